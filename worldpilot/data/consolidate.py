"""`LeRobotWriter.finalize`'s last step: the per-flush files merged losslessly (parquet concat, mp4 packet remux)
into as few as LeRobot's size limits allow (file-000, ...), in two committed steps, so a crash at any point leaves a
readable dataset: the merged files under fresh numbers first (the old ones intact until info.json says otherwise),
then renamed down to the low numbers through hard links."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from worldpilot.data.layout import CHUNKS_SIZE, DATA_FILES_SIZE_IN_MB, VIDEO_FILES_SIZE_IN_MB, split_file_number
from worldpilot.data.video import remux_videos
from worldpilot.fileio import atomic_write


def consolidate(w) -> None:
    """Merge the files of writer `w` (a `LeRobotWriter` that has just flushed) and commit its metadata."""
    kinds = ["data", *w.video_keys]
    plans = {}
    for kind in kinds:
        prefix = "data" if kind == "data" else f"videos/{kind}"
        files = sorted({e[f"{prefix}/chunk_index"] * CHUNKS_SIZE + e[f"{prefix}/file_index"] for e in w.episodes})
        limit = (DATA_FILES_SIZE_IN_MB if kind == "data" else VIDEO_FILES_SIZE_IN_MB) * 2**20
        groups, size = [], 0
        for f in files:
            s = w._path(kind, f).stat().st_size
            if not groups or size + s > limit:
                groups.append([])
                size = 0
            groups[-1].append(f)
            size += s
        if groups != [[i] for i in range(len(groups))]:
            plans[kind] = (prefix, groups, max(files) + 1)
    if not plans:
        return
    # 1. merged files under fresh numbers, then commit: the old files are still intact until it lands
    for kind, (prefix, groups, temp0) in plans.items():
        for g, members in enumerate(groups):
            offsets = _merge(w, kind, members, w._path(kind, temp0 + g))
            for e in w.episodes:
                old = e[f"{prefix}/chunk_index"] * CHUNKS_SIZE + e[f"{prefix}/file_index"]
                if old in members:
                    e[f"{prefix}/chunk_index"], e[f"{prefix}/file_index"] = split_file_number(temp0 + g)
                    if kind != "data":
                        e[f"{prefix}/from_timestamp"] += offsets[members.index(old)]
                        e[f"{prefix}/to_timestamp"] += offsets[members.index(old)]
    w._commit()
    w._remove_unreferenced()
    # 2. give the merged files the low numbers (a hard link, so both names are valid meanwhile)
    for kind, (prefix, groups, temp0) in plans.items():
        for g in range(len(groups)):
            src, dst = w._path(kind, temp0 + g), w._path(kind, g)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.link(src, dst)
            for e in w.episodes:
                if e[f"{prefix}/chunk_index"] * CHUNKS_SIZE + e[f"{prefix}/file_index"] == temp0 + g:
                    e[f"{prefix}/chunk_index"], e[f"{prefix}/file_index"] = split_file_number(g)
    w._commit()
    w._remove_unreferenced()


def _merge(w, kind: str, members: list[int], out: Path) -> list[float]:
    """Concatenate files `members` of `kind` into `out`; returns each member's start time (videos)."""
    paths = [w._path(kind, m) for m in members]
    if kind == "data":
        table = pa.concat_tables([pq.ParquetFile(p).read() for p in paths])
        atomic_write(out, lambda p: pq.write_table(table, p, compression="snappy"))
        return [0.0] * len(members)
    prefix = f"videos/{kind}"
    frames = [sum(e["length"] for e in w.episodes
                  if e[f"{prefix}/chunk_index"] * CHUNKS_SIZE + e[f"{prefix}/file_index"] == m) for m in members]
    starts = list(np.cumsum([0, *frames[:-1]]) / w.info["fps"])
    atomic_write(out, lambda p: remux_videos(paths, starts, p))
    return [float(s) for s in starts]
