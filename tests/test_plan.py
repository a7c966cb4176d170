"""`worldpilot plan`: the model built on the meta device has the parameters of the model built for real (a tiny
random Qwen3-VL through the same code path), Qwen3-VL-4B's published count, the memory arithmetic, the printed
table, and bad flags named."""

from __future__ import annotations

import pytest
import torch
from fixtures.hf_tiny import build_tiny_qwen3vl

from worldpilot.cli import main
from worldpilot.config import make_config
from worldpilot.experiments.plan import (
    PlanRun,
    build_meta,
    make_plan,
    parameter_counts,
    plan_config,
    state_bytes,
    vlm_config,
)
from worldpilot.model.world_pilot import WorldPilot

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny_qwen3vl_plan"))


@pytest.mark.parametrize("preset,head", [("full", {}), ("full@release", dict(width=64, depth=4, heads=4))])
def test_meta_model_has_the_real_models_parameters(tiny_dir, preset, head):
    cfg = make_config(preset, backbone=dict(kind="hf", hf_path=tiny_dir), head=head,
                      steering=dict(latent_dim=48))
    torch.manual_seed(0)
    real = WorldPilot(cfg)  # built normally: HFBackbone loads the directory's weights
    meta = build_meta(cfg, vlm_config(tiny_dir))
    assert all(p.is_meta for p in meta.parameters()) and all(b.is_meta for b in meta.buffers())
    assert parameter_counts(meta) == parameter_counts(real)
    shapes = lambda m: {k: tuple(v.shape) for k, v in m.state_dict().items()}  # noqa: E731
    assert shapes(meta) == shapes(real)


def test_qwen3_vl_4b_on_meta_is_the_published_model():
    plan = make_plan(PlanRun(dry_run=True))
    c = plan["parameters"]
    assert plan["meta"] and c["backbone"] == 4_437_815_808  # Qwen3-VL-4B-Instruct (its LM head tied)
    assert c["total"] == c["trainable"] == c["backbone"] + c["steering"] + c["head"]
    cfg = plan_config("full@release", "qwen3-vl-4b")
    d = 2560
    latent = 12544 * d + d + 2 * d + (4 * d * d + 4 * d) + 2 * d  # Linear, rho_fut + null, attention, post-norm
    action = (2 * 10 * 7 * 768 + 768) + (768 * 768 + 768) + 768
    assert c["steering"] == latent + action and cfg.head.width == 768
    assert plan["seq_len"] == 2 * (7 * 7 + 2) + 40 and plan["global_batch"] == 64
    s = plan["state_bytes_per_gpu"]
    p = c["total"]
    assert s["adamw_moments_fp32"] == 8 * p / 8 and s["weights_fp32"] == 4 * p / 8 and s["ema_fp32"] == 0
    assert plan["tokens_per_s_per_gpu"] == pytest.approx(50000 * 8 * plan["seq_len"] / (24 * 3600))


def test_strategies_shard_what_they_shard():
    counts = {"total": 1000, "trainable": 800}
    fsdp = state_bytes(counts, PlanRun(gpus=4, strategy="fsdp", ema=True))
    ddp = state_bytes(counts, PlanRun(gpus=4, strategy="ddp", ema=True))
    zero2 = state_bytes(counts, PlanRun(gpus=4, strategy="zero2", dtype="float32"))
    assert ddp["total"] == 4 * fsdp["total"] == (4 + 2) * 1000 + (4 + 8 + 4) * 800
    assert zero2 == {"weights_fp32": 4000, "weights_compute": 0, "grads_fp32": 800, "adamw_moments_fp32": 1600,
                     "ema_fp32": 0, "total": 6400}


def test_cli_prints_the_table(tiny_dir, capsys):
    assert main(["plan", "--preset", "full", "--vlm", tiny_dir, "--gpus", "2", "--dry-run"]) == 0
    out = capsys.readouterr().out
    real = WorldPilot(make_config("full", backbone=dict(kind="hf", hf_path=tiny_dir)))
    total = sum(p.numel() for p in real.parameters())
    assert "| parameters, total |" in out and f"{total / 1e6:,.1f} M" in out
    for row in ("backbone", "steering", "head", "AdamW moments per GPU", "activations per GPU", "tokens/s per GPU"):
        assert row in out


@pytest.mark.parametrize("argv,named", [(["--gpus", "0"], "--gpus"), (["--batch-size", "0"], "--batch-size"),
                                        (["--hours", "0"], "--hours"), (["--vlm", "/no/such/dir"], "--vlm")])
def test_bad_flags_are_named(argv, named, capsys):
    assert main(["plan", "--dry-run", *argv]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
