"""`worldpilot eval` end to end on a tiny real checkpoint: every group, resume, batched-vs-per-env parity, server."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from worldpilot.eval.report import summarize, wilson
from worldpilot.eval.rollout import AXES, LEVELS, RolloutSettings, plan_episodes, run_episodes
from worldpilot.eval.suite import EvalRun, eval_run, evaluate

TABLE_HEAD = "| Model | ID | Camera | Robot | Language | Light | Background | Noise | Layout | Total |"


def make_checkpoint(directory: Path) -> Path:
    """A loadable baseline-preset RUN (no WAM) for the tabletop env: A = 5, S = 8, two 64-pixel cameras."""
    from worldpilot.config import make_config
    from worldpilot.data.normalize import Normalizer
    from worldpilot.model.checkpoint import save_policy
    from worldpilot.model.world_pilot import WorldPilot
    from worldpilot.sim.tabletop import TabletopEnv

    cfg = make_config("baseline", action_dim=TabletopEnv.action_dim, state_dim=TabletopEnv.state_dim,
                      backbone={"width": 32, "depth": 1, "heads": 2, "image_size": 64, "patch": 8},
                      head={"width": 32, "depth": 1, "heads": 2, "num_queries": 4})
    torch.manual_seed(0)
    model = WorldPilot(cfg)
    with torch.no_grad():
        for p in model.parameters():  # off the zero init, so actions depend on the observation
            p.add_(0.2 * torch.randn_like(p))
    stats = {"action": {"mean": np.zeros(cfg.action_dim), "std": np.ones(cfg.action_dim)},
             "observation.state": {"mean": np.zeros(cfg.state_dim), "std": np.ones(cfg.state_dim)}}
    save_policy(directory / "checkpoint", model, 0, Normalizer(stats),
                extra={"camera_names": ["agentview", "wrist"], "image_size": 64})
    return directory


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("eval_run"))


def read_jsonl(path: Path) -> list[dict]:
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def test_cli_smoke_every_group_two_workers(run_dir, tmp_path):
    from worldpilot.cli import main

    out = tmp_path / "eval"
    rc = main(["eval", "--checkpoint", str(run_dir), "--suite", "tabletop", "--out", str(out), "--episodes", "1",
               "--max-steps", "3", "--workers", "2", "--envs-per-worker", "4", "--videos", "2", "--no-progress"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    recs = read_jsonl(out / "episodes.jsonl")
    assert len(recs) == 5 + 7 * 5 and len({r["key"] for r in recs}) == len(recs)
    assert all(r["steps"] <= 3 and r["max_steps"] == 3 for r in recs)
    for key in ("suite", "preset", "seed", "checkpoint", "episodes", "groups", "total", "timing", "tasks"):
        assert key in res, key
    assert (res["suite"], res["preset"], res["seed"], res["episodes"]) == ("tabletop", "baseline", 0, 40)
    assert list(res["groups"]) == ["id", *AXES]
    for g, c in res["groups"].items():
        mine = [r for r in recs if r["group"] == g]
        assert c["episodes"] == len(mine) == 5 and c["successes"] == sum(r["success"] for r in mine)
        assert c["success_rate"] == c["successes"] / c["episodes"]
        assert c["ci95"] == [pytest.approx(x, abs=1e-6) for x in wilson(c["successes"], c["episodes"])]
        if g != "id":
            assert list(c["levels"]) == [str(lv) for lv in LEVELS]
            for lv, cl in c["levels"].items():
                assert set(cl) >= {"success_rate", "episodes", "successes"} and cl["episodes"] == 1
                assert cl["successes"] == sum(r["success"] for r in mine if r["level"] == int(lv))
    perturbed = [r for r in recs if r["group"] != "id"]
    assert res["total"]["episodes"] == 35
    assert res["total"]["success_rate"] == sum(r["success"] for r in perturbed) / 35
    assert set(res["total"]) >= {"success_rate", "episodes", "ci95"}
    for k in ("wam_ms", "vla_ms", "total_ms"):
        assert res["timing"][k]["median"] > 0 and res["timing"][k]["p95"] >= res["timing"][k]["median"]
    again = summarize(recs, groups=["id", *AXES], levels=LEVELS, tasks=list(res["tasks"]), preset="baseline")
    assert again["groups"] == res["groups"] and again["total"] == res["total"]
    table = (out / "table.md").read_text()
    assert TABLE_HEAD in table and "| baseline |" in table
    assert sorted(p.name for p in (out / "plots").glob("*.png")) == sorted(f"{a}.png" for a in AXES)
    videos = sorted((out / "videos").glob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)
    assert all(v.stem.endswith(("_success", "_failure")) for v in videos)


def test_resume_skips_finished_episodes(run_dir, tmp_path):
    out = tmp_path / "eval"
    kw = {"episodes": 1, "axes": ("camera",), "levels": (1, 2), "max_steps": 2, "workers": 1, "videos": 0,
          "no_progress": True}
    evaluate(str(run_dir), EvalRun(out=out, **kw))
    jsonl = out / "episodes.jsonl"
    lines = jsonl.read_text().splitlines()
    assert len(lines) == 4  # id x 2 + camera x 2
    jsonl.write_text("\n".join(lines[:2]) + "\n" + lines[2][:17])  # a crash: two done, a torn third line
    res = evaluate(str(run_dir), EvalRun(out=out, **kw))
    recs = read_jsonl(jsonl)
    assert [json.dumps(r) for r in recs[:2]] == lines[:2]  # kept as they were, not rerun
    assert sorted(r["key"] for r in recs) == sorted(json.loads(x)["key"] for x in lines)
    assert res["episodes"] == 4
    before = jsonl.read_text()
    evaluate(str(run_dir), EvalRun(out=out, **kw))  # nothing left to run
    assert jsonl.read_text() == before
    # evaluate's former keyword form is the same evaluation: it resumes this one, with nothing left to run
    evaluate(str(run_dir), out, episodes=1, axes=["camera"], levels=[1, 2], max_steps=2, workers=1, videos=0,
             progress=False)
    assert jsonl.read_text() == before
    kw2 = {**kw, "episodes": 2}  # extending the run adds only the new episodes
    res = evaluate(str(run_dir), EvalRun(out=out, **kw2))
    assert res["episodes"] == 8 and len(read_jsonl(jsonl)) == 8
    with pytest.raises(ValueError, match="replan_every"):
        evaluate(str(run_dir), EvalRun(out=out, **{**kw, "replan_every": 3}))


def test_batched_inference_matches_per_env(run_dir):
    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.tabletop import TASKS

    specs = plan_episodes(list(TASKS), ["id", "camera"], [2], episodes=2)  # 4 episodes
    policy = Policy.from_checkpoint(run_dir)

    def actions(envs):
        settings = RolloutSettings(replan_every=4, envs=envs, max_steps=9, record_actions=True)
        return {r["key"]: r for r in run_episodes(policy, specs, settings)}

    one, batched = actions(1), actions(3)
    assert set(one) == set(batched) == {s.key for s in specs}
    assert max(b for r in batched.values() for b in r["timing"]["batch_size"]) == 3
    for key in one:
        a, b = np.asarray(one[key]["actions"]), np.asarray(batched[key]["actions"])
        assert a.shape == (9, 5)
        # batched matmuls round differently in the last float32 bits (~1e-6 of actions of size ~5); the physics
        # then carries that into later chunks (the image encoder sees re-rendered frames of slightly different
        # states: measured 1.1e-4 at the third chunk), so the first chunk is held tighter than the rest
        np.testing.assert_allclose(a[:4], b[:4], rtol=1e-5, atol=2e-5)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=5e-4)
        assert one[key]["success"] == batched[key]["success"]
    keys = sorted(one)
    assert not np.allclose(one[keys[0]]["actions"], one[keys[1]]["actions"])  # the policy does react


def test_the_former_keyword_form_names_the_eval_run_it_means(tmp_path):
    """`evaluate(policy, out_dir, **keywords)`, its signature before it took an EvalRun, still runs: `eval_run` turns
    the keywords that are not EvalRun fields by name into the fields that hold them now."""
    from worldpilot.runtime.prior_plan import PriorPlan
    from worldpilot.sim.libero.plus import PlusSelection

    sel = {"root": tmp_path, "suites": ["libero_object"], "categories": ["camera"], "limit": 1}
    former = eval_run(tmp_path / "e", suite="libero-plus", episodes=2, include_id=False, progress=False,
                      torch_threads=3, wam_dir="ws://h:1", tasks=["push"], libero_plus=sel, prior=None, remote=None)
    assert former == EvalRun(out=tmp_path / "e", suite="libero-plus", episodes=2, no_id=True, no_progress=True,
                             threads=3, wam="ws://h:1", tasks=["push"], prior=PriorPlan(),
                             plus=PlusSelection(libero_plus_root=tmp_path, suites=["libero_object"],
                                                categories=["camera"], limit=1))
    assert former.plus.opts("libero-plus") == {**sel, "instruction": "benchmark"}
    assert eval_run(tmp_path / "e") == EvalRun(out=tmp_path / "e")
    with pytest.raises(TypeError, match="unexpected keyword argument 'episode'"):
        eval_run(tmp_path / "e", episode=1)
    with pytest.raises(TypeError, match=r"the settings are the EvalRun's fields, found keywords \['episodes'\]"):
        evaluate(None, EvalRun(out=tmp_path / "e"), episodes=1)
    with pytest.raises(ValueError, match="field 'out' of the EvalRun: expected the evaluation directory, found None"):
        evaluate(None, EvalRun())


def test_server_path_matches_in_process(run_dir, tmp_path):
    from worldpilot.runtime.policy import Policy
    from worldpilot.serve.server import PolicyServer

    kw = {"episodes": 1, "axes": (), "levels": (1, 2), "max_steps": 6, "replan_every": 3, "workers": 1,
          "videos": 0, "no_progress": True}
    local = evaluate(str(run_dir), EvalRun(out=tmp_path / "local", envs_per_worker=1, **kw),  # batch 1, as each
                     record_actions=True)  # request is
    with PolicyServer(Policy.from_checkpoint(run_dir), port=0) as srv:  # two env slots, a client each
        remote = evaluate(None, EvalRun(out=tmp_path / "remote", server=f"ws://127.0.0.1:{srv.port}", envs_per_worker=2,
                                        **kw), record_actions=True)
    assert remote["preset"] == local["preset"] == "baseline"
    assert "roundtrip_ms" in remote["timing"] and remote["timing"]["vla_ms"]["median"] > 0
    a = {r["key"]: r["actions"] for r in read_jsonl(tmp_path / "local" / "episodes.jsonl")}
    b = {r["key"]: r["actions"] for r in read_jsonl(tmp_path / "remote" / "episodes.jsonl")}
    assert set(a) == set(b) and len(a) == 2
    for k, acts in a.items():
        np.testing.assert_allclose(acts, b[k], atol=1e-5)


def test_three_shards_merged_equal_one_unsharded_run(run_dir, tmp_path):
    from worldpilot.cli import main
    from worldpilot.eval.suite import merge

    kw = dict(episodes=1, axes=("camera", "light"), levels=(1, 2), max_steps=6, workers=1, envs_per_worker=2,
              videos=0, no_progress=True)
    whole = evaluate(run_dir, EvalRun(out=tmp_path / "whole", **kw), record_actions=True)
    for i in range(3):
        evaluate(run_dir, EvalRun(out=tmp_path / f"s{i}", shard=(i, 3), **kw), record_actions=True)
    parts = [read_jsonl(tmp_path / f"s{i}" / "episodes.jsonl") for i in range(3)]
    assert sorted(len(p) for p in parts) == [2, 2, 2]  # 6 planned episodes, a deterministic third each
    with pytest.raises(ValueError, match="once each"):
        merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "bad")
    assert main(["eval", "--merge", *(str(tmp_path / f"s{i}") for i in range(3)), "--out", str(tmp_path / "m")]) == 0
    merged = json.loads((tmp_path / "m" / "results.json").read_text())
    volatile = ("timing", "wall_s", "workers", "envs_per_worker", "shard", "merged_from", "videos", "label")
    assert {k: v for k, v in merged.items() if k not in volatile} == \
        {k: v for k, v in whole.items() if k not in volatile}
    same = ("key", "task", "seed", "success", "steps")
    whole_rows = sorted(read_jsonl(tmp_path / "whole" / "episodes.jsonl"), key=lambda r: r["key"])
    merged_rows = read_jsonl(tmp_path / "m" / "episodes.jsonl")
    a = [{k: r.get(k) for k in same} for r in whole_rows]
    b = [{k: r.get(k) for k in same} for r in merged_rows]
    from worldpilot.sim.tabletop.tasks import TASKS

    assert [r["key"] for r in b] == [e.key for e in plan_episodes(list(TASKS), ["id", "camera", "light"], [1, 2], 1)]
    assert a == sorted(b, key=lambda r: r["key"])
    # the same actions: a shard batches its envs with other episodes than the whole run does, and a batched
    # matmul may round differently with another batch (seen on CI's CPU: 1e-6 apart), so exact up to float noise
    for w, m in zip(whole_rows, sorted(merged_rows, key=lambda r: r["key"])):
        assert m["actions"] and np.allclose(w["actions"], m["actions"], rtol=0, atol=1e-4), w["key"]
    # the command line: a shard of another evaluation (other max steps) is refused by the merge, naming the field
    assert main(["eval", "--checkpoint", str(run_dir), "--out", str(tmp_path / "other"), "--shard", "2/3",
                 "--episodes", "1", "--axes", "camera,light", "--levels", "1,2", "--max-steps", "5",
                 "--workers", "1", "--videos", "0", "--no-progress"]) == 0
    assert len(read_jsonl(tmp_path / "other" / "episodes.jsonl")) == 2
    with pytest.raises(ValueError, match="'max_steps'"):
        merge([tmp_path / "s0", tmp_path / "s1", tmp_path / "other"], tmp_path / "bad")
    with pytest.raises(SystemExit):
        main(["eval", "--checkpoint", str(run_dir), "--out", str(tmp_path / "x"), "--shard", "3/3"])


def test_env_pool_keeps_at_most_max_free_idle_envs_and_closes_the_rest():
    """Without a cap an eval worker kept (tasks x slots) idle envs; on Metaworld that reached 10 GB."""
    from worldpilot.eval.rollout import EnvPool

    pool = EnvPool(32, "tabletop", max_free=2)
    envs = [pool.get(t, None) for t in ("push", "push", "push", "stack")]
    for e in envs:
        pool.put(e)
    assert pool.idle == 2
    closed = [e for e in envs if e._renderer is None]
    assert len(closed) == 2 and all(e.task == "push" for e in closed)  # the task with the most idle envs gives way
    assert pool.get("stack", None) is envs[3]  # a kept env is reused
    pool.close()


def test_eval_runs_a_checkpoint_as_it_records(run_dir, tmp_path, capsys):
    """A checkpoint's extra.run_with is how eval runs it when no flag says otherwise (and says so); a flag wins;
    a checkpoint from before the record gets the default; a malformed record is named."""
    from worldpilot.eval.rollout import RolloutSettings
    from worldpilot.model.checkpoint import CheckpointError

    recorded = tmp_path / "recorded"
    shutil.copytree(run_dir, recorded)
    cfg_path = recorded / "checkpoint" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["extra"]["run_with"] = {"replan_every": 3, "prior_every": 1}
    cfg_path.write_text(json.dumps(cfg))
    kw = {"episodes": 1, "axes": (), "levels": (1,), "max_steps": 4, "workers": 1, "videos": 0, "no_progress": True}
    evaluate(str(recorded), EvalRun(out=tmp_path / "a", **kw))
    assert json.loads((tmp_path / "a" / "eval_config.json").read_text())["replan_every"] == 3
    assert "replan every 3 actions (the checkpoint's" in capsys.readouterr().err
    evaluate(str(recorded), EvalRun(out=tmp_path / "b", **kw, replan_every=2))
    assert json.loads((tmp_path / "b" / "eval_config.json").read_text())["replan_every"] == 2
    evaluate(str(run_dir), EvalRun(out=tmp_path / "c", **kw))  # no record: the rollout's default
    default = RolloutSettings().replan_every
    assert json.loads((tmp_path / "c" / "eval_config.json").read_text())["replan_every"] == default
    assert f"replan every {default} actions (the default" in capsys.readouterr().err
    cfg["extra"]["run_with"] = {"replan_every": 0}
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"extra\.run_with\.replan_every.*integer >= 1.*found 0"):
        evaluate(str(recorded), EvalRun(out=tmp_path / "d", **kw))


def test_broker_takes_the_policys_recorded_replan_interval():
    from worldpilot.runtime.broker import ActionChunkBroker

    class Fake:
        metadata = {"replan_every": 3}

        def infer(self, obs):
            return {"actions": np.arange(10, dtype=np.float32)[:, None]}

        def reset(self):
            pass

    b = ActionChunkBroker(Fake())
    assert [float(b.act({})[0]) for _ in range(4)] == [0.0, 1.0, 2.0, 0.0]
    assert ActionChunkBroker(Fake(), replan_every=5).replan_every == 5
    Fake.metadata = {"replan_every": "3"}
    with pytest.raises(ValueError, match="metadata 'replan_every'"):
        ActionChunkBroker(Fake())


def test_rendering_only_the_frames_a_decision_reads_gives_the_same_episodes(run_dir):
    """Between decisions the env skips its renders (eval/rollout.py `_step_slot`); the episodes, the noise axis's
    included (its noise stream advances per rendered frame, so those frames are rendered anyway), are the same
    action for action as with every frame rendered, and fewer frames are rendered."""
    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.tabletop import TASKS, TabletopEnv

    specs = plan_episodes(list(TASKS)[:2], ["id", "noise", "camera"], [3], episodes=1)
    policy = Policy.from_checkpoint(run_dir)
    renders = {"n": 0}
    real = TabletopEnv._obs

    def counted(self):
        renders["n"] += 1
        return real(self)

    def run(every: bool) -> tuple[dict, int]:
        renders["n"] = 0
        settings = RolloutSettings(replan_every=3, envs=2, max_steps=7, record_actions=True, render_every_step=every)
        return {r["key"]: (r["actions"], r["success"]) for r in run_episodes(policy, specs, settings)}, renders["n"]

    TabletopEnv._obs = counted
    try:
        (all_frames, n_all), (needed, n_needed) = run(True), run(False)
    finally:
        TabletopEnv._obs = real
    assert all_frames == needed and len(needed) == len(specs)
    assert n_needed < n_all


def test_workers_end_when_eval_is_killed(run_dir, tmp_path):
    """`kill -9` of a two-worker `eval` (no clean-up runs in it): its spawned workers notice within seconds and end,
    instead of stepping on alone; the episodes they finished before stay in episodes.jsonl."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "worldpilot.cli", "eval", "--checkpoint", str(run_dir), "--suite",
                             "tabletop", "--out", str(out), "--episodes", "20", "--max-steps", "40", "--workers", "2",
                             "--videos", "0", "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})

    def children() -> list[int]:
        path = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        return [int(x) for x in path.read_text().split()] if path.is_file() else []

    kids: list[int] = []
    try:
        deadline = time.time() + 120
        jsonl = out / "episodes.jsonl"
        while time.time() < deadline and not (jsonl.is_file() and read_jsonl(jsonl)):  # the workers are stepping
            assert proc.poll() is None, "eval ended before it was killed"
            time.sleep(0.2)
        kids = children()
        assert read_jsonl(jsonl) and len(kids) >= 2
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()

    def running(pid: int) -> bool:  # a process that exists and is not a zombie waiting to be reaped
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.time() + 15
    alive = kids
    while alive and time.time() < deadline:
        time.sleep(0.5)
        alive = [k for k in kids if running(k)]
    for k in alive:  # do not leave them to the next test
        os.kill(k, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived the killed eval"
    assert read_jsonl(out / "episodes.jsonl")  # what was finished is kept
