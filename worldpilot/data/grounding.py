"""Reading a grounding set: the labelled scenes an image-language encoder is pretrained on.

The set is made on the simulator's side (`worldpilot grounding-set`, worldpilot/sim/grounding.py, which documents
the files) and read here as data, so that training (`worldpilot pretrain-encoder`) imports nothing from the
simulator. Every shard's sha256 is checked against the manifest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from worldpilot.errors import UserError
from worldpilot.fileio import matches_sha256, read_format_json

FORMAT = "worldpilot-grounding/4"


class GroundingError(UserError, RuntimeError):
    """A grounding set that is missing, unfinished, damaged or made with other settings; the message names it."""


def read_grounding_manifest(directory: str | Path) -> dict:
    """DIR/grounding.json of a finished set (every scene written)."""
    mpath = Path(directory) / "grounding.json"
    manifest = read_format_json(mpath, FORMAT, GroundingError, "make it with `worldpilot grounding-set`")
    want = manifest["settings"]["scenes"]
    if sum(s["scenes"] for s in manifest["shards"]) != want:
        raise GroundingError(f"{mpath}: {sum(s['scenes'] for s in manifest['shards'])} of {want} scenes written; "
                             "re-run the same command to finish it")
    return manifest


def grounding_state_width(directory: str | Path) -> int:
    """The width of the proprio state the set's scenes store (its suite's), read from its first shard."""
    manifest = read_grounding_manifest(directory)
    with np.load(Path(directory) / manifest["shards"][0]["file"]) as z:
        return int(z["state"].shape[1])


def load_grounding_set(directory: str | Path) -> dict[str, np.ndarray]:
    """All shards of a finished grounding set, concatenated; every shard's hash is checked."""
    directory = Path(directory)
    manifest = read_grounding_manifest(directory)
    parts = []
    for s in manifest["shards"]:
        path = directory / s["file"]
        if not matches_sha256(path, s["sha256"]):
            raise GroundingError(f"{path}: missing or its sha256 differs from {directory / 'grounding.json'}; "
                                 "delete it and re-run")
        with np.load(path) as z:
            parts.append({k: z[k] for k in z.files})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
