"""The Metaworld suite under the tabletop's interface: real Metaworld physics and rendering, real LeRobot files."""

import argparse

import numpy as np
import pytest

from worldpilot.data.reader import LeRobotDataset
from worldpilot.sim import collect
from worldpilot.sim.metaworld import ALL_TASKS, MT10, MetaworldEnv, make_expert
from worldpilot.sim.metaworld.tasks import TRAIN_INSTRUCTIONS
from worldpilot.sim.perturbations import Perturbation
from worldpilot.sim.suites import get_suite


@pytest.fixture(scope="module")
def env():
    e = MetaworldEnv("pick-place-v3")
    yield e
    e.close()


def _run_expert(env, seed: int, noise: float) -> tuple[bool, int]:
    """The scripted expert on physics only (it reads the simulator state, not pixels)."""
    env.reset(seed=seed)
    expert = make_expert(env, noise=noise, seed=seed)
    expert.reset()
    for t in range(env.max_steps):
        executed, clean = expert.act_pair()
        assert np.all(np.abs(clean) <= 1.0) and np.all(np.abs(executed) <= 1.0)
        if env._advance(executed):
            return True, t + 1
    return False, env.max_steps


def test_reset_and_step_shapes(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"agentview", "wrist", "state", "instruction"}
    for k in ("agentview", "wrist"):
        assert obs[k].shape == (64, 64, 3) and obs[k].dtype == np.uint8 and obs[k].std() > 5
    assert obs["state"].shape == (4,) and obs["state"].dtype == np.float32
    assert obs["instruction"] == TRAIN_INSTRUCTIONS["pick-place-v3"][0]
    assert env.observation_space.contains({**obs, "instruction": obs["instruction"]})
    obs2, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0, 0.0, -1.0], np.float32))
    assert obs2["state"][0] > obs["state"][0] + 1e-3  # +x moved the hand along +x
    assert reward == 0.0 and not terminated and not truncated and info["success"] is False and info["steps"] == 1
    with pytest.raises(ValueError, match="action: expected 4"):
        env.step(np.zeros(5))


def test_seed_reproduces_scene_and_other_seed_changes_it(env):
    a, _ = env.reset(seed=3)
    obj_a, goal_a = env.object_pos().copy(), env.goal.copy()
    b, _ = env.reset(seed=3)
    assert np.array_equal(a["agentview"], b["agentview"]) and np.array_equal(a["state"], b["state"])
    assert np.allclose(env.object_pos(), obj_a) and np.allclose(env.goal, goal_a)
    c, _ = env.reset(seed=4)
    assert np.linalg.norm(env.object_pos() - obj_a) > 1e-3 and np.linalg.norm(env.goal - goal_a) > 1e-3
    assert np.abs(c["agentview"].astype(int) - a["agentview"]).mean() > 0.1


def test_truncated_at_max_steps():
    e = MetaworldEnv("reach-v3", image_size=32, max_steps=3)
    e.reset(seed=0)
    out = [e.step(np.zeros(4))[3] for _ in range(3)]
    e.close()
    assert out == [False, False, True]


@pytest.mark.parametrize("task", ["reach-v3", "drawer-close-v3", "button-press-topdown-v3"])
def test_expert_succeeds_with_noise(task):
    e = MetaworldEnv(task, image_size=32)
    results = [_run_expert(e, seed, noise=0.2) for seed in range(3)]
    e.close()
    assert all(ok for ok, _ in results), results


def test_door_open_fix_solves_a_scene_metaworlds_policy_stalls_on():
    e = MetaworldEnv("door-open-v3", image_size=16)
    e.reset(seed=2)
    stock = make_expert(e, patched=False)
    assert type(stock.policy).__name__ == "SawyerDoorOpenV3Policy"
    stalled = not any(e._advance(stock.act()) for _ in range(300))
    fixed = [_run_expert(e, seed, noise=0.2)[0] for seed in (2, 6)]
    e.close()
    assert stalled and fixed == [True, True]


def test_unknown_task_lists_valid_ones():
    with pytest.raises(KeyError, match="pick-place-v3"):
        MetaworldEnv("pick-place")
    assert len(ALL_TASKS) == 50 and set(MT10) <= set(ALL_TASKS)
    with pytest.raises(ValueError, match=r"randomize: expected None or one of \['visual'\] for MetaworldEnv, found 'all'"):
        MetaworldEnv("reach-v3", randomize="all")
    with pytest.raises(ValueError, match="unknown metaworld tasks"):
        get_suite("metaworld").check_tasks(["reach-v3", "stack"])


