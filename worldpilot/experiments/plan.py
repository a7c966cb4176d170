"""`worldpilot plan`: what a real-scale training run needs, from the model built on the meta device (nothing allocated).

    worldpilot plan --preset full@release --vlm qwen3-vl-4b --gpus 8 --dry-run

The policy is built as `worldpilot train` builds it (`make_config(preset)` with an `hf` backbone, `WorldPilot`), but
under `torch.device("meta")` and with the VLM made from its config alone (`MetaVLM`: the same `vlm` module tree as
`HFBackbone`, no tokenizer, no weights): `qwen3-vl-4b` is Qwen3-VL-4B-Instruct's published config.json, written
below (there is no hub access), or `--vlm DIR` reads DIR/config.json only. Printed, per GPU where it says so:

- parameters: total, trainable, and per part (backbone, steering = Latent + Action Steering, head);
- state bytes, as docs/scale.md counts them: float32 master weights (4 B/param), the bfloat16 compute copy (2 B, with
  `--dtype bfloat16`), float32 gradients (4 B per trainable), AdamW's two float32 moments (8 B per trainable) and,
  with `--ema`, a float32 EMA (4 B per trainable); `--strategy fsdp` shards all of it over `--gpus`, `ddp`
  replicates all of it, `zero2` (the release's DeepSpeed ZeRO-2) shards gradients and moments only;
- activations (an estimate; `activation_estimate`): `--batch-size` samples per GPU of `--seq-len` tokens;
- throughput needed: tokens (and samples) per second per GPU to finish `--steps` steps in `--hours` hours.

The defaults are the release's recipe (docs/libero.md, "The paper and the authors' release"): 8 samples per GPU,
50,000 steps, no EMA, bfloat16, gradient checkpointing on. The command runs in a few seconds on a CPU (most of it
importing transformers) and only ever plans: `--dry-run` says so on the command line.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from worldpilot.config import PRESETS, VARIANTS, ModelConfig, make_config
from worldpilot.errors import UserError
from worldpilot.model.hf_backbone import QWEN_VL_TYPES
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.settings import add_fields, from_args, setting

# Qwen/Qwen3-VL-4B-Instruct's config.json (the model ABot-M0 and the release start from), the values that shape it
QWEN3_VL_4B = {
    "image_token_id": 151655, "video_token_id": 151656, "vision_start_token_id": 151652,
    "vision_end_token_id": 151653, "tie_word_embeddings": True,
    "text_config": {
        "attention_bias": False, "attention_dropout": 0.0, "bos_token_id": 151643, "eos_token_id": 151645,
        "head_dim": 128, "hidden_act": "silu", "hidden_size": 2560, "initializer_range": 0.02,
        "intermediate_size": 9728, "max_position_embeddings": 262144, "num_attention_heads": 32,
        "num_hidden_layers": 36, "num_key_value_heads": 8, "rms_norm_eps": 1e-6,
        "rope_scaling": {"mrope_interleaved": True, "mrope_section": [24, 20, 20], "rope_type": "default"},
        "rope_theta": 5000000, "tie_word_embeddings": True, "vocab_size": 151936,
    },
    "vision_config": {
        "deepstack_visual_indexes": [5, 11, 17], "depth": 24, "hidden_act": "gelu_pytorch_tanh", "hidden_size": 1024,
        "in_channels": 3, "initializer_range": 0.02, "intermediate_size": 4096, "num_heads": 16,
        "num_position_embeddings": 2304, "out_hidden_size": 2560, "patch_size": 16, "spatial_merge_size": 2,
        "temporal_patch_size": 2,
    },
}
KNOWN_BACKBONES = {"qwen3-vl-4b": QWEN3_VL_4B}
STRATEGIES = ("fsdp", "zero2", "ddp")
GB = 1e9


class PlanError(UserError):
    """A bad `worldpilot plan` flag."""


@dataclass(frozen=True)
class PlanRun:
    preset: str = setting("full@release", "preset or variant (docs/design.md §3)",
                          choices=tuple(sorted(PRESETS)) + tuple(sorted(VARIANTS)))
    vlm: str = setting("qwen3-vl-4b", "the VLM: qwen3-vl-4b (its published config, built in) or a local model "
                                      "directory, of which only config.json is read", metavar="NAME|DIR",
                       was="--backbone")
    gpus: int = setting(8, "GPUs the run is spread over")
    strategy: str = setting("fsdp", "fsdp: weights, gradients and AdamW moments sharded over --gpus; zero2 (the "
                                    "release's DeepSpeed ZeRO-2): gradients and moments sharded; ddp: nothing "
                                    "sharded", choices=STRATEGIES)
    dtype: str = setting("bfloat16", "compute dtype (bfloat16 adds a 2-byte copy of the weights and halves the "
                                     "activations)", choices=("bfloat16", "float32"))
    batch_size: int = setting(8, "samples per GPU per step (the release: 8)")
    seq_len: int = setting(0, "tokens per sample through the VLM (0: --views images of --image-size plus "
                              "--text-tokens)")
    views: int = setting(2, "camera images per sample")
    image_size: int = setting(224, "side of each (square) image, pixels")
    text_tokens: int = setting(40, "prompt tokens besides the images (chat template and instruction)")
    steps: int = setting(50000, "optimizer steps (the release: 50,000)")
    hours: float = setting(24.0, "wall-clock budget for --steps")
    ema: bool = setting(False, "count a float32 EMA of the trainable weights (the release keeps none)")
    activation_checkpointing: bool = setting(True, "estimate activations without per-layer recomputation (the "
                                                   "release recomputes)", flag="--no-activation-checkpointing",
                                             dest_off=True)
    dry_run: bool = setting(False, "build on the meta device and print the plan (the only mode: plan never "
                                   "allocates weights or runs a step)")
    json: Path | None = setting(None, "also write the numbers to this JSON file", kind=Path, metavar="FILE")

    def __post_init__(self):
        for name in ("gpus", "batch_size", "views", "image_size", "steps"):
            if getattr(self, name) < 1:
                raise PlanError(f"plan: --{name.replace('_', '-')}: expected a positive integer, found "
                                f"{getattr(self, name)}")
        for name in ("seq_len", "text_tokens"):
            if getattr(self, name) < 0:
                raise PlanError(f"plan: --{name.replace('_', '-')}: expected an integer >= 0, found "
                                f"{getattr(self, name)}")
        if not self.hours > 0:
            raise PlanError(f"plan: --hours: expected a positive number of hours, found {self.hours}")


def vlm_config(backbone: str):
    """The transformers config of `backbone`: a built-in name or a local directory's config.json (nothing else read)."""
    from transformers import AutoConfig, Qwen3VLConfig

    if backbone in KNOWN_BACKBONES:
        return Qwen3VLConfig(**copy.deepcopy(KNOWN_BACKBONES[backbone]))
    path = Path(backbone)
    if not (path / "config.json").is_file():
        raise PlanError(f"plan: --vlm: expected one of {sorted(KNOWN_BACKBONES)} or a model directory with a "
                        f"config.json, found {backbone!r}")
    config = AutoConfig.from_pretrained(path, local_files_only=True)
    if config.model_type not in QWEN_VL_TYPES:
        raise PlanError(f"plan: --vlm: model_type {config.model_type!r} in {str(path)!r} is not supported "
                        f"(supported: {QWEN_VL_TYPES})")
    return config


