"""The zero-shot protocol on Metaworld and LIBERO (docs/protocol.md): their `randomize="visual"` never draws from
their evaluation's camera, light or background pools.

Every training randomization (`collect --suite metaworld|libero --randomize visual`, through each suite's
`scene.train_visual_draws`, seeded as the env seeds it) is drawn here, and so is every evaluation condition of the
suites' demo and study plans (their tasks, 20 episodes per (axis, level), base seeds 0-2, both splits; LIBERO's
camera under both its mechanisms, the official and the worldpilot one). The test fails on a camera or light inside
a training region, a training camera that is not closer than the base view, an evaluation material or tint drawn
in training, a paraphrase that is a training instruction, or a reused scene seed. The parameter tests need neither simulator; the simulator tests read what the
envs actually render with and are skipped where Metaworld or the `libero` extra is not installed.
"""

import numpy as np
import pytest

from worldpilot.eval.rollout import LEVELS, SPLITS, episode_seed, plan_episodes
from worldpilot.sim import collect
from worldpilot.sim import perturbations as P
from worldpilot.sim.libero import axes as LA
from worldpilot.sim.libero import plus
from worldpilot.sim.libero import scene as LS
from worldpilot.sim.libero.tasks import SUITE_TASKS
from worldpilot.sim.metaworld import scene as MS
from worldpilot.sim.metaworld.env import _pick
from worldpilot.sim.metaworld.tasks import MT10
from worldpilot.sim.tabletop.render import CameraPose

LIBERO_TASKS = [f"{s}/{t}" for s, tasks in SUITE_TASKS.items() for t in tasks]
N_TRAIN = 3000  # training-pool draws per suite (seeds [s, 7], as the envs seed `randomize_visual`)
DIM_MAX = P.TRAIN_DIM["brightness"][1]

# LIBERO's base views, measured from the envs (`LiberoEnv(task).base_pose`, `._agent_default`, 2026-12-25): one per
# arena camera and pivot kind (the floor scenes of LIBERO-Object and the living rooms, the table scenes, the study).
# (base pose: lookat, distance, azimuth, elevation; LIBERO's own agentview: position, quaternion w x y z)
_TABLE_CAM = ((0.65861317, 0.0, 1.61035002), (0.63801772, 0.30484972, 0.30484984, 0.63801772))
_FLOOR_QUAT = (0.61821664, 0.34323072, 0.34323141, 0.61821765)
LIBERO_BASES = {
    "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket":
        (CameraPose((-0.047549, 0.0, 0.061822), 1.112352, -180.0, -31.922369), ((0.896577, 0.0, 0.65), _FLOOR_QUAT)),
    "libero_spatial/pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate":
        (CameraPose((-0.066145, 0.0, 1.025077), 0.931568, -180.0, -38.922340), _TABLE_CAM),
    "libero_goal/turn_on_the_stove":
        (CameraPose((-0.096702, 0.0, 1.000401), 0.970845, -180.0, -38.922340), _TABLE_CAM),
    "libero_10/STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy":
        (CameraPose((-0.246559, 0.0, 1.040893), 0.906393, -180.0, -38.922340),
         ((0.45861317, 0.0, 1.61035002), _TABLE_CAM[1])),
    "libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket":
        (CameraPose((-0.076545, 0.0, 0.534424), 0.804842, -180.0, -31.922369), ((0.606577, 0.0, 0.96), _FLOOR_QUAT)),
}


def _eval_specs(tasks, axis: str, episodes: int = 20):
    """The evaluation's episodes on `axis` in the suite's demo and study plans (seeds 0-2, both splits)."""
    return [s for split in SPLITS
            for s in plan_episodes(list(tasks), [axis], list(LEVELS), episodes, seeds=(0, 1, 2), split=split)]


def _mw_train(n: int = N_TRAIN):
    return [MS.train_visual_draws(np.random.default_rng([s, 7]), MS.AGENTVIEW)[0] for s in range(n)]


def _libero_train(base: CameraPose, n: int = N_TRAIN):
    return [LS.train_visual_draws(np.random.default_rng([s, 7]), base) for s in range(n)]


def _random_bases(n: int = 30):
    """Base views that no LIBERO scene has, for the claims that hold for any base: a camera 0.5-1.5 m from a pivot
    near the table, looking down at it from the robot's front (LIBERO's agentview looks along -x)."""
    rng = np.random.default_rng(5)
    out = []
    for _ in range(n):
        lookat = (float(rng.uniform(-0.3, 0.1)), float(rng.uniform(-0.1, 0.1)), float(rng.uniform(0.0, 1.1)))
        out.append(CameraPose(lookat, float(rng.uniform(0.5, 1.5)), float(rng.uniform(-200, -160)),
                              float(rng.uniform(-60, -20))))
    return out


