"""What a policy run leaves beside its checkpoint as it trains: RUN/log.jsonl and TensorBoard events (`RunLog`),
and RUN/snapshots/step_N (`snapshot`, for a learning curve)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from worldpilot.fileio import atomic_dir, write_json


def snapshot(out: Path, step: int, train_s: float) -> None:
    """RUN/checkpoint (just saved) copied to RUN/snapshots/step_N, with the training seconds it took
    (snapshot.json); written beside and renamed into place, so a crash leaves no half snapshot."""
    def write(tmp: Path) -> None:
        shutil.copytree(out / "checkpoint", tmp)
        write_json(tmp / "snapshot.json", {"step": step, "train_seconds": round(train_s, 3)})

    atomic_dir(out / "snapshots" / f"step_{step:06d}", write)


class RunLog:
    """JSON lines + TensorBoard event files, rank 0 only; a resumed run appends after its last step."""

    def __init__(self, out: Path, enabled: bool, start_step: int):
        self.enabled, self.train_s = enabled, 0.0  # train_s: the training seconds of the last kept row
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        path = out / "log.jsonl"
        if path.exists():  # drop lines past the resumed step (logged after the last save of a killed run)
            keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start_step]
            path.write_text("".join(ln + "\n" for ln in keep))
            if keep:
                self.train_s = float(json.loads(keep[-1]).get("train_s", 0.0))
        self.f = open(path, "a")
        self.tb = SummaryWriter(str(out / "tb"), purge_step=start_step + 1 if start_step else None)

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()
        for k, v in row.items():
            if k != "step":
                self.tb.add_scalar(f"train/{k}", v, row["step"])

    def close(self) -> None:
        if self.enabled:
            self.f.close()
            self.tb.close()
