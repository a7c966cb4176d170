"""One rollout loop (issue 46, item 3): every caller that steps a sim env with an expert goes through
`worldpilot.sim.rollout.Rollout` (every control step it takes runs in the loop's frame), and the refactor that
made them do so changed nothing.

The fingerprints in tests/data/rollout_fingerprints.json were recorded with the code *before* the refactor, at
commit 3a0b3cdcad62dee5cbf7311138e5123cea2baa50 (`python tests/test_rollout_loop.py --record`), two runs giving
the same digests; each is the sha256 of an episode's (or a frame stream's) arrays, byte for byte:

- `collect.rollout`: agentview, wrist, state and the recorded (clean) action of every step, then success and the
  instruction, for 2 tabletop tasks x 2 seeds with --kick 0.5, one with --randomize visual, one Metaworld task;
- `shards.expert_frames` (the Metaworld and LIBERO grounding sets' loop; run here on tabletop and Metaworld
  envs): at every frame it hands out, the task, the instruction, the state and the agentview render, then every
  (executed, clean) action the experts returned;
- the tabletop grounding set's expert frames (`grounding._trajectory_scenes`), the same way;
- `expert_steps`: the state at every step it yields, then the experts' (executed, clean) actions;
- the oracle's `expert_lookahead`: its 8 clean actions from each of an episode's first 30 states.

So the same episodes, frames, actions, success flags and noise draws (the executed actions carry them) come out.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parent / "data" / "rollout_fingerprints.json"
SIZE = 32


class _Digest:
    def __init__(self):
        self.h = hashlib.sha256()

    def add(self, *parts) -> None:
        for p in parts:
            if isinstance(p, np.ndarray):
                self.h.update(str(p.dtype).encode() + str(p.shape).encode())
                self.h.update(np.ascontiguousarray(p).tobytes())
            else:
                self.h.update(repr(p).encode())

    def hex(self) -> str:
        return self.h.hexdigest()


def _collect_digest(ep: dict) -> str:
    d = _Digest()
    d.add(ep["agentview"], ep["wrist"], ep["state"], ep["action"], ep["success"], ep["instruction"])
    return d.hex()


def _recording(make_expert, log: list):
    """`make_expert` whose experts log every (executed, clean) pair `act_pair` returns."""

    def make(env, **kw):
        ex = make_expert(env, **kw)
        act_pair = ex.act_pair

        def logged(obs=None):
            out = act_pair(obs)
            log.append(out)
            return out

        ex.act_pair = logged
        return ex

    return make


def _frames_digest(frames, log: list) -> str:
    d = _Digest()
    for task, env in frames:
        d.add(task, env.instruction, env._state(), env.render())
    for executed, clean in log:
        d.add(np.asarray(executed), np.asarray(clean))
    return d.hex()


def _lookahead_digest(env) -> str:
    """The oracle's lookahead (8 clean steps) from each of an episode's first 30 states."""
    from worldpilot.sim.tabletop.expert import make_expert
    from worldpilot.sim.tabletop.oracle import expert_lookahead

    env.reset(seed=7)
    ex, d = make_expert(env, noise=0.2, seed=7), _Digest()
    for _ in range(30):
        d.add(expert_lookahead(env, ex, 8))
        executed, clean = ex.act_pair()
        d.add(executed, clean)
        env._advance(executed)
    return d.hex()


def fingerprints() -> dict[str, str]:
    import torch

    torch.set_num_threads(1)
    from worldpilot.sim import collect, grounding, shards
    from worldpilot.sim.metaworld import MetaworldEnv
    from worldpilot.sim.metaworld.expert import make_expert as mw_expert
    from worldpilot.sim.tabletop import ScriptedExpert, TabletopEnv, expert_steps
    from worldpilot.sim.tabletop import expert as tabletop_expert

    out = {}
    for task in ("pick_place", "push"):
        for slot in (0, 1):
            ep = collect.rollout(task, collect.episode_seed(0, slot, 0), SIZE, None, 0.2, kick=0.5)
            out[f"collect/{task}/{slot}/kick"] = _collect_digest(ep)
    ep = collect.rollout("stack", collect.episode_seed(3, 0, 0), SIZE, "visual", 0.2)
    out["collect/stack/visual"] = _collect_digest(ep)
    ep = collect.rollout("reach-v3", collect.episode_seed(0, 0, 0), SIZE, None, 0.2, suite="metaworld")
    out["collect/metaworld/reach-v3"] = _collect_digest(ep)

    tt = ["open_drawer", "pick_place"]
    envs = {t: TabletopEnv(t, image_size=SIZE) for t in tt}
    log: list = []
    frames = shards.expert_frames(envs, 40, 1, 2, _recording(tabletop_expert.make_expert, log),
                                  lambda done, e: tt[e % len(tt)], lambda env: env.steps >= 45)
    out["expert_frames/tabletop"] = _frames_digest(frames, log)
    mt = ["reach-v3", "push-v3"]
    mw = {t: MetaworldEnv(t, image_size=SIZE) for t in mt}
    log = []
    frames = shards.expert_frames(mw, 30, 0, 1, _recording(mw_expert, log),
                                  lambda done, e: mt[min(done * len(mt) // 30, len(mt) - 1)])
    out["expert_frames/metaworld"] = _frames_digest(frames, log)

    log = []
    real = ScriptedExpert.act_pair  # the experts of expert_steps and the tabletop grounding set

    def logged(self, obs=None):
        log.append(real(self, obs))
        return log[-1]

    ScriptedExpert.act_pair = logged
    try:
        out["grounding/tabletop"] = _frames_digest(grounding._trajectory_scenes(envs, tt, 30, 2, 0), log)
        log.clear()
        env = envs["pick_place"]
        d = _Digest()
        for t in expert_steps(env, collect.episode_seed(5, 0, 0), 0.2):
            d.add(t, env._state())
        for executed, clean in log:
            d.add(np.asarray(executed), np.asarray(clean))
        out["expert_steps/pick_place"] = d.hex()
        log.clear()
        out["oracle/lookahead"] = _lookahead_digest(envs["open_drawer"])
    finally:
        ScriptedExpert.act_pair = real
        for e in [*envs.values(), *mw.values()]:
            e.close()
    return out


@pytest.fixture(scope="module")
def recomputed() -> dict[str, str]:
    return fingerprints()


def test_every_caller_gives_what_it_gave_before_the_refactor(recomputed):
    recorded = json.loads(DATA.read_text())["fingerprints"]
    assert recomputed.keys() == recorded.keys()
    diff = [k for k in recorded if recomputed[k] != recorded[k]]
    assert not diff, f"changed by the refactor: {diff}"


def _in_the_loop() -> bool:
    """Whether the caller runs inside `Rollout.__iter__` (its generator frame is on the stack)."""
    from worldpilot.sim.rollout import Rollout

    f = sys._getframe(1)
    while f is not None and f.f_code is not Rollout.__iter__.__code__:
        f = f.f_back
    return f is not None


def test_every_caller_steps_the_env_through_the_one_loop(monkeypatch):
    """Every control step the callers take (`_advance`, which `env.step` runs too) comes from the loop's frame."""
    from worldpilot.sim import collect, grounding, shards
    from worldpilot.sim.metaworld import MetaworldEnv
    from worldpilot.sim.tabletop import TabletopEnv, expert_steps, make_expert
    from worldpilot.sim.tabletop.oracle import expert_lookahead

    steps = {True: 0, False: 0}
    for cls in (TabletopEnv, MetaworldEnv):
        def counted(self, action, _real=cls._advance):
            steps[_in_the_loop()] += 1
            return _real(self, action)

        monkeypatch.setattr(cls, "_advance", counted)

    def check(what, run) -> None:
        steps[True] = steps[False] = 0
        run()
        assert steps[True] > 0 and steps[False] == 0, f"{what}: {steps[False]} steps outside the loop"

    check("collect.rollout", lambda: collect.rollout("push", 3, SIZE, None, 0.2, kick=0.5))
    check("collect.rollout (metaworld)", lambda: collect.rollout("reach-v3", 3, SIZE, None, 0.2, suite="metaworld"))
    envs = {t: TabletopEnv(t, image_size=SIZE) for t in ("push", "stack")}
    try:
        check("expert_frames", lambda: list(shards.expert_frames(envs, 8, 0, 0, make_expert, lambda d, e: "push")))
        check("tabletop grounding", lambda: list(grounding._trajectory_scenes(envs, ["stack", "push"], 8, 0, 0)))
        check("expert_steps", lambda: list(expert_steps(envs["push"], 1, 0.2)))
        envs["stack"].reset(seed=2)
        check("expert_lookahead", lambda: expert_lookahead(envs["stack"], make_expert(envs["stack"]), 6))
        steps[False] = 0
        envs["stack"].step(make_expert(envs["stack"]).act())  # the check sees a step taken elsewhere
        assert steps[False] == 1
    finally:
        for e in envs.values():
            e.close()


if __name__ == "__main__":
    got = fingerprints()
    if "--record" in sys.argv:
        DATA.parent.mkdir(parents=True, exist_ok=True)
        DATA.write_text(json.dumps({"commit": "3a0b3cdcad62dee5cbf7311138e5123cea2baa50", "fingerprints": got},
                                   indent=1) + "\n")
    print(json.dumps(got, indent=1))
