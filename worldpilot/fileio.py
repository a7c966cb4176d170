"""Small file helpers shared by every artifact writer and reader: a streaming sha256, the one atomic write
(`atomic_write`, `write_json` on top of it, and `atomic_dir` for a directory) and the one reader of a JSON manifest with a format check."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def matches_sha256(path: str | Path, digest: str) -> bool:
    """Whether `path` exists and its sha256 is `digest` (the check a manifest's `files` entry asks for)."""
    return Path(path).is_file() and sha256_file(path) == digest


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Run `write(tmp)` on a per-process temporary name beside `path`, fsync it, then move it into place: readers
    see the old file or the new one, never half of one, and concurrent writers never share a temporary file.

    The temporary name keeps `path`'s suffix (`x.tmp<pid>.npz` for `x.npz`): numpy and PyAV pick the format
    from it. Leftovers of a killed writer match `*.tmp*`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_dir(path: str | Path, write: Callable[[Path], object]) -> Path:
    """`atomic_write` for a directory: `write(tmp)` fills `path.tmp` (emptied first), which then replaces `path`. A
    crash leaves the old directory or the new one plus, at worst, the `.tmp` one, never half of `path`."""
    import shutil

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    write(tmp)
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)
    return path


def write_json(path: str | Path, obj, indent: int = 2) -> Path:
    """`obj` as indented JSON with a final newline, written atomically."""
    text = json.dumps(obj, indent=indent) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def read_format_json(path: str | Path, fmt: str, error: type[Exception], missing_hint: str = "",
                     version: int | None = None, required: Sequence[str] = ()) -> dict:
    """A JSON manifest that must exist, hold an object with {"format": fmt} (and {"version": version} when given)
    and the `required` fields; `error` says which file and what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: missing{f' ({missing_hint})' if missing_hint else ''}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise error(f"{path}: format {found!r}, expected {fmt!r}")
    if version is not None and meta.get("version") != version:
        raise error(f"{path}: format {fmt!r} version {meta.get('version')!r}, expected {version!r}")
    missing = [f for f in required if f not in meta]
    if missing:
        raise error(f"{path}: missing field{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}")
    return meta
