"""The encoder shipped in worldpilot/pretrained/tabletop_encoder (the one `make demo` starts from).

It is a frozen artefact of the sim it was trained on: if the tabletop's colours, cameras, objects or layouts
change, it must be rebuilt (`make pretrained-encoder`). These tests fail when it no longer fits: the policy's
backbone settings must match it, and on freshly rendered grounding scenes (seeds it never saw) it must still
find the named object and place it.
"""

import json

import pytest
import torch

from worldpilot.config import make_config
from worldpilot.errors import UserError
from worldpilot.experiments.demo import PRESETS, PRETRAINED_ENCODER
from worldpilot.model.checkpoint import CheckpointError
from worldpilot.sim.grounding import make_shard
from worldpilot.sim.tabletop.tasks import TASKS
from worldpilot.train.pretrain_encoder import _evaluate, check_encoder_config, load_encoder, load_grounded_encoder


def test_shipped_encoder_loads_and_matches_the_policy_backbone():
    sd, meta = load_encoder(PRETRAINED_ENCODER)
    assert meta["step"] >= 1000  # a trained encoder, not a stub
    weights = PRETRAINED_ENCODER / "encoder.safetensors"
    assert meta["stored_dtype"] == "float16" and weights.stat().st_size < 5 * 2**20  # stays under git's 5 MB line
    cfg = make_config("baseline", backbone=dict(hand_state_dim=meta["backbone"]["hand_state_dim"]))
    check_encoder_config(meta, cfg.backbone, PRETRAINED_ENCODER)  # raises when the settings drifted apart
    assert any(k.startswith("keypoint_head") for k in sd)
    assert all(PRESETS[p].encoder_source == "pretrained" for p in ("default", "long"))


def test_shipped_encoder_still_sees_the_current_sim():
    torch.set_num_threads(1)
    enc = load_grounded_encoder(PRETRAINED_ENCODER)
    shipped = json.loads((PRETRAINED_ENCODER / "encoder.json").read_text())["metrics"]
    # 84 scenes no training shard holds (index far past any set's end, another seed)
    shard = make_shard(index=10**5, n=84, seed=7, image_size=enc.cfg.image_size, grid=enc.grid, tasks=list(TASKS))
    m = _evaluate(enc, shard, shard["task"])
    assert m["agentview_target"] >= 0.9, m
    assert m["target_offset_cm_median"] <= max(2.5, 2 * shipped["target_offset_cm_median"]), m


def test_corrupt_shipped_encoder_is_refused(tmp_path):
    for name in ("encoder.json", "encoder.safetensors"):
        (tmp_path / name).write_bytes((PRETRAINED_ENCODER / name).read_bytes())
    data = bytearray((tmp_path / "encoder.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (tmp_path / "encoder.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_encoder(tmp_path)


def test_demo_names_the_rebuild_when_the_shipped_encoder_is_damaged(tmp_path, monkeypatch):
    import worldpilot.experiments.demo as demo

    (tmp_path / "encoder.json").write_bytes((PRETRAINED_ENCODER / "encoder.json").read_bytes())
    (tmp_path / "encoder.safetensors").write_bytes(b"not the weights")
    monkeypatch.setitem(demo.PRETRAINED_ENCODERS, "tabletop", tmp_path)
    monkeypatch.setitem(demo.PRETRAINED_ENCODERS, "metaworld", tmp_path)
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="make pretrained-encoder` or"):
        demo._encoder(None, PRESETS["default"], "pretrained", tmp_path / "out", 0, [])
    with pytest.raises(UserError, match="make pretrained-encoder-metaworld"):
        demo._encoder(None, PRESETS["default"], "pretrained", tmp_path / "out", 0, [], "metaworld")
    (tmp_path / "encoder.safetensors").write_bytes((PRETRAINED_ENCODER / "encoder.safetensors").read_bytes())
    assert demo._encoder(None, PRESETS["default"], "pretrained", tmp_path / "out", 0, []) == tmp_path


def test_shipped_metaworld_encoder_reads_metaworlds_state_and_still_sees_its_sim():
    """worldpilot/pretrained/metaworld_encoder (`make pretrained-encoder-metaworld`), on 40 MT10 scenes it never saw."""
    from worldpilot.experiments.demo import PRETRAINED_ENCODERS
    from worldpilot.sim.metaworld import MT10, MetaworldEnv
    from worldpilot.sim.metaworld.grounding import make_shard as metaworld_shard

    torch.set_num_threads(1)
    where = PRETRAINED_ENCODERS["metaworld"]
    _, meta = load_encoder(where)
    assert meta["backbone"]["hand_state_dim"] == MetaworldEnv.state_dim and meta["settings"]["suite"] == "metaworld"
    assert meta["stored_dtype"] == "float16" and (where / "encoder.safetensors").stat().st_size < 5 * 2**20
    enc = load_grounded_encoder(where)
    shard = metaworld_shard(index=10**5, n=40, seed=7, image_size=enc.cfg.image_size, grid=enc.grid, tasks=list(MT10))
    m = _evaluate(enc, shard, shard["task"])
    assert m["agentview_target"] >= 0.9, m
    assert m["target_position_cm_median"] <= max(2.0, 2 * meta["metrics"]["target_position_cm_median"]), m
