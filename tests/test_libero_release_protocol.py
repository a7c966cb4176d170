"""`eval --suite libero-plus --protocol release` (worldpilot/eval/release_protocol.py, docs/libero.md "The release's
protocol"): the settings it fixes (seed 7, chunks of 10 executed whole, the benchmark's suffixed instruction, the
native renderer) and its refusals, the two headline numbers on a tiny fixture, the plan at seed 7, and one run end to
end on a fixture clone with robosuite's own renderer, paired by instance with the same run on the fast renderer."""

from __future__ import annotations

import json

import numpy as np
import pytest

from worldpilot.errors import UserError
from worldpilot.eval.release_protocol import RELEASE_REPLAN, RELEASE_SEED, check_chunk, resolve, totals, totals_line
from worldpilot.eval.rollout import episode_seed, plan_instances


def test_release_fixes_seed_replan_renderer():
    r = resolve("release", "libero-plus", None, (0,), None, "benchmark")
    assert (r.protocol, r.renderer, r.seeds, r.replan_every) == ("release", "native", (7,), 10)
    assert (RELEASE_SEED, RELEASE_REPLAN) == (7, 10)
    # the paired run's arm: the release's protocol on the fast renderer; 7 and 10 may be given as they are
    r = resolve("release", "libero-plus", "fast", (7,), 10, "benchmark")
    assert (r.renderer, r.seeds, r.replan_every) == ("fast", (7,), 10)
    # ours is unchanged: the checkpoint's replan interval, seed 0, the fast renderer on the LIBERO suites only
    assert resolve("worldpilot", "libero-plus", None, (0,), None, "base") == resolve("worldpilot", "libero-plus",
                                                                                    "fast", (0,), None)
    assert resolve("worldpilot", "tabletop", None, (0, 1), 5).renderer is None
    assert resolve("worldpilot", "libero", "native", (0,), None).renderer == "native"


@pytest.mark.parametrize("kw, match", [
    (dict(seeds=(3,)), r"--seeds: --protocol release runs seed 7 .*expected 7 or no --seeds, found 3"),
    (dict(replan_every=5), r"--replan-every: .*chunk of 10 .*expected 10 or no --replan-every, found 5"),
    (dict(instruction="base"), r"--libero-plus-instruction: .*expected benchmark, found base"),
    (dict(suite="libero"), r"--protocol release: expected --suite libero-plus .*found --suite libero"),
    (dict(renderer="opengl"), r"--renderer: expected one of \['fast', 'native'\], found 'opengl'"),
    (dict(protocol="openvla"), r"--protocol: expected one of \['worldpilot', 'release'\], found 'openvla'"),
    (dict(protocol="worldpilot", suite="tabletop", renderer="native"),
     r"--renderer: expected only with --suite libero or libero-plus .*found --suite tabletop"),
])
def test_bad_flags_are_named(kw, match):
    args = dict(protocol="release", suite="libero-plus", renderer=None, seeds=(0,), replan_every=None,
                instruction="benchmark") | kw
    with pytest.raises(ValueError, match=match):
        resolve(args["protocol"], args["suite"], args["renderer"], args["seeds"], args["replan_every"],
                args["instruction"])
    with pytest.raises(ValueError, match="at least 10 actions .*found action_horizon 8"):
        check_chunk("release", 8)
    check_chunk("worldpilot", 8)


