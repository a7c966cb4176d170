"""Evaluation report maths and tables: Wilson intervals, pooling into results.json, Table-1 Markdown, the plan."""

import numpy as np
import pytest

from worldpilot.eval.report import comparison_table, format_cell, summarize, wilson
from worldpilot.eval.rollout import AXES, plan_episodes

TASKS = ("pick_place", "push", "open_drawer")


@pytest.mark.parametrize("k, n, lo, hi", [
    (8, 10, 0.4901625, 0.9433178),  # statsmodels proportion_confint(method="wilson")
    (5, 10, 0.2365931, 0.7634069),
    (0, 10, 0.0, 0.2775328),
    (10, 10, 0.7224672, 1.0),
    (50, 100, 0.4038315, 0.5961685),
    (1, 3, 0.0614919, 0.7923404),
])
def test_wilson_known_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-6) and got[1] == pytest.approx(hi, abs=1e-6)


def test_wilson_edges():
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson(4, 3)


def _rec(group, level, task, success, i):
    return {"key": f"{group}/{level}/0/{i}", "group": group, "level": level, "task": task, "success": success,
            "timing": {"wam_ms": [1.0, 3.0], "vla_ms": [10.0, 20.0], "total_ms": [11.0, 23.0], "batch_size": [2, 2]}}


def test_summarize_pools_perturbed_episodes_only():
    recs = [_rec("id", 0, "push", True, i) for i in range(4)]  # id: 4/4 — must not enter Total
    recs += [_rec("camera", 1, "push", True, 0), _rec("camera", 1, "pick_place", False, 1),
             _rec("camera", 3, "push", False, 0), _rec("camera", 3, "push", False, 1)]
    recs += [_rec("light", 1, "open_drawer", True, 0), _rec("light", 3, "open_drawer", True, 1)]
    res = summarize(recs, groups=["id", "camera", "light"], levels=[1, 3], tasks=TASKS, preset="baseline")
    assert res["episodes"] == 10
    assert res["groups"]["id"] == {"success_rate": 1.0, "episodes": 4, "successes": 4,
                                   "ci95": [pytest.approx(wilson(4, 4)[0], abs=1e-6), 1.0]}
    cam = res["groups"]["camera"]
    assert (cam["successes"], cam["episodes"], cam["success_rate"]) == (1, 4, 0.25)
    assert cam["levels"]["1"]["successes"] == 1 and cam["levels"]["1"]["episodes"] == 2
    assert cam["levels"]["3"]["success_rate"] == 0.0
    assert res["total"]["episodes"] == 6 and res["total"]["success_rate"] == pytest.approx(3 / 6)
    assert res["total"]["ci95"] == [pytest.approx(x, abs=1e-6) for x in wilson(3, 6)]
    assert "levels" not in res["groups"]["id"]
    assert res["tasks"]["push"]["id"]["episodes"] == 4 and res["tasks"]["push"]["perturbed"]["successes"] == 1
    assert res["tasks"]["pick_place"]["perturbed"]["success_rate"] == 0.0
    t = res["timing"]
    assert t["wam_ms"]["median"] == 2.0 and t["vla_ms"]["median"] == 15.0
    assert t["total_ms"]["median"] == 17.0 and t["total_ms"]["p95"] == 23.0  # ten 11s and ten 23s
    assert t["decisions"] == 20 and t["mean_batch_size"] == 2.0


def test_comparison_table_rows_and_cells():
    a = summarize([_rec("id", 0, "push", True, 0), _rec("camera", 1, "push", False, 0)],
                  groups=["id", "camera"], levels=[1], tasks=TASKS, preset="baseline")
    b = summarize([_rec("id", 0, "push", True, 0), _rec("camera", 1, "push", True, 0)],
                  groups=["id", "camera"], levels=[1], tasks=TASKS, preset="full")
    md = comparison_table([a, b]).strip().splitlines()
    assert md[0] == "| Model | ID | Camera | Robot | Language | Light | Background | Noise | Layout | Total |"
    assert len(md) == 4
    assert md[2].startswith("| baseline | 100.0 ±") and md[3].startswith("| full | 100.0 ±")
    cells = [c.strip() for c in md[2].strip("|").split("|")]
    assert cells[2].startswith("0.0 ±") and cells[3] == "—" and cells[-1].startswith("0.0 ±")
    lo, hi = wilson(1, 1)
    assert format_cell(b["groups"]["camera"]) == f"100.0 ±{100 * (hi - lo) / 2:.1f}"
    assert format_cell(b["total"], "interval") == f"100.0 [{100 * lo:.1f}, 100.0]"
    assert comparison_table([a], labels=["ABot-M0"]).splitlines()[2].startswith("| ABot-M0 |")


def test_plan_is_deterministic_and_extendable():
    small = plan_episodes(TASKS, ["id", *AXES], [1, 2, 3, 4, 5], episodes=1)
    big = plan_episodes(TASKS, ["id", *AXES], [1, 2, 3, 4, 5], episodes=3)
    assert len(small) == 5 + 7 * 5 and len(big) == 15 + 7 * 15
    by_key = {s.key: s for s in big}
    assert all(by_key[s.key].seed == s.seed and by_key[s.key].task == s.task for s in small)
    assert len({s.seed for s in big}) == len(big)  # every episode its own scene
    assert {s.task for s in small if s.group != "id"} == set(TASKS)
    other = plan_episodes(TASKS, ["camera"], [3], episodes=1, seeds=[1])
    assert other[0].seed != by_key["camera/3/0/0"].seed
    assert plan_episodes(TASKS, ["camera"], [3], episodes=1)[0] == by_key["camera/3/0/0"]
    marked = plan_episodes(TASKS, ["id", *AXES], [1, 2, 3, 4, 5], episodes=1, videos=3)
    assert sum(s.video for s in marked) == 3 and marked[0].video and marked[-1].video
    with pytest.raises(ValueError):
        plan_episodes(TASKS, ["gravity"], [1], episodes=1)


