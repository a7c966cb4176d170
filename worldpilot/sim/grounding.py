"""The grounding set: many labelled tabletop scenes for pretraining the policy's image-language encoder.

A placed-hand scene costs one reset and four renders (two views, RGB and segmentation), about 7 ms; an expert
frame three unrendered control steps and the same four renders: 40,000 scenes took 173 s on two cores (the
demo, 2026-12-16), where 490 demonstrations give 490 scenes. Each scene
gets its instruction and, per view, how many pixels of each grid cell show the *target* (the named object,
or the drawer handle) and the *goal* (plate, box, base block or drawer tray; none for push and the drawer
tasks). Labels come from MuJoCo's segmentation render, so occlusion is exact. Half of each shard places the hand
(open, closed, or carrying the target) mostly close above the target or the goal (see `_scene`), so the encoder
learns to find objects behind and under it, and most precisely where grasps are decided; the other half are
frames of noisy expert episodes, the states a policy actually meets (an object in the fingers, a drawer
half open).

    DIR/grounding.json          {"format", "settings", "shards": [{"file", "scenes", "sha256"}]}
    DIR/shard-XXX.npz           images (n, V, H, W, 3) uint8, heat (n, V, 2, G*G) float16,
                                fine (n, V, 2, F*F) uint8 (the same at F = H / 2: pixels per 2 x 2 block),
                                geometry (n, 14) float32 (see `geometry`), state (n, 8) float32 (the env's
                                proprio state), instruction (n,) str, task (n,) str, has_goal (n,) bool,
                                trajectory (n,) bool (an expert-episode frame, not a placed hand)

The cell heat says roughly where, the fine heat where to a pixel (its centroid is the object's centre in the
image, which the encoder's fine map learns to find); `geometry` says precisely: the target's and the goal's
offsets from the fingertips and their positions in the world frame (decimetres), and the grasp yaw of the target
(sin 4θ, cos 4θ: a block looks the same every 90°; 0 for a cylinder, as the experts grasp it). The positions come
from the fixed agent view alone; the offsets need the hand, which the policy knows exactly from its state.

Shards are written whole (temporary name, then rename), so a killed run resumes at the first missing shard.
Scene seeds start at 10**9, far from the seeds `collect` and `eval` use.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from worldpilot.data.grounding import FORMAT, GroundingError, load_grounding_set  # noqa: F401 (re-exported)
from worldpilot.fileio import atomic_write, sha256_file, write_json
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.sim.shards import (  # noqa: F401 (the shard constants, re-exported)
    GEOMETRY_DIM,
    SEED_BASE,
    SHARD,
    TRAJ_EVERY,
    TRAJ_NOISE,
    TRAJ_SHARE,
    ShardKinds,
    build_shard,
    expert_frames,
)

GOAL_TASKS = ("pick_place", "place_in_container", "stack", "drawer_place")


def _geoms(env, names: list[str]) -> list[int]:
    return [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]


def target_geoms(env) -> list[int]:
    ep = env.episode
    if ep.target is not None:
        return [env.ids.object_geom[ep.target]]
    return _geoms(env, ["handle_vis"])


def goal_geoms(env) -> list[int]:
    ep, ids, m = env.episode, env.ids, env.model
    if ep.task == "pick_place":
        return [ids.plate_geom[ep.goal]]
    if ep.task == "place_in_container":
        return [g for g in range(m.ngeom) if m.geom_bodyid[g] == ids.container]
    if ep.task == "stack":
        return [ids.object_geom[ep.goal]]
    if ep.task == "drawer_place":
        return _geoms(env, ["tray_vis"])
    return []


def cell_counts(seg: np.ndarray, geoms: list[int], grid: int) -> np.ndarray:
    """(H, W) geom-id image -> pixels of `geoms` per grid cell, (grid*grid,)."""
    m = np.isin(seg, geoms).astype(np.float32)
    s = m.shape[0] // grid
    return m.reshape(grid, s, grid, s).sum((1, 3)).reshape(-1)


def goal_point(env) -> np.ndarray | None:
    """Where the goal is (world frame): the plate, box, base block or drawer tray centre; None without a goal."""
    ep = env.episode
    if ep.task == "pick_place":
        return env.plate_pos(ep.goal)
    if ep.task == "place_in_container":
        return env.container_pos()
    if ep.task == "stack":
        return env.object_pos(ep.goal)
    if ep.task == "drawer_place":
        return env.drawer_pos()
    return None


def geometry(env) -> np.ndarray:
    """(14,) [target - tcp (3), goal - tcp (3), sin 4θ, cos 4θ, target (3), goal (3)]: offsets from the fingertips
    and positions in the world frame, in decimetres (goal zeros if none); the yaw terms are unitless."""
    ep = env.episode
    target = env.object_pos(ep.target) if ep.target is not None else env.handle_pos()
    goal = goal_point(env)
    yaw = env.object_yaw(ep.target) if ep.target is not None and ep.target.endswith("block") else 0.0
    out = np.zeros(GEOMETRY_DIM, np.float32)
    out[:3] = (target - env.tcp) * 10
    out[8:11] = target * 10
    if goal is not None:
        out[3:6] = (goal - env.tcp) * 10
        out[11:14] = goal * 10
    out[6:8] = np.sin(4 * yaw), np.cos(4 * yaw)
    return out


def label_scene(env, grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render both views of the env's current state: images (2, H, W, 3), heat (2, 2, grid*grid) and the fine heat
    (2, 2, F*F) at F = H / 2."""
    r = env._renderer
    tg, gg = target_geoms(env), goal_geoms(env)
    f = env.image_size // 2
    images, heat, fine = [], np.zeros((2, 2, grid * grid), np.float32), np.zeros((2, 2, f * f), np.float32)
    for v, cam in enumerate((None, env.ids.wrist_cam)):
        images.append(r.render(env.data, cam))
        r.renderer.enable_segmentation_rendering()
        try:
            seg = r.render(env.data, cam)[..., 0]
        finally:
            r.renderer.disable_segmentation_rendering()
        heat[v, 0], fine[v, 0] = cell_counts(seg, tg, grid), cell_counts(seg, tg, f)
        if gg:
            heat[v, 1], fine[v, 1] = cell_counts(seg, gg, grid), cell_counts(seg, gg, f)
    return np.stack(images), heat, fine


