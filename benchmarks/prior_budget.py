"""What the online WAM costs, and what reusing its prior saves and loses: `baseline`, `full` with a fresh prior at
every decision (the paper), and `full` reusing each episode's prior for m decisions (`eval --prior-every m`).

    python benchmarks/prior_budget.py --baseline runs/demo/runs/baseline --full runs/demo/runs/full \
        --every 2,4 [--stale runs/stale/run] --out runs/prior_budget [--episodes 5] [--workers 2]

Printed in one run, per policy setting:
  - success: ID and Total on the suite (the 7 axes, 5 levels, --episodes per (axis, level)), the same scenes and
    seeds for every setting; the paired difference of Total against every-decision `full` and against `baseline`
    (each episode against the other policy's on the same scene, 95 % bootstrap interval);
  - WAM calls per episode and decisions per episode;
  - decision latency, p50 / p95 / mean of the whole decision (WAM + VLA), batched (--envs at a time, as the
    success run steps them) and at batch 1 (a separate run of --latency-episodes unperturbed episodes, one env:
    what one robot waits), and the batch-1 mean against `baseline`'s: with the same replanning, decisions per env
    step are the same for every setting, so this ratio is the amortized cost per env step.
--stale: a `full` run trained with `train --stale-prior M` (it is told its prior's age), evaluated at each m too.
--only LABELS: run just those settings (';'-separated labels, as the table prints them); the others are read from
--out when finished there, so two processes can share the work and a last call prints the whole table.
Every evaluation is an `eval` directory under --out, resumed when re-run (finished settings are not re-run).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from worldpilot.eval import report
from worldpilot.eval.suite import evaluate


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


def _settings(args) -> list[tuple[str, str, int]]:
    """(label, checkpoint, prior_every) of every setting, baseline and every-decision full first."""
    rows = [("baseline", args.baseline, 1), ("full", args.full, 1)]
    rows += [(f"full, prior every {m}", args.full, m) for m in args.every]
    if args.stale:
        rows += [(f"full stale-trained, prior every {m}", args.stale, m) for m in args.every]
    return rows


def _tag(label: str) -> str:
    return label.replace(", ", "_").replace(" ", "-")


def _done(args, label: str) -> bool:
    return all((args.out / d / "results.json").is_file() for d in (_tag(label), f"{_tag(label)}_batch1"))


def _run(args, label: str, checkpoint: str, every: int) -> dict:
    tag = _tag(label)
    common = dict(replan_every=args.replan_every, videos=0, progress=False, prior_every=every, torch_threads=1,
                  wam_dir=None if label == "baseline" else args.wam)
    t0 = time.time()
    res = evaluate(checkpoint, args.out / tag, episodes=args.episodes, workers=args.workers,
                   envs_per_worker=args.envs, **common)
    evaluate(checkpoint, args.out / f"{tag}_batch1", episodes=args.latency_episodes, axes=[], workers=1,
             envs_per_worker=1, **common)
    print(f"[prior_budget] {label}: {time.time() - t0:.0f} s", flush=True)
    recs = _records(args.out / tag)
    return {"label": label, "every": every, "results": res, "records": recs, "calls": _calls(recs, label != "baseline"),
            "batched": _latency(recs), "batch1": _latency(_records(args.out / f"{tag}_batch1"))}


def _diff(a: list[dict], b: list[dict]) -> str:
    d = report.paired_difference(a, b)["total"]
    return f"{100 * d['diff']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]"


def table(rows: list[dict], envs: int) -> str:
    base, full = rows[0], rows[1]
    lines = ["| setting | ID | Total | Total − full, paired | Total − baseline, paired | WAM calls / episode | "
             f"decisions / episode | batched ({envs}) p50 / p95 ms | batch 1 p50 / p95 ms | batch-1 mean ms | "
             "vs baseline |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        res = r["results"]
        lines.append(
            f"| {r['label']} | {report.format_cell(res['groups']['id'])} | {report.format_cell(res['total'])} | "
            f"{'—' if r is full else _diff(r['records'], full['records'])} | "
            f"{'—' if r is base else _diff(r['records'], base['records'])} | "
            f"{r['calls'][0]:.1f} | {r['calls'][1]:.1f} | "
            f"{r['batched']['p50']:.1f} / {r['batched']['p95']:.1f} | {r['batch1']['p50']:.1f} / "
            f"{r['batch1']['p95']:.1f} | {r['batch1']['mean']:.1f} | {r['batch1']['mean'] / base['batch1']['mean']:.2f}x |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="a baseline RUN directory")
    p.add_argument("--full", required=True, help="a full RUN directory (trained on fresh priors)")
    p.add_argument("--stale", default=None, help="optional: a full RUN trained with `train --stale-prior M`")
    p.add_argument("--wam", default=None, help="the WAM for the full runs (default: the one each checkpoint names)")
    p.add_argument("--every", type=lambda s: [int(x) for x in s.split(",") if x], default=[2, 4],
                   help="comma-separated reuse intervals m (decisions) to measure besides 1")
    p.add_argument("--out", type=Path, default=Path("runs/prior_budget"))
    p.add_argument("--episodes", type=int, default=5, help="episodes per (axis, level); ID gets 5x")
    p.add_argument("--latency-episodes", type=int, default=2, help="batch-1 run: unperturbed episodes x 5 levels")
    p.add_argument("--replan-every", type=int, default=2)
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
    if only is not None and not set(only) <= {s[0] for s in settings}:
        p.error(f"--only: {sorted(set(only) - {s[0] for s in settings})} not among {[s[0] for s in settings]}")
    rows = [_run(args, *s) for s in settings if only is None or s[0] in only or _done(args, s[0])]
    if [r["label"] for r in rows[:2]] != ["baseline", "full"]:
        print(f"[prior_budget] ran {[r['label'] for r in rows]}; the table needs baseline and full (run them too)")
        return 0
    text = table(rows, args.envs)
    stamp = f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}"
    print(f"\n## Prior budget ({stamp}; replan every {args.replan_every}, {args.episodes} episodes per (axis, level))\n")
    print(text)
    (args.out / "prior_budget.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
