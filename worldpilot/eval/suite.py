"""`worldpilot eval`: a checkpoint on a suite, unperturbed ("id") and on the 7 LIBERO-Plus axes x 5 levels.

    worldpilot eval --checkpoint RUN --suite tabletop --out EVAL [--episodes 10] [--axes camera,light] [--levels 1,3,5]

`--suite metaworld` runs Metaworld v3 tasks (MT10 by default; docs/metaworld.md) on the same axes, `--suite libero`
LIBERO's tasks (LIBERO-Object by default; the optional `libero` extra, docs/libero.md).

Writes EVAL/episodes.jsonl (one line per finished episode; a re-run skips those), EVAL/results.json
(docs/design.md §5), EVAL/table.md, EVAL/plots/<axis>.png and a few EVAL/videos/*.mp4. From Python:
`evaluate(checkpoint_or_factory, EvalRun(out=..., episodes=..., axes=..., levels=...)) -> results dict`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import pickle
import queue as queue_lib
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from worldpilot.errors import UserError
from worldpilot.eval import report
from worldpilot.eval.release_protocol import PROTOCOLS, RENDERERS, resolve
from worldpilot.eval.remote_policy import SERVER_GROUP, RemoteSource, ServerOptions, format_record
from worldpilot.eval.rollout import (
    AXES,
    GROUPS,
    LEVELS,
    SPLITS,
    PolicySource,
    RolloutSettings,
    open_policy,
    plan_episodes,
    plan_instances,
    run_episodes,
    worker_main,
)
from worldpilot.fileio import write_json
from worldpilot.runtime.prior_plan import PriorPlan
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.sim.libero.axes import style_for
from worldpilot.sim.libero.plus import PLUS_GROUP, PlusSelection
from worldpilot.wam.common import WAM_HELP, wam_ref

SUITES = ("tabletop", "metaworld", "libero", "libero-plus")
# settings an episode's outcome depends on: a resumed EVAL must have been written with the same ones
_RESUME_KEYS = ("suite", "checkpoint", "wam", "server", "server_format", "tasks", "replan_every", "max_steps", "shard",
                "prior_reuse", "libero_plus", "libero_axes", "protocol", "renderer")


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def _names(text: str) -> tuple[str, ...]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    if names == ["all"]:
        return AXES
    bad = [n for n in names if n not in GROUPS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown axes {bad}; choose from {list(AXES)} (or 'all')")
    return tuple(names)


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n (e.g. 0/4), found {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"expected i/n with 0 <= i < n, found {text!r}")
    return i, n


_R = RolloutSettings()  # the rollout's own defaults (chunk execution, lockstep envs, the episode cap)


@dataclass(frozen=True)
class EvalRun:
    """One `worldpilot eval` run; its flags are derived from these fields (worldpilot/settings.py), and `evaluate`
    takes it whole. From Python: `run(EvalRun(checkpoint=..., out=...))`, or `evaluate(policy, EvalRun(out=...))`
    (a policy factory in place of the checkpoint; `tasks` may be a sequence of names there)."""

    checkpoint: str | None = setting(None, "training run directory (RUN or RUN/checkpoint)", kind=str)
    suite: str = setting("tabletop", "benchmark suite; libero-plus: LIBERO-Plus's released instances (needs "
                                     "--libero-plus-root)", choices=SUITES)
    out: Path = setting(None, "evaluation directory (created, or resumed)", kind=Path, required=True)
    wam: str | None = setting(None, f"the WAM, if the checkpoint does not name one: {WAM_HELP}", kind=wam_ref)
    episodes: int = setting(10, "episodes per (axis, level); 'id' gets this x #levels")
    axes: tuple[str, ...] = setting(AXES, "comma-separated perturbation axes, or 'all'", kind=_names)
    no_id: bool = setting(False, "skip the unperturbed 'id' group")
    levels: tuple[int, ...] = setting(LEVELS, "comma-separated levels (1..5)", kind=_ints)
    seeds: tuple[int, ...] = setting((0,), "comma-separated base seeds; each repeats the plan", kind=_ints)
    split: str = setting("test", "which scenes: test (the figures to report) or val (disjoint scene seeds, for every "
                                 "choice that is tuned; docs/protocol.md)", choices=SPLITS)
    tasks: str | Sequence[str] | None = setting(None, "comma-separated task names; all tasks when omitted", kind=str)
    replan_every: int | None = setting(None, "execute the first n actions of a chunk, then replan (default: the "
                                             "checkpoint's, which `train --lead-steps` records, else "
                                             f"{_R.replan_every})", kind=int)
    max_steps: int | None = setting(_R.max_steps, "cap on episode length (default: each task's own)", kind=int)
    workers: int = setting(2, "rollout processes (1 = in this process)")
    envs_per_worker: int | None = setting(None, "envs a worker steps in lockstep, all replanned in one batched "
                                                "policy call (the batch size; default 16, 3 on the LIBERO suites, "
                                                "whose envs hold ~0.9 GB each; docs/eval.md)", kind=int)
    videos: int = setting(4, "episodes to record as mp4 (agentview | wrist)")
    server: str | None = setting(None, "ws://HOST:PORT of a policy server to evaluate instead of --checkpoint "
                                       "(`worldpilot serve`, or the release's with --server-format)", kind=str)
    remote: ServerOptions = field(default_factory=ServerOptions)  # --server's wire format and timeout
    threads: int = setting(1, "torch CPU threads per worker")
    device: str = setting("cpu", "where the checkpoint's policy and its WAM run, in every worker: cpu, cuda, cuda:N "
                                 "or auto (cuda when there is one); the simulator renders on the CPU either way")
    no_progress: bool = setting(False, "no progress bar")
    prior: PriorPlan = field(default_factory=PriorPlan)  # how the policy gets its WAM priors (--prior-every, ...)
    shard: tuple[int, int] | None = setting(None, "i/n: run only the plan's episodes k with k %% n == i (e.g. a SLURM "
                                                  "array task or a torchrun rank); join the n --out directories with "
                                                  "--merge", kind=_shard)
    plus: PlusSelection = field(default_factory=PlusSelection)  # --suite libero-plus: which instances
    merge: tuple[Path, ...] | None = setting(None, "join the shard directories of one evaluation into --out (the "
                                                   "tables of one unsharded run)", kind=Path, nargs="+", metavar="DIR")
    libero_axes: str | None = setting(
        None, "--suite libero: the mechanisms of the seeded camera, robot, noise and layout axes. official (the "
              "default): LIBERO-Plus's own (its camera formula, its 500 robot variants, its five noise kernels, its "
              "region shifts of up to 3L cm), level L mapped into a band of each official range; worldpilot: this "
              "project's earlier ones, which docs/libero.md's LIBERO figures were measured with. Language, light and "
              "background are the same in both (docs/libero.md)", kind=str, metavar="official|worldpilot")
    protocol: str = setting("worldpilot", "whose evaluation protocol: worldpilot (this project's) or release (--suite "
                                          "libero-plus only: the authors' release's LIBERO-Plus runner: robosuite's "
                                          "own rendering at 256 px resized to 224, seed 7, one trial per instance, "
                                          "chunks of 10 executed whole, the benchmark's suffixed instruction; "
                                          "docs/libero.md)", choices=PROTOCOLS)
    renderer: str | None = setting(None, "the LIBERO suites' renderer: fast (the project's, simplified meshes, at the "
                                         "policy's image size; the default) or native (robosuite's own on the full "
                                         "meshes at 256 px, resized to 224 and then to the policy's size as the "
                                         "release does; --protocol release's default)", kind=str, choices=RENDERERS)


NESTED = {"prior": PriorPlan, "plus": PLUS_GROUP, "remote": SERVER_GROUP}
_D = EvalRun()  # the defaults


def evaluate(policy: str | Path | Callable | None = None, job: EvalRun | str | Path | None = None, *,
             record_actions: bool = False, label: str | None = None, **former) -> dict:
    """Evaluate a policy as `job` (an `EvalRun`: `worldpilot eval`'s settings) says and write the report into
    `job.out`; returns the results.json dict.

    `policy`: a RUN (or RUN/checkpoint) directory, or a factory returning an object with `infer_batch`, `reset` and
    `metadata` (module-level / functools.partial when workers > 1, since workers are spawned); None: `job.checkpoint`,
    or `job.server`'s policy. `record_actions` puts each episode's executed actions in its record (parity tests);
    `label` names the arm in the report. Of the job's settings (each field's help says what it does):
    `episodes` per (axis, level) cell; "id" gets episodes x len(levels). `max_steps` caps every episode.
    `shard` = (i, n): only the plan's episodes k with k % n == i (`merge` joins the n shards' directories).
    `prior`: a `worldpilot.runtime.prior_plan.PriorPlan` for a checkpoint's policy (reuse of each episode's WAM prior,
    its triggers, the WAM's stop step; the default: the paper's fresh prior at every decision). An asynchronous plan
    is taken here (benchmarks/prior_budget.py measures it) but not offered by the CLI: what its policy gets depends on
    timing, so such an evaluation does not repeat exactly. `device`: a checkpoint policy's (a run resumes on another).

    `suite="libero-plus"`: the benchmark's released instances instead of the seeded axes, one episode each, as
    `plus` (a `PlusSelection`) selects them, with `levels` the difficulty labels kept (worldpilot/sim/libero/plus.py).
    Instances the installed simulator cannot build are listed as skipped and counted in the report. `libero_axes`
    (suite libero only): its seeded axes' mechanisms, "official" (the default) or "worldpilot" (sim/libero/axes.py).
    `split`: "test" (the reported scenes) or "val" (disjoint scene seeds, for tuning; eval/rollout.py).
    `server`: a policy server's address instead of `policy` (not both); `remote`: its ServerOptions (remote_policy).

    The former keyword form, `evaluate(policy, out_dir, episodes=..., include_id=..., wam_dir=..., ...)`, still
    runs: `eval_run` turns its keywords into the EvalRun."""
    job = _as_job(job, former)
    policy = job.checkpoint if policy is None else policy
    suite, split, wam, server = job.suite, job.split, job.wam, job.server
    episodes, videos, max_steps, shard = job.episodes, job.videos, job.max_steps, job.shard
    _check_suite(suite, split)
    libero_axes = style_for(suite, job.libero_axes)  # the seeded LIBERO axes' mechanisms (None on the other suites)
    tasks, groups, instances, skipped = _what_to_run(job)
    proto = resolve(job.protocol, suite, job.renderer, job.seeds, job.replan_every,
                    job.plus.libero_plus_instruction if suite == "libero-plus" else None, _D.seeds)
    source, checkpoint = _source(policy, wam, server, job.device, job.remote)
    replan_every, prior, reuse = _execution(source, proto.replan_every, job.prior)
    if reuse is not None:
        source = dataclasses.replace(source, prior=prior)
    levels, seeds = sorted({int(lv) for lv in job.levels}), list(proto.seeds)
    out = Path(job.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = RolloutSettings(replan_every, job.envs_per_worker, max_steps, str(out / "videos") if videos else None,
                               record_actions, suite, ORACLE_HORIZON if getattr(prior, "oracle", False) else 0,
                               libero_axes, renderer=proto.renderer, protocol=proto.protocol)
    shard = _check_shard(shard)
    config = {"suite": suite, "checkpoint": checkpoint, "wam": None if wam is None else str(wam),
              "server": server, "server_format": format_record(source), "tasks": tasks, "replan_every": replan_every,
              "max_steps": max_steps, "shard": None if shard is None else list(shard), "prior_reuse": reuse,
              "libero_axes": libero_axes, "protocol": proto.protocol, "renderer": proto.renderer,
              "plan": {"groups": groups, "levels": levels, "episodes": episodes,
                                                   "seeds": seeds, "videos": videos, "split": split}}
    if instances is not None:
        config = _with_instances(config, job.plus.opts(suite), instances, skipped)
    config = _check_resume(out / "eval_config.json", config)
    return _execute(out, config, source, settings, job.workers, settings.envs, job.threads, not job.no_progress, label)


def _as_job(job, former: dict) -> EvalRun:
    """`evaluate`'s job: the EvalRun given, or the one its former keyword form names (`eval_run`)."""
    if not isinstance(job, EvalRun):
        return eval_run("eval" if job is None else job, **former)
    if former:
        raise TypeError(f"evaluate(policy, job): the settings are the EvalRun's fields, found keywords "
                        f"{sorted(former)} beside it (dataclasses.replace(job, ...) changes them)")
    if job.out is None:
        raise ValueError("evaluate: field 'out' of the EvalRun: expected the evaluation directory, found None")
    return job


