"""The zero-shot protocol (docs/protocol.md): nothing that trains draws from the evaluation's perturbation pools.

Every training-time randomization of the tabletop (`collect --randomize visual|appearance`, the encoder's randomized
grounding scenes, which both go through `perturbations.randomize_visual`) is drawn here and so is every evaluation
condition of the demo and the study (their plans: 20 episodes per cell, base seeds 0-2, both splits); the test fails
on a shared material, a camera or light inside a training region, a start inside the training starts' box, a shared
instruction, a layout that is a training layout, or a reused scene seed.
"""

import numpy as np
import pytest

from worldpilot.eval.rollout import AXES, GROUPS, LEVELS, SPLIT_SEED_RANGES, SPLITS, episode_seed, plan_episodes
from worldpilot.sim import collect
from worldpilot.sim import perturbations as P
from worldpilot.sim.shards import SEED_BASE
from worldpilot.sim.tabletop import layout as L
from worldpilot.sim.tabletop.env import TCP_START, TabletopEnv
from worldpilot.sim.tabletop.tasks import TASKS

TASK_NAMES = list(P.TASK_ORDER)
N_TRAIN = 4000  # training-pool draws


def _eval_specs(axis: str, episodes: int = 20):
    """The evaluation's episodes on `axis` in the demo's and the study's plans (seeds 0-2, both splits)."""
    return [s for split in SPLITS
            for s in plan_episodes(TASK_NAMES, [axis], list(LEVELS), episodes, seeds=(0, 1, 2), split=split)]


def _train_draws(n: int = N_TRAIN):
    return [P.train_draws(np.random.default_rng([s, 7])) for s in range(n)]


def test_camera_poses_disjoint():
    for d in _train_draws():
        assert P.in_region(d, P.TRAIN_CAMERA_REGIONS)
    for s in _eval_specs("camera"):
        p = P.Perturbation("camera", s.level, s.seed).params
        assert not P.in_region(p, P.TRAIN_CAMERA_REGIONS), f"camera level {s.level} seed {s.seed}: {p} is a training pose"
    # a pose near each level's centre is outside every training region (the regions are not just missed by chance)
    for lv in LEVELS:
        centre = {"d_azimuth": 15.0 * (lv - 0.5), "d_elevation": 3.0 * (lv - 0.5), "distance_scale": 1 + 0.2 * (lv - 0.5)}
        assert not P.in_region(centre, P.TRAIN_CAMERA_REGIONS)


def test_light_disjoint():
    for d in _train_draws():
        assert P.in_region(d, P.TRAIN_LIGHT_REGIONS)
    for s in _eval_specs("light"):
        p = P.Perturbation("light", s.level, s.seed).params
        point = {"log_intensity": float(np.log(p["intensity"])), "angle_deg": float(np.rad2deg(p["angle"]))}
        assert not P.in_region(point, P.TRAIN_LIGHT_REGIONS), f"light level {s.level} seed {s.seed}: {point}"


def test_background_materials_and_tints_disjoint():
    assert not set(P.TRAIN_MATERIALS) & set(P.BACKGROUND_ALTERNATIVES)
    for d in _train_draws():
        for mat, tint in (d["table"], d["room"]):
            assert (mat is None and tint is None) or (mat in P.TRAIN_MATERIALS and tint is not None)
    for s in _eval_specs("background"):
        p = P.Perturbation("background", s.level, s.seed).params
        assert p["table_mat"] is None or p["table_mat"] in P.BACKGROUND_ALTERNATIVES
        assert p["room_mat"] is None or p["room_mat"] in P.BACKGROUND_ALTERNATIVES
        if p["table_mat"] is None:  # levels 1-2: the default table, tinted (a training default surface never is)
            assert np.abs(np.asarray(p["table_tint"]) - 1).max() > 1e-3


def _surfaces(env):
    import mujoco

    m, ids = env.model, env.ids
    out = []
    for geom in (ids.table_geom, ids.room_geom):
        mat = int(m.geom_matid[geom])
        out.append((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MATERIAL, mat), m.mat_rgba[mat, :3].copy()))
    return out


def test_background_in_the_simulator():
    """What the env actually renders with: training scenes use only training materials (or the untinted defaults),
    evaluation scenes only the evaluation's (or a tinted default table)."""
    clean = TabletopEnv("push")
    clean.reset(seed=1)
    defaults = _surfaces(clean)
    train = TabletopEnv("push", randomize="visual")
    for seed in range(40):
        train.reset(seed=seed)
        for (name, rgba), (d_name, d_rgba) in zip(_surfaces(train), defaults):
            assert name in P.TRAIN_MATERIALS or (name == d_name and np.allclose(rgba, d_rgba)), (seed, name, rgba)
    env = TabletopEnv("push")
    for s in _eval_specs("background", episodes=2)[:40]:
        env.set_perturbation(P.Perturbation("background", s.level, s.seed))
        env.reset(seed=s.seed)
        (table, t_rgba), (room, _) = _surfaces(env)
        assert table not in P.TRAIN_MATERIALS and room not in P.TRAIN_MATERIALS
        assert table in P.BACKGROUND_ALTERNATIVES or not np.allclose(t_rgba, defaults[0][1])