# --- camera --------------------------------------------------------------------------------------------------------


def test_metaworld_camera_disjoint():
    """Metaworld's camera axis has the tabletop's bands (its azimuth turned away from the robot), so its training
    cameras are the tabletop's TRAIN_CAMERA_REGIONS."""
    for d in _mw_train():
        assert P.in_region({**d, "d_azimuth": abs(d["d_azimuth"])}, P.TRAIN_CAMERA_REGIONS), d
    for s in _eval_specs(MT10, "camera"):
        p = P.Perturbation("camera", s.level, s.seed).params
        point = {**p, "d_azimuth": abs(p["d_azimuth"])}  # as the env orbits (env._camera_pose)
        assert not P.in_region(point, P.TRAIN_CAMERA_REGIONS), f"camera level {s.level} seed {s.seed}: {p}"


def test_libero_training_cameras_are_closer_than_the_base_view():
    bases = [(b, 400) for b, _ in LIBERO_BASES.values()] + [(b, 60) for b in _random_bases()]
    for base, n in bases:
        kept = 0
        for d, pose in _libero_train(base, n):
            assert P.in_region(d, LS.train_camera_regions()) or d["distance_scale"] == 1.0
            if pose == base:  # no draw fitted: the unperturbed view, every clean demonstration's
                continue
            kept += 1
            assert max(LS.camera_distance_ratios(pose.position(), base)) <= LS.TRAIN_CAMERA_MAX_RATIO + 1e-9
        assert kept > 0
    for base, _ in LIBERO_BASES.values():  # on LIBERO's own scenes every draw finds a closer view
        assert all(pose != base for _, pose in _libero_train(base, n=400))


def test_libero_official_cameras_are_never_closer_to_the_pivot():
    """The official mechanism (`plus.camera_pose`): H turns about the world z axis, V about a y axis through PIVOT,
    S scales the distance from PIVOT by S / 100 >= 1, ER / EV only turn the camera. So every evaluation view is at
    least as far from PIVOT as the base view (up to the benchmark's 4-decimal rounding), where a training view is at
    most TRAIN_CAMERA_MAX_RATIO as far."""
    views = []
    for s in _eval_specs(LIBERO_TASKS, "camera"):
        o = LA.official(P.Perturbation("camera", s.level, s.seed))
        views.append(o["view"])
        assert o["view"][2] >= 100, o
    assert {LA.official(P.Perturbation("camera", s.level, s.seed))["family"]
            for s in _eval_specs(LIBERO_TASKS, "camera", 4)} == set(LA.CAMERA_FAMILIES)
    for base, (pos, quat) in LIBERO_BASES.values():
        assert np.allclose(base.position(), pos, atol=1e-5)  # the free camera starts where LIBERO's is
        for view in views:
            cam, _ = plus.camera_pose(pos, quat, view)
            assert LS.camera_distance_ratios(cam, base)[1] >= 1 - 1e-3 > LS.TRAIN_CAMERA_MAX_RATIO, view
    rng = np.random.default_rng(3)  # and for any base camera
    for base in _random_bases():
        q = rng.normal(size=4)
        for view in views[::7]:
            cam, _ = plus.camera_pose(base.position(), q / np.linalg.norm(q), view)
            assert LS.camera_distance_ratios(cam, base)[1] >= 1 - 1e-3, view


def test_libero_worldpilot_cameras_are_never_closer_to_the_base_pivot():
    """The worldpilot mechanism orbits the base view's pivot at a distance scale >= 1 (`Perturbation.camera_pose`,
    the look-direction turn keeping the camera where it is)."""
    specs = _eval_specs(LIBERO_TASKS, "camera")
    for s in specs:
        assert P.Perturbation("camera", s.level, s.seed).params["distance_scale"] >= 1.0
    for base in [b for b, _ in LIBERO_BASES.values()] + _random_bases(10):
        for s in specs[::5]:
            pose = P.Perturbation("camera", s.level, s.seed).camera_pose(base)
            assert LS.camera_distance_ratios(pose.position(), base)[0] >= 1 - 1e-9 > LS.TRAIN_CAMERA_MAX_RATIO


# --- light ---------------------------------------------------------------------------------------------------------


