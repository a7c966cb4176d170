"""Checkpoints rebuild the model from the directory alone; normalization is part of them."""

import json

import numpy as np
import pytest
import torch
from helpers import synthetic_batch

from worldpilot.config import make_config
from worldpilot.data.normalize import NormalizationError, Normalizer
from worldpilot.model.checkpoint import CheckpointError, load_policy, read_checkpoint, save_policy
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
        assert meta.step == 123 and loaded.cfg == m.cfg == meta.model
        assert meta["step"] == 123  # the dict it replaced reads the same (worldpilot/train/feature_wam.py)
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


def test_the_record_types_what_a_policy_reads_and_old_checkpoints_keep_their_defaults(tmp_path):
    """config.json is read as a CheckpointRecord: the keys of extra a policy reads are typed, with the defaults a
    checkpoint written before them (or, for the WAM, with its former key wam_dir) runs with."""
    m = WorldPilot(make_config("baseline"))
    save_policy(tmp_path, m, 3, Normalizer(stats()), extra={"camera_names": ["a", "b", "c"], "image_size": 32,
                                                            "wam": "ws://h:1", "run_with": {"replan_every": 4}})
    rec = read_checkpoint(tmp_path)
    assert (rec.camera_names, rec.image_size, rec.wam, rec.run_with) == (("a", "b", "c"), 32, "ws://h:1",
                                                                         {"replan_every": 4})
    path = tmp_path / "config.json"
    old = json.loads(path.read_text())
    old["extra"] = {"wam_dir": "/w", "dataset": "d"}  # a checkpoint from before the keys (and the rename)
    path.write_text(json.dumps(old))
    rec = read_checkpoint(tmp_path)
    assert (rec.camera_names, rec.image_size, rec.wam_steps, rec.latent_step, rec.uncertainty_draws, rec.wam,
            rec.run_with) == (("agentview", "wrist"), 64, 5, 5, 0, "/w", {})
    assert rec.extra == old["extra"] and rec.to_dict() == old  # kept as written
    del old["extra"]
    path.write_text(json.dumps(old))
    assert read_checkpoint(tmp_path).extra == {} and load_policy(tmp_path)[1].step == 3


@pytest.mark.parametrize(("field", "value", "message"), [
    ("step", "12", "field 'step': expected an integer >= 0, found '12'"),
    ("files", ["model.safetensors"], "field 'files': expected a mapping of file names to sha256 digests, found 'list'"),
    ("normalizer", 3, r"field 'normalizer': expected a mapping \(Normalizer.to_dict\) or null, found 3"),
    ("model", {"nonsense": 1}, r"field 'model' is not a valid ModelConfig \(ModelConfig: unknown keys"),
    ("extra.image_size", 0, "field 'extra.image_size': expected an integer >= 1, found 0"),
    ("extra.camera_names", "agentview", "field 'extra.camera_names': expected a non-empty list of camera names, "
                                        "found 'agentview'"),
    ("extra.wam", 7, r"field 'extra.wam': expected a WAM directory or address \(a string\) or null, found 7"),
    ("extra.run_with", {"prior_every": True}, "field 'extra.run_with.prior_every': expected an integer >= 1, "
                                              "found True"),
])
def test_a_malformed_record_names_its_field_what_it_expects_and_what_it_found(tmp_path, field, value, message):
    m = WorldPilot(make_config("baseline"))
    save_policy(tmp_path, m, 1, Normalizer(stats()))
    path = tmp_path / "config.json"
    meta = json.loads(path.read_text())
    top, _, key = field.partition(".")
    if key:
        meta[top][key] = value
    else:
        meta[top] = value
    path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=f"{path}: {message}"):
        load_policy(tmp_path)
    if key:  # the writer checks the same record, before it writes anything
        with pytest.raises(CheckpointError, match=message):
            save_policy(tmp_path / "new", m, 1, Normalizer(stats()), extra={key: value})
        assert not (tmp_path / "new" / "model.safetensors").exists()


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