def test_robot_starts_disjoint():
    for s in _eval_specs("robot"):
        off = np.asarray(P.Perturbation("robot", s.level, s.seed).params["offset"])
        assert np.abs(off).max() > P.TRAIN_START_JITTER, (s.level, s.seed, off)
    env = TabletopEnv("push")
    for seed in range(30):  # training starts (and the unperturbed evaluation's): inside the box
        env.set_perturbation(None)
        env.reset(seed=seed)
        assert np.abs(env._target - TCP_START).max() <= P.TRAIN_START_JITTER + 1e-9
    for s in _eval_specs("robot", episodes=1)[:30]:
        env.set_perturbation(P.Perturbation("robot", s.level, s.seed))
        env.reset(seed=s.seed)
        assert np.abs(env._target - TCP_START).max() > P.TRAIN_START_JITTER, (s.level, s.seed)


def _training_instructions(n: int = 300) -> set[str]:
    out = set()
    for task in TASK_NAMES:
        for seed in range(n):
            out.add(L.sample_episode(task, np.random.default_rng(seed)).instruction)
    return out


def test_paraphrases_disjoint():
    train = _training_instructions()
    assert len(train) > 50
    env_by_task = {}
    seen = 0
    for s in _eval_specs("language", episodes=4):
        env = env_by_task.setdefault(s.task, TabletopEnv(s.task))
        env.set_perturbation(P.Perturbation("language", s.level, s.seed))
        env.reset(seed=s.seed)
        assert env.instruction not in train, f"language level {s.level}: {env.instruction!r} is a training instruction"
        seen += 1
    assert seen == 4 * len(LEVELS) * 3 * len(SPLITS)
    # every template of every tier, filled as the training templates are: none is a training template
    for task, spec in TASKS.items():
        assert not set(spec.templates) & {t for tier in _paraphrase_templates(task) for t in tier}


def _paraphrase_templates(task):
    from worldpilot.sim.paraphrases import PARAPHRASES

    return PARAPHRASES[task]


def test_layouts_disjoint():
    """Training scenes hold four objects inside the sampling region; every layout-axis scene holds more, or has its
    target / goal moved off the region."""
    def in_region(xy):
        return L.REGION_X[0] <= xy[0] <= L.REGION_X[1] and L.REGION_Y[0] <= xy[1] <= L.REGION_Y[1]

    for task in TASK_NAMES:
        for seed in range(100):
            ep = L.sample_episode(task, np.random.default_rng(seed))
            assert len(ep.objects) <= 4
    for s in _eval_specs("layout", episodes=4):
        extra, displaced = P.Perturbation("layout", s.level, s.seed).layout()
        ep = L.sample_episode(s.task, np.random.default_rng(s.seed), extra_distractors=extra, displaced=displaced)
        moved = ep.target is not None and displaced and not in_region(ep.objects[ep.target][:2])
        assert len(ep.objects) > 4 or moved or (displaced and ep.target is None), (s.task, s.level, s.seed)


def _scene_colors() -> np.ndarray:
    """Every colour a training scene's model gives a geom of its own (objects, plates, container, drawer, gripper:
    every geom without a textured material), read off the compiled model."""
    m = TabletopEnv("push").model
    return np.array([m.geom_rgba[g, :3] for g in range(m.ngeom) if m.geom_matid[g] < 0 and m.geom_rgba[g, 3] > 0])


def test_distractor_objects_disjoint():
    """The layout axis's added objects and plate wear evaluation-only colours, far from every colour a training
    scene shows; training scenes recolour nothing; the base scene under the layout edit is the training one."""
    from worldpilot.sim.tabletop import scene as S

    shown = _scene_colors()
    for c in S.EVAL_COLORS.values():
        assert np.abs(shown - np.array(c)).max(axis=1).min() > 0.2, c
    for task in TASK_NAMES:
        for seed in range(100):
            assert L.sample_episode(task, np.random.default_rng(seed)).eval_colors == {}
    n_layout = 0
    for s in _eval_specs("layout", episodes=4):
        extra, displaced = P.Perturbation("layout", s.level, s.seed).layout()
        base = L.sample_episode(s.task, np.random.default_rng(s.seed))
        ep = L.sample_episode(s.task, np.random.default_rng(s.seed), extra_distractors=extra, displaced=displaced)
        added = {n for n in ep.objects if n not in base.objects} | {f"plate_{c}" for c in ep.plates
                                                                       if c not in base.plates}
        assert set(ep.eval_colors) == added and set(ep.eval_colors.values()) <= set(S.EVAL_COLORS), (s, ep.eval_colors)
        assert ep.target not in ep.eval_colors and f"plate_{ep.goal}" not in ep.eval_colors
        n_layout += len(added) > 0
    assert n_layout > 0.9 * len(_eval_specs("layout", episodes=4))


