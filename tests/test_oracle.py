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
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.wam import PriorCache

    data = tmp_path / "demos"
    assert main(["collect", "--episodes", "2", "--out", str(data), "--seed", "9", "--no-progress"]) == 0
    from helpers import write_full_run

    root = write_full_run(tmp_path / "r")  # its tiny VAE WAM gives the latents the oracle cache keeps
    assert main(["precompute", "--wam", str(root / "wam"), "--data", str(data), "--out", str(tmp_path / "p"),
                 "--wam-steps", "2", "--latent-step", "2", "--no-progress"]) == 0
    assert main(["wam-control", "--control", "oracle", "--priors", str(tmp_path / "p"), "--data", str(data),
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
                 "--preset", "wam-only", "--out", str(tmp_path / "wo"), "--no-progress"]) == 0
    assert main(["eval", "--checkpoint", str(tmp_path / "wo"), "--out", str(tmp_path / "ev"), "--axes", "",
                 "--episodes", "1", "--levels", "1,2", "--tasks", "open_drawer,push", "--replan-every", "2",
                 "--workers", "1", "--videos", "0", "--no-progress", "--oracle-prior"]) == 0
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert res["groups"]["id"]["successes"] == res["groups"]["id"]["episodes"] == 2
    cfg = json.loads((tmp_path / "ev" / "eval_config.json").read_text())
    assert cfg["prior_reuse"]["oracle"] is True


def test_shuffled_cache_gives_each_frame_another_episodes_prior_of_the_same_task(tmp_path):
    """`wam-control --control shuffled` (the `full@shuffled-prior` control): every frame carries the cached prior of the
    same frame index (clamped) of another episode of its task; nothing else of the cache changes."""
    from helpers import write_full_run

    from worldpilot.cli import main
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.wam import PriorCache
    from worldpilot.wam.controls import word_overlap

    data = tmp_path / "demos"
    assert main(["collect", "--episodes", "6", "--tasks", "push,open_drawer", "--out", str(data), "--seed", "3",
                 "--no-progress"]) == 0
    root = write_full_run(tmp_path / "r")
    assert main(["precompute", "--wam", str(root / "wam"), "--data", str(data), "--out", str(tmp_path / "p"),
                 "--wam-steps", "2", "--latent-step", "2", "--no-progress"]) == 0
    assert main(["wam-control", "--control", "shuffled", "--priors", str(tmp_path / "p"), "--data", str(data),
                 "--out", str(tmp_path / "s")]) == 0
    ds = LeRobotDataset(data)
    src, out = PriorCache(tmp_path / "p"), PriorCache(tmp_path / "s", expect={"source": "shuffled"})
    assert out.manifest["dataset_fingerprint"] == ds.fingerprint
    index = np.arange(len(ds))
    a, b = src.get_numpy(index), out.get_numpy(index)
    ep_of = {ep["episode_index"]: ep for ep in ds.episodes}
    moved = 0
    for i in index:
        s = ds[int(i)]
        ep = ep_of[s["episode_index"]]
        hits = [j for j in index if np.array_equal(a["latent"][j], b["latent"][i])]
        assert np.array_equal(a["trajectory"][hits[0]], b["trajectory"][i]) if hits else True
        assert hits, i  # a prior the WAM cached for some frame ...
        others = [ds[int(j)] for j in hits if ds[int(j)]["episode_index"] != s["episode_index"]]
        assert others, i  # ... of another episode ...
        same = [e["task"] for e in ds.episodes if e["task"] == ep["task"] and e is not ep]
        best = max(word_overlap(ep["task"], e["task"]) for e in ds.episodes if e is not ep)
        ok = [j for j in others if (ep_of[j["episode_index"]]["task"] == ep["task"] if same else
                                    word_overlap(ep["task"], ep_of[j["episode_index"]]["task"]) == best)
              and j["frame_index"] == min(s["frame_index"], ep_of[j["episode_index"]]["length"] - 1)]
        assert ok, i  # ... of the same task (or the nearest one), at the same frame index or that episode's last
        moved += not np.array_equal(a["latent"][i], b["latent"][i])
    assert moved > len(ds) // 2
    assert len({e["task"] for e in ds.episodes}) < len(ds.episodes)  # the same-instruction branch was exercised