def _what_to_run(job: EvalRun) -> tuple[list[str], list[str], list | None, list]:
    """(tasks, groups, LIBERO-Plus instances or None, the instances skipped) of `job`'s plan."""
    from worldpilot.sim.suites import get_suite

    suite, axes, include_id = job.suite, job.axes, not job.no_id
    tasks = (job.tasks.split(",") if job.tasks else None) if isinstance(job.tasks, str) else job.tasks
    instances, skipped = None, []
    if suite == "libero-plus":  # the instances decide the tasks and the groups (no unperturbed one)
        instances, skipped = _plus_instances(job.plus.opts(suite), job.levels)
        tasks = sorted({i.task for i in instances}, key=get_suite(suite).all_tasks.index)
        include_id, axes = False, sorted({i.axis for i in instances + skipped}, key=AXES.index)
    tasks = get_suite(suite).check_tasks(tasks or get_suite(suite).default_tasks)
    groups = (["id"] if include_id else []) + [a for a in AXES if a in axes and a != "id"]
    if not groups:
        raise ValueError("nothing to evaluate: no axes and include_id=False")
    return tasks, groups, instances, skipped


def eval_run(out_dir: str | Path, *, include_id: bool = True, progress: bool = True, torch_threads: int = _D.threads,
             wam_dir: str | Path | None = None, libero_plus: dict | None = None, prior=None, remote=None,
             **fields) -> EvalRun:
    """The EvalRun of `evaluate`'s former keyword form: its keywords that are not EvalRun fields by name
    (include_id, progress, torch_threads, wam_dir, the libero_plus dict) as the fields that hold them now; the others
    are EvalRun's own."""
    plus = PlusSelection() if libero_plus is None else PlusSelection(
        libero_plus_root=libero_plus.get("root"), suites=libero_plus.get("suites") or PlusSelection().suites,
        categories=libero_plus.get("categories"), limit=libero_plus.get("limit"),
        libero_plus_instruction=libero_plus.get("instruction", PlusSelection().libero_plus_instruction))
    return EvalRun(out=Path(out_dir), no_id=not include_id, no_progress=not progress, threads=torch_threads,
                   plus=plus, prior=prior or PriorPlan(), remote=remote or ServerOptions(),
                   **({} if wam_dir is None else {"wam": wam_dir}), **fields)