def test_distractor_colours_in_the_simulator():
    """The env renders the added objects in their evaluation colour, and the next unperturbed episode in the
    training colours again (geom_rgba is reset per episode)."""
    from worldpilot.sim.tabletop import scene as S

    env = TabletopEnv("pick_place")
    env.set_perturbation(P.Perturbation("layout", 5, 3))
    env.reset(seed=3)
    assert len(env.episode.eval_colors) >= 3
    for name, color in env.episode.eval_colors.items():
        assert np.allclose(env.model.geom_rgba[env.ids.geom_of(name), :3], S.EVAL_COLORS[color])
    env.set_perturbation(None)
    env.reset(seed=3)
    assert env.episode.eval_colors == {}
    for name, g in env.ids.object_geom.items():
        assert np.allclose(env.model.geom_rgba[g, :3], S.COLORS[name.split("_")[0]]), name


def test_noise_is_never_drawn_in_training():
    """The noise axis's kinds and kernels are the evaluation's only: training envs carry no perturbation, so
    `corrupt_image` is never reached (a randomized env's agentview is the frame its renderer made)."""
    collect.rollout("push", collect.episode_seed(0, 0, 0), 32, "visual", 0.2)
    env = collect._ENVS[("tabletop", "push", 32, "visual")]
    assert env.perturbation is None


def _training_seeds() -> set[int]:
    """Every scene seed `collect` gives the demo's, the shipped WAM's and the study's collections (base seeds 0-3,
    100, 200, 1000-1003, 2,000 slots, 4 attempts)."""
    bases = [0, 1, 2, 3, 100, 200, 1000, 1001, 1002, 1003]
    return {collect.episode_seed(b, k, a) for b in bases for k in range(2000) for a in range(4)}


def test_scene_seeds_disjoint():
    train = _training_seeds()
    assert max(train) < collect.COLLECT_SEED_LIMIT <= SEED_BASE  # grounding scenes start at 10**9
    (v_lo, v_hi), (t_lo, t_hi) = SPLIT_SEED_RANGES["val"], SPLIT_SEED_RANGES["test"]
    assert t_hi <= 2**31
    assert v_hi <= t_lo and SEED_BASE + 6 * 10**8 <= v_lo  # grounding seeds stay below 1.6e9 (sim/grounding.py)
    by_split = {}
    for split in SPLITS:
        seeds = {episode_seed(b, g, lv if g != "id" else 0, e, split)
                 for b in (0, 1, 2) for g in GROUPS for lv in LEVELS for e in range(100)}
        lo, hi = SPLIT_SEED_RANGES[split]
        assert all(lo <= s < hi for s in seeds)
        assert not seeds & train
        by_split[split] = seeds
    assert not by_split["val"] & by_split["test"]


def test_split_flag_changes_the_scenes():
    val = plan_episodes(TASK_NAMES, ["id", *AXES], [1], 2, split="val")
    test = plan_episodes(TASK_NAMES, ["id", *AXES], [1], 2, split="test")
    assert [s.key for s in val] == [s.key for s in test]
    assert not {s.seed for s in val} & {s.seed for s in test}
    with pytest.raises(ValueError, match="split"):
        episode_seed(0, "id", 0, 0, "train")


def test_resuming_into_the_other_split_is_refused(tmp_path):
    from worldpilot.eval.suite import _check_resume

    cfg = {"suite": "tabletop", "checkpoint": "c", "plan": {"groups": ["id"], "levels": [1], "episodes": 1,
                                                            "seeds": [0], "videos": 0, "split": "val"}}
    _check_resume(tmp_path / "eval_config.json", cfg)
    assert _check_resume(tmp_path / "eval_config.json", cfg)["plan"]["split"] == "val"
    other = {**cfg, "plan": {**cfg["plan"], "split": "test"}}
    with pytest.raises(ValueError, match="split: 'val' vs 'test'"):
        _check_resume(tmp_path / "eval_config.json", other)
