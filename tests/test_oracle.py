"""The oracle prior (the `full@oracle-prior` ceiling): the expert's lookahead leaves the episode untouched and is
what the expert then does; the oracle cache holds the recorded future actions; `eval --oracle-prior` hands them to
the policy, so `wam-only` executing them solves the scenes."""

import json

import numpy as np
import pytest

from worldpilot.sim.tabletop.env import TabletopEnv
from worldpilot.sim.tabletop.expert import make_expert
from worldpilot.sim.tabletop.oracle import expert_lookahead


@pytest.mark.parametrize("task", ["pick_place", "open_drawer"])
def test_lookahead_leaves_the_episode_untouched_and_is_the_future(task):
    env, ref = TabletopEnv(task), TabletopEnv(task)
    env.reset(seed=4)
    ref.reset(seed=4)
    ex, rex = make_expert(env), make_expert(ref)
    for t in range(40):
        look = expert_lookahead(env, ex, 10)
        a, b = ex.act(), rex.act()
        np.testing.assert_array_equal(a, b)  # the expert's plan is where it was
        np.testing.assert_array_equal(look[0], a)
        o1, o2 = env.step(a)[0], ref.step(b)[0]
        np.testing.assert_array_equal(o1["state"], o2["state"])  # the simulator too
        np.testing.assert_array_equal(o1["agentview"], o2["agentview"])
    look = expert_lookahead(env, ex, 10)
    real = []
    for _ in range(10):
        real.append(ex.act())
        env.step(real[-1])
    np.testing.assert_array_equal(look, np.stack(real))


def test_oracle_cache_and_eval_oracle_prior(tmp_path):
    from worldpilot.cli import main
    from worldpilot.data.dataset import LeRobotDataset
    from worldpilot.wam import PriorCache

    data = tmp_path / "demos"
    assert main(["collect", "--episodes", "2", "--out", str(data), "--seed", "9", "--no-progress"]) == 0
    from helpers import write_full_run

    root = write_full_run(tmp_path / "r")  # its tiny VAE WAM gives the latents the oracle cache keeps
    assert main(["precompute", "--wam", str(root / "wam"), "--data", str(data), "--out", str(tmp_path / "p"),
                 "--steps", "2", "--latent-step", "2", "--no-progress"]) == 0
    assert main(["wam-control", "--kind", "oracle", "--priors", str(tmp_path / "p"), "--data", str(data),
                 "--out", str(tmp_path / "oracle")]) == 0
    ds = LeRobotDataset(data)
    cache = PriorCache(tmp_path / "oracle", expect={"dataset_fingerprint": ds.fingerprint, "source": "oracle"})
    idx = [0, len(ds) - 1]
    got = cache.get_numpy(idx)
    np.testing.assert_allclose(got["trajectory"], np.stack([ds[i]["actions"] for i in idx]))
    np.testing.assert_array_equal(got["trajectory_mask"], np.stack([ds[i]["action_mask"] for i in idx]))
    np.testing.assert_array_equal(got["latent"], PriorCache(tmp_path / "p").get_numpy(idx)["latent"])
    # wam-only executes whatever trajectory it is handed: with the oracle's it solves the scenes
    assert main(["train", "--data", str(data), "--priors", str(tmp_path / "oracle"), "--wam", str(root / "wam"),
                 "--preset", "wam-only", "--out", str(tmp_path / "wo"), "--quiet"]) == 0
    assert main(["eval", "--checkpoint", str(tmp_path / "wo"), "--out", str(tmp_path / "ev"), "--axes", "",
                 "--episodes", "1", "--levels", "1,2", "--tasks", "open_drawer,push", "--replan-every", "2",
                 "--workers", "1", "--videos", "0", "--no-progress", "--oracle-prior"]) == 0
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert res["groups"]["id"]["successes"] == res["groups"]["id"]["episodes"] == 2
    cfg = json.loads((tmp_path / "ev" / "eval_config.json").read_text())
    assert cfg["prior_reuse"]["oracle"] is True
