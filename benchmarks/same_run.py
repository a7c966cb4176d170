"""Are two demo (or study) directories the same run? Every weight file's sha256 and every results.json, compared
with the wall times, latencies and paths left out (they differ between any two runs).

    python benchmarks/same_run.py runs/smoke-before runs/smoke-after

Used to check that a refactor left behaviour unchanged: a seeded `demo --recipe smoke` before and after must give
the same weights and the same results. Exits 1 when anything differs, naming it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

VOLATILE = ("checkpoint", "timing", "wall_s", "seconds", "wam_dir", "videos", "video", "out")


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def strip(obj):
    if isinstance(obj, dict):
        return {k: strip(v) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [strip(v) for v in obj]
    return obj


def compare(a: Path, b: Path) -> list[str]:
    diffs = []
    for rel in sorted(p.relative_to(a) for p in a.rglob("*.safetensors")):
        if not (b / rel).is_file() or digest(a / rel) != digest(b / rel):
            diffs.append(f"weights {rel}")
    for rel in sorted(p.relative_to(a) for p in a.rglob("results.json")):
        if not (b / rel).is_file() or strip(json.loads((a / rel).read_text())) != strip(
                json.loads((b / rel).read_text())):
            diffs.append(f"results {rel}")
    return diffs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args()
    n_w, n_r = len(list(args.a.rglob("*.safetensors"))), len(list(args.a.rglob("results.json")))
    diffs = compare(args.a, args.b)
    print(f"{n_w} weight files, {n_r} results.json: " + ("the same run" if not diffs else
                                                          "differ in " + ", ".join(diffs)))
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
