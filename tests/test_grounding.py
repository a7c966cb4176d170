"""The grounding set and the grounded encoder's pretraining.

1. labels: the target / goal heat of `make_shard` is where the named things are (checked against the env's own
   instruction, against a geometric projection of the object, and causally by moving the target);
2. `make_grounding_set` resumes after a crash to the same arrays, refuses other settings, and
   `load_grounding_set` refuses an incomplete set and a damaged shard;
3. `worldpilot pretrain-encoder` learns to ground far above chance, and `load_encoder` checks settings and hash;
4. the bounded FiLM scale of `FiLMConvBlock` cannot switch the image off.
"""

import json
import shutil
import time

import mujoco
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from worldpilot.config import BackboneConfig
from worldpilot.errors import UserError
from worldpilot.model.backbone import FILM_RANGE, FiLMConvBlock, GroundedEncoder
from worldpilot.model.checkpoint import CheckpointError
from worldpilot.sim import grounding as G
from worldpilot.sim.grounding import (
    GOAL_TASKS,
    SEED_BASE,
    GroundingError,
    label_scene,
    load_grounding_set,
    make_grounding_set,
    make_shard,
)
from worldpilot.sim.tabletop import TabletopEnv
from worldpilot.sim.tabletop.layout import REGION_X, REGION_Y, describe
from worldpilot.sim.tabletop.tasks import TASKS

TASK_LIST = list(TASKS)
SEED = 3
GRID = 8


# ---------------------------------------------------------------------------------------------------------------
# 1. the labels are right
# ---------------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def shard():
    return make_shard(0, 28, SEED, 64, GRID, TASK_LIST)  # 14 placed-hand scenes (each task twice), 14 expert frames


def _agentview_projection(env, point: np.ndarray) -> tuple[float, float]:
    """World point -> (column, row) in agentview grid cells, from MuJoCo's own GL camera (independent of seg)."""
    r = env._renderer
    r.renderer.update_scene(env.data, camera=r.free_cam, scene_option=r.option)
    cams = r.renderer.scene.camera
    pos = (np.array(cams[0].pos) + np.array(cams[1].pos)) / 2  # mono view: between the two stereo eyes
    fwd, up = np.array(cams[0].forward), np.array(cams[0].up)
    right = np.cross(fwd, up)
    d = point - pos
    near, half = cams[0].frustum_near, cams[0].frustum_top  # square image: half-width = half-height
    x, y = near * (d @ right) / (d @ fwd), near * (d @ up) / (d @ fwd)
    size = env.image_size / GRID
    return (x + half) / (2 * half) * env.image_size / size - 0.5, (half - y) / (2 * half) * env.image_size / size - 0.5


def _centroid(cells: np.ndarray) -> tuple[float, float]:
    h = cells.reshape(GRID, GRID).astype(np.float64)
    rows, cols = np.mgrid[0:GRID, 0:GRID]
    return float((h * cols).sum() / h.sum()), float((h * rows).sum() / h.sum())


