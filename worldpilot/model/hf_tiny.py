"""A tiny, randomly initialised Qwen3-VL checkpoint directory (or Qwen2.5-VL / Qwen2-VL), written fully offline.

It stands in for a real Qwen3-VL directory (e.g. a downloaded Qwen/Qwen3-VL-2B-Instruct) in tests and
smoke runs: the same files (config.json, model.safetensors, tokenizer.json + tokenizer_config.json,
preprocessor_config.json), the same classes on load (Qwen3VLForConditionalGeneration, Qwen2Tokenizer,
Qwen2VLImageProcessor), the same special tokens, only every size is small. The byte-level BPE tokenizer
is trained here with the `tokenizers` library on a few hundred tabletop instructions, so nothing is
fetched from the hub.

    python -m worldpilot.model.hf_tiny OUT_DIR [FAMILY]    # writes the directory and prints its path
"""

from __future__ import annotations

import itertools
import json
import random
import sys
from importlib.util import find_spec
from pathlib import Path

import torch

# The Qwen2/Qwen3 special tokens the Qwen-VL processor and chat format rely on, in Qwen's order.
SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>",
)

_VERBS = ("pick up", "push", "lift", "move", "grasp", "slide", "put", "place", "stack", "nudge")
_COLOURS = ("red", "green", "blue", "yellow", "orange", "purple", "white", "black")
_OBJECTS = ("block", "cube", "bowl", "mug", "cup", "plate", "ball", "box")
_PLACES = ("on the plate", "in the bowl", "to the left", "to the right", "onto the tray", "next to the mug",
           "into the drawer", "behind the box", "in front of the cup", "on top of the cube")
_EXTRA = ("open the drawer", "close the drawer", "turn on the stove", "turn off the light", "open the microwave",
          "put both the alphabet soup and the tomato sauce in the basket",
          "activate the appliance used for cooking food", "what should the robot do next?")


def instruction_corpus(n: int = 400) -> list[str]:
    """A deterministic list of tabletop-style instructions (LIBERO-like), for training the tiny tokenizer."""
    combos = list(itertools.product(_VERBS, _COLOURS, _OBJECTS, _PLACES))
    picked = random.Random(0).sample(combos, max(0, n - len(_EXTRA)))
    sents = [f"{v} the {c} {o} {p}" for v, c, o, p in picked] + list(_EXTRA)
    return sents + [s.capitalize() + "." for s in sents[:50]]


def train_tokenizer(sentences: list[str], vocab_size: int = 512):
    """A byte-level BPE with Qwen2's normalizer, split regex and decoder, wrapped as a `Qwen2Tokenizer`."""
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX, Qwen2Tokenizer

    bpe = Tokenizer(models.BPE())
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    bpe.train_from_iterator(sentences, trainer)
    model = json.loads(bpe.to_str())["model"]
    # Qwen2Tokenizer rebuilds the same pipeline from vocab + merges, exactly as it does for a real checkpoint.
    tok = Qwen2Tokenizer(vocab=model["vocab"], merges=[tuple(m) for m in model["merges"]])
    tok.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    return tok


def _image_processor(patch_size: int, merge_size: int, image_size: int):
    """Qwen2VLImageProcessor (the class Qwen3-VL uses); its PIL twin where torchvision is absent (same config)."""
    import transformers

    cls = transformers.Qwen2VLImageProcessor if find_spec("torchvision") else transformers.Qwen2VLImageProcessorPil
    factor = patch_size * merge_size
    return cls(patch_size=patch_size, merge_size=merge_size, temporal_patch_size=2, image_mean=[0.5] * 3,
               image_std=[0.5] * 3, size={"shortest_edge": factor * factor, "longest_edge": (4 * image_size) ** 2})


