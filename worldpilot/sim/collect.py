"""`worldpilot collect`: run the scripted experts over a suite's tasks and write a LeRobot v3.0 dataset.

`--suite tabletop` (default: its 7 tasks) or `--suite metaworld` (default: MT10; `--tasks` takes any of the 50
Metaworld v3 tasks, with Metaworld's own scripted policies as experts; see docs/metaworld.md) or `--suite libero`
(LIBERO-Object's 10 tasks, with a scripted pick-and-place expert; the optional `libero` extra, docs/libero.md).

Episode slot k runs task k mod len(tasks) with a seed derived from (--seed, k, attempt), so a collection
is the same whether it ran in one go or was interrupted and resumed. The recorded action is the expert's
clean action; the executed one carries the --noise perturbation. Rollouts the expert fails are discarded
and the slot retried with the next attempt seed (unless --keep-failures). Re-running the same command
continues after the last finished episode; `--episodes` is the total wanted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from worldpilot.data.layout import JSON_INDENT
from worldpilot.data.writer import CODECS, LeRobotWriter
from worldpilot.errors import UserError
from worldpilot.fileio import write_json
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.sim.libero.plus import PLUS_GROUP, PlusSelection
from worldpilot.sim.rollout import start_expert
from worldpilot.sim.suites import SUITE_NAMES, get_suite

CONFIG_FILE = "meta/worldpilot_collect.json"  # LeRobot ignores extra files in meta/
CONFIG_KEYS = ("suite", "tasks", "randomize", "image_size", "seed", "noise", "kick", "keep_failures", "codec", "storage")
CONFIG_DEFAULTS = {"kick": 0.0}  # settings added later: what a dataset recorded before them was collected with
ACTION_NAMES = ["dx", "dy", "dz", "dyaw", "grip"]  # the tabletop's; each suite names its own


class CollectError(UserError):
    """A problem with the command's inputs (reported without a traceback)."""


@dataclass(frozen=True)
class CollectRun:
    """One `worldpilot collect` run; its flags are derived from these fields (worldpilot/settings.py). From Python:
    `run(CollectRun(out=..., episodes=...))`."""

    suite: str = setting("tabletop", "benchmark suite; libero-plus: expert demonstrations on LIBERO-Plus's released "
                                     "instances (LIBERO-Object's, where the expert runs; needs --libero-plus-root)",
                         choices=SUITE_NAMES)
    episodes: int = setting(50, "total number of episodes wanted in --out")
    out: Path = setting(None, "dataset directory (created, or resumed)", kind=Path, required=True)
    randomize: str | None = setting(None, "per-episode visual randomization: camera, light and background (visual), "
                                          "or light and background with the camera kept (appearance; the tabletop "
                                          "only)", kind=str, choices=("visual", "appearance"))
    tasks: str | None = setting(None, "comma-separated task names; all tasks of the suite when omitted", kind=str)
    image_size: int = setting(64, "camera resolution (square)")
    seed: int = setting(0, "base seed of the episode seeds")
    noise: float = setting(0.2, "std of the noise on executed (not recorded) actions")
    kick: float = setting(0.0, "per-step chance of a DART-style lateral shove of the executed action near an "
                               "approach's end (the recorded action is the expert's correction; 0 = none)")
    workers: int = setting(1, "rollout processes")
    keep_failures: bool = setting(False, "keep episodes the expert failed")
    max_attempts: int = setting(10, "attempts per episode slot before giving up")
    storage: str = setting("image", "camera frames as lossless PNG images (default: training sees exactly the pixels "
                                    "evaluation renders) or as LeRobot's lossy AV1/H.264 video (smaller files)",
                           choices=("image", "video"))
    codec: str = setting("libsvtav1", "video encoder (--storage video)", choices=sorted(CODECS))
    flush_every: int = setting(10, "episodes per crash-safe flush to disk")
    no_progress: bool = setting(False, "no progress bar")
    plus: PlusSelection = field(default_factory=PlusSelection)  # --suite libero-plus: which instances