def test_shard_labels_name_the_target_and_goal(shard):
    np.testing.assert_array_equal(shard["trajectory"], np.arange(28) >= 14)
    shard = {k: v[:14] for k, v in shard.items()}  # the placed-hand scenes (expert frames: the next test)
    n = 14
    assert shard["images"].shape == (n, 2, 64, 64, 3) and shard["images"].dtype == np.uint8
    assert shard["heat"].shape == (n, 2, 2, GRID * GRID) and shard["heat"].dtype == np.float16
    assert shard["fine"].shape == (n, 2, 2, 32 * 32) and shard["fine"].dtype == np.uint8
    # the fine heat is the same pixels at 32 x 32: summed back to 8 x 8 it is the coarse heat exactly
    coarse = shard["fine"].astype(np.float32).reshape(n, 2, 2, GRID, 4, GRID, 4).sum((4, 6)).reshape(n, 2, 2, -1)
    np.testing.assert_array_equal(coarse, shard["heat"].astype(np.float32))
    assert list(shard["task"]) == [TASK_LIST[i % len(TASK_LIST)] for i in range(n)]
    assert set(GOAL_TASKS) == {"pick_place", "place_in_container", "stack", "drawer_place"}
    np.testing.assert_array_equal(shard["has_goal"], [t in GOAL_TASKS for t in shard["task"]])

    heat = shard["heat"].astype(np.float32)
    target_av = heat[:, 0, 0].sum(-1)
    # measured: all 14 scenes show the target in the agentview (the hand is placed over the table in 80 %)
    assert (target_av > 0).sum() >= 13, target_av
    goal = heat[:, :, 1].sum(-1)  # (n, V)
    no_goal = ~shard["has_goal"]
    assert (goal[no_goal] == 0).all(), "push / open_drawer / close_drawer have no goal, so no goal heat"
    # measured: 8 of 8 goal scenes show the goal in the agentview
    assert (goal[shard["has_goal"], 0] > 0).sum() >= 6, goal[:, 0]
    # the images are real renders, and the scenes differ
    assert shard["images"].std() > 10 and len({im.tobytes() for im in shard["images"][:, 0]}) == n

    # replay the same scenes in fresh envs: the instruction is the env's, the labels are reproducible, and the
    # target heat sits where the target object projects into the agentview
    envs = {t: TabletopEnv(t, image_size=64) for t in TASK_LIST}
    rng = np.random.default_rng([SEED, 0])
    near = 0
    try:
        for i in range(n):
            env = envs[shard["task"][i]]
            G._scene(env, rng, SEED_BASE + SEED * 10**7 + i)
            assert shard["instruction"][i] == env.instruction == env.episode.instruction
            if env.episode.target is not None:
                assert describe(env.episode.target) in env.instruction
            _, h, fine = label_scene(env, GRID)
            np.testing.assert_array_equal(h.astype(np.float16), shard["heat"][i])
            np.testing.assert_array_equal(fine.astype(np.uint8), shard["fine"][i])
            if "geometry" in shard:  # the target's offset from the fingertips, in decimetres
                ep = env.episode
                point = env.object_pos(ep.target) if ep.target is not None else env.handle_pos()
                np.testing.assert_allclose(shard["geometry"][i, :3], (point - env.tcp) * 10, atol=1e-5)
                if not shard["has_goal"][i]:
                    assert (shard["geometry"][i, 3:6] == 0).all()
            if target_av[i] > 0:
                ep = env.episode
                point = env.object_pos(ep.target) if ep.target is not None else env.handle_pos()
                pc, pr = _agentview_projection(env, np.asarray(point))
                cc, cr = _centroid(heat[i, 0, 0])
                # measured: within 0.8 cells (the visible pixels of an object lie a little above its centre's
                # projection; an object on the image edge is cut); a wrong label is several cells off
                if 0 <= pc < GRID and 0 <= pr < GRID:
                    near += 1
                    assert np.hypot(pc - cc, pr - cr) < 1.6, (i, shard["task"][i], (pc, pr), (cc, cr))
    finally:
        for e in envs.values():
            e.close()
    assert near >= 10


def test_expert_frames_follow_an_episode_and_carrying_scenes_hold_the_target(shard):
    traj = {k: v[14:] for k, v in shard.items()}
    # the first episode (pick_place), every TRAJ_EVERY-th step: one instruction, the hand closes in on the target
    assert set(traj["task"]) == {"pick_place"} and len(set(traj["instruction"])) == 1
    dist_cm = np.linalg.norm(traj["geometry"][:, :3], axis=1) * 10
    assert dist_cm[0] > 20 and dist_cm.min() < 3, dist_cm  # measured: 40.8 cm at the start, 0.4 cm at the closest
    assert (traj["heat"][:, 0, 0].astype(np.float32).sum(-1) > 0).all()  # the target shows in every agentview frame
    assert len({im.tobytes() for im in traj["images"][:, 1]}) == 14  # the wrist view moves with the hand

    # a carrying scene: the target sits between closed fingers, CARRY_OFFSET above the fingertips
    from worldpilot.sim.tabletop.expert import CARRY_OFFSET

    env = TabletopEnv("stack", image_size=64)
    try:
        env.reset(seed=11)
        ep = env.episode
        env._set_hand(G.goal_point(env) + np.array([0.0, 0.0, 0.1]), 0.3)
        G._hold(env, ep.target, 0.3)
        assert env.touching(ep.target) and env.gripper_closed
        geo = G.geometry(env)
        np.testing.assert_allclose(geo[:3], [0.0, 0.0, 10 * CARRY_OFFSET], atol=0.05)  # within 5 mm
        np.testing.assert_allclose(geo[3:5], 0.0, atol=0.05)  # above the base block
        _, heat, _ = label_scene(env, GRID)
        assert heat[1, 0].sum() > 0.2 * 64 * 64  # it fills much of the wrist view (measured 27 % of its pixels)
    finally:
        env.close()


