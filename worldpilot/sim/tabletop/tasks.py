"""The task suite: specs, training instruction templates and success predicates.

Every task uses the same kind of scene (see `layout.py`), so only the instruction says what to do. Place tasks
count only after release: the object rests at the goal, the fingers are open and off it, and the fingertips
are above it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from worldpilot.sim.tabletop import scene as S

PUSH_DISTANCE = 0.08  # success threshold; the expert pushes PUSH_TRAVEL
PUSH_TRAVEL = 0.12


@dataclass(frozen=True)
class TaskSpec:
    """One task of the suite; `templates` are the training instructions ({obj}, {plate}, {base}, {dir})."""

    name: str
    max_steps: int
    templates: tuple[str, ...]
    description: str


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec("pick_place", 120, ("put the {obj} on the {plate} plate", "place the {obj} on the {plate} plate"),
                 "pick the named object and release it on the named plate"),
        TaskSpec("place_in_container", 120, ("put the {obj} in the box", "place the {obj} into the box"),
                 "pick the named object and release it inside the open box"),
        TaskSpec("push", 80, ("push the {obj} to the {dir}", "slide the {obj} to the {dir}"),
                 "push the named object >= 8 cm toward the robot's left (+y) or right (-y) without lifting it"),
        TaskSpec("stack", 120, ("stack the {obj} on the {base}", "put the {obj} on top of the {base}"),
                 "pick the named object and release it on top of the named block"),
        TaskSpec("open_drawer", 80, ("open the drawer", "pull the drawer open"),
                 "hook the handle and pull the drawer out >= 10 cm"),
        TaskSpec("close_drawer", 60, ("close the drawer", "push the drawer shut"),
                 "push an open drawer closed (<= 1 cm)"),
        TaskSpec("drawer_place", 200, ("open the drawer and put the {obj} in it",
                                       "open the drawer then place the {obj} inside"),
                 "multi-step: open the drawer, then pick the named object and release it in the drawer"),
    )
}
TRAIN_INSTRUCTIONS: dict[str, tuple[str, ...]] = {name: spec.templates for name, spec in TASKS.items()}


# --- success predicates -----------------------------------------------------------------------------------------
# Each takes the env (for its privileged accessors) and returns a bool.


def _released(env, name: str) -> bool:
    """Fingers open (command and opening), not touching the object, fingertips above its top."""
    pos = env.object_pos(name)
    return (
        not env.gripper_closed
        and env.finger_gap > 2 * S.OBJECT_HALF + 0.004
        and not env.touching(name)
        and env.tcp[2] > pos[2] + S.OBJECT_HALF + 0.015
    )


def _on_plate(env, name: str, color: str) -> bool:
    p, c = env.object_pos(name), env.plate_pos(color)
    z_rest = 2 * S.PLATE_HALF_H + S.OBJECT_HALF
    return bool(np.hypot(*(p[:2] - c[:2])) < S.PLATE_RADIUS - 0.005 and abs(p[2] - z_rest) < 0.008)


def _in_container(env, name: str) -> bool:
    p, c = env.object_pos(name), env.container_pos()
    return bool(np.all(np.abs(p[:2] - c[:2]) < S.BOX_INNER) and p[2] < S.BOX_HEIGHT)


def _stacked(env, top: str, base: str) -> bool:
    p, b = env.object_pos(top), env.object_pos(base)
    dz = p[2] - b[2]
    return bool(np.hypot(*(p[:2] - b[:2])) < 0.02 and 2 * S.OBJECT_HALF - 0.006 < dz < 2 * S.OBJECT_HALF + 0.01)


def _in_drawer(env, name: str) -> bool:
    p, t = env.object_pos(name), env.drawer_pos()
    return bool(abs(p[0] - t[0]) < S.TRAY_IN_X and abs(p[1] - t[1]) < S.TRAY_IN_Y and p[2] < S.TRAY_TOP)


def _pushed(env) -> bool:
    ep = env.episode
    p, p0 = env.object_pos(ep.target), env.initial_object_pos(ep.target)
    d = 1.0 if ep.direction == "left" else -1.0
    return bool(
        d * (p[1] - p0[1]) >= PUSH_DISTANCE
        and abs(p[0] - p0[0]) < 0.06
        and p[2] < S.OBJECT_HALF + 0.01
        and not env.touching(ep.target)
    )


SUCCESS: dict[str, Callable] = {
    "pick_place": lambda env: _on_plate(env, env.episode.target, env.episode.goal) and _released(env, env.episode.target),
    "place_in_container": lambda env: _in_container(env, env.episode.target) and _released(env, env.episode.target),
    "push": _pushed,
    "stack": lambda env: _stacked(env, env.episode.target, env.episode.goal) and _released(env, env.episode.target),
    "open_drawer": lambda env: env.drawer_q >= 0.10,
    "close_drawer": lambda env: env.drawer_q <= 0.01,
    "drawer_place": lambda env: _in_drawer(env, env.episode.target) and _released(env, env.episode.target),
}
