"""benchmarks/prior_budget.py's choice: the overlapped WAM qualifies with full's success only when its batch-1
episodes are full's, episode by episode (its actions are full's by construction; the table checks it)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("prior_budget", ROOT / "benchmarks" / "prior_budget.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["prior_budget"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _records(success):
    return [{"key": f"k{i}", "group": "camera" if i % 2 else "id", "level": 1, "task": "push", "seed": i,
             "success": bool(s), "steps": 10 + i} for i, s in enumerate(success)]


def _row(label, recs, batch1_ms, batched=True):
    cell = {"success_rate": 0.5, "episodes": 20, "successes": 10, "ci95": [0.3, 0.7]}
    res = {"groups": {"id": cell}, "total": cell}
    lat = {"p50": batch1_ms, "p95": batch1_ms, "mean": batch1_ms}
    return {"label": label, "results": res if batched else None, "records": recs if batched else None,
            "batch1_results": res, "batch1_records": recs, "calls": (1.0, 40.0), "batched": lat if batched else None,
            "batch1": lat}


def test_the_overlapped_wam_is_chosen_only_with_fulls_own_episodes():
    pb = _module()
    rng = np.random.default_rng(0)
    base, full = _records(rng.random(40) < 0.5), _records(rng.random(40) < 0.6)
    rows = [_row("baseline", base, 10.0), _row("full", full, 16.0), _row(pb.OVERLAP, full, 14.0, batched=False)]
    best, why = pb.choose(rows, 2.0)
    assert best is rows[2] and "the same actions" in why and "1.40x" in why
    assert "| full, WAM overlapped with the encoder | — |" in pb.table(rows, 16)
    other = [dict(r) for r in full]
    other[3]["steps"] += 1  # one episode ran otherwise: not full's actions, so it does not qualify
    rows[2] = _row(pb.OVERLAP, other, 14.0, batched=False)
    best, why = pb.choose(rows, 2.0)
    assert best is rows[1] and "0 cheaper setting(s) qualified" in why
