"""`worldpilot train --strategy fsdp`: FSDP2 over gloo with 2 processes on the tiny random Qwen3-VL. The sharded
loss equals the one-process loss on the same global batch; a killed and resumed run continues the loss curve
of an uninterrupted one exactly; the exported checkpoint loads into `Policy` and acts; bad combinations fail
naming the flag."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from worldpilot.cli import main
from worldpilot.errors import UserError

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1",
       "TRANSFORMERS_OFFLINE": "1"}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "d"
    assert main(["collect", "--suite", "tabletop", "--episodes", "3", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    from fixtures.hf_tiny import build_tiny_qwen3vl

    return build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny_qwen3vl"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(*args: str) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}", *args]
    r = subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]


def log(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def launched(data, tiny_dir, tmp_path_factory):
    """One 2-process launch of tests/fsdp_parity_worker.py: the parity steps, the straight run, and the first two
    steps of the run the resume test continues (through the Python API, on the launch's group)."""
    out = tmp_path_factory.mktemp("fsdp")
    torchrun(str(REPO / "tests" / "fsdp_parity_worker.py"), tiny_dir, str(out), str(data))
    return out


def test_fsdp_two_processes_match_one_process_on_the_same_global_batch(tiny_dir, launched):
    from fsdp_parity_worker import FixedNoiseLoss, build_model, run_steps

    got = json.loads((launched / "losses.json").read_text())
    # every VLM decoder layer and vision block and every head block is a unit (2 + 2 + 2 here), then the root
    assert got["world_size"] == 2 and got["fsdp_units"] >= 7 and got["sharded_params"] > 0
    model = build_model(tiny_dir)
    init = {k: v.clone() for k, v in model.state_dict().items()}
    ref = run_steps(model, FixedNoiseLoss(model), rank=0, world=1)
    assert len(ref) == 3 and ref[0] != ref[-1]  # the steps moved the loss
    assert got["losses"] == pytest.approx(ref, rel=1e-5, abs=1e-6)
    sharded = load_file(launched / "weights.safetensors")
    full = model.state_dict()
    assert sharded.keys() == full.keys()
    for k, v in full.items():  # after 3 AdamW steps: the one-process weights, to 1% of how far they moved
        moved = (v - init[k]).abs().max().item()
        assert (sharded[k] - v).abs().max().item() <= 0.01 * moved + 1e-7, (k, moved)
    assert (full["backbone.vlm.language_model.layers.0.mlp.up_proj.weight"]
            - init["backbone.vlm.language_model.layers.0.mlp.up_proj.weight"]).abs().max() > 1e-4


def test_fsdp_resume_continues_exactly_and_the_export_acts(data, tiny_dir, launched):
    """A run stopped at step 2 of 4 (the worker's `killed`) and resumed from the command line in a new 2-process
    launch equals the worker's uninterrupted `straight` run: the same loss curve and exported EMA weights."""
    args = ["-m", "worldpilot.cli", "train", "--data", str(data), "--preset", "baseline", "--batch-size", "2",
            "--warmup", "1", "--threads", "1", "--no-progress", "--device", "cpu", "--strategy", "fsdp", "--backbone",
            "hf", "--hf-path", tiny_dir, "--log-every", "1", "--save-every", "2", "--out", str(launched / "killed")]
    assert [r["step"] for r in log(launched / "killed")] == [1, 2]
    torchrun(*args, "--steps", "4", "--resume")
    a, b = log(launched / "straight"), log(launched / "killed")
    assert [r["step"] for r in b] == [1, 2, 3, 4]
    assert [r["loss"] for r in a] == pytest.approx([r["loss"] for r in b], rel=1e-6)
    assert len({r["loss"] for r in a}) == 4
    state = launched / "killed" / "state"
    assert sorted(p.name for p in state.glob("dcp-*")) == ["dcp-00000004"]  # the older shards are removed
    assert {p.name for p in (state / "dcp-00000004").iterdir()} >= {".metadata", "__0_0.distcp", "__1_0.distcp"}
    ea = load_file(launched / "straight" / "checkpoint" / "model.safetensors")
    eb = load_file(launched / "killed" / "checkpoint" / "model.safetensors")
    assert ea.keys() == eb.keys() and all(torch.equal(ea[k], eb[k]) for k in ea)
    from worldpilot.runtime.policy import Policy

    policy = Policy.from_checkpoint(launched / "killed")  # the format of a DDP run's checkpoint
    assert policy.model.cfg.backbone.kind == "hf" and json.loads(
        (launched / "killed" / "checkpoint" / "config.json").read_text())["step"] == 4
    rng = np.random.default_rng(0)
    obs = {cam: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for cam in policy.camera_names}
    obs.update(instruction="pick up the red block", state=np.zeros(policy.model.cfg.state_dim, np.float32))
    actions = policy.infer(obs)["actions"]
    assert actions.shape == (policy.model.cfg.action_horizon, policy.model.cfg.action_dim)
    assert np.isfinite(actions).all()


def train_args(data, out, *extra) -> list[str]:
    return ["train", "--data", str(data), "--preset", "baseline", "--out", str(out), "--batch-size", "4",
            "--log-every", "1", "--warmup", "2", "--threads", "1", "--no-progress", "--device", "cpu", "--steps", "2",
            *extra]


def in_process(data, out, *extra):
    assert main(train_args(data, out, *extra)) == 0


def refused(capsys, data, out, *extra) -> str:
    """The command's one-line error (exit status 2)."""
    capsys.readouterr()
    assert main(train_args(data, out, *extra)) == 2
    return capsys.readouterr().err


def test_fsdp_as_a_world_of_one_and_what_it_refuses(data, tmp_path, capsys, monkeypatch):
    in_process(data, tmp_path / "ddp")
    in_process(data, tmp_path / "fsdp", "--strategy", "fsdp")  # no torchrun: a one-process group
    assert not torch.distributed.is_initialized()  # and it is gone again
    a, b = log(tmp_path / "ddp"), log(tmp_path / "fsdp")
    assert [r["loss"] for r in a] == pytest.approx([r["loss"] for r in b], rel=1e-5)
    wa = load_file(tmp_path / "ddp" / "checkpoint" / "model.safetensors")
    wb = load_file(tmp_path / "fsdp" / "checkpoint" / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)
    assert "setting 'strategy' was 'ddp', now 'fsdp'" in refused(
        capsys, data, tmp_path / "ddp", "--strategy", "fsdp", "--resume", "--steps", "3")
    assert "setting 'strategy' was 'fsdp', now 'ddp'" in refused(capsys, data, tmp_path / "fsdp", "--resume")
    assert "setting 'fsdp' was" in refused(capsys, data, tmp_path / "fsdp", "--strategy", "fsdp",
                                           "--fsdp-param-dtype", "bfloat16", "--resume")
    shard = tmp_path / "fsdp" / "state" / "dcp-00000002" / "__0_0.distcp"
    shard.write_bytes(shard.read_bytes()[:-1] + bytes([shard.read_bytes()[-1] ^ 1]))
    assert "__0_0.distcp: sha256 does not match state.json" in refused(
        capsys, data, tmp_path / "fsdp", "--strategy", "fsdp", "--resume", "--steps", "3")
    assert not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="--fsdp-param-dtype / --activation-checkpointing: expected with"):
        in_process(data, tmp_path / "x", "--fsdp-param-dtype", "bfloat16")
    with pytest.raises(UserError, match="--verify-sync: compares DDP replicas, found --strategy fsdp"):
        in_process(data, tmp_path / "x", "--strategy", "fsdp", "--verify-sync")


def test_fsdp_bfloat16_and_activation_checkpointing_train(data, tiny_dir, tmp_path):
    """bfloat16 gathered parameters (CPU autocast) give finite losses; recomputation leaves the loss as it was."""
    hf = ("--strategy", "fsdp", "--backbone", "hf", "--hf-path", tiny_dir)
    in_process(data, tmp_path / "plain", *hf)
    in_process(data, tmp_path / "ac", *hf, "--activation-checkpointing")
    in_process(data, tmp_path / "bf16", *hf, "--fsdp-param-dtype", "bfloat16", "--activation-checkpointing")
    assert [r["loss"] for r in log(tmp_path / "plain")] == pytest.approx([r["loss"] for r in log(tmp_path / "ac")],
                                                                         rel=1e-5)
    bf16 = log(tmp_path / "bf16")
    assert all(np.isfinite(r["loss"]) and np.isfinite(r["grad_norm"]) for r in bf16)
    assert load_file(tmp_path / "bf16" / "checkpoint" / "model.safetensors")["head.out.weight"].dtype == torch.float32