class MetaVLM(nn.Module):
    """Stands in for `HFBackbone` when only the parameters matter: the same `vlm` (the VLM's vision tower and
    language model, its LM head dropped) built from a config, so its state dict has HFBackbone's names and shapes."""

    def __init__(self, config, freeze: bool = False):
        super().__init__()
        from transformers import AutoModelForImageTextToText

        self.vlm = AutoModelForImageTextToText.from_config(config).model
        self.width = config.get_text_config().hidden_size
        if freeze:
            self.requires_grad_(False)


def build_meta(cfg: ModelConfig, config) -> WorldPilot:
    """The policy of `cfg` with the VLM of transformers config `config`, every tensor on the meta device."""
    with torch.device("meta"):
        return WorldPilot(cfg, backbone=MetaVLM(config, cfg.backbone.freeze))


def plan_config(preset: str, backbone: str) -> ModelConfig:
    return make_config(preset, backbone=dict(kind="hf", hf_path=backbone))


def count(module: nn.Module | None, trainable: bool = False) -> int:
    if module is None:
        return 0
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable)


def parameter_counts(model: WorldPilot) -> dict[str, int]:
    """total, trainable and per part; the parts add up to the total (an assertion, not a hope)."""
    steering = [model.latent_steering, model.action_steering, model.gate, model.age_dyn, model.age_act]
    parts = {"backbone": count(model.backbone), "steering": sum(count(m) for m in steering),
             "head": count(model.head)}
    total = count(model)
    if sum(parts.values()) != total:
        raise AssertionError(f"plan: parts {parts} do not add up to the model's {total} parameters")
    return {"total": total, "trainable": count(model, trainable=True), **parts}


