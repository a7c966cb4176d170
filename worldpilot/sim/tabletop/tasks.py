"""The task suite: specs, training instruction templates, per-seed scene sampling and success predicates.

Every task uses the same kind of scene (four objects, two plates, the open box and the drawer), so only the
instruction says what to do. Distractors resemble the target: the same colour in the other shape and the same
shape in another colour. Place tasks count only after release: the object rests at the goal, the fingers are
open and off it, and the fingertips are above it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from worldpilot.sim.tabletop import scene as S

REGION_X = (-0.16, 0.18)  # where object / plate / box centres are sampled (table frame, metres)
REGION_Y = (-0.28, 0.07)
DISPLACED_X = (-0.22, 0.22)  # layout axis: targets pushed toward the region's edges
DISPLACED_Y = (-0.34, 0.08)
FOOTPRINT = {"object": 0.04, "plate": 0.05, "container": 0.085}
GAP = 0.015
PUSH_DISTANCE = 0.08  # success threshold; the expert pushes 0.12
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


@dataclass
class Episode:
    """A sampled scene: what is on the table, where, and what the instruction refers to."""

    task: str
    objects: dict[str, tuple[float, float, float]]  # name -> (x, y, yaw) for objects on the table
    plates: dict[str, tuple[float, float]]  # colour -> (x, y)
    container: tuple[float, float]
    housing: tuple[float, float]
    drawer_q: float
    target: str | None = None  # object name, e.g. "red_block"
    goal: str | None = None  # plate colour (pick_place) or base object (stack)
    direction: str | None = None  # "left" / "right" (push)
    template: int = 0
    fields: dict[str, str] = field(default_factory=dict)

    @property
    def instruction(self) -> str:
        return TASKS[self.task].templates[self.template].format(**self.fields)


def describe(name: str) -> str:
    """'red_block' -> 'red block'."""
    return name.replace("_", " ")


class _Packer:
    """Rejection sampling of non-overlapping circular footprints."""

    def __init__(self, rng: np.random.Generator, gap: float = GAP):
        self.rng, self.gap = rng, gap
        self.placed: list[tuple[float, float, float]] = []
        self.corridors: list[tuple[np.ndarray, np.ndarray, float]] = []  # keep-out segments (push paths)

    def free(self, x: float, y: float, r: float) -> bool:
        for px, py, pr in self.placed:
            if (x - px) ** 2 + (y - py) ** 2 < (r + pr + self.gap) ** 2:
                return False
        for a, b, w in self.corridors:
            p = np.array([x, y])
            t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
            if np.linalg.norm(p - (a + t * (b - a))) < r + w:
                return False
        return True

    def place(self, r: float, xr=REGION_X, yr=REGION_Y, tries: int = 300) -> tuple[float, float] | None:
        for _ in range(tries):
            x, y = self.rng.uniform(xr[0], xr[1]), self.rng.uniform(yr[0], yr[1])
            if self.free(x, y, r):
                self.placed.append((x, y, r))
                return float(x), float(y)
        return None


def _pick_objects(task: str, rng: np.random.Generator, n_extra: int) -> tuple[list[str], str, str | None]:
    """Target first, then look-alike distractors, then random fill; returns (names, target, base)."""
    colors, shapes = list(S.COLORS), list(S.SHAPES)
    color, shape = colors[rng.integers(len(colors))], shapes[rng.integers(len(shapes))]
    target = f"{color}_{shape}"
    other_shape = shapes[1 - shapes.index(shape)]
    others = [c for c in colors if c != color]
    rng.shuffle(others)
    names = [target, f"{color}_{other_shape}", f"{others[0]}_{shape}"]
    base = None
    if task == "stack":
        base = f"{others[1]}_block"
        names.append(base)
    pool = [n for n in S.object_names() if n not in names]
    rng.shuffle(pool)
    names += pool[: max(0, 4 - len(names)) + n_extra]
    return names, target, base


def sample_episode(task: str, seed_rng: np.random.Generator, extra_distractors: int = 0,
                   displaced: bool = False) -> Episode:
    """Sample a scene for `task`; `extra_distractors` / `displaced` implement the layout axis."""
    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; choose from {sorted(TASKS)}")
    for _attempt in range(50):
        ep = _try_sample(task, seed_rng, extra_distractors, displaced)
        if ep is not None:
            return ep
    raise RuntimeError(f"could not lay out a scene for {task}")


def _try_sample(task: str, rng: np.random.Generator, n_extra: int, displaced: bool) -> Episode | None:
    names, target, base = _pick_objects(task, rng, n_extra)
    pk = _Packer(rng)
    housing = (float(rng.uniform(0.155, 0.185)), float(rng.uniform(0.225, 0.24)))
    drawer_q = 0.0
    if task == "close_drawer":
        drawer_q = float(rng.uniform(0.11, 0.15))
    elif task not in ("open_drawer", "drawer_place") and rng.random() < 0.35:
        drawer_q = float(rng.uniform(0.08, 0.15))  # an open drawer alone must not tell the task
    tr = (DISPLACED_X, DISPLACED_Y) if displaced else (REGION_X, REGION_Y)
    objects: dict[str, tuple[float, float, float]] = {}
    direction = None
    # The target (and for push its corridor) goes first so the constraint can always be met.
    if task == "push":
        direction = "left" if rng.random() < 0.5 else "right"
        d = 1.0 if direction == "left" else -1.0
        yr = (tr[1][0], REGION_Y[1] - PUSH_TRAVEL - 0.02) if d > 0 else (REGION_Y[0] + PUSH_TRAVEL, tr[1][1])
        xy = pk.place(FOOTPRINT["object"], tr[0], yr)
        if xy is None:
            return None
        a = np.array([xy[0], xy[1] - d * 0.07])
        b = np.array([xy[0], xy[1] + d * (PUSH_TRAVEL + 0.04)])
        pk.corridors.append((a, b, 0.035))
    else:
        xy = pk.place(FOOTPRINT["object"], *tr)
        if xy is None:
            return None
    objects[target] = (*xy, _yaw(rng, target))
    container = pk.place(FOOTPRINT["container"])
    if container is None:
        return None
    plate_colors = list(S.COLORS)
    rng.shuffle(plate_colors)
    plates: dict[str, tuple[float, float]] = {}
    n_plates = 2 + (1 if n_extra >= 3 else 0)
    for c in plate_colors[:n_plates]:
        p = pk.place(FOOTPRINT["plate"], *(tr if (displaced and task == "pick_place" and not plates) else
                                           (REGION_X, REGION_Y)))
        if p is None:
            return None
        plates[c] = p
    for n in names[1:]:
        xr, yr = (DISPLACED_X, DISPLACED_Y) if n_extra else (REGION_X, REGION_Y)
        p = pk.place(FOOTPRINT["object"], xr, yr)
        if p is None:
            if names.index(n) >= 4:  # an added distractor that does not fit is dropped
                continue
            return None
        objects[n] = (*p, _yaw(rng, n))
    goal = None
    fields = {"obj": describe(target)}
    if task == "pick_place":
        goal = next(iter(plates))
        fields["plate"] = goal
    elif task == "stack":
        goal = base
        fields["base"] = describe(base)
    elif task == "push":
        fields["dir"] = direction
    if task in ("open_drawer", "close_drawer"):
        target, fields = None, {}
    template = int(rng.integers(len(TASKS[task].templates)))
    return Episode(task, objects, plates, container, housing, drawer_q, target, goal, direction, template, fields)


def _yaw(rng: np.random.Generator, name: str) -> float:
    return float(rng.uniform(-np.pi / 6, np.pi / 6)) if name.endswith("block") else float(rng.uniform(-np.pi, np.pi))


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
