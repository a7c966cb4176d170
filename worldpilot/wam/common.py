"""What both embedded WAM kinds share: the checkpoint format name, its error, and the per-frame noise seed."""

from __future__ import annotations

from worldpilot.errors import UserError

FORMAT = "worldpilot-wam/1"  # wam.json's "format", whatever the kind


class WamCheckpointError(UserError, RuntimeError):
    pass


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
