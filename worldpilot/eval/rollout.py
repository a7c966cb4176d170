"""Rollouts: episodes of a suite (tabletop or metaworld) stepped in lockstep, with one batched policy call per decision step.

The evaluation plan is a list of `EpisodeSpec`s, each fixed by (group, level, base seed, episode index): the task
comes round-robin from the index, the scene seed is derived from the four numbers, so any episode can be rerun
alone and gives the same scene. A worker owns `envs` env slots; every control step, the slots whose chunk is
used up (its `ActionChunkBroker` says `needs_chunk`: every n steps) ask for a new chunk together, in one
`policy.infer_batch`, each broker is handed its env's chunk, and every live slot then takes its next action from its
own broker. A finished slot takes the next episode of the worker's share at the worker's next decision tick (every
n control steps of its clock), so all live slots stay in phase and replan in one synchronised call: one policy
call per n steps for the whole batch, not one per phase the slots drifted into (`RolloutSettings.aligned`).

The flow's starting noise is drawn per episode from the episode seed and passed in explicitly, and `Policy` seeds
each sample's WAM noise from that sample's flow noise, so nothing an episode draws depends on which other episodes
share its batch, nor on the batch size; the float32 rounding of batched matmuls does (about 1e-6 in the actions,
which contact physics can grow into another episode over a long one: docs/eval.md, tests/test_eval_batch.py). With
`--server` each slot has its own websocket client and asks alone.
"""

from __future__ import annotations

import os
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from worldpilot.eval.video import write_video
from worldpilot.runtime.broker import ActionChunkBroker
from worldpilot.runtime.interface import require_batch_policy
from worldpilot.sim.perturbations import AXES, LEVELS, Perturbation

GROUPS = ("id",) + AXES  # "id": the unperturbed suite
_NOISE_STREAM = 0x5EED  # a second stream of the episode seed, for the flow noise


# ---- the plan ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeSpec:
    group: str  # "id" or a perturbation axis
    level: int  # 1..5; 0 for "id"
    episode: int  # index within the (group, level) cell
    task: str
    seed: int  # scene + perturbation + noise seed of this episode
    base_seed: int = 0
    video: bool = False
    instance: object = None  # a LIBERO-Plus `Instance` (worldpilot/sim/libero/plus.py): the benchmark's own condition

    @property
    def key(self) -> str:
        if self.instance is not None:
            return self.instance.key
        return episode_key(self.group, self.level, self.base_seed, self.episode)


def episode_key(group: str, level: int, base_seed: int, episode: int) -> str:
    return f"{group}/{level}/{base_seed}/{episode}"


# The evaluation's scene seeds, per split (`eval --split`): disjoint ranges above every training scene's (collect's
# seeds lie below 2**29, the encoder's grounding scenes in [10**9, 1.6 * 10**9)); docs/protocol.md
SPLIT_SEED_RANGES = {"val": (2**31 - 2**29, 2**31 - 2**28), "test": (2**31 - 2**28, 2**31)}
SPLITS = tuple(SPLIT_SEED_RANGES)
_SPLIT_TAG = {"val": 0x7A11D, "test": 0x7E57}  # a word of its own per split, so the two never draw alike


def episode_seed(base_seed: int, group: str, level: int, episode: int, split: str = "test") -> int:
    """A 31-bit seed that depends only on (split, base seed, group, level, episode), inside the split's range."""
    if split not in SPLIT_SEED_RANGES:
        raise ValueError(f"split: expected one of {list(SPLITS)}, found {split!r}")
    lo, hi = SPLIT_SEED_RANGES[split]
    ss = np.random.SeedSequence([_SPLIT_TAG[split], int(base_seed), GROUPS.index(group), int(level), int(episode)])
    return lo + int(ss.generate_state(1)[0] % (hi - lo))


