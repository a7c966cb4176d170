"""What the online WAM costs, and what cheaper priors save and lose: `baseline`, `full` with a fresh prior at
every decision (the paper), and `full` reusing each episode's prior for m decisions (`eval --prior-every m`),
re-querying on a change of the VLA's features (`--prior-feature-trigger`), running fewer WAM steps
(`--wam-stop-step`), with the WAM beside the policy (async), or with the WAM overlapped with the policy's encoder
(`--wam-overlap`: the same actions, fresh priors).

    python benchmarks/prior_budget.py --baseline runs/demo/runs/baseline --full runs/demo/runs/full \
        --every 2,4 [--stop 1] [--step1 RUN] [--feature-trigger 0.1] [--async] [--stale runs/stale/run] \
        --out runs/prior_budget [--episodes 5] [--workers 2]

Printed in one run, per policy setting:
  - success: ID and Total on the suite (the 7 axes, 5 levels, --episodes per (axis, level)), the same scenes and
    seeds for every setting; the paired difference of Total against every-decision `full` and against `baseline`
    (each episode against the other policy's on the same scene, 95 % bootstrap interval);
  - WAM calls per episode and decisions per episode;
  - decision latency, p50 / p95 / mean of the whole decision (WAM + VLA), batched (--envs at a time, as the
    success run steps them) and at batch 1 (a separate run of --latency-episodes unperturbed episodes, one env:
    what one robot waits), and the batch-1 mean against `baseline`'s: with the same replanning, decisions per env
    step are the same for every setting, so this ratio is the amortized cost per env step.
--stale: a `full` run trained with `train --stale-prior M` (it is told its prior's age), evaluated at each m too;
`--stale M=RUN` (repeatable) evaluates that run at its own M only.
--split: the scenes (`eval --split`); val by default, since this table chooses a default (docs/protocol.md: every
choice is tuned on val, the README reports test).
The chosen plan: of the settings with a success run, the one with the lowest batch-1 mean decision time whose
Total stays within --tolerance points of every-decision `full` (the paired point estimate; its interval printed
beside it), written under the table.
--step1: a `full` run trained on the WAM's latent after denoising step 1 (the study's full@step1 cell): with WAM
stop 1 its latent is the one it was trained on and the WAM runs one step instead of five.
--overlap: a batch-1 row of `full` with `--wam-overlap` (the WAM on a second thread while the policy's encoder
reads the frames). Its actions are every-decision `full`'s by construction; the table checks it on the batch-1 run
(every episode's success and steps equal to `full`'s) and, if so, lets it be chosen with `full`'s success.
--async: batch-1 rows only; their WAM calls column counts the decisions that waited for the WAM (a stream's first),
not the priors the background thread computed.
--only LABELS: run just those settings (';'-separated labels, as the table prints them); the others are read from
--out when finished there, so two processes can share the work and a last call prints the whole table.
Every evaluation is an `eval` directory under --out, resumed when re-run (finished settings are not re-run).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worldpilot.eval import report
from worldpilot.eval.suite import EvalRun, evaluate
from worldpilot.runtime.prior_plan import PriorPlan


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def _records(d: Path) -> list[dict]:
    return [json.loads(ln) for ln in (d / "episodes.jsonl").read_text().splitlines() if ln.strip()]


def _calls(recs: list[dict], uses_wam: bool) -> tuple[float, float]:
    """(WAM calls, decisions) per episode. Records from before `eval` counted calls have no `wam_calls`; such an
    evaluation queried the WAM at every decision (it could not reuse), so their calls are their decisions."""
    dec = [len(r.get("timing", {}).get("total_ms", [])) for r in recs]
    calls = [r.get("wam_calls", d if uses_wam else 0) for r, d in zip(recs, dec, strict=True)]
    return float(np.mean(calls)), float(np.mean(dec))


def _latency(recs: list[dict]) -> dict:
    v = np.asarray([x for r in recs for x in r.get("timing", {}).get("total_ms", [])], dtype=np.float64)
    return {"p50": float(np.median(v)), "p95": float(np.percentile(v, 95)), "mean": float(v.mean())}


@dataclass(frozen=True)
class Setting:
    label: str
    checkpoint: str
    plan: PriorPlan
    batch1_only: bool = False  # async: what it gets depends on timing, so only the one-robot run is measured


OVERLAP = "full, WAM overlapped with the encoder"


def _settings(args) -> list[Setting]:
    """Every setting, baseline and every-decision full first."""
    rows = [Setting("baseline", args.baseline, PriorPlan()), Setting("full", args.full, PriorPlan())]
    rows += [Setting(f"full, prior every {m}", args.full, PriorPlan(every=m)) for m in args.every]
    rows += [Setting(f"full, WAM stop {k}", args.full, PriorPlan(stop_step=k)) for k in args.stop]
    if args.step1:
        rows.append(Setting("full@step1, WAM stop 1", args.step1, PriorPlan(stop_step=1)))
        rows += [Setting(f"full@step1, WAM stop 1, prior every {m}", args.step1, PriorPlan(every=m, stop_step=1))
                 for m in args.every]
    for t in args.feature_trigger:
        rows.append(Setting(f"full, prior every {args.trigger_every} or features moved {t:g}", args.full,
                            PriorPlan(every=args.trigger_every, feature_trigger=t)))
    for spec in args.stale:
        m_own, _, run = spec.partition("=") if "=" in spec else ("", "", spec)
        if m_own:  # M=RUN: that run at its own interval only
            rows.append(Setting(f"full trained --stale-prior {m_own}, prior every {m_own}", run,
                                PriorPlan(every=int(m_own))))
        else:
            rows += [Setting(f"full stale-trained, prior every {m}", run, PriorPlan(every=m)) for m in args.every]
    if args.overlap:
        rows.append(Setting(OVERLAP, args.full, PriorPlan(overlap=True), True))
    if args.asynchronous:
        rows.append(Setting("full, WAM beside the policy (async)", args.full, PriorPlan(asynchronous=True), True))
        if args.step1:
            rows.append(Setting("full@step1, WAM stop 1, async", args.step1,
                                PriorPlan(stop_step=1, asynchronous=True), True))
    return rows


def _same_episodes(a: list[dict], b: list[dict]) -> bool:
    """Every episode of `a` has `b`'s success and steps on the same scene (and they cover the same scenes)."""
    key = {r["key"]: (bool(r["success"]), r["steps"]) for r in b}
    return len(a) == len(key) and all(key.get(r["key"]) == (bool(r["success"]), r["steps"]) for r in a)


