"""Tabletop env: spaces, observation layout, determinism, step limit, release-gated success, discrimination."""

import dataclasses

import numpy as np
import pytest

from worldpilot.sim.tabletop import ACTION_NAMES, STATE_NAMES, TASKS, TabletopEnv, make_expert
from worldpilot.sim.tabletop import scene as S
from worldpilot.sim.tabletop.tasks import _on_plate


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv("pick_place")
    yield e
    e.close()


def _rollout(env, seed, noise=0.0, max_steps=None):
    obs, info = env.reset(seed=seed)
    expert = make_expert(env, noise=noise, seed=seed)
    frames, actions = [obs], []
    for _ in range(max_steps or env.max_steps):
        executed, clean = expert.act_pair(obs)
        actions.append(clean)
        obs, _, terminated, truncated, info = env.step(executed)
        frames.append(obs)
        if terminated or truncated:
            break
    return frames, actions, info


def test_spaces_and_observation_layout(env):
    obs, info = env.reset(seed=3)
    assert env.camera_names == ("agentview", "wrist")
    assert env.state_dim == len(STATE_NAMES) == 8 and env.action_dim == len(ACTION_NAMES) == 5
    assert env.action_space.shape == (5,) and env.action_space.low.min() == -1 and env.action_space.high.max() == 1
    assert env.observation_space.contains(obs)
    for cam in env.camera_names:
        assert obs[cam].shape == (64, 64, 3) and obs[cam].dtype == np.uint8
        assert obs[cam].std() > 10  # a real picture, not a blank buffer
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (8,)
    tcp, (s, c), (fl, fr), grip = obs["state"][:3], obs["state"][3:5], obs["state"][5:7], obs["state"][7]
    np.testing.assert_allclose(tcp, env.tcp, atol=1e-5)
    assert abs(s**2 + c**2 - 1) < 1e-5 and grip == -1.0
    np.testing.assert_allclose([fl, fr], S.FINGER_OPEN, atol=2e-3)  # starts open
    assert info == {"success": False, "task": "pick_place", "steps": 0}
    assert env.max_steps == TASKS["pick_place"].max_steps


def test_action_moves_hand_and_gripper_sign(env):
    env.reset(seed=0)
    z0 = env.tcp[2]
    for _ in range(3):
        obs, *_ = env.step(np.array([0, 0, -1, 0, -1], np.float32))
    assert z0 - env.tcp[2] == pytest.approx(0.06, abs=0.01)  # 2 cm per step at |a| = 1
    for _ in range(3):
        obs, *_ = env.step(np.array([0, 0, 0, 0, 1], np.float32))  # +1 closes
    assert obs["state"][7] == 1.0 and obs["state"][5] < S.FINGER_CLOSED + 0.002
    obs, *_ = env.step(np.array([5, 0, 0, 0, -1], np.float32))  # out-of-range actions are clipped
    assert obs["state"][7] == -1.0 and np.isfinite(obs["state"]).all()


def test_same_seed_same_first_frame_and_rollout(env):
    frames_a, actions_a, _ = _rollout(env, seed=5, noise=0.2, max_steps=25)
    frames_b, actions_b, _ = _rollout(env, seed=5, noise=0.2, max_steps=25)
    for cam in ("agentview", "wrist"):
        np.testing.assert_array_equal(frames_a[0][cam], frames_b[0][cam])
        np.testing.assert_array_equal(frames_a[-1][cam], frames_b[-1][cam])
    assert frames_a[0]["instruction"] == frames_b[0]["instruction"]
    np.testing.assert_array_equal(np.stack(actions_a), np.stack(actions_b))
    np.testing.assert_array_equal(frames_a[-1]["state"], frames_b[-1]["state"])
    other, _ = env.reset(seed=6)
    assert not np.array_equal(other["agentview"], frames_a[0]["agentview"])


def test_scenes_have_lookalike_distractors_and_vary_with_seed(env):
    layouts = set()
    for seed in range(8):
        env.reset(seed=seed)
        ep = env.episode
        color, shape = ep.target.split("_")
        names = set(ep.objects)
        assert len(names) == 4 and ep.target in names
        assert any(n.startswith(color) and n != ep.target for n in names)  # same colour, other shape
        assert any(n.endswith(shape) and n != ep.target for n in names)  # same shape, other colour
        assert len(ep.plates) == 2 and ep.goal in ep.plates
        assert f"{color} {shape}" in ep.instruction and ep.goal in ep.instruction
        layouts.add((ep.target, ep.goal, round(ep.objects[ep.target][0], 3)))
    assert len(layouts) == 8


def test_truncates_at_step_limit():
    env = TabletopEnv("close_drawer")
    env.reset(seed=0)
    for t in range(env.max_steps):
        _, reward, terminated, truncated, info = env.step(np.zeros(5, np.float32))
        assert not terminated and reward == 0.0
        assert truncated == (t == env.max_steps - 1)
    assert not info["success"]
    env.close()