def episode_task(tasks: Sequence[str], group: str, level: int, episode: int) -> str:
    """Round-robin over the tasks, independent of how many episodes are asked for (so a run can be extended):
    "id" walks the tasks with the episode index; level L of the g-th axis (g = 1..7) takes index
    5 * episode + (L - 1) + g, so the levels of one episode index, and the axes, start on different tasks (a
    one-episode smoke run still touches every task) while every level cycles all the tasks."""
    j = episode if group == "id" else len(LEVELS) * episode + (level - 1) + GROUPS.index(group)
    return tasks[j % len(tasks)]


def plan_episodes(tasks: Sequence[str], groups: Sequence[str], levels: Sequence[int], episodes: int,
                  seeds: Sequence[int] = (0,), videos: int = 0, split: str = "test") -> list[EpisodeSpec]:
    """Every episode of an evaluation. "id" gets `episodes * len(levels)` episodes, so it weighs as much as an axis.
    `videos` episodes, spread evenly over the plan, are marked to be recorded. `split`: the scene seeds' range."""
    if episodes < 1:
        raise ValueError(f"episodes: expected >= 1, found {episodes}")
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(f"groups: unknown {unknown}; choose from {list(GROUPS)}")
    bad = [lv for lv in levels if lv not in LEVELS]
    if bad:
        raise ValueError(f"levels: expected values in {list(LEVELS)}, found {bad}")
    cells = []
    for s in seeds:
        for g in groups:
            if g == "id":
                cells += [(g, 0, s, e) for e in range(episodes * len(levels))]
            else:
                cells += [(g, lv, s, e) for lv in levels for e in range(episodes)]
    marked = set(np.linspace(0, len(cells) - 1, videos).round().astype(int).tolist()) if videos > 0 else set()
    return [EpisodeSpec(g, lv, e, episode_task(tasks, g, lv, e), episode_seed(s, g, lv, e, split), s,
                        i in marked)
            for i, (g, lv, s, e) in enumerate(cells)]


# ---- where the actions come from -------------------------------------------------------------------------------


def _load_checkpoint_policy(checkpoint: str, wam: str | None, seed: int, prior=None, device: str = "cpu"):
    from worldpilot.runtime.policy import Policy

    return Policy.from_checkpoint(checkpoint, wam=wam, seed=seed, device=device,
                                  **({} if prior is None else {"plan": prior}))


@dataclass(frozen=True)
class PolicySource:
    """A picklable recipe for the policy, so each spawned worker builds its own: a checkpoint directory, a
    module-level `factory()` (a `BatchPolicy`, worldpilot/runtime/interface.py), or a server URI."""

    checkpoint: str | None = None
    wam: str | None = None  # a checkpoint's WAM reference (a directory, ws:// or cosmos-bridge://), else its recorded one
    factory: Callable | None = None
    server: str | None = None
    seed: int = 0
    prior: object = None  # a PriorPlan: how a checkpoint's Policy gets its WAM priors (None: every decision)
    device: str = "cpu"  # where a checkpoint's policy (and its WAM) runs, in every worker

    def __post_init__(self):
        if sum(x is not None for x in (self.checkpoint, self.factory, self.server)) != 1:
            raise ValueError("PolicySource: give exactly one of checkpoint, factory, server")

    def open(self):
        """In-process: the policy. Server: a function making one client per env slot."""
        if self.server is not None:
            from worldpilot.serve.client import WebsocketClientPolicy

            return lambda: WebsocketClientPolicy(self.server)
        if self.factory is not None:
            return self.factory()
        return _load_checkpoint_policy(self.checkpoint, self.wam, self.seed, self.prior, self.device)


# env slots an eval worker steps in lockstep by default, all replanned in one batched policy call: the demo's `full`
# costs 27 ms a sample in a call of one, 12.5 in a call of 4, 8.5 of 16 and 7.5 of 32 on this project's CPU, and
# 16 slots ran `full`'s episodes faster than 32 and `baseline`'s within 4 % (a shorter half-empty tail; measured by
# benchmarks/eval_throughput.py, docs/eval.md); a suite with `heavy_envs` (LIBERO: ~0.9 GB an env) steps 3
BATCH_ENVS, HEAVY_BATCH_ENVS = 16, 3