def _tag(label: str) -> str:
    return label.replace(", ", "_").replace(" ", "-")


def _done(args, s: Setting) -> bool:
    dirs = [f"{_tag(s.label)}_batch1"] + ([] if s.batch1_only else [_tag(s.label)])
    return all((args.out / d / "results.json").is_file() for d in dirs)


def _run(args, s: Setting) -> dict:
    tag = _tag(s.label)
    common = dict(replan_every=args.replan_every, videos=0, no_progress=True, prior=s.plan, threads=1, split=args.split,
                  wam=None if s.label == "baseline" else args.wam)
    t0 = time.time()
    res = recs = None
    if not s.batch1_only:
        res = evaluate(s.checkpoint, EvalRun(out=args.out / tag, episodes=args.episodes, workers=args.workers,
                                             envs_per_worker=args.envs, **common))
        recs = _records(args.out / tag)
    one = evaluate(s.checkpoint, EvalRun(out=args.out / f"{tag}_batch1", episodes=args.latency_episodes, axes=(),
                                         workers=1, envs_per_worker=1, **common))
    print(f"[prior_budget] {s.label}: {time.time() - t0:.0f} s", flush=True)
    recs1 = _records(args.out / f"{tag}_batch1")
    return {"label": s.label, "results": res, "records": recs, "batch1_results": one,
            "batch1_records": recs1, "calls": _calls(recs or recs1, s.label != "baseline"),
            "batched": None if recs is None else _latency(recs),
            "batch1": _latency(recs1)}


def _diff(a: list[dict], b: list[dict]) -> str:
    return report.format_diff(report.paired_difference(a, b)["total"])


def _cells(r: dict, base: dict, full: dict) -> list[str]:
    res = r["results"]
    if res is None:  # a batch-1-only row
        return ["—"] * 4
    return [report.format_cell(res["groups"]["id"]), report.format_cell(res["total"]),
            "—" if r is full else _diff(r["records"], full["records"]),
            "—" if r is base else _diff(r["records"], base["records"])]


