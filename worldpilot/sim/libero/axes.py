"""The two mechanisms of `--suite libero`'s seeded axes: LIBERO-Plus's official ones (the default) or this project's.

`LiberoEnv(axes="official")` builds camera, robot, noise and layout shifts with the benchmark's own mechanisms
(`plus.py`, `plus_noise.py`: its camera formula, its 500 robot variants, its five noise kernels, its region-centre
shifts), their magnitude drawn from the seeded `Perturbation(axis, level, seed)` by the mapping below (docs/libero.md,
"Perturbation axes"); `axes="worldpilot"` keeps the project's earlier mechanisms (`env.py`'s `_edit_start`,
`Perturbation.params`), with which docs/libero.md's LIBERO figures were measured. Language, light and background
are the same in both (they need the benchmark's rewrites or its asset archive).

The benchmark's difficulty labels are not magnitude bands (its level-1 instances already reach 72 deg of azimuth);
ours are: level L draws inside a band of the official range that grows with L.

- camera: the seed picks one of the benchmark's four families, each instance varying one, as its released ones do;
  the view (H, V, S, ER, EV) goes through `plus.camera_pose` on LIBERO's own agentview camera:
  azimuth                 |H| in [15 (L-1) + 1, 15 L] deg (level 1 from 4, the benchmark's least), either sign
  azimuth + elevation     the same |H| (level 1 from 1) with V = 15, as every released instance of the family has
  distance                S in [115, 132] at level 1, then (115 + 17 (L-1), 115 + 17 L]: x1.15 to x2.0
  orientation             ER and EV even, nonzero, either sign: one of them +-2 L deg, the other +-2 .. +-2 L
- robot: variant I drawn from (100 (L-1), 100 L], so the joint offset is 0.1 L rad (`plus.robot_init_qpos`)
- noise: one of the five kernel families, chosen by the seed, at severity 2 L - 1 or 2 L (`_noise_N`,
  N = 10 family + severity; `plus_noise.corrupt`)
- layout: the added distractors as before (the asset-free analogue of the benchmark's `_add_` instances), then every
  object moved by up to 3 L cm (at least half of it), as `_levelL_sampleM` moves its region centres by up to 3L cm
"""

from __future__ import annotations

import numpy as np

from worldpilot.errors import UserError
from worldpilot.sim.libero import plus_noise

STYLES = ("official", "worldpilot")
DEFAULT_STYLE = "official"
OFFICIAL_AXES = ("camera", "robot", "noise", "layout")  # the others are the same in both styles
CAMERA_FAMILIES = ("azimuth", "azimuth_elevation", "distance", "orientation")
AZIMUTH_STEP_DEG = 15  # |H| band per level; the benchmark's |H| <= 75
AZIMUTH_MIN_DEG = {"azimuth": 4, "azimuth_elevation": 1}  # the least |H| the released instances of each family have
ELEVATION_DEG = 15  # V of every released azimuth + elevation instance
DISTANCE = (115, 17)  # S band per level: [115 + 17 (L-1), 115 + 17 L]; the benchmark's S is 115..200
ORIENTATION_STEP_DEG = 2  # the benchmark's ER / EV are +-2, 4, .. 10
ROBOT_BLOCK = 100  # robot variants per level: 0.1 ceil(I / 100) rad
LAYOUT_SHIFT_M = 0.03  # layout: up to 3 L cm, the benchmark's region-centre shift
_STREAM = 17  # the official draws' stream of `Perturbation._rng` (the worldpilot style draws `params` from another)


def check_style(style, field: str = "axes") -> str:
    """`style` when it is one of STYLES, else a UserError naming `field` (a flag, e.g. --libero-axes)."""
    if style not in STYLES:
        raise UserError(f"{field}: expected one of {list(STYLES)} (the official LIBERO-Plus mechanisms, or this "
                        f"project's earlier ones), found {style!r}")
    return style


def style_for(suite: str, style: str | None, field: str = "--libero-axes") -> str | None:
    """The style a command on `suite` runs its seeded axes with: `style` or the default on suite libero, None on
    the others (whose axes have one style; a style given there is a UserError naming `field`)."""
    if suite == "libero":
        return check_style(DEFAULT_STYLE if style is None else style, field)
    if style is not None:
        raise UserError(f"{field}: only --suite libero's seeded axes have two styles (libero-plus runs the "
                        f"benchmark's own instances); expected it unset with --suite {suite}, found {style!r}")
    return None


def _sign(rng: np.random.Generator) -> int:
    return 1 if rng.random() < 0.5 else -1


def camera_view(rng: np.random.Generator, level: int) -> tuple[str, tuple[int, int, int, int, int]]:
    """(family, the benchmark's view (H, V, S, ER, EV)) of a seeded camera perturbation at `level` (module doc)."""
    family = CAMERA_FAMILIES[int(rng.integers(len(CAMERA_FAMILIES)))]
    if family in AZIMUTH_MIN_DEG:
        lo = max(AZIMUTH_MIN_DEG[family], AZIMUTH_STEP_DEG * (level - 1) + 1)
        h = _sign(rng) * int(rng.integers(lo, AZIMUTH_STEP_DEG * level + 1))
        return family, (h, ELEVATION_DEG if family == "azimuth_elevation" else 0, 100, 0, 0)
    if family == "distance":
        base, step = DISTANCE
        lo = base + step * (level - 1) + (level > 1)
        return family, (0, 0, int(rng.integers(lo, base + step * level + 1)), 0, 0)
    big = ORIENTATION_STEP_DEG * level
    small = ORIENTATION_STEP_DEG * int(rng.integers(1, level + 1))
    er, ev = (big, small) if rng.random() < 0.5 else (small, big)
    return family, (0, 0, 100, _sign(rng) * er, _sign(rng) * ev)


def official(p) -> dict:
    """The official mechanism's parameters of the seeded perturbation `p` (a `Perturbation`): {"family", "view"}
    (camera), {"variant"} (robot), {"noise", "family", "severity"} (noise), {"max_shift"} (layout, metres); {} for
    the other axes and for an inactive `p`. Drawn from (axis, level, seed) alone."""
    if p is None or not p.active or p.axis not in OFFICIAL_AXES:
        return {}
    rng, lv = p._rng(_STREAM), int(p.level)
    if p.axis == "camera":
        family, view = camera_view(rng, lv)
        return {"family": family, "view": view}
    if p.axis == "robot":
        return {"variant": ROBOT_BLOCK * (lv - 1) + 1 + int(rng.integers(ROBOT_BLOCK))}
    if p.axis == "noise":
        family = int(rng.integers(len(plus_noise.FAMILIES)))
        severity = 2 * lv - 1 + int(rng.integers(2))
        return {"noise": 10 * family + severity, "family": plus_noise.FAMILIES[family], "severity": severity}
    return {"max_shift": LAYOUT_SHIFT_M * lv}
