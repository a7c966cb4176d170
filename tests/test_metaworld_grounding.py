"""Metaworld's grounding set (`pretrain-encoder --suite metaworld`): labels from projected points that land where
MuJoCo draws the object, shards in the tabletop's format, and an encoder that trains on them."""

import argparse
import json

import mujoco
import numpy as np
import pytest

from worldpilot.sim.metaworld import MetaworldEnv
from worldpilot.sim.metaworld import grounding as G


@pytest.fixture(scope="module")
def env():
    e = MetaworldEnv("pick-place-v3", image_size=64)
    yield e
    e.close()


def _segmented_centroid(env, geom: int, cam) -> tuple[float, float]:
    r = env._renderer
    r.renderer.enable_segmentation_rendering()
    try:
        seg = r.render(env.data, cam)
    finally:
        r.renderer.disable_segmentation_rendering()
    ys, xs = np.nonzero((seg[..., 0] == geom) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)))
    assert len(xs) >= 4, "the puck should show in this view"
    return xs.mean() + 0.5, ys.mean() + 0.5


@pytest.mark.parametrize("seed", [3, 8])
def test_projection_lands_on_the_rendered_object(env, seed):
    """The puck's projected centre is where the segmentation render draws it, in both views (agentview and the
    gripper camera; the mono camera is the average of the two stereo eyes, which sit 4-7 cm apart)."""
    env.reset(seed=seed)
    puck = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
    for cam in (None, env.wrist_cam):
        env._renderer.render(env.data, cam)
        uv = G.project(G.mono_camera(env._renderer.renderer), env.data.geom_xpos[puck], 64)
        seen = _segmented_centroid(env, puck, cam)
        assert uv is not None and np.hypot(uv[0] - seen[0], uv[1] - seen[1]) < 1.5, (cam, uv, seen)


def test_moving_the_object_moves_its_heat_and_not_the_goals(env):
    env.reset(seed=5)
    _, heat, fine = G.label_scene(env, 8)
    assert heat[0, 0].sum() > 0 and heat[0, 1].sum() > 0  # both show in the agentview
    qa = env.model.jnt_qposadr[env.model.body_jntadr[env.model.geom_bodyid[
        mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")]]]
    env.data.qpos[qa:qa + 2] += [0.12, 0.05]
    mujoco.mj_forward(env.model, env.data)
    env.raw_obs = env.mw._get_obs()
    _, moved, moved_fine = G.label_scene(env, 8)
    assert not np.array_equal(moved[0, 0], heat[0, 0]) and not np.array_equal(moved_fine[0, 0], fine[0, 0])
    np.testing.assert_array_equal(moved[0, 1], heat[0, 1])


def test_a_point_behind_the_camera_has_no_heat(env):
    env.reset(seed=1)
    env._renderer.render(env.data, None)
    cam = G.mono_camera(env._renderer.renderer)
    behind = np.asarray(cam.pos) - 0.5 * np.asarray(cam.forward)
    assert G.project(cam, behind, 64) is None and G.disk(None, 64, 2.5).sum() == 0


def test_shard_holds_both_kinds_of_scenes_with_the_suites_state():
    tasks = ["reach-v3", "drawer-open-v3"]
    s = G.make_shard(0, 12, seed=0, image_size=64, grid=8, tasks=tasks)
    assert s["images"].shape == (12, 2, 64, 64, 3) and s["state"].shape == (12, MetaworldEnv.state_dim)
    assert s["heat"].shape == (12, 2, 2, 64) and s["fine"].shape == (12, 2, 2, 32 * 32)
    assert s["has_goal"].all() and s["trajectory"].tolist() == [False] * 6 + [True] * 6
    assert set(s["task"]) == set(tasks)
    # the geometry's offsets are target / goal minus the fingertips, its positions the points themselves
    np.testing.assert_allclose(s["geometry"][:, 8:11] - s["geometry"][:, :3],
                               s["geometry"][:, 11:14] - s["geometry"][:, 3:6], atol=1e-5)
    # the agentview shows the target in most scenes, and expert frames move the hand
    assert (s["heat"][:, 0, 0].sum(-1) > 0).mean() > 0.8
    assert np.ptp(s["state"][6:, :3], axis=0).max() > 0.02


def test_pretrain_encoder_on_metaworld_reads_its_4_wide_state(tmp_path):
    from worldpilot.train import pretrain_encoder as P

    p = argparse.ArgumentParser()
    P.add_arguments(p)
    args = p.parse_args(["--suite", "metaworld", "--out", str(tmp_path / "enc"), "--scenes", "200", "--steps", "3",
                         "--workers", "1", "--no-progress"])
    assert P.run(args) == 0
    meta = json.loads((tmp_path / "enc" / "encoder.json").read_text())
    assert meta["backbone"]["hand_state_dim"] == MetaworldEnv.state_dim and meta["settings"]["suite"] == "metaworld"
    grounding = json.loads((tmp_path / "enc" / "grounding" / "grounding.json").read_text())
    assert grounding["settings"]["suite"] == "metaworld" and "reach-v3" in grounding["settings"]["tasks"]
    enc = P.load_grounded_encoder(tmp_path / "enc")
    assert enc.hand_dim == MetaworldEnv.state_dim