def default_envs(suite) -> int:
    """The env slots a worker steps on `suite` (a `worldpilot.sim.suites.Suite`) when none are asked for."""
    return HEAVY_BATCH_ENVS if suite.heavy_envs else BATCH_ENVS


@dataclass(frozen=True)
class RolloutSettings:
    replan_every: int = 5  # n: execute the first n of the K actions, then replan
    # env slots stepped in lockstep per worker (the batch of its policy calls); None: the suite's (`default_envs`)
    envs: int | None = BATCH_ENVS
    max_steps: int | None = None  # cap on every episode's length (None: the task's max_steps)
    video_dir: str | None = None
    record_actions: bool = False  # put the executed actions in each record (parity tests)
    suite: str = "tabletop"  # which benchmark's envs (worldpilot.sim.suites)
    # > 0: every observation carries "oracle_trajectory", the scripted expert's own next this-many actions from the
    # simulator's state (`eval --oracle-prior`, the full@oracle-prior ceiling; the tabletop only)
    oracle_horizon: int = 0
    # the mechanisms of suite libero's seeded axes (`eval --libero-axes`): "official" (LIBERO-Plus's) or "worldpilot"
    # (the earlier ones; worldpilot/sim/libero/axes.py); None for the other suites
    libero_axes: str | None = None
    # the LIBERO suites' renderer (`eval --renderer`): "fast" (the project's FastRenderer, simplified meshes, at the
    # policy's size) or "native" (robosuite's, full meshes, 256 px resized as the authors' release does); and the
    # evaluation protocol (`eval --protocol`): "worldpilot" or "release" (the release's LIBERO-Plus runner: its
    # simulator seed 7, chunks of 10; worldpilot/sim/libero/env.py). None / "worldpilot" on the other suites
    renderer: str | None = None
    protocol: str = "worldpilot"
    # render every control step's images, also those after which the policy is not asked (parity tests; the
    # default renders only the frames a decision or a video reads, which gives the same episodes)
    render_every_step: bool = False
    # start episodes only on the worker's decision ticks (every replan_every control steps), so that every live slot
    # replans in the same batched call; False: a finished slot starts its next episode at once and the slots drift
    # into up to n phases, each asking in a call of its own (the ablation benchmarks/eval_throughput.py measures).
    # Either way an episode's actions are its own: its flow noise and the WAM's come from its seed
    aligned: bool = True

    def __post_init__(self):
        if self.envs is None:
            from worldpilot.sim.suites import get_suite

            object.__setattr__(self, "envs", default_envs(get_suite(self.suite)))
        if self.oracle_horizon and self.suite != "tabletop":
            raise ValueError(f"oracle_horizon: the expert lookahead runs on the tabletop only, found suite "
                             f"{self.suite!r}")
        if self.libero_axes is not None:
            from worldpilot.sim.libero.axes import check_style

            check_style(self.libero_axes, "libero_axes")
            if self.suite != "libero":
                raise ValueError(f"libero_axes: only suite libero's seeded axes have two styles; expected None with "
                                 f"suite {self.suite!r}, found {self.libero_axes!r}")
        libero = self.suite in ("libero", "libero-plus")
        if self.renderer is not None and (not libero or self.renderer not in ("fast", "native")):
            raise ValueError(f"renderer: expected None, or fast / native on the LIBERO suites, found {self.renderer!r} "
                             f"with suite {self.suite!r}")
        if self.protocol not in ("worldpilot", "release") or (self.protocol == "release" and self.suite != "libero-plus"):
            raise ValueError(f"protocol: expected worldpilot, or release with suite libero-plus, found "
                             f"{self.protocol!r} with suite {self.suite!r}")
        if self.replan_every < 1 or self.envs < 1:
            raise ValueError(f"replan_every and envs must be >= 1, found {self.replan_every}, {self.envs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps: expected >= 1, found {self.max_steps}")

    @property
    def env_options(self) -> dict:
        """What every env of the evaluation is built with beyond the task, size and perturbation."""
        out = {} if self.libero_axes is None else {"axes": self.libero_axes}
        if self.renderer is not None:
            out["renderer"] = self.renderer
        if self.protocol != "worldpilot":
            out["protocol"] = self.protocol
        return out


