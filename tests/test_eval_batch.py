"""Evaluation's synchronised batch (issue 47, item 1): every live env slot of a worker replans in one batched call,
and an episode's outcome does not depend on the batch it shared (its flow noise and its WAM noise come from its own
seed); episodes.jsonl still gets each episode as it finishes, so a crash mid-batch loses only the unfinished ones."""

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import write_full_run

from worldpilot.eval.rollout import RolloutSettings, plan_episodes, run_episodes
from worldpilot.eval.suite import EvalRun, evaluate


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """A tiny random `full` run whose TinyWAM samples noise (so the WAM's draw is part of what must not depend on
    the batch)."""
    return write_full_run(tmp_path_factory.mktemp("eval_batch")) / "run"


def test_full_batch_1_and_4_give_the_same_episodes(full_run, tmp_path):
    """The same 6 scenes (id, camera and noise at levels 1 and 4) at batch 1 and batch 4: the same successes and step counts, and the
    same actions up to float32 rounding of batched matmuls."""
    kw = dict(episodes=1, axes=("camera", "noise"), levels=(1, 4), max_steps=8, replan_every=3, workers=1, videos=0,
              no_progress=True)
    one = evaluate(str(full_run), EvalRun(out=tmp_path / "b1", envs_per_worker=1, **kw), record_actions=True)
    four = evaluate(str(full_run), EvalRun(out=tmp_path / "b4", envs_per_worker=4, **kw), record_actions=True)
    assert one["preset"] == "full" and one["episodes"] == four["episodes"] == 6
    a = {r["key"]: r for r in read_jsonl(tmp_path / "b1" / "episodes.jsonl")}
    b = {r["key"]: r for r in read_jsonl(tmp_path / "b4" / "episodes.jsonl")}
    assert set(a) == set(b) and len(a) == 6
    assert max(x for r in a.values() for x in r["timing"]["batch_size"]) == 1
    assert max(x for r in b.values() for x in r["timing"]["batch_size"]) == 4  # really batched
    assert all(r["wam_calls"] == r["decisions"] == 3 for r in b.values())  # the WAM ran at every decision
    for key in a:
        assert (a[key]["success"], a[key]["steps"]) == (b[key]["success"], b[key]["steps"]), key
        x, y = np.asarray(a[key]["actions"]), np.asarray(b[key]["actions"])
        # not bit-equal: a batched matmul rounds its last float32 bits by batch shape (~1e-6 of actions of size
        # ~1), and the physics carries that into later chunks' observations; a batch-dependent noise draw (flow or
        # WAM) would move the actions by their own size instead
        np.testing.assert_allclose(x[:3], y[:3], rtol=1e-5, atol=2e-5)
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=5e-4)
    keys = sorted(a)
    assert not np.allclose(a[keys[0]]["actions"], a[keys[1]]["actions"])  # the episodes differ: the test can fail


class StubPolicy:
    """Zero actions; records the streams (episode keys) of every batched call."""

    metadata = {"action_horizon": 10, "action_dim": 5, "camera_names": ["agentview", "wrist"],
                "image_size": [64, 64], "state_dim": 8, "preset": "stub"}

    def __init__(self):
        self.calls: list[list[str]] = []

    def infer_batch(self, obs_list, noise=None, streams=None):
        if streams is not None:  # the warm-up call names none
            self.calls.append(list(streams))
        return [{"actions": np.zeros((10, 5), np.float32), "timing": {}} for _ in obs_list]

    def infer(self, obs, noise=None, stream=None):
        return self.infer_batch([obs], None if noise is None else noise[None], None if stream is None else [stream])[0]

    def reset(self):
        pass


def _calls(aligned: bool) -> tuple[list[list[str]], dict[str, dict]]:
    # push runs 80 steps, close_drawer 60: at replan 3 a push ends off a decision tick (80 = 3 * 26 + 2)
    specs = plan_episodes(["push", "close_drawer"], ["id"], [1], episodes=4)
    policy = StubPolicy()
    recs = {r["key"]: r for r in run_episodes(policy, specs, RolloutSettings(replan_every=3, envs=2, aligned=aligned))}
    assert len(recs) == len(specs) == 4
    return policy.calls, recs


