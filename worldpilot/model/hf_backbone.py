"""The `hf` VLA backbone: a transformers Qwen-VL model (Qwen3-VL; also Qwen2.5-VL, Qwen2-VL) from a local directory.

    prompt  = <|im_start|>user\\n {<|vision_start|> <|image_pad|> x n <|vision_end|>} x V  instruction <|im_end|>\\n
              <|im_start|>assistant\\n
    H, mask = last hidden states of the language model over that joint image + text sequence  (B, L, d)

This is the Qwen-VL chat format with the V camera views first, as a Qwen-VL user turn is written and as
ABot-M0 / starVLA feed their Qwen-VL backbones. Images go from uint8 tensors to patches in torch, on the
model's device (no PIL round trip; the arithmetic of the directory's Qwen2VLImageProcessor: smart resize,
rescale, normalize, patchify); the tokenizer is the directory's own. Batches are right-padded, so with the
causal language model a sample's hidden states do not depend on what it is batched with. Nothing is fetched
from the hub: every `from_pretrained` is `local_files_only`.

Only the multimodal base model is kept (vision tower + language model, no LM head): H is all we need,
and a head that never receives gradients would break DDP's unused-parameter check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from worldpilot.config import BackboneConfig
from worldpilot.types import Observation

# model_type values sharing the <|image_pad|> + image_grid_thw + M-RoPE interface, each tested on a tiny model
QWEN_VL_TYPES = ("qwen3_vl", "qwen2_5_vl", "qwen2_vl")


def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """Qwen-VL's resize rule: both sides a multiple of `factor`, area within [min_pixels, max_pixels], aspect kept."""
    h = max(factor, round(height / factor) * factor)
    w = max(factor, round(width / factor) * factor)
    if h * w > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h = max(factor, math.floor(height / beta / factor) * factor)
        w = max(factor, math.floor(width / beta / factor) * factor)
    elif h * w < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h = math.ceil(height * beta / factor) * factor
        w = math.ceil(width * beta / factor) * factor
    return h, w