def _light_point(p: dict) -> dict:
    return {"log_intensity": float(np.log(p["intensity"])), "angle_deg": float(np.rad2deg(p["angle"]))}


def test_light_disjoint():
    """Both suites' light axis is the tabletop's (`Perturbation.params` through `metaworld.scene.set_light`)."""
    base = LIBERO_BASES[LIBERO_TASKS[10]][0]  # LIBERO-Object's first task
    train = _mw_train(1500) + [d for d, _ in _libero_train(base, 1500)]
    for d in train:
        assert P.in_region(d, P.TRAIN_LIGHT_REGIONS), d
    for tasks in (MT10, LIBERO_TASKS):
        for s in _eval_specs(tasks, "light"):
            point = _light_point(P.Perturbation("light", s.level, s.seed).params)
            assert not P.in_region(point, P.TRAIN_LIGHT_REGIONS), f"light level {s.level} seed {s.seed}: {point}"


# --- background ----------------------------------------------------------------------------------------------------


def test_background_tints_disjoint():
    """Training swaps no material and dims a surface to at most DIM_MAX in every channel; every evaluation tint keeps
    a channel at 1 (on a default surface), or comes with an evaluation material."""
    base = LIBERO_BASES[LIBERO_TASKS[10]][0]  # LIBERO-Object's first task
    assert DIM_MAX < 0.95  # every evaluation tint has a channel at 1
    dims = [t for d in _mw_train(1500) + [d for d, _ in _libero_train(base, 1500)] for t in d["dims"]]
    assert 0.3 < np.mean([t is None for t in dims]) < 0.5
    for t in dims:
        assert t is None or (t.shape == (3,) and t.max() <= DIM_MAX + 1e-9 and t.min() >= 0), t
    for tasks in (MT10, LIBERO_TASKS):
        for s in _eval_specs(tasks, "background"):
            p = P.Perturbation("background", s.level, s.seed).params
            for tint in (p["table_tint"], p["room_tint"]):
                assert abs(np.asarray(tint).max() - 1.0) < 1e-9, (s.level, s.seed, tint)
            # what each suite swaps in: evaluation materials, which training never puts anywhere
            assert _pick(p["table_mat"], MS.TABLE_ALTERNATIVES) in (None, *MS.TABLE_ALTERNATIVES)
            assert _pick(p["room_mat"], MS.ROOM_ALTERNATIVES) in (None, *MS.ROOM_ALTERNATIVES)
            assert LS.pick_material(p["table_mat"]) in (None, *LS.ARENA_MATERIALS)
            assert LS.pick_material(p["room_mat"]) in (None, *LS.ARENA_MATERIALS)


# --- language ------------------------------------------------------------------------------------------------------


def test_paraphrases_are_never_the_training_instruction():
    """Training episodes carry their task's own instruction; no evaluation paraphrase is one of them."""
    from worldpilot.sim.libero import tasks as LT
    from worldpilot.sim.metaworld import tasks as MT

    for T, tasks in ((MT, MT10), (LT, LIBERO_TASKS)):
        train = {T.instruction(t) for t in T.ALL_TASKS}
        for s in _eval_specs(tasks, "language", episodes=4):
            p = P.Perturbation("language", s.level, s.seed)
            said = T.paraphrase(s.task, s.level, p._rng(T.ALL_TASKS.index(s.task)))  # as the envs draw it
            assert said not in train, (s.task, s.level, said)


# --- scene seeds ---------------------------------------------------------------------------------------------------


def test_scene_seeds_disjoint():
    """The suites' demo and study collections (demonstrations at base seeds 0-2, their randomized corpora at
    1000-1002) against every evaluation scene of their plans."""
    train = {collect.episode_seed(b, k, a) for b in (0, 1, 2, 1000, 1001, 1002) for k in range(1000)
             for a in range(4)}
    for tasks in (MT10, LIBERO_TASKS):
        for split in SPLITS:
            seeds = {s.seed for s in plan_episodes(list(tasks), ["id", *P.AXES], list(LEVELS), 20, seeds=(0, 1, 2),
                                                   split=split)}
            assert len(seeds) > 1000 and not seeds & train
    assert episode_seed(0, "id", 0, 0, "val") != episode_seed(0, "id", 0, 0, "test")