def test_every_live_slot_replans_in_the_same_call():
    """Aligned (the default): each episode is in every call from its first decision to its last, with no call
    between that it misses, so the worker makes one call per 3 steps; unaligned, a push's successor starts off the
    others' phase and the worker asks twice as often."""
    calls, recs = _calls(aligned=True)
    for key, rec in recs.items():
        idx = [i for i, c in enumerate(calls) if key in c]
        assert idx == list(range(idx[0], idx[0] + len(idx))), key  # consecutive calls: in phase with the rest
        assert len(idx) == rec["decisions"] == -(-rec["steps"] // 3)
    assert max(len(c) for c in calls) == 2
    loose, loose_recs = _calls(aligned=False)
    assert {k: r["steps"] for k, r in loose_recs.items()} == {k: r["steps"] for k, r in recs.items()}
    gapped = [k for k in loose_recs if (ix := [i for i, c in enumerate(loose) if k in c]) != list(range(ix[0], ix[0] + len(ix)))]
    assert gapped  # the unaligned loop does drift out of phase: the aligned assertion above can fail
    assert len(calls) < len(loose)


_CRASH_AFTER = [None]  # the stub's calls before it raises (None: never)


class CrashingStub(StubPolicy):
    def infer_batch(self, obs_list, noise=None, streams=None):
        if streams is not None and _CRASH_AFTER[0] is not None and len(self.calls) >= _CRASH_AFTER[0]:
            raise RuntimeError("simulated crash")
        return super().infer_batch(obs_list, noise, streams)


def stub_factory():
    return CrashingStub()


def test_a_crash_mid_batch_keeps_every_finished_episode_and_resumes(tmp_path):
    """Batch 4, 8 episodes of 9 steps (the cap; replan 3): the policy dies at its 5th call, after the first four
    episodes finished (3 calls) and while the next four are in flight (1 call). The four finished are in
    episodes.jsonl; the rerun runs only the other four."""
    kw = dict(episodes=4, axes=[], levels=[1, 2], max_steps=9, replan_every=3, workers=1, envs_per_worker=4,
              videos=0, no_progress=True, tasks=("push", "close_drawer"))
    out = tmp_path / "eval"
    _CRASH_AFTER[0] = 4
    try:
        with pytest.raises(RuntimeError, match="simulated crash"):
            evaluate(stub_factory, EvalRun(out=out, **kw))
        kept = read_jsonl(out / "episodes.jsonl")
        assert len(kept) == 4 and all(r["steps"] == 9 for r in kept)
        _CRASH_AFTER[0] = None
        res = evaluate(stub_factory, EvalRun(out=out, **kw))
    finally:
        _CRASH_AFTER[0] = None
    recs = read_jsonl(out / "episodes.jsonl")
    assert res["episodes"] == 8 and len(recs) == 8
    assert recs[:4] == kept  # kept as they were, not rerun
    assert len({r["key"] for r in recs}) == 8


def test_the_default_batch_is_the_suites():
    """`--envs-per-worker` unset: 16 slots (measured, docs/eval.md), 3 on a suite whose envs are heavy (LIBERO)."""
    from types import SimpleNamespace

    from worldpilot.eval.rollout import BATCH_ENVS, HEAVY_BATCH_ENVS, default_envs
    from worldpilot.eval.suite import EvalRun

    assert EvalRun.__dataclass_fields__["envs_per_worker"].default is None
    assert RolloutSettings(envs=None).envs == BATCH_ENVS == 16
    assert RolloutSettings(envs=None, suite="metaworld").envs == BATCH_ENVS
    assert default_envs(SimpleNamespace(heavy_envs=True)) == HEAVY_BATCH_ENVS == 3
    with pytest.raises(ValueError, match="envs must be >= 1"):
        RolloutSettings(envs=0)
