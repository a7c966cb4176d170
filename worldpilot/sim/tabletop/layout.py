"""Per-seed scene sampling: which objects are on the table, where, and what the instruction refers to.

A scene holds four objects, two plates, the open box and the drawer. Distractors resemble the target (the same
colour in the other shape, the same shape in another colour), so the instruction decides the task. The layout
axis edits a sampled scene rather than drawing a new one: it adds pooled objects (and a plate) around the
unchanged scene and moves the target (and goal) outside the region training scenes use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from worldpilot.sim.tabletop import scene as S
from worldpilot.sim.tabletop.tasks import PUSH_TRAVEL, TASKS

REGION_X = (-0.16, 0.18)  # where object / plate / box centres are sampled (table frame, metres)
REGION_Y = (-0.28, 0.07)
WIDE_X = (-0.24, 0.24)  # layout axis: extra distractors anywhere here, displaced targets here but off REGION
WIDE_Y = (-0.36, 0.08)
HOUSING_X, HOUSING_Y = (0.155, 0.185), (0.225, 0.24)
HOUSING_WIDE_X, HOUSING_WIDE_Y = (0.08, 0.24), (0.215, 0.3)
FOOTPRINT = {"object": 0.04, "plate": 0.05, "container": 0.085}
GAP = 0.015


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
    # the layout axis's additions, recoloured to an evaluation-only colour (scene.EVAL_COLORS): object name or
    # "plate_<colour>" -> EVAL_COLORS key; empty in every training scene
    eval_colors: dict[str, str] = field(default_factory=dict)

    @property
    def instruction(self) -> str:
        return TASKS[self.task].templates[self.template].format(**self.fields)


def describe(name: str) -> str:
    """'red_block' -> 'red block'."""
    return name.replace("_", " ")


def _in_region(x: float, y: float) -> bool:
    return REGION_X[0] <= x <= REGION_X[1] and REGION_Y[0] <= y <= REGION_Y[1]


class _Packer:
    """Rejection sampling of non-overlapping circular footprints, with keep-out corridors (push paths)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.placed: list[tuple[float, float, float]] = []
        self.corridors: list[tuple[np.ndarray, np.ndarray, float]] = []

    def free(self, x: float, y: float, r: float) -> bool:
        for px, py, pr in self.placed:
            if (x - px) ** 2 + (y - py) ** 2 < (r + pr + GAP) ** 2:
                return False
        p = np.array([x, y])
        for a, b, w in self.corridors:
            t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
            if np.linalg.norm(p - (a + t * (b - a))) < r + w:
                return False
        return True

    def place(self, r: float, xr=REGION_X, yr=REGION_Y, outside_region: bool = False,
              tries: int = 300) -> tuple[float, float] | None:
        for _ in range(tries):
            x, y = float(self.rng.uniform(*xr)), float(self.rng.uniform(*yr))
            if outside_region and _in_region(x, y):
                continue
            if self.free(x, y, r):
                self.placed.append((x, y, r))
                return x, y
        return None


def _push_y_range(direction: str, yr: tuple[float, float]) -> tuple[float, float]:
    """Start positions from which the push ends inside the region."""
    if direction == "left":
        return yr[0], min(yr[1], REGION_Y[1] - PUSH_TRAVEL - 0.02)
    return max(yr[0], REGION_Y[0] + PUSH_TRAVEL), yr[1]


def _push_corridor(xy, direction: str) -> tuple[np.ndarray, np.ndarray, float]:
    d = 1.0 if direction == "left" else -1.0
    return np.array([xy[0], xy[1] - d * 0.07]), np.array([xy[0], xy[1] + d * (PUSH_TRAVEL + 0.04)]), 0.035


def _corridor_clear(pk: _Packer, xy, direction: str) -> bool:
    """Whether the push path from `xy` misses everything placed before the last item."""
    probe = _Packer(pk.rng)
    probe.corridors.append(_push_corridor(xy, direction))
    return all(probe.free(x, y, r - GAP) for x, y, r in pk.placed[:-1])


def _pick_objects(task: str, rng: np.random.Generator) -> tuple[list[str], str, str | None]:
    """Target first, then look-alike distractors, then random fill to four; returns (names, target, base)."""
    colors, shapes = list(S.COLORS), list(S.SHAPES)
    color, shape = colors[rng.integers(len(colors))], shapes[rng.integers(len(shapes))]
    target = f"{color}_{shape}"
    others = [c for c in colors if c != color]
    rng.shuffle(others)
    names = [target, f"{color}_{shapes[1 - shapes.index(shape)]}", f"{others[0]}_{shape}"]
    base = None
    if task == "stack":
        base = f"{others[1]}_block"
        names.append(base)
    pool = [n for n in S.object_names() if n not in names]
    rng.shuffle(pool)
    return names + pool[: 4 - len(names)], target, base


def _yaw(rng: np.random.Generator, name: str) -> float:
    return float(rng.uniform(-np.pi / 6, np.pi / 6)) if name.endswith("block") else float(rng.uniform(-np.pi, np.pi))