# ---- envs ------------------------------------------------------------------------------------------------------


def plan_instances(instances, videos: int = 0, base_seed: int = 0) -> list[EpisodeSpec]:
    """One episode per LIBERO-Plus instance (the benchmark's one trial), grouped under its category and
    difficulty level; `videos` of them, spread evenly, are recorded. `base_seed` (the release's protocol: 7) seeds
    each episode's flow noise and sensor noise through `episode_seed`."""
    marked = set(np.linspace(0, len(instances) - 1, videos).round().astype(int).tolist()) if videos > 0 else set()
    return [EpisodeSpec(inst.axis, inst.level, inst.id, inst.task,
                        episode_seed(base_seed, inst.axis, inst.level, inst.id), base_seed, i in marked, inst)
            for i, inst in enumerate(instances)]


def make_perturbation(spec: EpisodeSpec):
    if spec.instance is not None:
        return spec.instance
    if spec.group == "id":
        return None
    return Perturbation(spec.group, spec.level, spec.seed)


HEAVY_IDLE_ENVS = 2  # idle envs an eval worker keeps for a suite with `heavy_envs` (LIBERO: ~0.9 GB, ~6 s each)


class EnvPool:
    """Envs kept per task and reused: building one (MuJoCo model + renderer) costs ~0.1 s, a reset ~15 ms. At most
    `max_free` idle envs are kept (the oldest of the task with the most idle ones is closed first): without a cap
    the pool grows to (tasks x slots) envs, ~50 MB each on Metaworld (an eval worker reached 10 GB)."""

    def __init__(self, image_size: int, suite: str = "tabletop", max_free: int = 16, env_options: dict | None = None):
        from worldpilot.sim.suites import get_suite

        self.image_size = image_size
        self.suite = get_suite(suite)
        self.max_free = int(max_free)
        self.env_options = dict(env_options or {})  # e.g. LIBERO's axes style (`RolloutSettings.env_options`)
        self._free: dict[str, list] = {}

    def get(self, task: str, perturbation):
        free = self._free.get(task)
        if not free:
            return self.suite.make_env(task, image_size=self.image_size, perturbation=perturbation,
                                       **self.env_options)
        # one whose scene fits the perturbation, if any (LIBERO's layout axis rebuilds the scene with added objects)
        env = next((e for e in reversed(free) if not getattr(e, "rebuilds_for", lambda p: False)(perturbation)), free[-1])
        free.remove(env)
        env.set_perturbation(perturbation)  # read at the next reset, which first restores the scene defaults
        return env

    def put(self, env) -> None:
        self._free.setdefault(env.task, []).append(env)
        while self.idle > self.max_free:
            envs = max(self._free.values(), key=len)
            envs.pop(0).close()

    @property
    def idle(self) -> int:
        return sum(len(v) for v in self._free.values())

    def close(self) -> None:
        for envs in self._free.values():
            for env in envs:
                env.close()
        self._free.clear()


@dataclass
class _Slot:
    spec: EpisodeSpec
    env: object
    broker: ActionChunkBroker  # fed by the batched call; counts the steps to the next replan
    client: object | None  # the websocket client (server path)
    obs: dict
    rng: np.random.Generator
    max_steps: int
    t: int = 0
    success: bool = False
    started: float = field(default_factory=time.perf_counter)
    timing: list = field(default_factory=list)  # one [wam_ms, vla_ms, total_ms, batch_size] per decision step
    wam_calls: int = 0  # decisions for which the WAM ran (all of them, unless the policy reuses priors)
    frames: list | None = None
    actions: list | None = None
    expert: object | None = None  # the scripted expert whose lookahead is the oracle prior (oracle_horizon > 0)


