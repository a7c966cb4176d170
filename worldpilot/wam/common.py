"""What both embedded WAM kinds share: the checkpoint format name, its error, the per-frame noise seed, and how a
`--wam` value names a server (`ws://HOST:PORT`, wam/remote.py) rather than a directory."""

from __future__ import annotations

from worldpilot.errors import UserError

FORMAT = "worldpilot-wam/1"  # wam.json's "format", whatever the kind


class WamCheckpointError(UserError, RuntimeError):
    pass


def is_remote(location) -> bool:
    """Whether a --wam value is a `worldpilot serve-wam` address rather than a directory."""
    return isinstance(location, str) and location.startswith(("ws://", "wss://"))


def wam_location(location) -> str:
    """What a run records as its WAM: a directory resolved to an absolute path, a server address as given."""
    from pathlib import Path

    return str(location) if is_remote(str(location)) else str(Path(location).resolve())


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