def sample_episode(task: str, rng: np.random.Generator, extra_distractors: int = 0,
                   displaced: bool = False) -> Episode:
    """Sample a scene for `task`; `extra_distractors` / `displaced` apply the layout axis on top of it."""
    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; choose from {sorted(TASKS)}")
    for _attempt in range(50):
        ep = _try_sample(task, rng)
        if ep is not None:
            break
    else:
        raise RuntimeError(f"could not lay out a scene for {task}")
    if extra_distractors or displaced:
        _edit_layout(ep, np.random.default_rng(rng.integers(2**63)), extra_distractors, displaced)
    return ep


def _try_sample(task: str, rng: np.random.Generator) -> Episode | None:
    names, target, base = _pick_objects(task, rng)
    pk = _Packer(rng)
    housing = (float(rng.uniform(*HOUSING_X)), float(rng.uniform(*HOUSING_Y)))
    drawer_q = 0.0
    if task == "close_drawer":
        drawer_q = float(rng.uniform(0.11, 0.15))
    elif task not in ("open_drawer", "drawer_place") and rng.random() < 0.35:
        drawer_q = float(rng.uniform(0.08, 0.15))  # an open drawer alone must not tell the task
    direction = None
    yr = REGION_Y
    if task == "push":  # the target and its corridor go first so the constraint can always be met
        direction = "left" if rng.random() < 0.5 else "right"
        yr = _push_y_range(direction, REGION_Y)
    xy = pk.place(FOOTPRINT["object"], REGION_X, yr)
    if xy is None:
        return None
    if task == "push":
        pk.corridors.append(_push_corridor(xy, direction))
    objects = {target: (*xy, _yaw(rng, target))}
    container = pk.place(FOOTPRINT["container"])
    plate_colors = list(rng.permutation(list(S.COLORS)))
    plates = {str(c): pk.place(FOOTPRINT["plate"]) for c in plate_colors[:2]}
    if container is None or any(p is None for p in plates.values()):
        return None
    for n in names[1:]:
        p = pk.place(FOOTPRINT["object"])
        if p is None:
            return None
        objects[n] = (*p, _yaw(rng, n))
    goal, fields = None, {"obj": describe(target)}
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


def _edit_layout(ep: Episode, rng: np.random.Generator, n_extra: int, displaced: bool) -> None:
    """Layout axis: move the target / goal off the training region, then add distractors (in place)."""
    movers = [ep.target] if ep.target is not None else []
    mover_plates = [ep.goal] if (displaced and ep.task == "pick_place") else []
    if not displaced:
        movers = []
    pk = _Packer(rng)
    for n, (x, y, _) in ep.objects.items():
        if n not in movers:
            pk.placed.append((x, y, FOOTPRINT["object"]))
    for c, (x, y) in ep.plates.items():
        if c not in mover_plates:
            pk.placed.append((x, y, FOOTPRINT["plate"]))
    pk.placed.append((*ep.container, FOOTPRINT["container"]))
    if displaced and ep.task in ("open_drawer", "close_drawer"):
        for _ in range(100):  # no target object: the drawer itself moves
            h = (float(rng.uniform(*HOUSING_WIDE_X)), float(rng.uniform(*HOUSING_WIDE_Y)))
            if not (HOUSING_X[0] <= h[0] <= HOUSING_X[1] and HOUSING_Y[0] <= h[1] <= HOUSING_Y[1]):
                ep.housing = h
                break
    for n in movers:
        yr = _push_y_range(ep.direction, WIDE_Y) if ep.task == "push" else WIDE_Y
        for _ in range(200):
            xy = pk.place(FOOTPRINT["object"], WIDE_X, yr, outside_region=True)
            if xy is None or ep.task != "push" or _corridor_clear(pk, xy, ep.direction):
                break
            pk.placed.pop()  # its push path is blocked; try elsewhere
            xy = None
        if xy is not None:
            ep.objects[n] = (*xy, ep.objects[n][2])
        else:
            pk.placed.append((*ep.objects[n][:2], FOOTPRINT["object"]))
    if ep.task == "push":
        x, y, _ = ep.objects[ep.target]
        pk.corridors.append(_push_corridor((x, y), ep.direction))
    for c in mover_plates:
        xy = pk.place(FOOTPRINT["plate"], WIDE_X, WIDE_Y, outside_region=True, tries=2000)
        if xy is not None:
            ep.plates[c] = xy
    pool = [n for n in S.object_names() if n not in ep.objects]
    rng.shuffle(pool)
    added = []
    for n in pool[:n_extra]:  # a distractor that does not fit is dropped
        xy = pk.place(FOOTPRINT["object"], WIDE_X, WIDE_Y)
        if xy is not None:
            ep.objects[n] = (*xy, _yaw(rng, n))
            added.append(n)
    if n_extra >= 3:
        spare = [c for c in S.COLORS if c not in ep.plates]
        xy = pk.place(FOOTPRINT["plate"], WIDE_X, WIDE_Y)
        if xy is not None:
            c = spare[int(rng.integers(len(spare)))]
            ep.plates[c] = xy
            added.append(f"plate_{c}")
    # drawn last, so the placements above are the ones the layout axis always drew
    colors = list(S.EVAL_COLORS)
    ep.eval_colors = {n: colors[int(rng.integers(len(colors)))] for n in added}