def _args(out, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    collect.add_arguments(p)
    argv = ["--suite", "metaworld", "--out", str(out), "--tasks", "reach-v3,drawer-close-v3", "--episodes", "2",
            "--no-progress", "--image-size", "32"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def test_collect_writes_a_lerobot_dataset_the_reader_takes(tmp_path):
    out = tmp_path / "mw"
    assert collect.run(_args(out)) == 0
    ds = LeRobotDataset(out, action_horizon=4)
    assert ds.meta.info["fps"] == 80 and ds.meta.info["robot_type"] == "metaworld_sawyer"
    assert ds.meta.info["total_episodes"] == 2
    assert ds.meta.info["features"]["action"]["names"] == ["dx", "dy", "dz", "grip"]
    s = ds[0]
    assert s["images"].shape == (2, 32, 32, 3) and s["images"].dtype == np.uint8
    assert tuple(s["state"].shape) == (4,) and tuple(s["actions"].shape) == (4, 4)
    assert s["instruction"] == TRAIN_INSTRUCTIONS["reach-v3"][0]
    assert ds[len(ds) - 1]["instruction"] == TRAIN_INSTRUCTIONS["drawer-close-v3"][0]
    # slot 0 re-run on its seed gives the same frames and the expert's clean actions (what was recorded)
    ep = collect.rollout("reach-v3", collect.episode_seed(0, 0, 0), 32, None, 0.2, suite="metaworld")
    assert ep["success"] and np.allclose(ep["action"][:4], s["actions"], atol=1e-6)
    assert np.array_equal(ep["agentview"][0], s["images"][0])
    assert collect.run(_args(tmp_path / "bad", tasks="reach-v3,stack")) == 2
    assert collect.run(_args(tmp_path / "kick", kick=0.5)) == 2  # kicks are the tabletop expert's


# ---- perturbation axes ----------------------------------------------------------------------------------------


def _perturbed(env, axis, level, seed=0):
    env.set_perturbation(Perturbation(axis, level, seed=0))
    obs, _ = env.reset(seed=seed)
    env.set_perturbation(None)
    return obs


def _diff(a, b) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


@pytest.fixture(scope="module")
def clean(env):
    env.set_perturbation(None)
    return env.reset(seed=0)[0]


@pytest.mark.parametrize("axis", ["camera", "light", "background"])
def test_visual_axes_change_agentview_not_state(env, clean, axis):
    for level, least in ((1, 0.3), (5, 2.0)):
        obs = _perturbed(env, axis, level)
        assert _diff(obs["agentview"], clean["agentview"]) > least, (axis, level)
        assert np.array_equal(obs["state"], clean["state"]) and obs["instruction"] == clean["instruction"]
        if axis == "camera":
            assert np.array_equal(obs["wrist"], clean["wrist"])
    env.reset(seed=0)
    assert np.array_equal(env._obs()["agentview"], clean["agentview"])  # the next reset restores the scene


def test_noise_corrupts_agentview_only(env, clean):
    obs = _perturbed(env, "noise", 3)
    assert _diff(obs["agentview"], clean["agentview"]) > 1.0
    assert np.array_equal(obs["wrist"], clean["wrist"]) and np.array_equal(obs["state"], clean["state"])


def test_language_rewords_the_instruction_only(env, clean):
    seen = set()
    for level in (1, 3, 5):
        obs = _perturbed(env, "language", level)
        assert obs["instruction"] != clean["instruction"] and np.array_equal(obs["agentview"], clean["agentview"])
        seen.add(obs["instruction"])
    assert len(seen) == 3


def test_robot_axis_moves_the_start_pose_more_with_level(env, clean):
    shift = [np.linalg.norm(_perturbed(env, "robot", lv)["state"][:3] - clean["state"][:3]) for lv in (1, 3, 5)]
    assert 0.005 < shift[0] < shift[1] < shift[2], shift


def test_layout_axis_widens_object_sampling(env):
    low0, high0 = env.reset_space
    env.set_perturbation(Perturbation("layout", 5, seed=0))
    env.reset(seed=0)
    low, high = env.reset_space
    spread = []
    for seed in range(12):
        env.reset(seed=seed)
        spread.append(env.object_pos()[:2].copy())
    env.set_perturbation(None)
    env.reset(seed=0)
    assert np.all(high - low >= high0 - low0) and (high - low)[0] > 1.9 * (high0 - low0)[0]
    assert np.array_equal(env.reset_space[0], low0)  # restored
    xs = np.array(spread)[:, 0]
    assert xs.min() >= low[0] - 1e-6 and xs.max() <= high[0] + 1e-6 and (xs < low0[0]).any() | (xs > high0[0]).any()


def _zero_policy():
    return _ZeroPolicy()


class _ZeroPolicy:
    metadata = {"action_horizon": 4, "action_dim": 4, "image_size": 32}

    def infer(self, obs, noise=None, stream=None):
        return self.infer_batch([obs])[0]

    def infer_batch(self, obs, noise=None, streams=None):
        assert all(o["state"].shape == (4,) for o in obs)
        return [{"actions": np.zeros((4, 4), np.float32)} for _ in obs]

    def reset(self):
        pass


def test_eval_runs_the_metaworld_suite(tmp_path):
    from worldpilot.eval.suite import EvalRun, evaluate

    res = evaluate(_zero_policy, EvalRun(out=tmp_path / "ev", suite="metaworld", tasks=("reach-v3", "push-v3"),
                                         episodes=1, axes=("camera",), levels=(1,), workers=1, envs_per_worker=2,
                                         videos=0, max_steps=6, no_progress=True, replan_every=2))
    assert res["suite"] == "metaworld" and res["episodes"] == 2
    with pytest.raises(ValueError, match="unknown metaworld tasks"):
        evaluate(_zero_policy, EvalRun(out=tmp_path / "ev2", suite="metaworld", tasks="push", workers=1))


def test_eval_refuses_a_policy_of_the_other_suite(tmp_path):
    from worldpilot.eval.suite import EvalRun, evaluate

    with pytest.raises(ValueError, match="action_dim: the tabletop suite takes 5-D"):
        evaluate(_zero_policy, EvalRun(out=tmp_path / "ev", suite="tabletop", tasks=("push",), episodes=1, axes=(),
                                       levels=(1,), workers=1, videos=0, max_steps=2, no_progress=True,
                                       replan_every=2))


def test_visual_randomization_draws_per_seed_and_keeps_state(clean):
    e = MetaworldEnv("pick-place-v3", randomize="visual")
    a, b, a2 = e.reset(seed=0)[0], e.reset(seed=1)[0], e.reset(seed=0)[0]
    e.close()
    assert np.array_equal(a["agentview"], a2["agentview"]) and _diff(a["agentview"], b["agentview"]) > 2.0
    assert _diff(a["agentview"], clean["agentview"]) > 2.0 and np.array_equal(a["state"], clean["state"])


@pytest.mark.parametrize("task", ["pick-place-v3", "door-open-v3", "window-open-v3"])
def test_wrist_view_skips_the_arm_links_with_the_same_pixels(task):
    """The gripper camera never sees the Sawyer's links (scene.ARM_BODIES), so it renders without them: the image
    must be the one the full scene gives, along an expert episode; the agentview still draws the arm."""
    import mujoco

    from worldpilot.sim.metaworld import scene as MS
    from worldpilot.sim.tabletop.render import _OFF_FLAGS

    env = MetaworldEnv(task)
    r = env._renderer
    everything = mujoco.MjvOption()
    everything.geomgroup[:] = r.option.geomgroup
    assert everything.geomgroup[MS.ARM_GROUP] == 1 and r.camera_options[env.wrist_cam].geomgroup[MS.ARM_GROUP] == 0

    def full_render(cam):
        r.renderer.update_scene(env.data, camera=cam, scene_option=everything)
        for f in _OFF_FLAGS:
            r.renderer.scene.flags[f] = 0
        return r.renderer.render().copy()

    env.reset(seed=4)
    expert = make_expert(env, noise=0.2, seed=4)
    expert.reset()
    for t in range(120):
        if t % 30 == 0:
            np.testing.assert_array_equal(r.render(env.data, env.wrist_cam), full_render(env.wrist_cam))
        executed, _ = expert.act_pair()
        if env._advance(executed):
            break
    no_arm = mujoco.MjvOption()
    no_arm.geomgroup[:] = everything.geomgroup
    no_arm.geomgroup[MS.ARM_GROUP] = 0
    r.renderer.update_scene(env.data, camera=r.free_cam, scene_option=no_arm)
    assert (r.renderer.render() != r.render(env.data)).any(-1).sum() > 50  # the arm shows in the agentview
    env.close()
