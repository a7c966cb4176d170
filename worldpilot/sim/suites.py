"""The benchmark suites `worldpilot collect` / `eval` / `demo` run on, behind one interface.

`get_suite(name)` -> a `Suite`: its task names (the default set and every valid one), env and expert
factories, state / action names, control rate and LeRobot robot_type. Each suite's modules are imported on
first use (Metaworld and LIBERO pull in their own packages; LIBERO's simulator only when an env is built).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

SUITE_NAMES = ("tabletop", "metaworld", "libero", "libero-plus")


@dataclass(frozen=True)
class Suite:
    name: str
    default_tasks: tuple[str, ...]
    all_tasks: tuple[str, ...]
    make_env: Callable  # (task, image_size=64, perturbation=None, randomize=None) -> env
    make_expert: Callable  # (env, noise=0.0, seed=0) -> expert with reset(), act(obs), act_pair(obs)
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    fps: int
    robot_type: str
    # an env costs seconds to build and ~1 GB (LIBERO: robosuite's model, 140 MB of textures, a large data arena):
    # eval runs a worker's episodes grouped by task and keeps few idle envs
    heavy_envs: bool = False
    # what `collect` builds its envs with, beyond the evaluation's (the training side of a split pool): LIBERO's
    # demonstrations start from scenes its placement sampler draws, not from the benchmark's initial states
    train_env: dict = field(default_factory=dict)

    def check_tasks(self, tasks) -> list[str]:
        """`tasks` as a list, or a ValueError naming the unknown ones and the valid ones."""
        tasks = list(tasks)
        unknown = [t for t in tasks if t not in self.all_tasks]
        if unknown or not tasks:
            raise ValueError(f"tasks: unknown {self.name} tasks {unknown}; choose from {list(self.all_tasks)}")
        return tasks


def _tabletop() -> Suite:
    from worldpilot.sim.tabletop import ACTION_NAMES, STATE_NAMES, TASKS, TabletopEnv, make_expert

    return Suite("tabletop", tuple(TASKS), tuple(TASKS), TabletopEnv, make_expert, tuple(STATE_NAMES),
                 tuple(ACTION_NAMES), TabletopEnv.metadata["render_fps"], "worldpilot_tabletop")


def _metaworld() -> Suite:
    from worldpilot.sim.metaworld import ACTION_NAMES, ALL_TASKS, MT10, STATE_NAMES, MetaworldEnv, make_expert

    return Suite("metaworld", MT10, ALL_TASKS, MetaworldEnv, make_expert, STATE_NAMES, ACTION_NAMES,
                 MetaworldEnv.metadata["render_fps"], "metaworld_sawyer")


def _libero() -> Suite:
    from worldpilot.sim.libero import ACTION_NAMES, ALL_TASKS, DEFAULT_TASKS, STATE_NAMES, LiberoEnv, make_expert

    return Suite("libero", DEFAULT_TASKS, ALL_TASKS, LiberoEnv, make_expert, STATE_NAMES, ACTION_NAMES,
                 LiberoEnv.metadata["render_fps"], "panda", heavy_envs=True, train_env={"starts": "sampled"})


def _libero_plus() -> Suite:
    """LIBERO-Plus's released instances (worldpilot/sim/libero/plus.py): LIBERO's envs, every LIBERO task; an
    evaluation's episodes carry their instance (eval --suite libero-plus --libero-plus-root DIR)."""
    from dataclasses import replace

    lib = _libero()
    return replace(lib, name="libero-plus", default_tasks=lib.all_tasks, train_env={})  # the instances' own states


_BUILDERS = {"tabletop": _tabletop, "metaworld": _metaworld, "libero": _libero, "libero-plus": _libero_plus}
_CACHE: dict[str, Suite] = {}


def get_suite(name: str) -> Suite:
    if name not in _BUILDERS:
        raise ValueError(f"suite: expected one of {list(SUITE_NAMES)}, found {name!r}")
    if name not in _CACHE:
        _CACHE[name] = _BUILDERS[name]()
    return _CACHE[name]