def test_the_command_line_names_a_contradicting_flag_in_one_line(tmp_path, capsys):
    from worldpilot.cli import main

    assert main(["eval", "--checkpoint", str(tmp_path), "--suite", "tabletop", "--renderer", "native", "--out",
                 str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # the message, then where a traceback would be
    assert err[0] == ("worldpilot eval: error: --renderer: expected only with --suite libero or libero-plus (the other "
                      "suites have one renderer), found --suite tabletop") and "Traceback" not in "".join(err)


def test_totals_task_weighted_and_unweighted():
    """camera 3 of 4, robot 0 of 1, noise 1 of 1: every instance once, 4 / 6; each category once, (0.75 + 0 + 1) / 3."""
    recs = [{"group": "camera", "success": s} for s in (True, True, True, False)] + \
           [{"group": "robot", "success": False}, {"group": "noise", "success": True}]
    t = totals(recs, ["camera", "robot", "language", "noise"])
    assert t["total_task_weighted"] == pytest.approx(4 / 6) and t["mean_unweighted"] == pytest.approx(1.75 / 3)
    assert (t["instances"], t["successes"], t["categories_run"]) == (6, 4, ["camera", "robot", "noise"])
    line = totals_line(t)
    assert "Total (task-weighted" in line and "66.7 %" in line and "mean of the 3 categories run (unweighted" in line
    assert "58.3 %" in line
    assert totals([], ["camera"])["total_task_weighted"] is None and "no instance run" in totals_line(totals([], []))


def _instances(tmp_path):
    from tests.plus_fixture import make_clone
    from worldpilot.sim.libero import plus

    clone = make_clone(tmp_path / "clone")
    return clone, plus.catalog(clone, categories=("camera", "noise"), check=lambda i: [])


def test_plan_at_seed_7_keys_by_instance(tmp_path):
    _, insts = _instances(tmp_path)
    at7, at0 = plan_instances(insts, base_seed=7), plan_instances(insts)
    assert [s.key for s in at7] == [f"plus/libero_object/{i.id}" for i in insts] == [s.key for s in at0]
    assert all(s.base_seed == 7 and s.seed == episode_seed(7, i.axis, i.level, i.id) for s, i in zip(at7, insts))
    assert all(a.seed != b.seed for a, b in zip(at7, at0))
    # the instruction the benchmark gives: the file name's words, suffix included
    assert insts[0].instruction.endswith("view 30 15 100 0 0 initstate 0")


class RecordingPolicy:
    """Zero actions in chunks of 10; keeps what it was shown."""

    metadata = {"action_horizon": 10, "action_dim": 7, "image_size": 64}
    seen: list = []

    def infer(self, obs, noise=None, stream=None):
        return self.infer_batch([obs])[0]

    def infer_batch(self, obs, noise=None, streams=None):
        for o in obs:
            RecordingPolicy.seen.append({"agentview": o["agentview"].copy(), "instruction": o["instruction"]})
        return [{"actions": np.zeros((10, 7), np.float32)} for _ in obs]

    def reset(self):
        pass


class ShortChunkPolicy(RecordingPolicy):
    metadata = {"action_horizon": 8, "action_dim": 7, "image_size": 64}


def test_release_protocol_end_to_end_native_and_fast(tmp_path, capsys):
    """One camera instance (30 deg about z, 15 about y) under the release's protocol: robosuite's renderer (native) and ours (fast) on the same
    instance, 12 steps, so the policy is asked at steps 0 and 10 only; per-instance 0/1 results with the instance id
    at seed 7; both totals printed by name; the two runs pair by instance; a resume on the other renderer is
    refused; a policy with a chunk of 8 is refused."""
    pytest.importorskip("libero")
    from worldpilot.cli import main
    from worldpilot.eval.suite import EvalRun, evaluate
    from worldpilot.sim.libero.plus import PlusSelection

    clone, _ = _instances(tmp_path)
    plus = PlusSelection(libero_plus_root=clone, categories=("camera",), limit=1)
    job = EvalRun(out=tmp_path / "native", suite="libero-plus", plus=plus, protocol="release", max_steps=12,
                  workers=1, envs_per_worker=1, videos=0, no_progress=True)
    RecordingPolicy.seen = []
    res = evaluate(RecordingPolicy, job)
    native = RecordingPolicy.seen[1:]  # the first call warms the policy up on the task's own scene
    assert len(native) == 2 and native[0]["agentview"].shape == (64, 64, 3)  # replan 10 over 12 steps
    (rec,) = [json.loads(x) for x in (tmp_path / "native" / "episodes.jsonl").read_text().splitlines()]
    assert rec["instance_id"] == 3 and rec["result"] in (0, 1) and rec["key"] == "plus/libero_object/3"
    assert rec["seed"] == episode_seed(7, "camera", 3, 3) and rec["base_seed"] == 7
    suffix = "alphabet soup and place it in the basket view 30 15 100 0 0 initstate 0"
    assert rec["instruction"].endswith(suffix) and native[0]["instruction"].endswith(suffix)
    cfg = json.loads((tmp_path / "native" / "eval_config.json").read_text())
    assert (cfg["protocol"], cfg["renderer"], cfg["replan_every"], cfg["plan"]["seeds"]) == ("release", "native", 10, [7])
    t = res["libero_plus"]["totals"]
    assert t["instances"] == 1 and t["total_task_weighted"] == t["mean_unweighted"] == rec["result"]
    table = (tmp_path / "native" / "table.md").read_text()
    assert "Total (task-weighted" in table and "(unweighted" in table and "Protocol: release; renderer: native" in table
    # the same instance on the fast renderer, through the command line
    RecordingPolicy.seen = []
    job_fast = EvalRun(out=tmp_path / "fast", suite="libero-plus", plus=plus, protocol="release", renderer="fast",
                       max_steps=12, workers=1, envs_per_worker=1, videos=0, no_progress=True)
    res_fast = evaluate(RecordingPolicy, job_fast)
    fast = RecordingPolicy.seen[1:]
    a, b = native[0]["agentview"].astype(float), fast[0]["agentview"].astype(float)
    same, mirrored = np.abs(a - b).mean(), np.abs(a - b[:, ::-1]).mean()
    print(f"native vs fast agentview: mean abs difference {same:.2f}, against the mirrored frame {mirrored:.2f}")
    assert same < 12 and same < 0.6 * mirrored  # the same view, the same orientation
    assert res_fast["libero_plus"]["totals"]["instances"] == 1
    assert main(["compare", str(tmp_path / "fast"), str(tmp_path / "native"), "--json", str(tmp_path / "c.json")]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["episodes"] == 1  # paired by instance
    with pytest.raises(ValueError, match="renderer: 'native' vs 'fast'"):
        evaluate(RecordingPolicy, EvalRun(out=tmp_path / "native", suite="libero-plus", plus=plus, protocol="release",
                                          renderer="fast", max_steps=12, workers=1, no_progress=True))
    with pytest.raises(UserError, match="--protocol release: expected a policy whose chunk has at least 10"):
        evaluate(ShortChunkPolicy, EvalRun(out=tmp_path / "short", suite="libero-plus", plus=plus,
                                           protocol="release", max_steps=12, workers=1, no_progress=True))
    from worldpilot.sim.libero.env import LiberoEnv

    with pytest.raises(ValueError, match="renderer native: .*expected axes 'official' and no randomize, found axes "
                                         "'worldpilot'"):
        LiberoEnv("libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket", renderer="native",
                  axes="worldpilot")
    capsys.readouterr()  # eval prints both numbers by name (here through --merge, which prints what eval prints)
    assert main(["eval", "--merge", str(tmp_path / "native"), "--out", str(tmp_path / "merged")]) == 0
    out = capsys.readouterr().out
    assert "Total (task-weighted: every instance counts once" in out and "categor" in out and "(unweighted" in out