def test_metaworld_layout_draws_only_outside_the_training_box():
    """The layout axis's sampler (`scene.outside_training_box`): every draw leaves the training box in a coordinate
    the box lets vary, stays inside the widened box, and a box with no room outside is refused."""
    rng = np.random.default_rng(0)
    low0, high0 = np.array([-0.1, 0.6, 0.02, 0.0, 0.8, 0.1]), np.array([0.1, 0.7, 0.02, 0.0, 0.8, 0.1])
    for level in (1, 3, 5):
        low, high = MS.widen_reset_space(low0, high0, 1.0 + 0.2 * level)
        for _ in range(500):
            v = MS.outside_training_box(rng, low, high, low0, high0)
            assert not MS.in_training_box(v, low0, high0) and np.all((v >= low) & (v <= high))
    for _ in range(200):  # what a training scene draws is inside
        assert MS.in_training_box(rng.uniform(low0, high0), low0, high0)
    with pytest.raises(ValueError, match="does not reach outside"):
        MS.outside_training_box(rng, low0, high0, low0, high0)


# --- in the simulators -----------------------------------------------------------------------------------------


def test_metaworld_layout_in_the_simulator():
    """Every MT10 task: training resets put the objects and goal inside the task's own box; every evaluation layout
    scene of the plans (a few per level) puts them outside it, inside the widened box."""
    pytest.importorskip("metaworld", reason="Metaworld is not installed")
    from worldpilot.sim.metaworld.env import MetaworldEnv

    specs = _eval_specs(MT10, "layout", episodes=2)
    for task in MT10:
        env = MetaworldEnv(task)
        low0, high0 = env.reset_space
        for seed in range(20):
            env.reset(seed=collect.episode_seed(0, seed, 0))
            assert MS.in_training_box(env.mw._last_rand_vec, low0, high0), (task, seed)
        for s in [s for s in specs if s.task == task][:10]:
            env.set_perturbation(P.Perturbation("layout", s.level, s.seed))
            env.reset(seed=s.seed)
            low, high = env.reset_space
            v = env.mw._last_rand_vec
            assert not MS.in_training_box(v, low0, high0) and np.all((v >= low - 1e-12) & (v <= high + 1e-12)), \
                (task, s.level, s.seed)
        env.set_perturbation(None)
        env.reset(seed=0)
        assert MS.in_training_box(env.mw._last_rand_vec, low0, high0), task  # the task's own sampler is back
        env.close()


def _ratios(rgba: np.ndarray, default: np.ndarray) -> np.ndarray:
    lit = default > 1e-3
    return rgba[lit] / default[lit]


def test_metaworld_background_in_the_simulator():
    pytest.importorskip("metaworld", reason="Metaworld is not installed")
    from worldpilot.sim.metaworld.env import MetaworldEnv

    clean = MetaworldEnv("push-v3")
    clean.reset(seed=1)
    surfaces = np.concatenate([MS.geoms_with_material(clean.model, m)
                               for m in (MS.TABLE_MATERIAL, MS.FLOOR_MATERIAL, MS.WALL_MATERIAL)])
    mats = [MS.material_id(clean.model, m) for m in (MS.TABLE_MATERIAL, MS.FLOOR_MATERIAL, MS.WALL_MATERIAL)]
    d_matid, d_rgba = clean.model.geom_matid[surfaces].copy(), clean.model.mat_rgba[mats, :3].copy()
    clean.close()
    env = MetaworldEnv("push-v3", randomize="visual")
    dimmed = 0
    for seed in range(30):
        env.reset(seed=seed)
        assert np.array_equal(env.model.geom_matid[surfaces], d_matid), seed  # no material swapped
        for m, default in zip(mats, d_rgba):
            r = _ratios(env.model.mat_rgba[m, :3], default)
            assert np.allclose(r, 1.0) or r.max() <= DIM_MAX + 1e-6, (seed, m, r)
            dimmed += not np.allclose(r, 1.0)
    assert dimmed > 10
    env.randomize = None  # the same env as the evaluation builds it (no randomization)
    for s in _eval_specs(MT10, "background", episodes=2)[:30]:
        env.set_perturbation(P.Perturbation("background", s.level, s.seed))
        env.reset(seed=s.seed)
        swapped = not np.array_equal(env.model.geom_matid[surfaces], d_matid)
        tinted = [_ratios(env.model.mat_rgba[m, :3], default).max() for m, default in zip(mats, d_rgba)]
        assert swapped or max(tinted) > 0.999, (s.level, s.seed, tinted)
        if not swapped:  # every tinted default material keeps a channel at its default
            assert all(t > 0.999 for t in tinted), (s.level, s.seed, tinted)
    env.close()


@pytest.fixture(scope="module")
def libero_env():
    pytest.importorskip("libero.libero", reason="the optional `libero` extra is not installed")
    from worldpilot.sim.libero import DEFAULT_TASKS, LiberoEnv

    e = LiberoEnv(DEFAULT_TASKS[0], image_size=32, randomize="visual")
    yield e
    e.close()