def _vision_config(family: str, hidden: int, depth: int, patch: int, out: int, grid: int) -> dict:
    """The vision tower of each family at toy size; the 2x2 spatial merge and 2-frame patches are as released."""
    common = {"depth": depth, "num_heads": max(1, hidden // 16), "patch_size": patch, "spatial_merge_size": 2,
              "temporal_patch_size": 2}
    if family == "qwen3_vl":  # one DeepStack feature, added after text layer 0 (every merger is used, as DDP needs)
        return common | {"hidden_size": hidden, "intermediate_size": 2 * hidden, "out_hidden_size": out,
                         "num_position_embeddings": grid * grid, "deepstack_visual_indexes": [0]}
    if family == "qwen2_5_vl":  # windowed attention over 2x2 merge windows, full attention in the last block
        return common | {"hidden_size": hidden, "intermediate_size": 2 * hidden, "out_hidden_size": out,
                         "window_size": 2 * 2 * patch, "fullatt_block_indexes": [depth - 1]}
    return common | {"embed_dim": hidden, "hidden_size": out, "mlp_ratio": 2}  # qwen2_vl


def build_tiny_qwen_vl(out_dir: str | Path, family: str = "qwen3_vl", hidden_size: int = 64, num_layers: int = 2,
                       num_heads: int = 4, vision_hidden_size: int = 32, vision_depth: int = 2, patch_size: int = 8,
                       image_size: int = 64, vocab_size: int = 512, seed: int = 0) -> str:
    """Write a tiny random Qwen-VL of `family` ("qwen3_vl" | "qwen2_5_vl" | "qwen2_vl") to `out_dir`; return the path.

    With the defaults a 64x64 view is 8x8 patches of 8 pixels, merged 2x2 into 16 language-model tokens;
    the text model has `num_layers` decoder layers of width `hidden_size` (~0.2 M parameters in all).
    Loadable with `from_pretrained(out_dir)` and HF_HUB_OFFLINE=1.
    """
    import transformers

    classes = {"qwen3_vl": ("Qwen3VLConfig", "Qwen3VLForConditionalGeneration"),
               "qwen2_5_vl": ("Qwen2_5_VLConfig", "Qwen2_5_VLForConditionalGeneration"),
               "qwen2_vl": ("Qwen2VLConfig", "Qwen2VLForConditionalGeneration")}
    if family not in classes:
        raise ValueError(f"family: expected one of {sorted(classes)}, found {family!r}")
    if hidden_size % num_heads or (hidden_size // num_heads) % 8:
        raise ValueError(f"hidden_size ({hidden_size}) / num_heads ({num_heads}) must be a multiple of 8 "
                         "(the head dim carries the 3-axis M-RoPE)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = train_tokenizer(instruction_corpus(), vocab_size)
    ids = {t: tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}

    head_dim = hidden_size // num_heads
    half = head_dim // 2  # M-RoPE splits the head's frequencies over (t, h, w): Qwen3-VL [24, 20, 20] of 64
    if family == "qwen3_vl":
        rope = {"mrope_section": [half - 2 * (half // 4), half // 4, half // 4], "mrope_interleaved": True}
    else:  # Qwen2-VL / Qwen2.5-VL: contiguous sections, [16, 24, 24] of 64
        rope = {"mrope_section": [half // 4, half * 3 // 8, half - half // 4 - half * 3 // 8]}
    text = {
        "vocab_size": len(tok), "hidden_size": hidden_size, "intermediate_size": 2 * hidden_size,
        "num_hidden_layers": num_layers, "num_attention_heads": num_heads,
        "num_key_value_heads": max(1, num_heads // 2), "max_position_embeddings": 4096,
        "pad_token_id": tok.pad_token_id, "bos_token_id": None, "eos_token_id": tok.eos_token_id,
        "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0} | rope,
    }
    if family == "qwen3_vl":
        text["head_dim"] = head_dim
    config_cls, model_cls = (getattr(transformers, name) for name in classes[family])
    config = config_cls(
        text_config=text,
        vision_config=_vision_config(family, vision_hidden_size, vision_depth, patch_size, hidden_size,
                                     image_size // patch_size),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = model_cls(config)
    model.save_pretrained(out)
    tok.save_pretrained(out)
    _image_processor(patch_size, 2, image_size).save_pretrained(out)
    return str(out)


def build_tiny_qwen3vl(out_dir: str | Path, hidden_size: int = 64, **sizes) -> str:
    """A tiny random Qwen3-VL (Qwen3VLForConditionalGeneration) in `out_dir`: see `build_tiny_qwen_vl`."""
    return build_tiny_qwen_vl(out_dir, "qwen3_vl", hidden_size, **sizes)


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python -m worldpilot.model.hf_tiny OUT_DIR [qwen3_vl|qwen2_5_vl|qwen2_vl]")
    print(build_tiny_qwen_vl(*sys.argv[1:]))