def _check_suite(suite: str, split: str = "test") -> None:
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {list(SPLITS)}, found {split!r}")
    os.environ.setdefault("MUJOCO_GL", "egl")  # the renderer, before any env is built
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    if suite not in SUITES:
        raise ValueError(f"suite: expected one of {SUITES}, found {suite!r}")


def _with_defaults(config: dict) -> dict:
    """An eval_config.json as read, with the settings added since filled in with what it was run with: a LIBERO
    evaluation from before `--libero-axes` ran the earlier mechanisms ("worldpilot")."""
    if config.get("suite") == "libero" and "libero_axes" not in config:
        config = {**config, "libero_axes": "worldpilot"}
    if "protocol" not in config:  # before `--protocol` / `--renderer`: ours, the fast renderer on the LIBERO suites
        config = {**config, "protocol": "worldpilot",
                  "renderer": "fast" if config.get("suite") in ("libero", "libero-plus") else None}
    return config


def _execute(out: Path, config: dict, source: PolicySource, settings: RolloutSettings, workers: int,
             envs_per_worker: int, torch_threads: int, progress: bool, label: str | None) -> dict:
    """Run what eval_config.json plans that out/episodes.jsonl lacks, then write the report."""
    plan = _plan(config)
    shard = config["shard"]
    if shard is not None:
        plan = plan[shard[0]::shard[1]]
    done = _read_done(out / "episodes.jsonl", plan)
    todo = [s for s in plan if s.key not in done]
    t0 = time.perf_counter()
    meta = config.get("policy")
    if todo:
        meta = _run(source, todo, settings, max(1, min(workers, len(todo))), torch_threads, out / "episodes.jsonl",
                    done, len(plan), progress) or meta
        config["policy"] = meta
        write_json(out / "eval_config.json", config)
    records = [done[s.key] for s in plan]
    layout = {"label": label or (meta or {}).get("preset"), "workers": workers, "envs_per_worker": envs_per_worker,
              "wall_s": round(time.perf_counter() - t0, 1), "shard": config["shard"]}
    return _write_report(out, records, config, meta or {}, layout)


