"""What both embedded WAM kinds share: the checkpoint format name, its error, the per-frame noise seed, and how a
`--wam` value names a server (`ws://HOST:PORT`, wam/remote.py; `cosmos-bridge://HOST:PORT`, the release's Cosmos
server, wam/cosmos_bridge.py) rather than a directory."""

from __future__ import annotations

import argparse

from worldpilot.errors import UserError

FORMAT = "worldpilot-wam/1"  # wam.json's "format", whatever the kind


class WamCheckpointError(UserError, RuntimeError):
    pass


REMOTE_SCHEMES = ("ws://", "wss://", "cosmos-bridge://")


# what a --wam value may be, in every command that takes one (`wam_ref` checks it)
WAM_HELP = ("a WAM directory (`worldpilot train-wam`, or a shipped one), ws://HOST:PORT of `worldpilot serve-wam`, or "
            "cosmos-bridge://HOST:PORT[?options] of the release's Cosmos server (docs/wam.md)")


def wam_ref(text: str) -> str:
    """A --wam value as the command line gives it, checked: a WAM directory's path or a server's address (ws://,
    wss://, cosmos-bridge://); an address of another scheme is refused naming what was expected."""
    if "://" in text and not text.startswith(REMOTE_SCHEMES):
        raise argparse.ArgumentTypeError(f"expected a WAM directory, ws://HOST:PORT, wss://HOST:PORT or "
                                         f"cosmos-bridge://HOST:PORT, found {text!r}")
    return text


def is_remote(location) -> bool:
    """Whether a --wam value is a server's address (`worldpilot serve-wam`, or the release's Cosmos server) rather
    than a directory."""
    return isinstance(location, str) and location.startswith(REMOTE_SCHEMES)


def wam_location(location) -> str:
    """What a run records as its WAM: a directory resolved to an absolute path, a server address as given (a
    cosmos-bridge address's `?stats=` path made absolute, so the record works from any directory)."""
    from pathlib import Path

    location = str(location)
    if location.startswith("cosmos-bridge://"):
        from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

        parts = urlsplit(location)
        query = [(k, str(Path(v).resolve()) if k == "stats" and v else v) for k, v in parse_qsl(parts.query, True)]
        return urlunsplit(parts._replace(query=urlencode(query, safe="/:,")))
    return location if is_remote(location) else str(Path(location).resolve())


def recorded_wam(record: dict):
    """The WAM reference a checkpoint's extra or a prior cache's manifest records: its `wam` (a directory or a
    server's address), or `wam_dir`, the key records were written with before that name held addresses too."""
    return record.get("wam", record.get("wam_dir"))


def config_from_dict(cls, d: dict):
    """A frozen config dataclass from its JSON dict, refusing keys it does not know (named, with the known ones)."""
    import dataclasses

    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)} (known: {sorted(known)})")
    return cls(**d)


def noise_seed(seed: int, index: int) -> int:
    """The per-frame noise seed shared by precompute and online inference (so both give the same prior)."""
    return (int(seed) * 1_000_003 + int(index)) % (2**63 - 1)