def _image_size(meta: dict) -> int:
    size = meta.get("image_size", 64)
    return int(size[0] if isinstance(size, (list, tuple)) else size)


def _timing_row(out: dict, batch: int, roundtrip_ms: float | None = None) -> list:
    t = out.get("timing") or out.get("server_timing") or {}
    total = t.get("infer_ms", t.get("total_ms", float("nan")))  # a server's total_ms also counts its queue
    row = [float(t.get("wam_ms", float("nan"))), float(t.get("vla_ms", float("nan"))), float(total), batch]
    return row + ([roundtrip_ms] if roundtrip_ms is not None else [])


def run_episodes(policy, specs: Sequence[EpisodeSpec], settings: RolloutSettings = RolloutSettings(),
                 make_client: Callable | None = None) -> Iterator[dict]:
    """Run `specs` on `settings.envs` lockstep env slots; yield one record per episode as it finishes.

    `policy` answers `infer_batch(list[obs], noise=(B, K, A))`; or pass `make_client` (a function returning a
    fresh client with `infer(obs)`, `reset()`, `metadata`) to ask a server per env slot instead."""
    n = settings.replan_every
    if not specs:
        return
    clients = [make_client() for _ in range(min(settings.envs, len(specs)))] if make_client else []
    meta = clients[0].metadata if clients else policy.metadata
    horizon, width = int(meta["action_horizon"]), int(meta["action_dim"])
    if n > horizon:
        from worldpilot.eval.release_protocol import check_chunk

        check_chunk(settings.protocol, horizon)
        raise ValueError(f"replan_every ({n}) exceeds the policy's chunk of {horizon} actions")
    from worldpilot.sim.suites import get_suite

    heavy = get_suite(settings.suite).heavy_envs  # envs cost seconds and ~1 GB: a task's episodes in a row, few idle
    if heavy:  # and its layout episodes last, by level (LIBERO rebuilds the scene with added objects per level)
        specs = sorted(specs, key=lambda sp: (sp.task, sp.group == "layout", sp.level if sp.group == "layout" else 0))
    pool = EnvPool(_image_size(meta), settings.suite,
                   max_free=min(settings.envs, len(specs), *([HEAVY_IDLE_ENVS] if heavy else [])),
                   env_options=settings.env_options)
    if width != len(pool.suite.action_names):
        raise ValueError(f"action_dim: the {settings.suite} suite takes {len(pool.suite.action_names)}-D actions "
                         f"{pool.suite.action_names}, found a policy with {width}")
    pending = deque(specs)
    slots: list[_Slot | None] = [None] * min(settings.envs, len(specs))
    try:
        if policy is not None and not clients:  # the first call pays for lazy init; keep it out of the latencies
            _warm_up(policy, pool, specs[0].task, horizon, width, settings.oracle_horizon)
        tick = 0  # the worker's clock, in control steps; decision ticks are its multiples of n
        while pending or any(slots):
            if tick % n == 0 or not settings.aligned:  # a new episode decides with the slots already running
                for i, s in enumerate(slots):
                    if s is None and pending:
                        slots[i] = _start_slot(pool, pending.popleft(), clients[i] if clients else None, settings)
            deciding = [s for s in slots if s is not None and s.broker.needs_chunk]
            if deciding:
                if settings.oracle_horizon:
                    _add_oracle(deciding, settings.oracle_horizon)
                _hand_out_chunks(deciding, None if clients else policy, horizon, width)
            for i, s in enumerate(slots):
                if s is not None and _step_slot(s, settings.render_every_step):
                    yield _finish(s, settings)
                    pool.put(s.env)
                    slots[i] = None
            tick += 1
    finally:
        pool.close()
        for c in clients:
            getattr(c, "close", lambda: None)()