def _plan(config: dict) -> list:
    """The episodes an eval_config.json plans: the seeded axes' cells, or one per LIBERO-Plus instance."""
    p = config["plan"]
    if config.get("libero_plus"):
        from worldpilot.sim.libero.plus import Instance

        return plan_instances([Instance.from_dict(d) for d in config["libero_plus"]["instances"]], p["videos"],
                              base_seed=p["seeds"][0])
    return plan_episodes(config["tasks"], p["groups"], p["levels"], p["episodes"], p["seeds"], p["videos"],
                         p.get("split", "test"))


def _with_instances(config: dict, opts: dict, instances, skipped) -> dict:
    """eval_config.json of a LIBERO-Plus evaluation: the selection, every instance planned and every one skipped, in
    the form the file holds (tuples as lists), so a resumed run compares equal."""
    seeds = [7] if config.get("protocol") == "release" else [0]  # one trial per instance, at the protocol's seed
    config = {**config, "plan": {**config["plan"], "episodes": 1, "seeds": seeds},
              "libero_plus": {**{k: v for k, v in opts.items() if k != "root"}, "root": str(Path(opts["root"]).resolve()),
                              "instances": [dataclasses.asdict(i) for i in instances],
                              "skipped": [{"key": i.key, "axis": i.axis, "level": i.level, "needs": list(i.needs)}
                                          for i in skipped]}}
    return json.loads(json.dumps(config))