def test_libero_training_starts_are_not_the_benchmark_states(libero_env):
    """`collect`'s LIBERO env (`Suite.train_env`: starts='sampled') starts each demonstration from a scene LIBERO's
    placement sampler draws, seeded by the episode: never one of the benchmark's saved initial states, which every
    evaluation reset starts from, and the same scene for the same seed. It refuses a perturbation."""
    from worldpilot.sim.libero import DEFAULT_TASKS, LiberoEnv
    from worldpilot.sim.suites import get_suite

    assert get_suite("libero").train_env == {"starts": "sampled"} and get_suite("libero-plus").train_env == {}
    saved = np.asarray(libero_env.init_states)
    libero_env.randomize = None
    for k in (0, 7, 49):  # an evaluation reset starts from the saved state seed % 50
        libero_env.set_perturbation(None)
        libero_env.reset(seed=k)
        assert np.array_equal(libero_env.start_state[1:], saved[k % len(saved), 1:])
    libero_env.randomize = "visual"
    env = LiberoEnv(DEFAULT_TASKS[0], image_size=32, randomize="visual", starts="sampled")
    qpos = [a for _, a in env.objects]
    moved = [a for a in qpos if np.ptp(saved[:, 1 + a:3 + a], axis=0).max() > 1e-3]  # objects the states place apart
    assert moved, "no object of this task moves between the saved states"

    def objects(state):
        return np.stack([state[1 + a:3 + a] for a in moved])

    for k in range(4):
        seed = collect.episode_seed(0, k, 0)
        env.reset(seed=seed)
        start = env.start_state.copy()
        gaps = [np.abs(objects(start) - objects(s)).max() for s in saved]
        assert min(gaps) > 1e-4, (seed, min(gaps))  # no saved state: some object at least 0.1 mm elsewhere
        env.reset(seed=seed)
        assert np.array_equal(env.start_state, start)  # seeded: the same scene again
    with pytest.raises(ValueError, match="starts"):
        env.set_perturbation(P.Perturbation("layout", 2, 0))
        env.reset(seed=1)
    env.close()


def test_libero_in_the_simulator(libero_env):
    """What the LIBERO env renders with: a randomized reset keeps the arena's materials (dimmed or not) and moves the
    free camera closer; an evaluation reset under the official camera moves LIBERO's own camera no closer to PIVOT."""
    env = libero_env
    m = env.model
    geoms = np.concatenate(env.background_geoms)
    env.randomize = None
    env.set_perturbation(None)
    env.reset(seed=0)
    d_matid = m.geom_matid[geoms].copy()
    mats = sorted(set(d_matid.tolist()))
    d_rgba = m.mat_rgba[mats, :3].copy()
    base = env.base_pose
    env.randomize = "visual"
    for seed in range(3):
        env.reset(seed=seed)
        assert np.array_equal(m.geom_matid[geoms], d_matid)
        for i, default in zip(mats, d_rgba):
            r = _ratios(m.mat_rgba[i, :3], default)
            assert np.allclose(r, 1.0) or r.max() <= DIM_MAX + 1e-6, (seed, i, r)
        assert env.camera_pose != base and not env.fixed_agentview
        assert max(LS.camera_distance_ratios(env.camera_pose.position(), base)) <= LS.TRAIN_CAMERA_MAX_RATIO + 1e-9
    env.randomize = None  # as the evaluation builds its envs
    pos0 = np.array(env._agent_default[0])  # LIBERO's agentview is on the world body: cam_pos is its position
    specs = _eval_specs(LIBERO_TASKS, "camera", episodes=1)
    for level in (1, 3, 5):
        s = next(s for s in specs if s.level == level)
        p = P.Perturbation("camera", level, s.seed)
        env.set_perturbation(p)
        env.axes = "official"
        env.reset(seed=1)
        assert env.fixed_agentview
        cam = np.array(env.data.cam_xpos[env.agent_cam])
        ratio = np.linalg.norm(cam - plus.PIVOT) / np.linalg.norm(pos0 - plus.PIVOT)
        assert ratio >= 1 - 1e-3, (level, LA.official(p), ratio)
        env.axes = "worldpilot"
        env.reset(seed=1)
        assert LS.camera_distance_ratios(env.camera_pose.position(), base)[0] >= 1 - 1e-9
    env.axes = LA.DEFAULT_STYLE
    env.set_perturbation(None)