def test_moving_the_target_moves_its_heat_and_not_the_goals():
    env = TabletopEnv("pick_place", image_size=64)
    try:
        env.reset(seed=5)
        ep = env.episode
        images0, heat0, _ = label_scene(env, GRID)
        assert heat0[0, 0].sum() > 0 and heat0[0, 1].sum() > 0
        old = env.object_pos(ep.target)[:2].copy()
        # the free spot in the object region farthest from everything else, at least 10 cm across from the old one
        others = [env.object_pos(n)[:2] for n in ep.objects if n != ep.target]
        others += [np.asarray(xy) for xy in ep.plates.values()] + [np.asarray(ep.container)]
        best, best_d = None, -1.0
        for x in np.linspace(*REGION_X, 9):
            for y in np.linspace(*REGION_Y, 9):
                p = np.array([x, y])
                d = min(np.linalg.norm(p - o) for o in others)
                if abs(y - old[1]) >= 0.1 and d > best_d:
                    best, best_d = p, d
        assert best_d > 0.08
        qa = env.ids.object_qpos[ep.target]
        env.data.qpos[qa:qa + 2] = best
        env.data.qvel[:] = 0
        mujoco.mj_forward(env.model, env.data)
        images1, heat1, _ = label_scene(env, GRID)
    finally:
        env.close()
    assert not np.array_equal(images0[0], images1[0])
    assert heat1[0, 0].sum() > 0
    assert heat1[0, 0].argmax() != heat0[0, 0].argmax()
    # image left = robot left (+y): the target's heat moves the opposite way to its y
    (c0, _), (c1, _) = _centroid(heat0[0, 0]), _centroid(heat1[0, 0])
    assert np.sign(c1 - c0) == -np.sign(best[1] - old[1]) and abs(c1 - c0) > 1, (old, best, c0, c1)
    np.testing.assert_array_equal(heat1[0, 1], heat0[0, 1])  # the goal (plate) has not moved


# ---------------------------------------------------------------------------------------------------------------
# 2. resumable and checked
# ---------------------------------------------------------------------------------------------------------------

def test_grounding_set_resumes_to_the_same_arrays_and_is_checked(tmp_path):
    d = tmp_path / "set"
    kw = dict(scenes=30, shard_size=10, workers=1, progress=False)
    manifest = make_grounding_set(d, **kw)
    assert [s["file"] for s in manifest["shards"]] == ["shard-000.npz", "shard-001.npz", "shard-002.npz"]
    assert [s["scenes"] for s in manifest["shards"]] == [10, 10, 10]
    assert json.loads((d / "grounding.json").read_text()) == manifest
    for s in manifest["shards"]:
        assert G.sha256_file(d / s["file"]) == s["sha256"]
    fresh = load_grounding_set(d)
    assert fresh["images"].shape == (30, 2, 64, 64, 3) and len(fresh["task"]) == 30
    # per shard of 10: 5 placed-hand scenes, the tasks in turn by scene number, then 5 expert frames
    placed = [k for k in range(30) if k % 10 < 5]
    assert list(fresh["task"][placed]) == [TASK_LIST[k % len(TASK_LIST)] for k in placed]
    np.testing.assert_array_equal(fresh["trajectory"], [k % 10 >= 5 for k in range(30)])

    # a crash after two shards: the manifest lacks the last one, its file is gone, a temporary file is left
    m = json.loads((d / "grounding.json").read_text())
    m["shards"] = m["shards"][:2]
    (d / "grounding.json").write_text(json.dumps(m))
    (d / "shard-002.npz").unlink()
    (d / "shard-002.tmp999.npz").write_bytes(b"half a shard")
    with pytest.raises(GroundingError, match="20 of 30 scenes"):
        load_grounding_set(d)
    kept = {f: ((d / f).stat().st_mtime_ns, G.sha256_file(d / f)) for f in ("shard-000.npz", "shard-001.npz")}
    resumed = make_grounding_set(d, **kw)
    assert resumed == manifest  # same hashes: the redone shard is byte-identical
    assert {f: ((d / f).stat().st_mtime_ns, G.sha256_file(d / f)) for f in kept} == kept  # not redone
    again = load_grounding_set(d)
    assert again.keys() == fresh.keys()
    for k in fresh:
        np.testing.assert_array_equal(again[k], fresh[k], err_msg=k)

    # the same directory asked for other settings
    before = (d / "grounding.json").read_text()
    with pytest.raises(GroundingError, match=r"settings") as e:
        make_grounding_set(d, **{**kw, "scenes": 40})
    assert "'scenes': 30" in str(e.value) and "'scenes': 40" in str(e.value)
    with pytest.raises(GroundingError, match=r"'seed': 1"):
        make_grounding_set(d, **kw, seed=1)
    assert (d / "grounding.json").read_text() == before

    # a damaged shard (one byte flipped), then a missing one
    path = d / "shard-001.npz"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(GroundingError, match=r"shard-001\.npz"):
        load_grounding_set(d)
    path.unlink()
    with pytest.raises(GroundingError, match=r"shard-001\.npz"):
        load_grounding_set(d)
    with pytest.raises(GroundingError, match="missing"):
        load_grounding_set(tmp_path / "nothing-here")