@dataclass(frozen=True)
class QwenVLImagePrep:
    """The numbers of a Qwen2VLImageProcessor, applied to uint8 tensors in torch."""

    patch_size: int
    merge_size: int
    temporal_patch_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    rescale: float
    min_pixels: int
    max_pixels: int

    @staticmethod
    def from_pretrained(path: str | Path, min_pixels: int | None = None, max_pixels: int | None = None):
        from transformers import AutoImageProcessor

        ip = AutoImageProcessor.from_pretrained(path, local_files_only=True)
        size = ip.size if isinstance(ip.size, dict) else vars(ip.size)
        return QwenVLImagePrep(
            ip.patch_size, ip.merge_size, ip.temporal_patch_size, tuple(ip.image_mean), tuple(ip.image_std),
            ip.rescale_factor, min_pixels or size["shortest_edge"], max_pixels or size["longest_edge"])

    def grid(self, height: int, width: int) -> tuple[int, int]:
        """Patch grid (gh, gw) of one image of this size."""
        h, w = smart_resize(height, width, self.patch_size * self.merge_size, self.min_pixels, self.max_pixels)
        return h // self.patch_size, w // self.patch_size

    def tokens_per_image(self, height: int, width: int) -> int:
        gh, gw = self.grid(height, width)
        return gh * gw // self.merge_size**2

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images (N, H, W, 3) uint8 -> pixel_values (N * gh * gw, 3 * T * p * p) float, grid_thw (N, 3) long."""
        n, height, width, _ = images.shape
        gh, gw = self.grid(height, width)
        p, m, t = self.patch_size, self.merge_size, self.temporal_patch_size
        x = images.permute(0, 3, 1, 2).float()  # (N, 3, H, W) in [0, 255]
        if (gh * p, gw * p) != (height, width):
            down = gh * p < height or gw * p < width
            x = F.interpolate(x, size=(gh * p, gw * p), mode="bicubic", align_corners=False, antialias=down)
            x = x.clamp(0, 255).round()  # the processor resizes uint8 images, so it rounds here too
        mean = x.new_tensor(self.mean).view(1, 3, 1, 1)
        std = x.new_tensor(self.std).view(1, 3, 1, 1)
        x = (x * self.rescale - mean) / std  # (N, 3, gh*p, gw*p)
        # patch order: merge windows row-major, then the m x m patches inside each window (what the merger expects)
        x = x.view(n, 3, gh // m, m, p, gw // m, m, p).permute(0, 2, 5, 3, 6, 1, 4, 7)  # (N, gh/m, gw/m, m, m, 3, p, p)
        x = x.unsqueeze(6).expand(-1, -1, -1, -1, -1, -1, t, -1, -1)  # a still image fills all T frames
        pixel_values = x.reshape(n * gh * gw, 3 * t * p * p)
        grid_thw = torch.tensor([[1, gh, gw]] * n, dtype=torch.long, device=images.device)
        return pixel_values, grid_thw


class HFBackbone(nn.Module):
    """encode(obs) -> (H (B, L, d), mask (B, L) bool, True = real token); `width` = d, the LM hidden size.

    Trainable by default (part of theta); `cfg.freeze` turns gradients off and runs the VLM under no_grad.
    Optional fields, read from `cfg` when present: `hf_dtype` ("float32" | "bfloat16" | "float16" | "auto",
    default float32, the dtype the weights are loaded in), `hf_attn` (attn_implementation, default "sdpa") and
    `hf_grad_checkpointing` (bool). Constructor arguments override them; `min_pixels` / `max_pixels`
    override the directory's image processor (a 64x64 view is upscaled to 256x256 by Qwen3-VL's default).
    """

    def __init__(self, cfg: BackboneConfig, dtype: torch.dtype | str | None = None,
                 attn_implementation: str | None = None, gradient_checkpointing: bool | None = None,
                 min_pixels: int | None = None, max_pixels: int | None = None):
        super().__init__()
        from transformers import AutoConfig, AutoModelForImageTextToText, AutoTokenizer

        path = Path(cfg.hf_path or "")
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"BackboneConfig.hf_path: no config.json in {str(path)!r}; point it at a local "
                                    "transformers model directory (download it beforehand, see docs/hf_backbone.md)")
        config = AutoConfig.from_pretrained(path, local_files_only=True)
        if config.model_type not in QWEN_VL_TYPES:
            raise ValueError(f"HFBackbone: model_type {config.model_type!r} in {str(path)!r} is not supported "
                             f"(supported: {QWEN_VL_TYPES})")
        dtype = dtype or getattr(cfg, "hf_dtype", None) or torch.float32
        dtype = getattr(torch, dtype) if isinstance(dtype, str) and dtype != "auto" else dtype  # "auto": as saved
        attn = attn_implementation or getattr(cfg, "hf_attn", None) or "sdpa"
        full = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True, dtype=dtype,
                                                           attn_implementation=attn)
        self.vlm = full.model  # vision tower + language model; the LM head is dropped with `full`
        if gradient_checkpointing is None:
            gradient_checkpointing = getattr(cfg, "hf_grad_checkpointing", False)
        if gradient_checkpointing:  # recompute each layer in backward: memory for time, same gradients
            kwargs = {"use_reentrant": False}
            if hasattr(self.vlm, "activation_checkpointing_enable"):  # transformers >= 5.2x name
                self.vlm.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
            else:
                self.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)
        self.tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
        if self.tokenizer.pad_token_id is None:
            self.tokenizer.pad_token = self.tokenizer.eos_token
        self.prep = QwenVLImagePrep.from_pretrained(path, min_pixels, max_pixels)
        self.image_token_id = config.image_token_id
        self.image_token = self.tokenizer.convert_ids_to_tokens(config.image_token_id)
        self.vision_start = self.tokenizer.convert_ids_to_tokens(config.vision_start_token_id)
        self.vision_end = self.tokenizer.convert_ids_to_tokens(config.vision_end_token_id)
        self.width = config.get_text_config().hidden_size  # d
        self.frozen = cfg.freeze
        if self.frozen:
            self.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.vlm.eval()
        return self

    def prompt(self, instruction: str, num_views: int, tokens_per_image: int) -> str:
        """The user turn: V image placeholders (each expanded to its token count), then the instruction."""
        views = (self.vision_start + self.image_token * tokens_per_image + self.vision_end) * num_views
        return f"<|im_start|>user\n{views}{instruction}<|im_end|>\n<|im_start|>assistant\n"

    def inputs(self, obs: Observation) -> dict[str, torch.Tensor]:
        """The language model's inputs for a batch, on the model's device (what Qwen3VLProcessor would give)."""
        device = self.vlm.get_input_embeddings().weight.device
        v, height, width = obs.images.shape[1:4]
        n = self.prep.tokens_per_image(height, width)
        text = [self.prompt(s, v, n) for s in obs.instruction]
        tok = self.tokenizer(text, padding=True, padding_side="right", return_tensors="pt")
        input_ids = tok["input_ids"].to(device)  # (B, L)
        pixel_values, grid_thw = self.prep(obs.images.to(device).flatten(0, 1))  # (B*V*gh*gw, 3*T*p*p), (B*V, 3)
        return {
            "input_ids": input_ids,
            "attention_mask": tok["attention_mask"].to(device),  # (B, L), 1 = real token
            "pixel_values": pixel_values.to(self.vlm.dtype),
            "image_grid_thw": grid_thw,
            "mm_token_type_ids": (input_ids == self.image_token_id).int(),  # 1 = image token: M-RoPE's grid positions
        }

    def encode(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        inputs = self.inputs(obs)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            out = self.vlm(**inputs, use_cache=False)
        h = out.last_hidden_state.float()  # (B, L, d), float32 whatever dtype the VLM runs in
        return h, inputs["attention_mask"].bool()  # (B, L)

    forward = encode