NESTED = {"plus": PLUS_GROUP}
_D = CollectRun()  # the defaults `rollout` takes


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, CollectRun, NESTED)


# Training scenes' seeds lie below 2**29: grounding scenes start at 10**9 (sim/shards.py) and evaluation's at
# 2**31 - 2**29 (eval/rollout.py, SPLIT_SEED_RANGES), so no training scene is ever an evaluation scene
COLLECT_SEED_LIMIT = 2**29


def episode_seed(base: int, slot: int, attempt: int) -> int:
    return int(np.random.SeedSequence([base, slot, attempt]).generate_state(1)[0] % COLLECT_SEED_LIMIT)


_ENVS: dict = {}  # per process: (suite, task, image_size, randomize) -> env, so the scene is built once


def rollout(task, seed: int, image_size: int, randomize: str | None, noise: float, kick: float = _D.kick,
            suite: str = _D.suite) -> dict:
    """One expert episode (sim/rollout.py's loop, rendered): observations and clean actions per step, and whether it
    succeeded. `task`: a task name, or a LIBERO-Plus `Instance` (its task's scene under the instance's condition)."""
    s = get_suite(suite)
    instance, task = (task, task.task) if not isinstance(task, str) else (None, task)
    key = (suite, task, image_size, randomize)
    if key not in _ENVS:  # a training env: the training side of every split pool (`Suite.train_env`)
        _ENVS[key] = s.make_env(task, image_size=image_size, randomize=randomize, **s.train_env)
    env = _ENVS[key]
    if instance is not None:
        env.set_perturbation(instance)
    episode = start_expert(env, s.make_expert, seed, noise, **({"kick": kick} if kick else {}))  # kicks: tabletop only
    instruction = episode.obs["instruction"]
    steps = episode.run()  # every step's observation and the clean action taken from it
    out = {k: np.stack([st.obs[k] for st in steps]) for k in ("agentview", "wrist", "state")}
    return {**out, "action": np.stack([st.clean for st in steps]), "instruction": instruction,
            "success": episode.success, "task": task, "seed": seed,
            **({"instance": instance.name} if instance is not None else {})}