def _add_oracle(deciding: list[_Slot], k: int) -> None:
    """Each deciding slot's observation gets the expert's next k actions from its env's current state."""
    from worldpilot.sim.tabletop.oracle import expert_lookahead

    for s in deciding:
        s.obs = {**s.obs, "oracle_trajectory": expert_lookahead(s.env, s.expert, k)}


def _warm_up(policy, pool: EnvPool, task: str, horizon: int, width: int, oracle: int = 0) -> None:
    """One call on a reset scene of `task`, so that no episode's first latency holds the policy's lazy init."""
    first = pool.get(task, None)
    obs = first.reset(seed=0)[0]
    if oracle:
        obs = {**obs, "oracle_trajectory": np.zeros((oracle, width), np.float32)}
    policy.infer_batch([obs], noise=np.zeros((1, horizon, width), np.float32))
    policy.reset()
    pool.put(first)


def _start_slot(pool: EnvPool, spec: EpisodeSpec, client, settings: RolloutSettings) -> _Slot:
    """Episode `spec` on an env from `pool`, reset to its seed, with a fresh broker (and its slot's `client`)."""
    env = pool.get(spec.task, make_perturbation(spec))
    obs, _ = env.reset(seed=spec.seed)
    broker = ActionChunkBroker(replan_every=settings.replan_every)
    if client is not None:
        client.reset()
    cap = min(settings.max_steps, env.max_steps) if settings.max_steps else env.max_steps
    slot = _Slot(spec, env, broker, client, obs, np.random.default_rng([spec.seed, _NOISE_STREAM]), cap)
    slot.frames = [_frame(obs)] if spec.video and settings.video_dir else None
    if settings.oracle_horizon:
        from worldpilot.sim.tabletop.expert import make_expert

        slot.expert = make_expert(env)  # clean: no noise, no kicks
    slot.actions = [] if settings.record_actions else None
    return slot


def _hand_out_chunks(deciding: list[_Slot], policy, horizon: int, width: int) -> None:
    """A new chunk into the broker of each slot in `deciding`, from one batched `policy` call, or (policy None)
    from each slot's own client; every slot's flow noise is drawn from its own episode's generator, and its stream
    id is its episode's key."""
    noise = np.stack([s.rng.standard_normal((horizon, width), dtype=np.float32) for s in deciding])
    if policy is None:  # one request per env; the noise travels with the request (docs/serve.md)
        for s, x in zip(deciding, noise, strict=True):
            t0 = time.perf_counter()
            out = s.client.infer({**s.obs, "noise": x})
            s.broker.set_chunk(out)
            s.timing.append(_timing_row(out, 1, 1e3 * (time.perf_counter() - t0)))
            s.wam_calls += _wam_ran(out)
        return
    outs = policy.infer_batch([s.obs for s in deciding], noise=noise,
                              streams=[s.spec.key for s in deciding])  # an episode: one stream
    for s, out in zip(deciding, outs, strict=True):
        s.broker.set_chunk(out)
        s.timing.append(_timing_row(out, len(deciding)))
        s.wam_calls += _wam_ran(out)


def _wam_ran(out: dict) -> bool:
    """Whether the WAM ran for this chunk: the reply's own word ("prior": {"queried"}), else (a policy that does
    not say) whether it timed a WAM call."""
    prior = out.get("prior")
    if isinstance(prior, dict) and "queried" in prior:
        return bool(prior["queried"])
    return bool(out.get("timing", {}).get("wam_ms"))


def _step_slot(s: _Slot, render_every_step: bool = False) -> bool:
    """The slot's env takes its broker's next action; -> whether the episode is over. The images are rendered only
    when something reads them: the next decision (the broker's chunk is used up), or the episode's video."""
    action = np.asarray(s.broker.step()["actions"], dtype=np.float32)
    if s.expert is not None:  # the oracle's expert follows the episode: its plan advances with the real state
        s.expert.act()
    render = render_every_step or s.broker.needs_chunk or s.frames is not None
    s.obs, _, terminated, truncated, info = s.env.step(action, render=render)  # every suite's env: a RenderedEnv
    s.t += 1
    s.success = s.success or bool(info.get("success", terminated))
    if s.frames is not None:
        s.frames.append(_frame(s.obs))
    if s.actions is not None:
        s.actions.append(action.tolist())
    return bool(terminated or truncated or s.success or s.t >= s.max_steps)


