"""`eval --suite libero-plus --protocol release`: the authors' release's LIBERO-Plus evaluation, as our runner runs it.

What the release's runner does (ZefuLin/WorldPilot at a30e1fb, `examples/LIBERO-plus/eval_files/`; read, not copied):
LIBERO's `OffScreenRenderEnv` renders both cameras at 256 x 256 with robosuite's own renderer on the full meshes;
the frames are turned by 180 degrees and resized to 224 x 224 with OpenCV's INTER_AREA by its client; the simulator
is seeded with `env.seed(7)` (and numpy's global generator with 7); every instance of a suite is one task with one
trial from its first initial state, after 10 no-op steps with the gripper open; the policy's chunk of
`future_action_window_size + 1` = 10 actions is executed whole before the next query; the instruction is the
benchmark's `task.language`, which LIBERO-Plus builds from the instance's file name, suffix included; each suite's
`<suite>.json` counts successes per category and `aggregate_results.py` pools them over every instance of the four
suites (`overall`), which is the leaderboard's Total.

Here: `resolve` turns `--protocol` and the flags it fixes into the run's settings (refusing a flag that contradicts
it, naming the flag, what the protocol expects and what was found); `totals` computes the two headline numbers of a
set of instance records, named so that neither is read for the other: the **task-weighted Total** (every instance,
one release "task", counts once: the release's `overall` and the leaderboard's Total, i.e. the categories weighted
by their instance counts) and the **unweighted mean** of the categories run.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from worldpilot.errors import UserError

PROTOCOLS = ("worldpilot", "release")
RENDERERS = ("fast", "native")
RELEASE_SEED = 7  # the release's `seed: int = 7` (env.seed, np.random.seed)
RELEASE_REPLAN = 10  # its chunk: future_action_window_size 9 + 1 (examples/LIBERO/train_files/WorldPilot.yaml)
RELEASE_INSTRUCTION = "benchmark"  # task.language: the instance's file name's words, suffix included
LIBERO_SUITES = ("libero", "libero-plus")


class ProtocolError(UserError, ValueError):
    """A flag that contradicts `--protocol` (or a bad `--protocol` / `--renderer`): `worldpilot` prints it on one
    line and exits 2."""


@dataclass(frozen=True)
class Resolved:
    """The settings a run takes under its protocol."""

    protocol: str
    renderer: str | None  # None on the suites without a choice of renderer
    seeds: tuple[int, ...]
    replan_every: int | None  # None: the checkpoint's (worldpilot protocol only)


def resolve(protocol: str, suite: str, renderer: str | None, seeds: Sequence[int], replan_every: int | None,
            instruction: str | None = None, default_seeds: Sequence[int] = (0,)) -> Resolved:
    """`--protocol` with the flags it fixes. `seeds` equal to `default_seeds` count as not given."""
    if protocol not in PROTOCOLS:
        raise ProtocolError(f"--protocol: expected one of {list(PROTOCOLS)}, found {protocol!r}")
    if renderer is not None and renderer not in RENDERERS:
        raise ProtocolError(f"--renderer: expected one of {list(RENDERERS)}, found {renderer!r}")
    if renderer is not None and suite not in LIBERO_SUITES:
        raise ProtocolError(f"--renderer: expected only with --suite libero or libero-plus (the other suites have one "
                         f"renderer), found --suite {suite}")
    seeds = tuple(int(s) for s in seeds)
    if protocol == "worldpilot":
        return Resolved(protocol, renderer or ("fast" if suite in LIBERO_SUITES else None), seeds, replan_every)
    if suite != "libero-plus":
        raise ProtocolError(f"--protocol release: expected --suite libero-plus (the release's protocol is its LIBERO-Plus "
                         f"runner), found --suite {suite}")
    if seeds not in (tuple(default_seeds), (RELEASE_SEED,)):
        raise ProtocolError(f"--seeds: --protocol release runs seed {RELEASE_SEED} (the release's env.seed(7)); expected "
                         f"{RELEASE_SEED} or no --seeds, found {','.join(map(str, seeds))}")
    if replan_every not in (None, RELEASE_REPLAN):
        raise ProtocolError(f"--replan-every: --protocol release executes each chunk of {RELEASE_REPLAN} actions whole "
                         f"(the release's future_action_window_size + 1); expected {RELEASE_REPLAN} or no "
                         f"--replan-every, found {replan_every}")
    if instruction not in (None, RELEASE_INSTRUCTION):
        raise ProtocolError(f"--libero-plus-instruction: --protocol release gives the benchmark's instruction (the "
                         f"instance file name's words, suffix included); expected {RELEASE_INSTRUCTION}, found "
                         f"{instruction}")
    return Resolved(protocol, renderer or "native", (RELEASE_SEED,), RELEASE_REPLAN)


def check_chunk(protocol: str, action_horizon: int) -> None:
    """The release's protocol executes chunks of 10: a policy with a shorter chunk cannot run under it."""
    if protocol == "release" and int(action_horizon) < RELEASE_REPLAN:
        raise ProtocolError(f"--protocol release: expected a policy whose chunk has at least {RELEASE_REPLAN} actions "
                         f"(the release executes {RELEASE_REPLAN} per query), found action_horizon {action_horizon}")


def totals(records: Sequence[dict], categories: Sequence[str]) -> dict:
    """The two headline numbers of LIBERO-Plus instance records (each with "group", its category, and "success"):
    "total_task_weighted" (successes / instances: every instance once, the release's `overall`, the leaderboard's
    Total) and "mean_unweighted" (the mean of the success rates of the categories with at least one record, each
    category weighing the same), with the per-category rates and counts they are made from. Rates in [0, 1]; None
    when nothing ran."""
    per = {}
    for c in categories:
        mine = [bool(r["success"]) for r in records if r["group"] == c]
        if mine:
            per[c] = {"successes": sum(mine), "instances": len(mine), "success_rate": sum(mine) / len(mine)}
    n = sum(v["instances"] for v in per.values())
    wins = sum(v["successes"] for v in per.values())
    return {"total_task_weighted": wins / n if n else None,
            "mean_unweighted": sum(v["success_rate"] for v in per.values()) / len(per) if per else None,
            "instances": n, "successes": wins, "categories_run": list(per), "per_category": per}


def totals_line(t: dict) -> str:
    """The two numbers, each with its name, in one line (what `eval` prints and table.md holds)."""
    if not t or t.get("total_task_weighted") is None:
        return "Total (task-weighted): no instance run; mean of categories (unweighted): no instance run"
    k = len(t["categories_run"])
    return (f"Total (task-weighted: every instance counts once, the release's `overall`, {t['successes']} of "
            f"{t['instances']}) {100 * t['total_task_weighted']:.1f} %; mean of the {k} categor"
            f"{'y' if k == 1 else 'ies'} run (unweighted: each category counts once) {100 * t['mean_unweighted']:.1f} %")