def _scene(env, rng: np.random.Generator, seed: int) -> None:
    """Reset, then put the hand where manipulation happens: 45 % close above the target (where grasps and
    pushes are decided, and where a few cm of error decide them), 20 % above the goal (for the goal tasks; 70 %
    of those carrying the target in the closed fingers, as when a placement is decided), 25 % anywhere over the
    table, 10 % at the start pose; otherwise closed in 30 % of the moved cases."""
    from worldpilot.sim.tabletop.env import WORKSPACE_HI, WORKSPACE_LO, YAW_LIMIT

    env.reset(seed=seed)
    r = rng.random()
    if r >= 0.9:
        return
    ep = env.episode
    target = env.object_pos(ep.target) if ep.target is not None else env.handle_pos()
    goal = goal_point(env)
    carry = False
    if r < 0.45:
        tcp = target + np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), rng.uniform(-0.01, 0.13)])
    elif r < 0.65 and goal is not None:
        tcp = goal + np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), rng.uniform(0.03, 0.18)])
        carry = ep.target is not None and rng.random() < 0.7
    else:
        tcp = np.array([rng.uniform(-0.22, 0.2), rng.uniform(-0.36, 0.12), rng.uniform(0.02, 0.3)])
    yaw = float(rng.uniform(-YAW_LIMIT, YAW_LIMIT) * 0.8)
    tcp = np.clip(tcp, WORKSPACE_LO, WORKSPACE_HI)
    if carry:
        tcp[2] = max(tcp[2], goal[2] + 0.06)  # the held object clears the goal
    env._set_hand(tcp, yaw)
    if carry:
        _hold(env, ep.target, yaw)
    elif rng.random() < 0.3:
        env._grip = 1.0
        env._apply_controls()
        for _ in range(5):
            mujoco.mj_step(env.model, env.data)