def _frame(obs: dict) -> np.ndarray:
    return np.concatenate([obs["agentview"], obs["wrist"]], axis=1)  # (H, 2W, 3): agentview | wrist


def _finish(s: _Slot, settings: RolloutSettings) -> dict:
    spec = s.spec
    rec = {"key": spec.key, "group": spec.group, "level": spec.level, "episode": spec.episode,
           "base_seed": spec.base_seed, "task": spec.task,
           **({"instance": spec.instance.name, "suite": spec.instance.suite, "instance_id": spec.instance.id,
               "result": int(bool(s.success))} if spec.instance is not None else {}),
           "seed": spec.seed, "success": bool(s.success),
           "steps": s.t, "max_steps": s.max_steps, "instruction": s.env.instruction,
           "wall_s": round(time.perf_counter() - s.started, 3), "decisions": len(s.timing), "wam_calls": s.wam_calls,
           "timing": {name: [round(row[j], 3) for row in s.timing] for j, name in
                      enumerate(("wam_ms", "vla_ms", "total_ms", "batch_size", "roundtrip_ms")[:len(s.timing[0])])}
           if s.timing else {}}
    if s.frames is not None:
        name = f"{spec.group}_L{spec.level}_s{spec.base_seed}_ep{spec.episode:03d}_{spec.task.replace('/', '-')}_" \
               f"{'success' if s.success else 'failure'}.mp4"
        if spec.instance is not None:
            name = f"{spec.instance.suite}_{spec.instance.id:05d}_{spec.group}_L{spec.level}_" \
                   f"{'success' if s.success else 'failure'}.mp4"
        path = Path(settings.video_dir) / name
        write_video(path, s.frames)
        rec["video"] = str(path)
    if s.actions is not None:
        rec["actions"] = s.actions
    return rec


# ---- worker processes -----------------------------------------------------------------------------------------


def open_policy(source: PolicySource):
    """(policy, make_client, metadata) for `run_episodes`."""
    opened = source.open()
    if source.server is not None:
        probe = opened()
        meta = dict(probe.metadata)
        probe.close()
        return None, opened, meta
    require_batch_policy(opened, "eval")
    opened.reset()
    return opened, None, dict(opened.metadata)


def exit_with_parent(every_s: float = 1.0) -> None:
    """In a spawned worker: end this process once its parent is gone (`kill` of `eval`, which runs no clean-up), so
    no orphan keeps stepping episodes nobody records. A background thread compares the parent's pid each second."""
    import multiprocessing
    import threading

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        while True:
            time.sleep(every_s)
            if os.getppid() != parent.pid:
                os._exit(3)

    threading.Thread(target=watch, name="worldpilot-parent-watch", daemon=True).start()


def worker_main(worker: int, source: PolicySource, specs: list[EpisodeSpec], settings: RolloutSettings, queue,
                torch_threads: int = 1) -> None:
    """Entry point of a spawned worker: build its own policy, run its share, stream records to `queue`."""
    exit_with_parent()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    try:
        import torch

        torch.set_num_threads(torch_threads)
        policy, make_client, meta = open_policy(source)
        queue.put(("hello", worker, meta))
        for rec in run_episodes(policy, specs, settings, make_client):
            queue.put(("episode", worker, rec))
        queue.put(("done", worker, None))
    except BaseException as err:  # noqa: BLE001 - reported to the parent, which raises
        from worldpilot.errors import UserError

        # a UserError (a WAM server gone, a bad checkpoint) is one line for the user; anything else, its traceback
        queue.put(("error", worker, {"user_error": isinstance(err, UserError), "message": str(err),
                                     "traceback": traceback.format_exc()}))