def table(rows: list[dict], envs: int) -> str:
    base, full = rows[0], rows[1]
    lines = ["| setting | ID | Total | Total − full, paired | Total − baseline, paired | WAM calls / episode | "
             f"decisions / episode | batched ({envs}) p50 / p95 ms | batch 1 p50 / p95 ms | batch-1 mean ms | "
             "vs baseline | batch-1 ID |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        batched = "—" if r["batched"] is None else f"{r['batched']['p50']:.1f} / {r['batched']['p95']:.1f}"
        one = r["batch1_results"]["groups"]["id"]
        lines.append(
            f"| {r['label']} | {' | '.join(_cells(r, base, full))} | {r['calls'][0]:.1f} | {r['calls'][1]:.1f} | "
            f"{batched} | {r['batch1']['p50']:.1f} / {r['batch1']['p95']:.1f} | {r['batch1']['mean']:.1f} | "
            f"{r['batch1']['mean'] / base['batch1']['mean']:.2f}x | {report.format_cell(one)} |")
    return "\n".join(lines) + "\n"


def choose(rows: list[dict], tolerance: float) -> tuple[dict, str]:
    """The cheapest setting (batch-1 mean decision time) whose Total is within `tolerance` points of every-decision
    `full` (rows[1]), paired; every-decision `full` itself when none is. Returns (row, a sentence saying why)."""
    full = rows[1]
    diffs = {id(r): report.paired_difference(r["records"], full["records"])["total"]
             for r in rows[2:] if r["results"] is not None}
    # the overlapped WAM computes full's own actions: it qualifies with full's success once its batch-1 episodes
    # are full's, episode by episode
    same = [r for r in rows[2:] if r["label"] == OVERLAP and _same_episodes(r["batch1_records"], full["batch1_records"])]
    ok = [full, *(r for r in rows[2:] if id(r) in diffs and 100 * diffs[id(r)]["diff"] >= -tolerance), *same]
    best = min(ok, key=lambda r: r["batch1"]["mean"])
    base = rows[0]["batch1"]["mean"]
    diff = ("—" if best is full else "+0.0 (the same actions: its batch-1 episodes are full's, episode by episode)"
            if best in same else report.format_diff(diffs[id(best)]))
    why = (f"chosen: **{best['label']}**: Total − every-decision full {diff} (within {tolerance:g} points, paired), "
           f"batch-1 mean {best['batch1']['mean']:.1f} ms = {best['batch1']['mean'] / base:.2f}x baseline's "
           f"{base:.1f} ms; {len(ok) - 1} cheaper setting(s) qualified")
    return best, why


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="a baseline RUN directory")
    p.add_argument("--full", required=True, help="a full RUN directory (trained on fresh priors)")
    p.add_argument("--stale", action="append", default=[], metavar="[M=]RUN",
                   help="optional, repeatable: a full RUN trained with `train --stale-prior M`; RUN alone: evaluated "
                        "at each --every; M=RUN: at its own M only")
    p.add_argument("--wam", default=None, help="the WAM for the full runs (default: the one each checkpoint names)")
    p.add_argument("--every", type=_ints, default=[2, 4],
                   help="comma-separated reuse intervals m (decisions) to measure besides 1")
    p.add_argument("--stop", type=_ints, default=[],
                   help="comma-separated WAM stop steps k: `full` with only the WAM's first k denoising steps")
    p.add_argument("--step1", default=None,
                   help="optional: a full RUN trained on latents after WAM step 1 (the study's full@step1 cell); "
                        "measured with WAM stop 1, at every decision and at each --every")
    p.add_argument("--feature-trigger", type=lambda s: [float(x) for x in s.split(",") if x], default=[],
                   help="comma-separated thresholds T: `full` re-querying when the VLA's pooled features moved by "
                        "more than T of their norm, or every --trigger-every decisions")
    p.add_argument("--trigger-every", type=int, default=8, help="the longest reuse with --feature-trigger")
    p.add_argument("--overlap", action="store_true",
                   help="add the batch-1 row of full with --wam-overlap (the same actions, the WAM on a second thread)")
    p.add_argument("--async", dest="asynchronous", action="store_true",
                   help="also the WAM beside the policy (batch-1 run only: its priors depend on timing)")
    p.add_argument("--out", type=Path, default=Path("runs/prior_budget"))
    p.add_argument("--episodes", type=int, default=5, help="episodes per (axis, level); ID gets 5x")
    p.add_argument("--latency-episodes", type=int, default=2, help="batch-1 run: unperturbed episodes x 5 levels")
    p.add_argument("--replan-every", type=int, default=2)
    p.add_argument("--split", choices=("val", "test"), default="val",
                   help="the scenes (`eval --split`): val to choose the default plan, test to report it")
    p.add_argument("--tolerance", type=float, default=2.0,
                   help="points of Total a cheaper plan may lose against every-decision full (paired point estimate)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs", type=int, default=16, help="envs per worker in the success run (the batch)")
    p.add_argument("--only", default=None,
                   help="';'-separated setting labels to run (e.g. 'full stale-trained, prior every 4'); the others "
                        "are taken from --out when finished there, else left out")
    args = p.parse_args(argv)
    if any(m < 2 for m in args.every):
        p.error(f"--every: intervals >= 2 (1 is always measured), found {args.every}")
    only = None if args.only is None else [x.strip() for x in args.only.split(";") if x.strip()]
    settings = _settings(args)
    if only is not None and not set(only) <= {s.label for s in settings}:
        p.error(f"--only: {sorted(set(only) - {s.label for s in settings})} not among {[s.label for s in settings]}")
    rows = [_run(args, s) for s in settings if only is None or s.label in only or _done(args, s)]
    if [r["label"] for r in rows[:2]] != ["baseline", "full"]:
        print(f"[prior_budget] ran {[r['label'] for r in rows]}; the table needs baseline and full (run them too)")
        return 0
    text = table(rows, args.envs)
    text += "\n" + choose(rows, args.tolerance)[1] + "\n"
    stamp = f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}"
    print(f"\n## Prior budget ({stamp}; split {args.split}, replan every {args.replan_every}, {args.episodes} episodes "
          "per (axis, level))\n")
    print(text)
    (args.out / "prior_budget.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