def sequence_length(job: PlanRun, config) -> int:
    """--seq-len, or Qwen-VL's tokens for --views images (patches merged m x m, a vision start and end each) plus
    --text-tokens."""
    if job.seq_len:
        return job.seq_len
    v = config.vision_config
    side = math.ceil(job.image_size / (v.patch_size * v.spatial_merge_size))  # the processor's resize, rounded up
    return job.views * (side * side + 2) + job.text_tokens


def state_bytes(counts: dict[str, int], job: PlanRun) -> dict[str, float]:
    """Bytes per GPU of the weights, gradients, optimizer and EMA, under --strategy over --gpus (docs/scale.md)."""
    n = job.gpus
    shard_w = n if job.strategy == "fsdp" else 1
    shard_go = 1 if job.strategy == "ddp" else n
    p, t = counts["total"], counts["trainable"]
    out = {"weights_fp32": 4 * p / shard_w, "weights_compute": (2 * p / shard_w) if job.dtype == "bfloat16" else 0,
           "grads_fp32": 4 * t / shard_go, "adamw_moments_fp32": 8 * t / shard_go,
           "ema_fp32": (4 * t / shard_w) if job.ema else 0}
    out["total"] = sum(out.values())
    return out


def activation_estimate(cfg: ModelConfig, config, job: PlanRun, seq: int) -> dict[str, float]:
    """Bytes of activations kept for backward per GPU, an estimate. Elements saved per token per layer:

        language model  4h + 3q + 3kv + 4i   (2 RMSNorm ins and outs; q, k, v and the q/k norms; the attention
                                              output; gate, up, act(gate), act(gate)*up), h the width, q = heads x
                                              head_dim, kv = kv_heads x head_dim, i the MLP width
        vision tower    8h_v + 2i_v per patch (2 LayerNorm ins and outs, q, k, v, attention output; fc1 and GELU)
        action head     16w per token per block (norms, q, k, v, attention output, MLP 4w and GELU 4w) over its
                        P + K tokens, and 2wL more per cross-attending block (k, v over H̄), for batch x tau_draws rows

    times the compute dtype's bytes. Attention is SDPA / flash (no L² term); with activation checkpointing each VLM
    layer keeps only its input (h per token, h_v per patch) and one layer is recomputed at a time. Not counted: the
    CUDA context and allocator slack, communication buckets, optimizer temporaries, DeepStack's merged features
    (3 x the merged tokens x h, small), Latent Steering (L x d).
    """
    t, v = config.get_text_config(), config.vision_config
    e, b = (2 if job.dtype == "bfloat16" else 4), job.batch_size
    q, kv = t.num_attention_heads * t.head_dim, t.num_key_value_heads * t.head_dim
    a_lm = 4 * t.hidden_size + 3 * q + 3 * kv + 4 * t.intermediate_size
    a_v = 8 * v.hidden_size + 2 * v.intermediate_size
    side = math.ceil(job.image_size / (v.patch_size * v.spatial_merge_size)) * v.spatial_merge_size
    patches = job.views * side * side  # per sample
    lm_layers, v_layers = t.num_hidden_layers, v.depth
    if job.activation_checkpointing:
        lm = b * seq * (lm_layers * t.hidden_size + a_lm) * e
        vis = b * patches * (v_layers * v.hidden_size + a_v) * e
    else:
        lm = b * seq * lm_layers * a_lm * e
        vis = b * patches * v_layers * a_v * e
    hc, act = cfg.head, cfg.steering.action
    prior_tokens = {"token": 1, "per-step": cfg.action_horizon, "raw": cfg.action_horizon}.get(act, 0)
    tokens = int(hc.use_state and cfg.state_dim > 0) + prior_tokens + hc.num_queries + cfg.action_horizon
    cross_blocks = hc.depth if hc.block_layout == "self+cross" else (hc.depth + 1) // 2
    rows = b * cfg.flow.tau_draws
    head = rows * (hc.depth * 16 * hc.width * tokens + cross_blocks * 2 * hc.width * seq) * e
    return {"language_model": lm, "vision_tower": vis, "action_head": head, "total": lm + vis + head}