def test_paired_difference_is_paired_and_pools_the_perturbed_groups():
    from worldpilot.eval.report import paired_difference, paired_markdown, task_table

    rng = np.random.default_rng(0)
    keys = [("id", 0, e) for e in range(60)] + [("camera", lv, e) for lv in (1, 2) for e in range(60)]
    scene = rng.random(len(keys)) < 0.5  # how hard each scene is: both policies meet the same scenes
    a = [{"key": f"{g}/{lv}/{e}", "group": g, "success": bool(s)} for (g, lv, e), s in zip(keys, scene)]
    b = [dict(r) for r in a]
    for r in b[:90]:  # B fails 90 scenes A solves or not: every flipped success lowers B
        r["success"] = False
    diff = paired_difference(a, b, n_boot=2000)
    want = (sum(r["success"] for r in a) - sum(r["success"] for r in b)) / len(a)
    assert diff["all"]["diff"] == pytest.approx(want, abs=1e-6)
    assert diff["total"]["episodes"] == 120 and diff["id"]["episodes"] == 60  # Total pools the perturbed only
    lo, hi = diff["all"]["ci95"]
    assert 0 < lo <= want <= hi  # B is never better on a scene: the paired interval excludes 0
    same = paired_difference(a, a, n_boot=500)
    assert same["all"]["diff"] == 0 and same["all"]["ci95"] == [0.0, 0.0]  # pairing removes scene noise
    assert "| A − B |" in paired_markdown(diff, "A", "B")
    with pytest.raises(ValueError, match="share no episode"):
        paired_difference(a, [{**r, "key": r["key"] + "x"} for r in b])
    res = {"preset": "p", "tasks": {"push": {"id": {"success_rate": 0.5, "episodes": 4}, "perturbed": {}}}}
    assert "| p | 50 (4) |" in task_table([res])


def test_a_bootstrap_over_scenes_widens_when_two_seeds_share_the_scenes():
    """Two training seeds evaluated on the same 60 scenes, with the same outcome on each scene: the pairs are not
    120 independent draws. Clustered by scene, the interval is as wide as one seed's (and wider than the episode
    bootstrap's); with scenes of their own per seed (the second edition) clustering changes nothing."""
    from worldpilot.eval.report import paired_difference

    rng = np.random.default_rng(1)
    wins_a, wins_b = rng.random(60) < 0.7, rng.random(60) < 0.5

    def recs(wins, same_scenes):
        return [{"key": f"s{s}/camera/1/{i}/{0 if same_scenes else s}", "scene": f"camera/1/{i}/{0 if same_scenes else s}",
                 "group": "camera", "success": bool(w)} for s in (0, 1) for i, w in enumerate(wins)]

    shared_a, shared_b = recs(wins_a, True), recs(wins_b, True)
    by_scene = paired_difference(shared_a, shared_b, cluster="scene")["total"]
    by_episode = paired_difference(shared_a, shared_b)["total"]
    one_seed = paired_difference(shared_a[:60], shared_b[:60])["total"]
    width = lambda d: d["ci95"][1] - d["ci95"][0]  # noqa: E731
    assert by_scene["diff"] == by_episode["diff"] == one_seed["diff"] and by_scene["episodes"] == 120
    assert width(by_scene) > 1.3 * width(by_episode)  # sqrt(2) in expectation
    assert abs(width(by_scene) - width(one_seed)) < 0.25 * width(one_seed)
    own_a, own_b = recs(wins_a, False), recs(wins_b, False)
    assert abs(width(paired_difference(own_a, own_b, cluster="scene")["total"])
               - width(paired_difference(own_a, own_b)["total"])) < 0.2 * width(by_episode)


def test_holm_adjusts_step_down_and_keeps_the_order():
    from worldpilot.eval.report import holm

    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])  # 3*0.01, max(2*0.03, .03), max(.04, .06)
    assert holm([0.5]) == [0.5] and holm([]) == []
    assert holm([0.4, 0.6]) == pytest.approx([0.8, 0.8])  # monotone, capped at 1
    assert holm([0.9, 0.9, 0.9]) == [1.0, 1.0, 1.0]


def test_the_bootstrap_p_value_reads_like_the_interval():
    from worldpilot.eval.report import paired_difference

    a = [{"key": f"camera/1/{i}", "group": "camera", "success": i % 10 < 8} for i in range(200)]
    b = [{"key": f"camera/1/{i}", "group": "camera", "success": i % 10 < 4} for i in range(200)]
    clear = paired_difference(a, b, n_boot=2000)["total"]
    assert clear["ci95"][0] > 0 and clear["p"] == pytest.approx(1 / 2000)
    level = paired_difference(a, a, n_boot=2000)["total"]
    assert level["diff"] == 0 and level["p"] == 1.0