def _hold(env, name: str, yaw: float) -> None:
    """Put object `name` between the open fingers (as the expert grasps it: centre CARRY_OFFSET above the
    fingertips, square to the hand) and close them on it."""
    from worldpilot.sim.tabletop import scene as S
    from worldpilot.sim.tabletop.expert import CARRY_OFFSET

    d = env.data
    qa = env.ids.object_qpos[name]
    d.qpos[qa:qa + 3] = env.tcp + np.array([0.0, 0.0, CARRY_OFFSET])
    d.qpos[qa + 3:qa + 7] = S.yaw_quat(yaw)
    d.qvel[:] = 0
    env._grip = 1.0
    env._apply_controls()
    for _ in range(2 * S.N_SUBSTEPS):
        mujoco.mj_step(env.model, env.data)


def _trajectory_scenes(envs: dict, tasks: list[str], n: int, seed: int, index: int):
    """Yield (task, env) at every TRAJ_EVERY-th step of noisy expert episodes, n in all, tasks in turn."""
    from worldpilot.sim.tabletop.expert import make_expert

    return expert_frames(envs, n, seed, index, make_expert, lambda done, e: tasks[e % len(tasks)])


def make_shard(index: int, n: int, seed: int, image_size: int, grid: int, tasks: list[str],
               shard_size: int = SHARD, randomize: str | None = None) -> dict:
    """Scenes index * shard_size ... + n - 1 of the set (seeded by their number, so any shard can be redone):
    the first (1 - TRAJ_SHARE) placed-hand scenes (`_scene`), then frames of noisy expert episodes. `randomize`
    ("appearance" or "visual", TabletopEnv's): every scene under its own seeded visual randomization."""
    from worldpilot.sim.tabletop import TabletopEnv

    envs = {t: TabletopEnv(t, image_size=image_size, randomize=randomize) for t in tasks}
    kinds = ShardKinds(_scene, _trajectory_scenes, label_scene, geometry, lambda task: task in GOAL_TASKS)
    return build_shard(envs, kinds, index, n, seed, grid, tasks, shard_size)


def _write_shard(directory: Path, index: int, arrays: dict) -> dict:
    name = f"shard-{index:03d}.npz"
    atomic_write(directory / name, lambda tmp: np.savez(tmp, **arrays))
    return {"file": name, "scenes": int(len(arrays["task"])), "sha256": sha256_file(directory / name)}


def suite_shard(suite: str, index: int, n: int, *job, randomize: str | None = None) -> dict:
    """`make_shard` of the suite's grounding module (the tabletop's here, Metaworld's and LIBERO's in
    sim/<suite>/grounding.py); `randomize` is the tabletop's only."""
    if randomize is not None and suite != "tabletop":
        raise GroundingError(f"randomize: the grounding set is randomized on the tabletop only, found suite "
                             f"{suite!r} with randomize={randomize!r}")
    if suite == "metaworld":
        from worldpilot.sim.metaworld.grounding import make_shard as shard
    elif suite == "libero":
        from worldpilot.sim.libero.grounding import make_shard as shard
    elif suite == "tabletop":
        shard = make_shard
    else:
        raise GroundingError(f"suite: expected 'tabletop', 'metaworld' or 'libero', found {suite!r}")
    return shard(index, n, *job, **({"randomize": randomize} if randomize is not None else {}))