def _plus_instances(opts: dict | None, levels) -> tuple[list, list]:
    """(runnable, skipped) LIBERO-Plus instances of evaluate's `libero_plus` selection; an error when none runs."""
    from worldpilot.sim.libero import plus

    run, skipped = plus.select(opts, levels)
    if not run:
        raise ValueError(f"--suite libero-plus: none of the {len(skipped)} selected instances can run here "
                         "(see the lines above)")
    return run, skipped


def _write_report(out: Path, records: list[dict], config: dict, meta: dict, layout: dict) -> dict:
    """results.json, table.md and the plots of `records` (in plan order) under `config` (eval_config.json's)."""
    plan, seeds = config["plan"], config["plan"]["seeds"]
    results = report.summarize(
        records, groups=plan["groups"], levels=plan["levels"], tasks=config["tasks"], suite=config["suite"],
        preset=meta.get("preset"), seed=seeds[0] if len(seeds) == 1 else seeds, checkpoint=config["checkpoint"],
        extra={"replan_every": config["replan_every"], "max_steps": config["max_steps"],
               "protocol": config.get("protocol", "worldpilot"), "renderer": config.get("renderer"),
               "action_horizon": meta.get("action_horizon"), "levels": plan["levels"],
               "axes": [g for g in plan["groups"] if g != "id"], "episodes_per_cell": plan["episodes"], **layout,
               "videos": sorted(r["video"] for r in records if r.get("video"))})
    if config.get("libero_plus"):
        results["libero_plus"] = report.plus_counts(records, config["libero_plus"])
    write_json(out / "results.json", results)
    (out / "table.md").write_text(report.plus_markdown(results) if config.get("libero_plus")
                                  else report.results_markdown(results))
    report.plot_axes(results, out / "plots")
    return results