# ---------------------------------------------------------------------------------------------------------------
# 3. pretraining learns to ground
# ---------------------------------------------------------------------------------------------------------------

def test_pretrain_encoder_learns_to_ground_and_load_encoder_checks(tmp_path, capsys, monkeypatch):
    from worldpilot.cli import main
    from worldpilot.config import make_config
    from worldpilot.model.world_pilot import WorldPilot
    from worldpilot.train.pretrain_encoder import ground_hits, held_out_split, load_encoder

    out = tmp_path / "enc"
    t0 = time.time()
    rc = main(["pretrain-encoder", "--out", str(out), "--scenes", "400", "--steps", "150", "--batch-size", "32",
               "--workers", "1", "--threads", "1", "--no-progress"])
    took = time.time() - t0  # measured 25-28 s here: ~6 s for the 400 scenes, ~20 s for 150 steps
    torch.set_num_threads(1)
    assert rc == 0
    assert "pretrain-encoder:" in capsys.readouterr().out
    meta = json.loads((out / "encoder.json").read_text())
    mt = meta["metrics"]
    assert meta["step"] == 150 and mt["held_out_scenes"] == 40
    # chance for the arg-max cell is ~1/64; measured 0.775 (agentview target), 0.800 (goal), 0.725 (wrist) with the
    # shared warmup-cosine schedule (0.850, 0.800, 0.725 with the encoder's former one); an untrained encoder
    # scores 0.075 on the same 40 held-out scenes
    assert mt["agentview_target"] > 0.3, (mt, took)
    assert mt["agentview_goal"] > 0.3, mt

    assert meta["backbone"]["hand_state_dim"] == 8  # by default the geometry heads read the proprio state
    cfg = BackboneConfig(hand_state_dim=8)
    sd, meta2 = load_encoder(out, cfg)
    assert meta2 == meta
    enc = GroundedEncoder(cfg)
    enc.load_state_dict(sd)  # strict: every key, every shape
    enc.eval()
    # the saved weights are the ones evaluated: they reproduce the metric on the held-out tail of the set
    data = load_grounding_set(out / "grounding")
    assert len(data["task"]) == 400
    train_idx, val_idx = held_out_split(data)
    assert len(val_idx) == 40 and data["trajectory"][val_idx].sum() == 20  # half placed scenes, half expert frames
    val = {k: v[val_idx] for k, v in data.items()}
    train = {k: v[train_idx] for k, v in data.items()}
    heat = torch.from_numpy(val["heat"].astype(np.float32))
    val_state = torch.from_numpy(val["state"])
    with torch.no_grad():
        out_trained = enc(torch.from_numpy(val["images"]), list(val["instruction"]), val_state)
        torch.manual_seed(0)
        out_random = GroundedEncoder(cfg).eval()(torch.from_numpy(val["images"]), list(val["instruction"]), val_state)
    hits = ground_hits(out_trained.ground, heat).float()
    assert hits[:, 0, 0].mean().item() == pytest.approx(mt["agentview_target"], abs=1e-3)
    assert hits[:, 1, 0].mean().item() == pytest.approx(mt["wrist_target"], abs=1e-3)
    random_hits = ground_hits(out_random.ground, heat).float()[:, 0, 0].mean().item()
    assert mt["agentview_target"] > random_hits + 0.2, (mt["agentview_target"], random_hits)
    # it finds the named object, not just where targets usually are: on 98 fresh scenes (another seed), against
    # the best fixed cell per task from the training scenes (drawer handles barely move, so object tasks only).
    # measured: 0.414 trained vs 0.171 fixed cell on the object tasks (on 140 scenes: 0.410 vs 0.190; overall
    # 0.579 vs 0.421; a random-init encoder 0.071)
    fresh = make_shard(0, 98, 1, 64, GRID, TASK_LIST)
    with torch.no_grad():
        out_fresh = enc(torch.from_numpy(fresh["images"]), list(fresh["instruction"]), torch.from_numpy(fresh["state"]))
    fresh_heat = fresh["heat"].astype(np.float32)
    trained = ground_hits(out_fresh.ground, torch.from_numpy(fresh_heat)).float()[:, 0, 0].numpy()
    seen = train["heat"][:, 0, 0].astype(np.float32) > 0
    fixed = np.array([fresh_heat[i, 0, 0, seen[train["task"] == t].mean(0).argmax()] > 0
                      for i, t in enumerate(fresh["task"])], np.float32)
    objects = np.array([t not in ("open_drawer", "close_drawer") for t in fresh["task"]])
    assert trained[objects].mean() > 0.28, (trained[objects].mean(), fixed[objects].mean())
    assert trained[objects].mean() > fixed[objects].mean() + 0.1, (trained[objects].mean(), fixed[objects].mean())
    # the model's GEOMETRY_DIM (model/ cannot import sim/) must be the width of the grounding set's labels
    assert out_fresh.geometry.shape[1] == fresh["geometry"].shape[1] == G.GEOMETRY_DIM
    if "geometry" in fresh and getattr(out_fresh, "geometry", None) is not None:
        # the target's position (world frame, from the images) and its offset from the hand beat predicting the
        # training mean
        errs = {}
        for name, dims in (("offset", slice(0, 3)), ("position", slice(8, 11))):
            geo = torch.from_numpy(fresh["geometry"][:, dims])
            err = (out_fresh.geometry[:, dims] - geo).norm(dim=1).median().item()
            errs[name] = err, (torch.from_numpy(train["geometry"][:, dims]).mean(0) - geo).norm(dim=1).median().item()
        # measured after 150 steps on 400 scenes (dm): offset 0.86 vs 0.97, position 0.66 vs 1.20; the offset
        # needs the hand, which the policy reads from its state, so the position is where precision is asked for
        assert errs["offset"][0] < 0.95 * errs["offset"][1], errs
        assert errs["position"][0] < 0.75 * errs["position"][1], errs
        # the fine map's soft arg-max lands on the target's pixels: its error against the label's centroid (agentview
        # pixels, scenes that show the target), against always guessing the training scenes' mean centroid
        fine = torch.from_numpy(fresh["fine"].astype(np.float32))[:, 0, 0]  # (98, F*F)
        shows = fine.sum(-1) >= 4
        centroid = (fine / fine.sum(-1, keepdim=True).clamp_min(1)) @ enc.fine_xy  # (98, 2)
        kp_px = (out_fresh.keypoints[:, 0, 0, :2] - centroid).norm(dim=-1)[shows] * 31
        tf = torch.from_numpy(train["fine"].astype(np.float32))[:, 0, 0]
        mean_xy = ((tf / tf.sum(-1, keepdim=True).clamp_min(1)) @ enc.fine_xy)[tf.sum(-1) >= 4].mean(0)
        guess_px = (mean_xy - centroid).norm(dim=-1)[shows] * 31
        # measured after 150 steps: 3.1 px against 10.5 px (after 2,500 steps on 40k scenes: 0.2 px on held-out)
        assert kp_px.median() < 0.5 * guess_px.median(), (kp_px.median(), guess_px.median())

    # the policy can start from it: WorldPilot.load_encoder gives the same grounding outputs
    wp = WorldPilot(make_config("baseline", backbone=dict(hand_state_dim=8))).load_encoder(sd).eval()
    with torch.no_grad():
        again = wp.backbone.encoder(torch.from_numpy(val["images"][:4]), list(val["instruction"][:4]), val_state[:4])
    torch.testing.assert_close(again.ground, out_trained.ground[:4])

    # a policy asking for other encoder shapes is refused, naming the setting
    with pytest.raises(CheckpointError, match="channels"):
        load_encoder(out, BackboneConfig(channels=(32, 48, 96), hand_state_dim=8))
    with pytest.raises(CheckpointError, match="text_width"):
        load_encoder(out, BackboneConfig(text_width=32, hand_state_dim=8))
    with pytest.raises(CheckpointError, match="hand_state_dim"):
        load_encoder(out, BackboneConfig())
    load_encoder(out, BackboneConfig(width=256, depth=2, freeze_encoder=True, hand_state_dim=8))  # not encoder settings
    # it reads the hand: without the proprio state it refuses, naming the field; another hand pose moves the geometry
    with pytest.raises(ValueError, match="proprio"):
        enc(torch.from_numpy(val["images"][:2]), list(val["instruction"][:2]))
    with torch.no_grad():
        moved = val_state[:4].clone()
        moved[:, 2] += 0.05  # the hand 5 cm higher
        shifted = enc(torch.from_numpy(val["images"][:4]), list(val["instruction"][:4]), moved).geometry
    assert (shifted - out_trained.geometry[:4]).abs().max() > 1e-3
    torch.testing.assert_close(enc.hand_mean, torch.from_numpy(train["state"]).mean(0))  # saved statistics

    # a tampered weights file is refused
    bad = tmp_path / "bad"
    shutil.copytree(out, bad, ignore=shutil.ignore_patterns("grounding", "state"))
    raw = bytearray((bad / "encoder.safetensors").read_bytes())
    raw[-7] ^= 0x01
    (bad / "encoder.safetensors").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="sha256"):
        load_encoder(bad, cfg)
    (bad / "encoder.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_encoder(bad, cfg)
    with pytest.raises(CheckpointError, match="missing"):
        load_encoder(tmp_path / "no-encoder", cfg)
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="--scenes"):
        main(["pretrain-encoder", "--out", str(tmp_path / "tiny"), "--scenes", "100", "--no-progress"])
    with pytest.raises(UserError, match="expected no --randomize with --suite metaworld, found --randomize appearance"):
        main(["pretrain-encoder", "--out", str(tmp_path / "mw"), "--suite", "metaworld", "--randomize", "appearance"])
    assert not (tmp_path / "mw").exists()  # refused before anything is written