def _features(image_size: int, suite: str = "tabletop") -> dict:
    s = get_suite(suite)
    cam = {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
    return {
        "observation.images.agentview": cam,
        "observation.images.wrist": dict(cam),
        "observation.state": {"dtype": "float32", "shape": (len(s.state_names),), "names": list(s.state_names)},
        "action": {"dtype": "float32", "shape": (len(s.action_names),), "names": list(s.action_names)},
    }


def _config(args: CollectRun, tasks: list) -> dict:
    names = [t if isinstance(t, str) else t.key for t in tasks]  # a LIBERO-Plus instance by its key
    return {"suite": args.suite, "tasks": names, "randomize": args.randomize, "image_size": args.image_size,
            "seed": args.seed, "noise": args.noise, "kick": args.kick, "keep_failures": args.keep_failures, "codec": args.codec,
            "storage": args.storage}


def _instances(args: CollectRun, suite) -> list:
    """`collect --suite libero-plus`: the selected runnable instances whose task has an expert (LIBERO-Object's)."""
    from worldpilot.sim.libero import plus

    try:
        run, skipped = plus.select(args.plus.opts(args.suite))
    except ValueError as err:
        raise CollectError(str(err)) from None
    usable = [i for i in run if i.task.startswith("libero_object/")]
    if not usable:
        raise CollectError(f"--suite libero-plus: none of the {len(run) + len(skipped)} selected instances can be "
                           "collected here (the expert is LIBERO-Object's; the others need the benchmark's assets)")
    print(f"[libero-plus] collecting on {len(usable)} of {len(run) + len(skipped)} selected instances", file=sys.stderr)
    return usable


def _open_writer(args: CollectRun, config: dict) -> LeRobotWriter:
    """A new dataset, or the existing one at --out when it was collected with the same settings."""
    out: Path = args.out
    cfg_path = out / CONFIG_FILE
    if (out / "meta" / "info.json").exists():
        if cfg_path.exists():  # compare before touching anything on disk
            old = json.loads(cfg_path.read_text())
            diff = {k: (old.get(k, CONFIG_DEFAULTS.get(k)), config[k]) for k in CONFIG_KEYS
                    if old.get(k, CONFIG_DEFAULTS.get(k)) != config[k]}
            if diff:
                lines = ", ".join(f"{k}: {a!r} on disk vs {b!r} asked" for k, (a, b) in diff.items())
                raise CollectError(f"{out} was collected with other settings ({lines}); "
                                   "use another --out, or the same settings to resume")
        elif json.loads((out / "meta" / "info.json").read_text()).get("total_episodes"):
            raise CollectError(f"{out} holds a dataset not written by `worldpilot collect`")
        writer = LeRobotWriter.open(out, flush_every=args.flush_every)
        write_json(cfg_path, config, indent=JSON_INDENT)
        return writer
    s = get_suite(args.suite)
    writer = LeRobotWriter.create(out, fps=s.fps, features=_features(args.image_size, args.suite),
                                  robot_type=s.robot_type, use_videos=args.storage == "video", codec=args.codec,
                                  flush_every=args.flush_every)
    write_json(cfg_path, config, indent=JSON_INDENT)
    return writer


class _Inline:
    """The executor interface for --workers 1: runs the job at submit time, in this process."""

    def submit(self, key: int, fn, *a) -> Future:
        f = Future()
        f.set_result(fn(*a))
        return f

    def shutdown(self, wait=True, cancel_futures=False) -> None:
        pass


class _KeyedPools:
    """One single-process pool per worker; a job goes to worker `key % workers`. Keyed by the task, each worker
    builds and keeps the envs of its share of the tasks only (a LIBERO env holds ~0.9 GB: with one shared pool
    every worker ended up holding all ten)."""

    def __init__(self, workers: int):
        self.pools = [ProcessPoolExecutor(1, mp_context=_spawn()) for _ in range(workers)]

    def submit(self, key: int, fn, *a) -> Future:
        return self.pools[key % len(self.pools)].submit(fn, *a)

    def shutdown(self, wait=True, cancel_futures=False) -> None:
        for p in self.pools:
            p.shutdown(wait=wait, cancel_futures=cancel_futures)


def run(args) -> int:
    """`worldpilot collect`. The submit / take-in-slot-order / retry / write loop stays whole (~70 lines):
    its invariants (episode k is slot k, episodes are written in slot order, a retry reuses its slot with the
    next attempt's seed) are checked by reading them together."""
    from tqdm import tqdm

    args = from_args(args, CollectRun, NESTED)  # a parsed command line, or a CollectRun
    suite = get_suite(args.suite)
    tasks = list(suite.default_tasks) if not args.tasks else [t.strip() for t in args.tasks.split(",") if t.strip()]
    bad = _bad_args(args, tasks, suite)
    if bad:
        print(f"worldpilot collect: {bad}", file=sys.stderr)
        return 2
    try:
        if args.suite == "libero-plus":  # the instances take the tasks' place, one after another per slot
            tasks = _instances(args, suite)
        config = _config(args, tasks)
        writer = _open_writer(args, config)
    except (CollectError, FileExistsError) as err:
        print(f"worldpilot collect: {err}", file=sys.stderr)
        return 2
    start = writer.num_episodes
    if start >= args.episodes:
        writer.finalize()
        print(f"{args.out}: already holds {start} episodes (>= --episodes {args.episodes}); nothing to do")
        return 0

    t0 = time.time()
    discarded, attempts = 0, 0
    pool = _Inline() if args.workers == 1 else _KeyedPools(args.workers)
    pending: dict[int, tuple[int, Future]] = {}  # slot -> (attempt, future)
    done: dict[int, dict] = {}
    next_slot, write_slot = start, start
    bar = tqdm(total=args.episodes, initial=start, desc="collect", unit="ep", disable=args.no_progress)

    def submit(slot: int, attempt: int) -> None:
        seed = episode_seed(args.seed, slot, attempt)
        key = slot % len(tasks) if len(tasks) >= args.workers else slot  # by task, when there are enough tasks
        pending[slot] = (attempt, pool.submit(key, rollout, tasks[slot % len(tasks)], seed, args.image_size,
                                              args.randomize, args.noise, args.kick, args.suite))

    try:
        with writer:
            while write_slot < args.episodes:
                while next_slot < args.episodes and len(pending) < 2 * args.workers:
                    submit(next_slot, 0)
                    next_slot += 1
                slot = min(pending)  # results are taken in slot order: episode k is slot k
                attempt, fut = pending.pop(slot)
                ep = fut.result()
                attempts += 1
                if not ep["success"] and not args.keep_failures:
                    discarded += 1
                    if attempt + 1 >= args.max_attempts:
                        raise CollectError(f"the {ep['task']} expert failed {args.max_attempts} times in a row "
                                           f"(episode slot {slot}); the finished episodes are kept")
                    submit(slot, attempt + 1)
                    bar.set_postfix(discarded=discarded)
                    continue
                done[slot] = ep
                while write_slot in done:
                    _write_episode(writer, done.pop(write_slot))
                    write_slot += 1
                    bar.update(1)
    except CollectError as err:
        print(f"worldpilot collect: {err}", file=sys.stderr)
        return 1
    finally:
        bar.close()
        pool.shutdown(wait=False, cancel_futures=True)
    dt = time.time() - t0
    made = write_slot - start
    print(f"{args.out}: wrote {made} episodes in {dt:.1f}s ({writer.num_frames} frames, {writer.num_episodes} "
          f"episodes in total); discarded {discarded} failed rollouts of {attempts}")
    return 0


def _bad_args(args: CollectRun, tasks: list[str], suite) -> str | None:
    """What is wrong with the command line, or None."""
    unknown = [t for t in tasks if t not in suite.all_tasks]
    if unknown or not tasks:
        return f"--tasks: unknown {suite.name} tasks {unknown}; choose from {sorted(suite.all_tasks)}"
    if args.episodes < 1 or args.workers < 1 or args.max_attempts < 1:
        return "--episodes, --workers and --max-attempts must be >= 1"
    if not 0.0 <= args.kick <= 1.0:
        return f"--kick: expected a per-step probability in [0, 1], found {args.kick}"
    if args.kick and suite.name != "tabletop":
        return f"--kick: only the tabletop's experts take kicks; expected 0 with --suite {suite.name}, found {args.kick}"
    if args.randomize == "appearance" and suite.name != "tabletop":
        return f"--randomize: appearance is the tabletop's; expected visual or none with --suite {suite.name}"
    if suite.name == "libero-plus" and (args.randomize or args.tasks):
        return "--randomize / --tasks: --suite libero-plus collects under the instances' own conditions; choose them " \
               "with --suites, --categories and --limit"
    return None


def _write_episode(writer, ep: dict) -> None:
    """One finished rollout (see `rollout`) -> frames and an episode of the LeRobot dataset."""
    for t in range(len(ep["action"])):
        writer.add_frame({"observation.images.agentview": ep["agentview"][t], "observation.images.wrist": ep["wrist"][t],
                          "observation.state": ep["state"][t], "action": ep["action"][t]})
    writer.save_episode(ep["instruction"])


def _spawn():
    import multiprocessing

    return multiprocessing.get_context("spawn")  # no fork after MuJoCo / EGL state exists