def test_success_requires_release(env):
    env.reset(seed=2)
    expert = make_expert(env)
    ep = env.episode
    held_on_plate, obs = False, None
    for _ in range(env.max_steps):
        obs, _, terminated, _, info = env.step(expert.act(obs))
        if _on_plate(env, ep.target, ep.goal) and env.gripper_closed:
            held_on_plate = True
            assert not info["success"]  # resting on the plate but still grasped
        if terminated:
            break
    assert held_on_plate and info["success"]
    assert not env.gripper_closed and not env.touching(ep.target)


def test_wrong_object_on_the_goal_is_not_success(env):
    env.reset(seed=4)
    ep = env.episode
    wrong = next(n for n in ep.objects if n != ep.target and n.split("_")[0] == ep.target.split("_")[0])
    expert = make_expert(env, retries=0)
    env.episode = dataclasses.replace(ep, target=wrong)  # plan the expert for the look-alike ...
    expert.reset()
    env.episode = expert._episode = ep  # ... but judge the real instruction
    obs = None
    for _ in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if expert.phase == "done" or terminated or truncated:
            break
    assert _on_plate(env, wrong, ep.goal) and not info["success"]


@pytest.mark.parametrize("task", list(TASKS))
def test_idle_policy_fails(task):
    env = TabletopEnv(task)
    env.reset(seed=1)
    for _ in range(env.max_steps):
        *_, terminated, truncated, info = env.step(np.array([0, 0, 0, 0, -1], np.float32))
        if terminated or truncated:
            break
    assert truncated and not info["success"]
    env.close()


def test_visual_randomization_is_seeded():
    env = TabletopEnv("push", randomize="visual")
    a0 = env.reset(seed=10)[0]["agentview"]
    a1 = env.reset(seed=11)[0]["agentview"]
    a0_again = env.reset(seed=10)[0]["agentview"]
    np.testing.assert_array_equal(a0, a0_again)
    assert np.abs(a0.astype(int) - a1.astype(int)).mean() > 10
    env.close()
    plain = TabletopEnv("push")
    assert np.abs(plain.reset(seed=10)[0]["agentview"].astype(int) - a0.astype(int)).mean() > 5
    plain.close()


def test_appearance_randomization_keeps_the_camera_and_the_visual_draws():
    """randomize="appearance": the light and background "visual" draws for the same seed, the camera not moved."""
    from worldpilot.sim.metaworld import MetaworldEnv

    envs = {m: TabletopEnv("push", randomize=m) for m in (None, "visual", "appearance")}
    try:
        for seed in (10, 11):
            obs = {m: e.reset(seed=seed)[0] for m, e in envs.items()}
            assert envs["appearance"].camera_pose == envs[None].camera_pose != envs["visual"].camera_pose
            for k in ("light_diffuse", "light_dir", "geom_matid", "mat_rgba"):
                assert np.array_equal(getattr(envs["appearance"].model, k), getattr(envs["visual"].model, k)), k
            assert np.abs(obs["appearance"]["agentview"].astype(int) - obs[None]["agentview"].astype(int)).mean() > 3
            assert np.array_equal(obs["appearance"]["state"], obs[None]["state"])  # the same scene and hand
    finally:
        for e in envs.values():
            e.close()
    with pytest.raises(ValueError, match=r"one of \['visual'\] for MetaworldEnv, found 'appearance'"):
        MetaworldEnv("reach-v3", randomize="appearance")


def test_collect_refuses_appearance_off_the_tabletop(tmp_path, capsys):
    from worldpilot.cli import main

    assert main(["collect", "--suite", "metaworld", "--randomize", "appearance", "--episodes", "1",
                 "--out", str(tmp_path / "d")]) == 2
    assert "--randomize: appearance is the tabletop's" in capsys.readouterr().err and not (tmp_path / "d").exists()


def test_bad_arguments():
    with pytest.raises(KeyError):
        TabletopEnv("fly")
    with pytest.raises(ValueError, match="randomize: expected None or one of"):
        TabletopEnv("push", randomize="everything")


def test_renderers_sharing_a_gl_context_draw_what_one_of_their_own_draws():
    """Every renderer of a thread draws in one GL context (each in its own offscreen buffer): two envs of different
    tasks, rendered in turn and after a third was built and closed, give the pixels of a `mujoco.Renderer` with a GL
    context of its own on the same state and camera."""
    import mujoco

    from worldpilot.sim.tabletop.render import _OFF_FLAGS, SharedContextRenderer

    a, b = TabletopEnv("pick_place"), TabletopEnv("open_drawer")
    try:
        assert isinstance(a._renderer.renderer, SharedContextRenderer)
        assert a._renderer.renderer._gl_context is b._renderer.renderer._gl_context
        obs_a, _ = a.reset(seed=3)
        obs_b, _ = b.reset(seed=4)
        TabletopEnv("stack").close()  # freeing another renderer's context leaves these alone
        for env, first in ((a, obs_a), (b, obs_b), (a, obs_a)):
            own = mujoco.Renderer(env.model, env.image_size, env.image_size)
            try:
                own.update_scene(env.data, camera=env._renderer.free_cam, scene_option=env._renderer.option)
                for f in _OFF_FLAGS:
                    own.scene.flags[f] = 0
                want = own.render().copy()
            finally:
                own.close()
            np.testing.assert_array_equal(env.render(), want)
            np.testing.assert_array_equal(first["agentview"], want)
    finally:
        a.close()
        b.close()