def _check_shard(shard) -> tuple[int, int] | None:
    if shard is None:
        return None
    i, n = (int(x) for x in shard)
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard: expected i/n with 0 <= i < n, found {i}/{n}")
    return i, n


def merge(dirs: Sequence[str | Path], out_dir: str | Path) -> dict:
    """Join the n shard directories of one evaluation (`evaluate(..., shard=(i, n))` for every i) into `out_dir`:
    episodes.jsonl in plan order, and the results.json, table.md and plots one unsharded run writes."""
    dirs = [Path(d) for d in dirs]
    cfgs = []
    for d in dirs:
        path = d / "eval_config.json"
        if not path.is_file():
            raise FileNotFoundError(f"merge: {path} not found; is {d} a `worldpilot eval --shard` directory?")
        cfgs.append(_with_defaults(json.loads(path.read_text())))
    ref = cfgs[0]
    for d, c in zip(dirs[1:], cfgs[1:]):
        for k in _differing(c, ref, [k for k in _RESUME_KEYS if k != "shard"] + ["plan"])[:1]:
            raise ValueError(f"merge: {d} and {dirs[0]} are not shards of one evaluation: field {k!r} is "
                             f"{c.get(k)!r} there and {ref.get(k)!r} here")
    got = sorted(tuple(c.get("shard") or (0, 1)) for c in cfgs)
    n = got[0][1]
    if got != [(i, n) for i in range(n)]:
        raise ValueError(f"merge: expected the shards 0/{n} .. {n - 1}/{n} once each, found "
                         f"{', '.join(f'{i}/{m}' for i, m in got)}")
    plan = _plan(ref)
    done: dict[str, dict] = {}
    for d in dirs:
        done.update(_read_done(d / "episodes.jsonl", plan))
    missing = [s.key for s in plan if s.key not in done]
    if missing:
        raise ValueError(f"merge: {len(missing)} of {len(plan)} planned episodes have no record (first: "
                         f"{missing[0]}); finish those shards by re-running their eval commands (they resume)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = [done[s.key] for s in plan]
    (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    config = {**ref, "shard": None, "merged_from": [str(d) for d in dirs]}
    write_json(out / "eval_config.json", config)
    shard_results = [json.loads((d / "results.json").read_text()) for d in dirs if (d / "results.json").is_file()]
    layout = {"label": (ref.get("policy") or {}).get("preset"), "shard": None, "merged_from": config["merged_from"],
              "wall_s": round(sum(r.get("wall_s", 0.0) for r in shard_results), 1)}
    return _write_report(out, records, config, ref.get("policy") or {}, layout)


def _source(policy, wam, server, device: str = "cpu", remote=None) -> tuple[PolicySource, str | None]:
    if server is not None:
        if policy is not None:
            raise ValueError(f"evaluate: give a policy or server=, not both (found {policy!r} and {server!r})")
        if wam is not None:
            raise ValueError("--wam: only for a --checkpoint policy (a policy server steers with its own WAM: "
                             "`worldpilot serve --wam`)")
        return (remote or ServerOptions()).source(server), server
    if policy is None:
        raise ValueError("evaluate: give a checkpoint directory, a policy factory, or server=")
    if callable(policy):
        return PolicySource(factory=policy), getattr(policy, "__name__", type(policy).__name__)
    path = Path(policy)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint: {path} does not exist")
    from worldpilot.runtime.policy import resolve_device

    return PolicySource(checkpoint=str(path.resolve()), wam=None if wam is None else str(wam),
                        device=resolve_device(device)), str(path.resolve())


def _execution(source: PolicySource, replan_every: int | None, prior):
    """(the replan interval, the prior plan, its eval_config record) this evaluation runs with: the flags where
    given, else what the checkpoint records it is meant to run with (`worldpilot.model.checkpoint.run_with`), else the
    defaults (replan every 5, a fresh prior at every decision); printed, so that no one reads a figure at settings
    they did not see."""
    recorded, whose = {}, "the checkpoint's"
    if source.checkpoint is not None:
        from worldpilot.model.checkpoint import run_with

        recorded = run_with(source.checkpoint)
    elif isinstance(source, RemoteSource):  # the server's metadata (this connects: an absent server fails here)
        recorded, whose = source.run_with(), "the server's"
    said = []
    if replan_every is None:
        replan_every = recorded.get("replan_every", _R.replan_every)
        said.append(f"replan every {replan_every} actions (" + (whose if "replan_every" in recorded
                                                                 else "the default") + "; --replan-every to change)")
    if prior is None or prior.every is None:
        resolved = (prior or PriorPlan()).resolved(recorded)
        if resolved.every > 1:
            said.append(f"a fresh WAM prior every {resolved.every} decisions (the checkpoint's; --prior-every 1 "
                        "for every decision)")
        prior = resolved if prior is not None or resolved.every > 1 else None
    if said:
        print("eval: " + "; ".join(said), file=sys.stderr)
    return replan_every, prior, _prior_reuse(source, prior)


ORACLE_HORIZON = 10  # steps of the expert lookahead `--oracle-prior` gives the policy (the policy's K)


def _prior_reuse(source: PolicySource, prior) -> dict | None:
    """The eval_config record of how the policy gets its WAM priors (None: a fresh prior at every decision, the
    whole schedule); checked here."""
    reuse = None if prior is None else prior.record
    if reuse is not None and source.checkpoint is None:
        raise ValueError("--prior-every / --prior-trigger / --prior-feature-trigger / --wam-stop-step: only for a "
                         "--checkpoint policy (a server's own `worldpilot serve --prior-every` decides; a factory "
                         "builds its own Policy)")
    return reuse


def _check_resume(path: Path, config: dict) -> dict:
    if path.is_file():
        old = _with_defaults(json.loads(path.read_text()))
        diff = _differing(old, _with_defaults(config), _RESUME_KEYS)  # a config without a newer key: its default
        old_split, new_split = (c.get("plan", {}).get("split", "test") for c in (old, config))
        if old_split != new_split:  # the two splits' scenes are disjoint: their episodes must not mix
            diff.append("split")
            old, config = {**old, "split": old_split}, {**config, "split": new_split}
        if diff:
            raise ValueError(f"{path.parent} holds an evaluation with other settings "
                             f"({', '.join(_setting_diff(k, old.get(k), config.get(k)) for k in diff)}); "
                             "use another --out or delete it")
        return {**old, **config}
    write_json(path, config)
    return config


def _setting_diff(key: str, old, new) -> str:
    """`key: old vs new`, or for a LIBERO-Plus selection the fields that differ and the instance counts."""
    if key == "libero_plus" and isinstance(old, dict) and isinstance(new, dict):
        fields = [k for k in sorted(set(old) | set(new)) if k not in ("instances", "skipped") and old.get(k) != new.get(k)]
        return (f"libero_plus: {', '.join(f'{k} {old.get(k)!r} vs {new.get(k)!r}' for k in fields) or 'the instances'}"
                f" ({len(old.get('instances', []))} vs {len(new.get('instances', []))} instances)")
    return f"{key}: {old!r} vs {new!r}"


def _differing(a: dict, b: dict, keys) -> list[str]:
    """The settings among `keys` on which two eval_config.json dicts differ."""
    return [k for k in keys if a.get(k) != b.get(k)]


def _read_done(path: Path, plan) -> dict[str, dict]:
    """Finished episodes of this plan (same key, task and seed); a torn last line from a crash is ignored."""
    want = {s.key: s for s in plan}
    done = {}
    if not path.is_file():
        return done
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        spec = want.get(rec.get("key"))
        if spec is not None and rec.get("task") == spec.task and rec.get("seed") == spec.seed:
            done[spec.key] = rec
    return done


class EvalInterrupted(UserError):
    """An evaluation stopped by a user-facing error (a WAM server gone, ...); its finished episodes are kept."""


def _run(source: PolicySource, todo, settings: RolloutSettings, workers: int, torch_threads: int, jsonl: Path,
         done: dict, planned: int, progress: bool) -> dict | None:
    """Run the unfinished episodes, appending each record to episodes.jsonl as it arrives. Returns the metadata."""
    from tqdm import tqdm

    bar = tqdm(total=planned, initial=planned - len(todo), desc="eval", unit="ep", disable=not progress,
               dynamic_ncols=True)
    wins = [sum(bool(r["success"]) for r in done.values()), len(done)]
    if jsonl.is_file() and jsonl.stat().st_size and not jsonl.read_bytes().endswith(b"\n"):
        with open(jsonl, "a") as f:  # end a torn line, so the next record starts on its own
            f.write("\n")
    with open(jsonl, "a") as f:

        def record(rec: dict) -> None:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done[rec["key"]] = rec
            wins[0] += bool(rec["success"])
            wins[1] += 1
            bar.set_postfix_str(f"success {100 * wins[0] / wins[1]:.1f}%")
            bar.update()

        try:
            if workers == 1:
                import torch

                torch.set_num_threads(torch_threads)
                policy, make_client, meta = open_policy(source)
                for rec in run_episodes(policy, todo, settings, make_client):
                    record(rec)
                return meta
            return _run_workers(source, todo, settings, workers, torch_threads, record)
        except UserError as err:  # e.g. the WAM server died: one line, and what is kept
            raise EvalInterrupted(f"{err} ({len(done)} of {planned} episodes finished and kept in {jsonl}; run the "
                                  "same command to resume)") from None
        finally:
            bar.close()


def _run_workers(source, todo, settings, workers, torch_threads, record) -> dict | None:
    """Spawned workers, each with its own policy and a fixed share (todo[i::W]), so a run is reproducible."""
    try:
        pickle.dumps(source)
    except Exception as err:
        raise TypeError(f"the policy factory cannot be sent to spawned workers ({err}); pass a module-level function "
                        "or functools.partial, or workers=1") from err
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=worker_main, args=(i, source, todo[i::workers], settings, q, torch_threads),
                         name=f"worldpilot-eval-{i}", daemon=True) for i in range(workers)]
    meta, finished = None, set()
    try:
        for p in procs:
            p.start()
        while len(finished) < len(procs):
            try:
                kind, w, payload = q.get(timeout=5.0)
            except queue_lib.Empty:
                dead = [i for i, p in enumerate(procs) if i not in finished and not p.is_alive()]
                if dead:
                    raise RuntimeError(f"eval worker {dead[0]} died (exit code {procs[dead[0]].exitcode})") from None
                continue
            if kind == "hello":
                meta = meta or payload
            elif kind == "episode":
                record(payload)
            elif kind == "done":
                finished.add(w)
            elif payload["user_error"]:
                raise UserError(f"eval worker {w}: {payload['message']}")
            else:
                raise RuntimeError(f"eval worker {w} failed:\n{payload['traceback']}")
    finally:
        for p in procs:
            if p.pid is None:  # never started
                continue
            if p.is_alive() and len(finished) < len(procs):
                p.terminate()
            p.join(timeout=30)
    return meta


# ---- command line ---------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, EvalRun, NESTED)


def run(args) -> int:
    job = from_args(args, EvalRun, NESTED)  # a parsed command line, or an EvalRun
    if job.merge:
        res = merge(job.merge, job.out)
        print(report.plus_table([res]) if res.get("libero_plus") else report.comparison_table([res]))
        if res.get("libero_plus"):
            print(report.plus_totals_line(res))
        print(f"merged {len(job.merge)} shards into {job.out / 'results.json'}, {job.out / 'table.md'}")
        return 0
    if (job.checkpoint is None) == (job.server is None):
        print("worldpilot eval: error: give --checkpoint RUN (the policy runs here) or --server ws://HOST:PORT (a "
              "policy server runs it), " + ("not both" if job.server else "found neither"), file=sys.stderr)
        return 2
    res = evaluate(job.checkpoint, job)
    print(report.plus_table([res]) if res.get("libero_plus") else report.comparison_table([res]))
    if res.get("libero_plus"):
        print(report.plus_totals_line(res))
    print(f"wrote {job.out / 'results.json'}, {job.out / 'table.md'}")
    return 0
