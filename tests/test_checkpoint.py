"""Checkpoints rebuild the model from the directory alone; normalization is part of them."""

import json

import numpy as np
import pytest
import torch
from helpers import synthetic_batch

from worldpilot.config import make_config
from worldpilot.data.normalize import NormalizationError, Normalizer
from worldpilot.model.checkpoint import CheckpointError, load_policy, save_policy
from worldpilot.model.world_pilot import WorldPilot


def stats(a=5, s=8):
    rng = np.random.default_rng(0)
    return {"action": {"mean": rng.normal(size=a), "std": rng.uniform(0.5, 2, a),
                       "q01": -np.ones(a), "q99": np.ones(a) * 3},
            "observation.state": {"mean": np.zeros(s), "std": np.ones(s), "q01": -np.ones(s), "q99": np.ones(s)}}


def test_round_trip_gives_identical_actions(tmp_path):
    torch.manual_seed(0)
    b = synthetic_batch()
    for preset in ("full", "per-step", "baseline"):
        m = WorldPilot(make_config(preset, action_dim=5, state_dim=8))
        for p in m.parameters():  # move off the zero-init so the comparison means something
            p.data.add_(0.01 * torch.randn_like(p))
        norm = Normalizer(stats(), {"action": "quantile", "observation.state": "mean_std"})
        save_policy(tmp_path / preset, m, 123, norm, extra={"camera_names": ["agentview", "wrist"]})
        loaded, meta, norm2 = load_policy(tmp_path / preset)
        noise = torch.randn(8, 10, 5)
        torch.testing.assert_close(m.eval().sample_actions(b.obs, b.prior, noise=noise),
                                   loaded.sample_actions(b.obs, b.prior, noise=noise), rtol=0, atol=0)
        assert meta["step"] == 123 and loaded.cfg == m.cfg
        x = np.random.default_rng(1).normal(size=(4, 5)).astype(np.float32)
        np.testing.assert_allclose(norm2.normalize("action", x), norm.normalize("action", x))
    files = sorted(p.name for p in (tmp_path / "full").iterdir())
    assert files == ["config.json", "model.safetensors"]  # nothing pickled


def test_damaged_checkpoints_raise_clear_errors(tmp_path):
    m = WorldPilot(make_config("baseline"))
    save_policy(tmp_path, m, 1, Normalizer(stats()))
    w = tmp_path / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-10] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_policy(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["normalizer"]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="normalizer"):
        load_policy(tmp_path)
    with pytest.raises(CheckpointError, match="config.json: missing"):
        load_policy(tmp_path / "nowhere")


def test_normalizer_modes_and_missing_keys():
    n = Normalizer(stats(), {"action": "quantile", "observation.state": "mean_std"})
    q = n.normalize("action", np.array([[-1.0] * 5, [3.0] * 5], dtype=np.float32))
    np.testing.assert_allclose(q, [[-1] * 5, [1] * 5], atol=1e-6)  # q01 -> -1, q99 -> +1
    x = torch.randn(3, 5)
    torch.testing.assert_close(n.unnormalize("action", n.normalize("action", x)), x, rtol=1e-5, atol=1e-5)
    with pytest.raises(NormalizationError, match="no statistics for feature 'observation.velocity'"):
        n.normalize("observation.velocity", x)
    with pytest.raises(NormalizationError, match="width 5"):
        n.normalize("action", torch.randn(3, 7))
    with pytest.raises(NormalizationError, match=r"lack \['q01', 'q99'\]"):
        Normalizer({"action": {"mean": [0.0], "std": [1.0]}}, "quantile")