def make_plan(job: PlanRun) -> dict:
    """Everything `plan` prints, as numbers."""
    config = vlm_config(job.vlm)
    cfg = plan_config(job.preset, job.vlm)
    model = build_meta(cfg, config)
    meta = all(p.is_meta for p in model.parameters())
    counts = parameter_counts(model)
    seq = sequence_length(job, config)
    tokens = job.steps * job.batch_size * seq
    seconds = job.hours * 3600
    return {"preset": job.preset, "backbone": job.vlm, "gpus": job.gpus, "strategy": job.strategy,
            "dtype": job.dtype, "batch_size": job.batch_size, "seq_len": seq, "steps": job.steps, "hours": job.hours,
            "meta": meta, "parameters": counts, "state_bytes_per_gpu": state_bytes(counts, job),
            "activation_bytes_per_gpu": activation_estimate(cfg, config, job, seq),
            "tokens_per_s_per_gpu": tokens / seconds, "samples_per_s_per_gpu": job.steps * job.batch_size / seconds,
            "global_batch": job.batch_size * job.gpus}


def markdown(plan: dict) -> str:
    """The plan as a table."""
    c, s, a = plan["parameters"], plan["state_bytes_per_gpu"], plan["activation_bytes_per_gpu"]
    m = lambda n: f"{n / 1e6:,.1f} M"  # noqa: E731
    g = lambda x: f"{x / GB:,.2f} GB"  # noqa: E731
    rows = [
        ("parameters, total", m(c["total"])), ("parameters, trainable", m(c["trainable"])),
        ("  backbone", m(c["backbone"])), ("  steering (latent + action)", m(c["steering"])),
        ("  head", m(c["head"])),
        (f"weights per GPU (fp32 master{' + bf16 copy' if plan['dtype'] == 'bfloat16' else ''})",
         g(s["weights_fp32"] + s["weights_compute"])),
        ("gradients per GPU (fp32)", g(s["grads_fp32"])),
        ("AdamW moments per GPU (fp32 m, v)", g(s["adamw_moments_fp32"])),
        ("EMA per GPU", g(s["ema_fp32"])), ("state per GPU, total", g(s["total"])),
        (f"activations per GPU ({plan['batch_size']} x {plan['seq_len']} tokens)", g(a["total"])),
        ("  language model / vision tower / head", f"{g(a['language_model'])} / {g(a['vision_tower'])} / "
                                                   f"{g(a['action_head'])}"),
        ("state + activations per GPU", g(s["total"] + a["total"])),
        (f"tokens/s per GPU for {plan['steps']:,} steps in {plan['hours']:g} h",
         f"{plan['tokens_per_s_per_gpu']:,.0f} ({plan['samples_per_s_per_gpu']:.2f} samples/s)"),
    ]
    head = (f"plan: {plan['preset']} on {plan['backbone']}, {plan['gpus']} GPUs, {plan['strategy']}, "
            f"{plan['dtype']}, global batch {plan['global_batch']} (built on the meta device: no weights allocated)")
    lines = [head, "", "| quantity | value |", "| --- | --- |"] + [f"| {k} | {v} |" for k, v in rows]
    return "\n".join(lines)


def add_arguments(p) -> None:
    add_fields(p, PlanRun)


def run(args) -> int:
    job = from_args(args, PlanRun)
    plan = make_plan(job)
    print(markdown(plan))
    if job.json:
        Path(job.json).write_text(json.dumps(plan, indent=1) + "\n")
    return 0
