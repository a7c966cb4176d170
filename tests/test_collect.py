"""`worldpilot collect` with the real simulator: what it records, discarding failures, resuming."""

import argparse
import json

import numpy as np
import pytest

from worldpilot.data.reader import LeRobotDataset
from worldpilot.sim import collect

TASKS = "push,close_drawer"  # the two shortest tasks (~25 steps)


def _args(out, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    collect.add_arguments(p)
    argv = ["--out", str(out), "--tasks", TASKS, "--episodes", "2", "--no-progress", "--flush-every", "1"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """Two episodes, one of whose first attempts is made to 'fail', then resumed to three episodes."""
    out = tmp_path_factory.mktemp("collect") / "ds"
    real = collect.rollout
    failing_seed = collect.episode_seed(0, 1, 0)

    def flaky(task, seed, *a):
        ep = real(task, seed, *a)
        return {**ep, "success": ep["success"] and seed != failing_seed}

    collect.rollout = flaky
    try:
        assert collect.run(_args(out)) == 0
    finally:
        collect.rollout = real
    assert collect.run(_args(out, episodes=3)) == 0  # resume: one more episode
    return out


def test_dataset_holds_what_the_expert_recorded(collected):
    ds = LeRobotDataset(collected)
    assert [e["episode_index"] for e in ds.episodes] == [0, 1, 2]
    assert ds.camera_keys == ["observation.images.agentview", "observation.images.wrist"]
    assert (ds.state_dim, ds.action_dim, ds.fps) == (8, 5, 10)
    # slot 1's first attempt was discarded, so it holds attempt 1; the resumed slot 2 holds attempt 0
    for slot, (task, attempt) in enumerate([("push", 0), ("close_drawer", 1), ("push", 0)]):
        ref = collect.rollout(task, collect.episode_seed(0, slot, attempt), 64, None, 0.2)
        ep = ds.episodes[slot]
        assert ep["task"] == ref["instruction"] and ep["length"] == len(ref["action"])
        rows = range(ep["from"], ep["to"])
        np.testing.assert_array_equal(np.stack([ds[i]["actions"][0] for i in rows]), ref["action"])
        np.testing.assert_array_equal(np.stack([ds[i]["state"] for i in rows]), ref["state"])
        err = np.abs(np.stack([ds.frame_images(i)[0] for i in rows]).astype(int) - ref["agentview"]).mean()
        assert err < 6.0, f"agentview frames drift from the rendered ones by {err:.2f} on average"
    assert ds.stats["action"]["min"].min() >= -1 and ds.stats["action"]["max"].max() <= 1


def test_clean_actions_recorded_not_noisy_ones():
    """Replaying the expert by hand: collect records its clean actions, while the env got the noisy ones."""
    from worldpilot.sim.tabletop import TabletopEnv, make_expert

    seed = collect.episode_seed(0, 0, 0)
    ep = collect.rollout("push", seed, 64, None, 0.5)
    env = TabletopEnv("push", image_size=64)
    obs, _ = env.reset(seed=seed)
    expert = make_expert(env, noise=0.5, seed=seed)
    expert.reset()
    executed, clean = [], []
    for _ in range(len(ep["action"])):
        e, c = expert.act_pair(obs)
        executed.append(e)
        clean.append(c)
        obs, *_ = env.step(e)
    env.close()
    np.testing.assert_array_equal(ep["action"], np.stack(clean))
    assert not np.array_equal(ep["action"], np.stack(executed))


def test_other_settings_in_existing_dir_is_an_error(collected, capsys):
    before = json.loads((collected / "meta/info.json").read_text())
    assert collect.run(_args(collected, episodes=5, seed=1)) == 2
    assert "seed: 0 on disk vs 1 asked" in capsys.readouterr().err
    assert json.loads((collected / "meta/info.json").read_text()) == before


def test_enough_episodes_is_a_no_op(collected, capsys):
    assert collect.run(_args(collected, episodes=3)) == 0
    assert "already holds 3 episodes" in capsys.readouterr().out


def test_two_workers_keyed_by_task_write_the_episodes_one_worker_does(tmp_path):
    """`--workers 2` sends each task to one worker (so a worker only builds its tasks' envs) and still writes
    episode k from slot k: the same tasks and actions as the one-process run."""
    import os

    assert collect.run(_args(tmp_path / "one", episodes=3)) == 0
    assert collect.run(_args(tmp_path / "two", episodes=3, workers=2)) == 0
    one, two = LeRobotDataset(tmp_path / "one"), LeRobotDataset(tmp_path / "two")
    assert [e["task"] for e in two.episodes] == [e["task"] for e in one.episodes]
    for a, b in zip(one.episodes, two.episodes):
        assert a["length"] == b["length"]
        np.testing.assert_array_equal(np.stack([one[i]["actions"][0] for i in range(a["from"], a["to"])]),
                                      np.stack([two[i]["actions"][0] for i in range(b["from"], b["to"])]))
    pools = collect._KeyedPools(2)
    try:
        pids = [pools.submit(k, os.getpid).result() for k in range(4)]
        assert pids[0] == pids[2] != pids[1] == pids[3] and os.getpid() not in pids
    finally:
        pools.shutdown()