# ---------------------------------------------------------------------------------------------------------------
# 4. FiLM cannot switch the image off
# ---------------------------------------------------------------------------------------------------------------

def test_film_scale_is_bounded_even_with_huge_weights():
    torch.manual_seed(0)
    block = FiLMConvBlock(5, 16, 24)
    with torch.no_grad():
        block.film.weight.normal_(0, 1e4)
        block.film.bias.normal_(0, 1e4)
    c = torch.randn(64, 24)
    s = block.film_scale(c)
    assert s.shape == (64, 16)
    lo, hi = 1 - FILM_RANGE, 1 + FILM_RANGE
    assert FILM_RANGE < 1 and lo == pytest.approx(0.1) and hi == pytest.approx(1.9)
    # tanh saturates in float32, so the extremes are reached exactly: the bound, not small weights, holds them
    assert s.min().item() >= lo - 1e-6 and s.max().item() <= hi + 1e-6
    assert s.min().item() < lo + 1e-3 and s.max().item() > hi - 1e-3
    assert (s > 0.05).all(), "a (near) zero scale would switch the image features off"

    # the forward pass uses exactly this bounded scale, and a shift bounded to (-1, 1)
    x = torch.randn(64, 5, 16, 16)
    beta = torch.tanh(block.film(c)[:, 16:, None, None])
    want = torch.nn.functional.silu(block.norm(block.conv(x)) * s[:, :, None, None] + beta)
    torch.testing.assert_close(block(x, c), want)

    # a huge negative shift cannot push SiLU into its flat tail: the output still follows the image
    with torch.no_grad():
        block.film.weight[16:] = 0
        block.film.bias[16:] = -50.0  # the huge random gamma stays
    x3 = torch.randn(64, 5, 16, 16)
    assert (block(x, c) - block(x3, c)).abs().max() > 0.1

    # with the shift held at zero, a huge gamma still leaves every channel a function of the image
    with torch.no_grad():
        block.film.weight[16:] = 0
        block.film.bias[16:] = 0
    x2 = torch.randn(64, 5, 16, 16)
    diff = (block(x, c) - block(x2, c)).abs().flatten(2).amax(-1)  # (B, C)
    assert (diff > 1e-3).all()

    # the encoder's probe reports the same bound for real instructions
    enc = GroundedEncoder(BackboneConfig())
    with torch.no_grad():
        for st in enc.cnns[0]:
            st.film.weight.normal_(0, 1e4)
    for scale in enc.film_scales(["put the red block on the blue plate", "open the drawer"]):
        assert scale.min().item() >= lo - 1e-6 and scale.max().item() <= hi + 1e-6


