"""Perturbation axes: each level changes what its axis says and nothing else; seeded and deterministic."""

import numpy as np
import pytest

from worldpilot.sim import image_noise
from worldpilot.sim.paraphrases import COLOR_SYNONYMS, PARAPHRASES, SHAPE_SYNONYMS, paraphrase
from worldpilot.sim.perturbations import AXES, LEVELS, Perturbation
from worldpilot.sim.tabletop import TASKS, TRAIN_INSTRUCTIONS, TabletopEnv, make_expert
from worldpilot.sim.tabletop import scene as S

SEED = 3


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv("pick_place")
    yield e
    e.close()


@pytest.fixture(scope="module")
def clean(env):
    env.set_perturbation(None)
    obs, _ = env.reset(seed=SEED)
    return obs, dict(env.episode.objects), env.camera_pose


def _obs(env, p):
    env.set_perturbation(p)
    obs, _ = env.reset(seed=SEED)
    env.set_perturbation(None)
    return obs


def _differs(a, b, tol=1.0):
    return np.abs(a.astype(int) - b.astype(int)).mean() > tol


def test_axes_and_levels():
    assert AXES == ("camera", "robot", "language", "light", "background", "noise", "layout")
    assert LEVELS == (1, 2, 3, 4, 5)
    with pytest.raises(ValueError):
        Perturbation("gravity", 1, 0)
    with pytest.raises(ValueError):
        Perturbation("camera", 6, 0)


@pytest.mark.parametrize("axis", AXES)
def test_level_zero_is_no_perturbation(env, clean, axis):
    obs = _obs(env, Perturbation(axis, 0, 7))
    for key in ("agentview", "wrist", "state"):
        np.testing.assert_array_equal(obs[key], clean[0][key])
    assert obs["instruction"] == clean[0]["instruction"]


@pytest.mark.parametrize("axis", AXES)
def test_parameters_are_reproducible_from_axis_level_seed(env, axis):
    for level in (1, 5):
        a, b = _obs(env, Perturbation(axis, level, 11)), _obs(env, Perturbation(axis, level, 11))
        for key in ("agentview", "wrist", "state"):
            np.testing.assert_array_equal(a[key], b[key])
        assert a["instruction"] == b["instruction"]
    assert repr(Perturbation(axis, 4, 2).params) == repr(Perturbation(axis, 4, 2).params)


@pytest.mark.parametrize("level", LEVELS)
def test_camera_changes_agentview_only(env, clean, level):
    obs = _obs(env, Perturbation("camera", level, SEED))
    assert _differs(obs["agentview"], clean[0]["agentview"], 0.5)
    np.testing.assert_array_equal(obs["wrist"], clean[0]["wrist"])
    np.testing.assert_array_equal(obs["state"], clean[0]["state"])
    p = Perturbation("camera", level, SEED).params
    assert 15 * (level - 1) <= abs(p["d_azimuth"]) <= 15 * level
    assert 1 + 0.2 * (level - 1) <= p["distance_scale"] <= 1 + 0.2 * level
    assert np.hypot(p["look_azimuth"], p["look_elevation"]) <= 2 * level + 1e-9


@pytest.mark.parametrize("level", LEVELS)
def test_noise_changes_agentview_only(env, clean, level):
    obs = _obs(env, Perturbation("noise", level, SEED))
    assert _differs(obs["agentview"], clean[0]["agentview"], 0.2)
    np.testing.assert_array_equal(obs["wrist"], clean[0]["wrist"])
    np.testing.assert_array_equal(obs["state"], clean[0]["state"])


@pytest.mark.parametrize("level", LEVELS)
def test_language_changes_instruction_only(env, clean, level):
    obs = _obs(env, Perturbation("language", level, SEED))
    for key in ("agentview", "wrist", "state"):
        np.testing.assert_array_equal(obs[key], clean[0][key])
    assert obs["instruction"] != clean[0]["instruction"]
    assert env.observation_space["instruction"].contains(obs["instruction"])


@pytest.mark.parametrize("axis", ["light", "background"])
@pytest.mark.parametrize("level", LEVELS)
def test_light_and_background_change_pixels_not_state(env, clean, axis, level):
    obs = _obs(env, Perturbation(axis, level, SEED))
    assert _differs(obs["agentview"], clean[0]["agentview"], 1.0)
    np.testing.assert_array_equal(obs["state"], clean[0]["state"])
    assert obs["instruction"] == clean[0]["instruction"]


@pytest.mark.parametrize("level", LEVELS)
def test_robot_offsets_initial_pose_growing_with_level(env, clean, level):
    obs = _obs(env, Perturbation("robot", level, SEED))
    offset = np.linalg.norm(obs["state"][:3] - clean[0]["state"][:3])
    assert 0.03 * level - 0.03 <= offset <= 0.03 * level + 0.01
    assert env.episode.objects == clean[1]  # same scene
    assert obs["instruction"] == clean[0]["instruction"]


@pytest.mark.parametrize("level", LEVELS)
def test_layout_adds_distractors_and_displaces_target(env, clean, level):
    _obs(env, Perturbation("layout", level, SEED))
    ep, base = env.episode, clean[1]
    assert len(ep.objects) > len(base)
    assert set(base) <= set(ep.objects)
    moved = {n for n in base if ep.objects[n] != base[n]}
    if level >= 3:
        assert moved == {ep.target}
    else:
        assert not moved


def test_experts_still_solve_layout_and_robot_levels():
    env = TabletopEnv("pick_place")
    for p in (Perturbation("layout", 5, 1), Perturbation("robot", 5, 1)):
        env.set_perturbation(p)
        obs, _ = env.reset(seed=0)
        expert = make_expert(env)
        for _ in range(env.max_steps):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        assert info["success"], p
    env.close()


def test_paraphrases_are_held_out_and_keep_identity():
    rng = np.random.default_rng(0)
    train = set()
    for task, templates in TRAIN_INSTRUCTIONS.items():
        for t in templates:
            for c in S.COLORS:
                for obj in S.object_names():
                    train.add(t.format(obj=obj.replace("_", " "), plate=c, base="blue block", dir="left"))
    for task in TASKS:
        assert sum(len(tier) for tier in PARAPHRASES[task]) >= 5
        for level in LEVELS:
            for _ in range(6):
                target, goal = "red_cylinder", ("green" if task == "pick_place" else "blue_block")
                text = paraphrase(task, level, rng, target=target, goal=goal, direction="left")
                assert text not in train and "{" not in text
                if task not in ("open_drawer", "close_drawer"):
                    red = ("red", *COLOR_SYNONYMS["red"])
                    cyl = ("cylinder", *SHAPE_SYNONYMS["cylinder"])
                    assert any(w in text for w in red) and any(w in text for w in cyl), text
                    others = [w for c in ("green", "blue", "yellow") if c != "green" or task != "pick_place"
                              for w in (c, *COLOR_SYNONYMS[c]) if not (task == "stack" and c == "blue")]
                    assert not any(w in text for w in others), text


def test_image_noise_ops_keep_shape_and_dtype():
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    rng = np.random.default_rng(1)
    for kind in image_noise.KINDS:
        out1 = image_noise.corrupt(img, kind, 1, 0.3, rng)
        out5 = image_noise.corrupt(img, kind, 5, 0.3, rng)
        assert out5.shape == img.shape and out5.dtype == np.uint8
        d1, d5 = (np.abs(o.astype(int) - img.astype(int)).mean() for o in (out1, out5))
        assert 0 < d1 < d5, kind  # stronger with the level