@dataclass(frozen=True)
class GroundingRun:
    """One `worldpilot grounding-set` run; its flags are derived from these fields (worldpilot/settings.py)."""

    out: Path = setting(None, "the set's directory (created, or resumed)", kind=Path, required=True)
    suite: str = setting("tabletop", "whose scenes: the tabletop's 7 tasks, Metaworld's MT10 or LIBERO-Object's 10",
                         choices=("tabletop", "metaworld", "libero"))
    scenes: int = setting(60000, "labelled scenes (>= 200)")
    seed: int = setting(0)
    image_size: int = setting(64, "camera resolution (square)")
    label_grid: int | None = setting(None, "label cells per side (default: image size / 8, the tiny encoder's patch "
                                           "grid)", kind=int, was="--grid")
    randomize: str | None = setting(None, "tabletop only: every scene under collect's visual randomization "
                                          "(appearance: light and background; visual: those and the camera)",
                                    kind=str, choices=("appearance", "visual"))
    workers: int = setting(2, "processes that render the scenes")
    no_progress: bool = setting(False, "no progress bar")


_D = GroundingRun()  # the defaults `make_grounding_set` takes


def make_grounding_set(directory: str | Path, scenes: int, seed: int = _D.seed, image_size: int = _D.image_size,
                       grid: int = 8, workers: int = _D.workers, tasks: list[str] | None = None, progress: bool = True,
                       shard_size: int = SHARD, suite: str = _D.suite, randomize: str | None = _D.randomize) -> dict:
    """Create (or finish) the grounding set of `suite` in `directory` (default tasks: the suite's), its scenes under
    the tabletop's `randomize` mode if given; -> its manifest."""
    from tqdm import tqdm

    from worldpilot.sim.suites import get_suite

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tasks = list(tasks or get_suite(suite).default_tasks)
    settings = {"scenes": scenes, "seed": seed, "image_size": image_size, "grid": grid, "tasks": tasks,
                "shard_size": shard_size, **({"suite": suite} if suite != "tabletop" else {}),
                **({"randomize": randomize} if randomize else {})}  # absent when off: older sets stay valid
    mpath = directory / "grounding.json"
    manifest = {"format": FORMAT, "settings": settings, "shards": []}
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old.get("format") != FORMAT:
            raise GroundingError(f"{mpath}: format {old.get('format')!r}, this version writes {FORMAT!r}; delete "
                                 f"{directory} and re-run to make it anew")
        if old.get("settings") != settings:
            raise GroundingError(f"{mpath}: made with settings {old.get('settings')}, asked for {settings}; "
                                 "use another directory or the same settings to resume")
        manifest = old
    n_shards = -(-scenes // shard_size)
    done = {s["file"] for s in manifest["shards"]}
    todo = [i for i in range(n_shards) if f"shard-{i:03d}.npz" not in done]
    sizes = {i: min(shard_size, scenes - i * shard_size) for i in range(n_shards)}
    bar = tqdm(total=scenes, initial=scenes - sum(sizes[i] for i in todo), unit="scene", desc="grounding set",
               disable=not progress)
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        job = (seed, image_size, grid, tasks, shard_size)
        kw = {"randomize": randomize}
        futures = [(i, pool.submit(suite_shard, suite, i, sizes[i], *job, **kw) if pool else None) for i in todo]
        for i, fut in futures:
            arrays = fut.result() if fut is not None else suite_shard(suite, i, sizes[i], *job, **kw)
            manifest["shards"].append(_write_shard(directory, i, arrays))
            manifest["shards"].sort(key=lambda s: s["file"])
            write_json(mpath, manifest)
            bar.update(sizes[i])
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return manifest


# ---- `worldpilot grounding-set` --------------------------------------------------------------------------------


def add_arguments(p) -> None:
    add_fields(p, GroundingRun)


def run(args) -> int:
    job = from_args(args, GroundingRun)  # a parsed command line, or a GroundingRun
    if job.scenes < 200:
        raise GroundingError(f"grounding-set: --scenes must be >= 200, found {job.scenes}")
    m = make_grounding_set(job.out, job.scenes, job.seed, job.image_size, job.label_grid or job.image_size // 8,
                           job.workers, progress=not job.no_progress, suite=job.suite, randomize=job.randomize)
    print(f"grounding-set: {job.out}: {sum(s['scenes'] for s in m['shards'])} scenes ({job.suite})")
    return 0
