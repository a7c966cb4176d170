"""Small file helpers shared by every artifact writer: a streaming sha256 and an atomic JSON write."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_json(path: str | Path, obj) -> None:
    """Write to a per-process temporary name, fsync, then move into place: readers see the old or the new file."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_format_json(path: str | Path, fmt: str, error: type[Exception], missing_hint: str = "") -> dict:
    """A JSON manifest that must exist and carry {"format": fmt}; `error` names the file and what is wrong."""
    path = Path(path)
    if not path.exists():
        raise error(f"{path}: missing{f' ({missing_hint})' if missing_hint else ''}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise error(f"{path}: format {found!r}, expected {fmt!r}")
    return meta