def test_pretrain_encoder_resumes_a_killed_run_exactly(tmp_path, monkeypatch):
    """Killed after its step-3 save, a rerun continues from the saved weights and AdamW moments to the weights an
    uninterrupted run reaches (the batches are seeded by step, the learning rate is a function of the step)."""
    from worldpilot.cli import main
    from worldpilot.train import pretrain_encoder as pe

    args = ["--scenes", "400", "--steps", "6", "--save-every", "3", "--batch-size", "8", "--workers", "1",
            "--threads", "1", "--no-progress"]
    assert main(["pretrain-encoder", "--out", str(tmp_path / "straight"), *args]) == 0
    torch.set_num_threads(1)
    shutil.copytree(tmp_path / "straight" / "grounding", tmp_path / "killed" / "grounding")  # the same scenes

    calls, real = {"n": 0}, pe.ground_loss

    def dies_in_step_5(*a, **k):
        calls["n"] += 1
        if calls["n"] > 8:  # two calls per step: steps 1-4 run, step 5 dies
            raise RuntimeError("killed")
        return real(*a, **k)

    monkeypatch.setattr(pe, "ground_loss", dies_in_step_5)
    with pytest.raises(RuntimeError, match="killed"):
        main(["pretrain-encoder", "--out", str(tmp_path / "killed"), *args])
    assert json.loads((tmp_path / "killed" / "state" / "state.json").read_text())["step"] == 3
    assert not (tmp_path / "killed" / "encoder.json").exists()
    monkeypatch.setattr(pe, "ground_loss", real)
    assert main(["pretrain-encoder", "--out", str(tmp_path / "killed"), *args]) == 0
    torch.set_num_threads(1)
    a = load_file(tmp_path / "straight" / "encoder.safetensors")
    b = load_file(tmp_path / "killed" / "encoder.safetensors")
    assert a.keys() == b.keys() and "hand_mean" in a
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
    at3 = load_file(tmp_path / "straight" / "state" / "encoder.safetensors")  # the straight run's step-3 save
    assert sum(not torch.equal(a[k], at3[k]) for k in a) > 10  # steps 4-6 trained (the comparison can fail)


def test_an_appearance_randomized_shard_changes_the_pixels_and_not_the_labels(shard):
    """`pretrain-encoder --randomize appearance` (the study's breadth controls): each scene is the clean set's scene
    under its own light and background draw, so every label and state is the clean one's and only the images
    differ; the other suites refuse it."""
    from worldpilot.sim.grounding import suite_shard

    rand = make_shard(0, 28, SEED, 64, GRID, TASK_LIST, randomize="appearance")
    assert rand.keys() == shard.keys()
    for k in rand:
        if k != "images":
            np.testing.assert_array_equal(rand[k], shard[k], err_msg=k)
    brightness = rand["images"].reshape(28, -1).mean(1) - shard["images"].reshape(28, -1).mean(1)
    assert (np.abs(brightness) > 2).mean() > 0.5, brightness  # most scenes lit or backed otherwise
    assert np.unique(np.round(brightness)).size > 10  # a draw per scene, not one shift for all
    with pytest.raises(GroundingError, match="tabletop only.*'metaworld'"):
        suite_shard("metaworld", 0, 4, SEED, 64, GRID, ["reach-v3"], randomize="appearance")
