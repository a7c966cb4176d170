"""LIBERO-Plus's released instances (`--suite libero-plus`): the id -> configuration mapping of every category, the
camera pose against the benchmark's formula, the robot variants, the noise kernels' severities, the skip-with-reason
path, on a fixture in the benchmark's layout (tests/plus_fixture.py). The simulator tests at the end need the
`libero` extra."""

import json

import numpy as np
import pytest

from tests.plus_fixture import OTHER, REWRITE, TASK, make_clone
from worldpilot.eval import report
from worldpilot.sim.libero import plus, plus_noise


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    return make_clone(tmp_path_factory.mktemp("libero-plus"))


def _no_check(_inst):
    return []


def _by_id(instances):
    return {i.id: i for i in instances}


def test_every_category_maps_to_its_configuration(clone):
    got = _by_id(plus.catalog(clone, check=_no_check))
    assert sorted(got) == list(range(1, 13))
    bddl = clone / plus.BDDL_DIR / "libero_object"
    base_init = str(clone / plus.INIT_DIR / "libero_object" / f"{TASK}.pruned_init")
    noise, cam, rob, lang = got[1], got[3], got[6], got[7]
    assert (noise.axis, noise.level, noise.noise, noise.view, noise.robot) == ("noise", 2, 12, (0, 0, 100, 0, 0), 0)
    assert noise.bddl == str(bddl / f"{TASK}.bddl") and noise.init == base_init and not noise.own_scene
    assert (cam.axis, cam.level, cam.view, cam.noise) == ("camera", 3, (30, 15, 100, 0, 0), 0)
    assert (rob.axis, rob.robot, rob.level) == ("robot", 420, 5)
    assert lang.axis == "language" and lang.bddl == str(bddl / f"{TASK}_language_3.bddl") and lang.init == base_init
    assert lang.instruction == REWRITE  # a language instance's own BDDL line
    # the benchmark's instruction for every other instance: the file name's words, suffix included
    assert noise.instruction == "pick up the alphabet soup and place it in the basket view 0 0 100 0 0 initstate 0 noise 12"
    light, table, tb = got[8], got[9], got[10]
    for inst, suffix in ((light, "_light_1"), (table, "_table_2"), (tb, "_tb_5")):
        assert inst.own_scene and inst.bddl == str(bddl / f"{TASK}{suffix}.bddl") and inst.init == base_init
    assert (light.axis, table.axis, tb.axis) == ("light", "background", "background")
    add, moved = got[11], got[12]
    newobj = clone / plus.INIT_DIR / "libero_newobj" / "libero_object"
    assert add.axis == moved.axis == "layout" and add.own_scene and moved.own_scene
    assert moved.init == str(newobj / f"{TASK}_level2_sample1.pruned_init") and moved.level == 4
    assert all(i.task == f"libero_object/{TASK}" and i.init_index == 0 and i.max_steps == 280 for i in got.values())
    assert len({i.key for i in got.values()}) == 12
    base = _by_id(plus.catalog(clone, check=_no_check, instruction="base"))
    assert base[1].instruction == "pick up the alphabet soup and place it in the basket"
    assert base[7].instruction == REWRITE


def test_selection_by_category_level_and_limit(clone):
    assert {i.axis for i in plus.catalog(clone, categories=("camera", "noise"), check=_no_check)} == {"camera", "noise"}
    assert [i.id for i in plus.catalog(clone, levels=(5,), check=_no_check)] == [6, 2]  # COLUMNS' order, then id
    one = plus.catalog(clone, limit=1, check=_no_check)
    assert sorted(i.axis for i in one) == sorted(plus.COLUMNS) and len(one) == 7
    # the limit samples the runnable ones; those that cannot run are all kept, to be counted as skipped
    unrunnable = lambda inst: ["file x"] if inst.id in (11, 12) else []  # noqa: E731
    layout = [i for i in plus.catalog(clone, limit=1, check=unrunnable) if i.axis == "layout"]
    assert sorted(i.id for i in layout) == [11, 12] and not any(i.runnable for i in layout)
    with pytest.raises(ValueError, match="--categories"):
        plus.catalog(clone, categories=("lighting",), check=_no_check)
    with pytest.raises(FileNotFoundError, match="task_classification.json"):
        plus.catalog(clone / "nowhere")


def test_goal_suite_names_and_unlabelled_levels(clone):
    """libero_goal's moved layouts are `<task>_moved_levelL_sampleM`; 121 of its light instances have no label."""
    moved = plus.parse(clone, "libero_goal", {"id": 9, "name": "turn_on_the_stove_moved_level3_sample2",
                                              "category": "Objects Layout", "difficulty_level": 2})
    assert moved.task == "libero_goal/turn_on_the_stove" and moved.own_scene and moved.init.endswith(
        "libero_newobj/libero_goal/turn_on_the_stove_moved_level3_sample2.pruned_init")
    light = plus.parse(clone, "libero_goal", {"id": 10, "name": "turn_on_the_stove_light_11",
                                              "category": "Light Conditions", "difficulty_level": None})
    assert light.level == 0 and light.axis == "light"


def test_a_name_outside_the_conventions_is_named(clone, tmp_path):
    bad = {"id": 3, "name": TASK + "_sideways_4", "category": "Camera Viewpoints", "difficulty_level": 1}
    with pytest.raises(ValueError, match="_sideways_4"):
        plus.parse(clone, "libero_object", bad)
    other = {"id": 4, "name": OTHER.replace("ketchup", "teapot") + "_light_1", "category": "Light Conditions",
             "difficulty_level": 1}
    with pytest.raises(ValueError, match="not one of libero_object"):
        plus.parse(clone, "libero_object", other)


def test_camera_pose_follows_the_benchmarks_formula():
    """LIBERO-Object's agentview: pos (0.8966, 0, 0.65); hand-computed poses of three families."""
    pos, quat = np.array([0.8965773716836134, 5.2e-07, 0.65]), np.array([0.6182167, 0.3432308, 0.3432314, 0.6182177])
    p, q = plus.camera_pose(pos, quat, (0, 0, 100, 0, 0))
    assert np.allclose(p, [0.8966, 0.0, 0.65]) and np.allclose(q, quat / np.linalg.norm(quat), atol=1e-4)
    # distance x1.5 from the pivot (0, 0, 0.8): x 0.8966 * 1.5, z 0.8 - 0.15 * 1.5; the orientation kept
    p, q2 = plus.camera_pose(pos, quat, (0, 0, 150, 0, 0))
    assert np.allclose(p, [1.3449, 0.0, 0.575]) and np.allclose(q2, q, atol=1e-4)
    # 90 deg about the world z axis: (x, y) -> (-y, x); the orientation turned by the same rotation
    p, q3 = plus.camera_pose(pos, quat, (90, 0, 100, 0, 0))
    c = np.sqrt(0.5)
    w, x, y, z = quat
    turned = np.array([c * w - c * z, c * x - c * y, c * y + c * x, c * z + c * w])  # (c, 0, 0, c) * q
    assert np.allclose(p, [0.0, 0.8966, 0.65], atol=1e-4) and np.allclose(q3, turned / np.linalg.norm(turned), atol=2e-4)
    # V = 15: -15 deg about y through the pivot: x = cos15 * 0.8966 + sin15 * 0.15, z = 0.8 + sin15 * 0.8966 - cos15 * 0.15
    p, _ = plus.camera_pose(pos, quat, (0, 15, 100, 0, 0))
    s15, c15 = np.sin(np.radians(15)), np.cos(np.radians(15))
    assert np.allclose(p, [round(c15 * 0.8966 + s15 * 0.15, 4), 0.0, round(0.8 + s15 * 0.8966 - c15 * 0.15, 4)],
                       atol=2e-4)
    assert p[2] > 0.65  # the camera rises
    # ER / EV turn the orientation only: the view axis (-z of the camera) yaws by ER about world z
    p, q4 = plus.camera_pose(pos, quat, (0, 0, 100, 10, 0))
    assert np.allclose(p, [0.8966, 0.0, 0.65])
    fwd = lambda qq: -plus._rotate(qq, np.array([0.0, 0.0, 1.0]))  # noqa: E731
    a0, a1 = np.degrees(np.arctan2(fwd(q)[1], fwd(q)[0])), np.degrees(np.arctan2(fwd(q4)[1], fwd(q4)[0]))
    assert abs((a1 - a0) - 10.0) < 0.1


def test_robot_variants():
    """Variant I: the Panda's home joints + a unit 7-D direction x 0.1 ceil(I / 100) rad; variant 1 is the
    benchmark's first robot class (its values, read from its robot file)."""
    assert np.allclose(plus.robot_init_qpos(1), [0.02097405, -0.16687568, 0.02734903, -2.38028663, -0.00988726,
                                                  2.21686563, 0.85208136], atol=1e-7)
    for i, norm in ((100, 0.1), (101, 0.2), (250, 0.3), (500, 0.5)):
        assert abs(np.linalg.norm(plus.robot_init_qpos(i) - plus.PANDA_HOME) - norm) < 1e-9
    assert not np.allclose(plus.robot_init_qpos(2), plus.robot_init_qpos(3))
    with pytest.raises(ValueError, match="initstate"):
        plus.robot_init_qpos(501)


def _checker(size=64) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size]
    img = (((yy // 4 + xx // 4) % 2) * 200 + 30).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def test_noise_kernels_and_their_severities():
    assert plus_noise.family_severity(1) == ("motion_blur", 1)
    assert plus_noise.family_severity(10) == ("motion_blur", 10)
    assert plus_noise.family_severity(11) == ("gaussian_blur", 1)
    assert plus_noise.family_severity(37) == ("fog", 7)
    assert plus_noise.family_severity(50) == ("glass_blur", 10)
    with pytest.raises(ValueError, match="noise"):
        plus_noise.family_severity(51)
    img = _checker(128)  # (at 64 px severity 1's Gaussian, 1 px of a 256 px frame, rounds away)
    for family_start in (1, 11, 21, 31, 41):  # severity 1 and 10 of each family: 10 destroys more detail
        lo = plus_noise.corrupt(img, family_start, np.random.default_rng(0))
        hi = plus_noise.corrupt(img, family_start + 9, np.random.default_rng(0))
        assert lo.shape == img.shape and lo.dtype == np.uint8
        d_lo, d_hi = np.abs(lo.astype(int) - img).mean(), np.abs(hi.astype(int) - img).mean()
        assert 0 < d_lo < d_hi, (family_start, d_lo, d_hi)
        again = plus_noise.corrupt(img, family_start + 9, np.random.default_rng(0))
        assert np.array_equal(hi, again)  # seeded: an episode repeats
    # the Gaussian's sigma is in pixels of a 256 px frame: the same blur, relative to the frame, at 64 and 256 px
    big = np.kron(_checker(), np.ones((4, 4, 1), np.uint8))
    small_b = plus_noise.corrupt(_checker(), 15, np.random.default_rng(0)).astype(float)
    big_b = plus_noise.corrupt(big, 15, np.random.default_rng(0)).astype(float)
    assert abs(small_b.std() - big_b.std()) < 0.15 * big_b.std()
    # the motion blur is one-sided: an impulse spreads along one direction from where it was
    dot = np.zeros((64, 64, 3), np.uint8)
    dot[32, 32] = 255
    trail = plus_noise.motion_blur(dot, 8, 3, 0.0)[..., 0]
    assert trail[32, 24:32].sum() > 0 and trail[32, 33:45].sum() == 0 and trail[[31, 33]].sum() == 0


def test_skipped_instances_are_named_and_counted(clone):
    """With the installed simulator (or none): the light / background problem classes and the `_add_` object are
    missing, so those instances are skipped with the reason; the report counts them and calls the Total partial."""
    insts = plus.catalog(clone)
    by = _by_id(insts)
    for i in (8, 10, 11):
        assert by[i].needs and not by[i].runnable, by[i]
    try:  # with the simulator: instance 9's class only sets stock floor / wall styles, so it is built from them
        import libero.libero  # noqa: F401

        assert by[9].runnable and by[9].styles == ("Libero_Floor_Manipulation", "dark", "dark-blue")
        assert any("jar_of_fixture" in n for n in by[11].needs)
        assert any("Libero_Floor_Manipulation_floor_light_sync_fixture_1" in n for n in by[8].needs)
    except ImportError:  # without it, what every instance lacks is the simulator itself, named with its install
        assert not by[9].runnable
        assert all(any("make install-libero" in n for n in by[i].needs) for i in (8, 9, 10, 11))
    counts = plus.summary(insts)
    assert counts["light"] == {"selected": 1, "runnable": 0} and counts["background"]["runnable"] == int(by[9].runnable)
    # the report of an evaluation that ran the rest
    run = [i for i in insts if i.runnable]
    records = [{"key": i.key, "group": i.axis, "level": i.level, "task": i.task, "success": k % 2 == 0}
               for k, i in enumerate(run)]
    cfg = {"instances": [{"axis": i.axis} for i in run], "suites": ["libero_object"], "limit": None,
           "instruction": "benchmark",
           "skipped": [{"key": i.key, "axis": i.axis, "level": i.level, "needs": list(i.needs)}
                       for i in insts if not i.runnable]}
    res = report.summarize(records, groups=sorted({i.axis for i in insts}), levels=[1, 2, 3, 4, 5],
                           tasks=[f"libero_object/{TASK}"], suite="libero-plus")
    res["libero_plus"] = report.plus_counts(records, cfg)
    c = res["libero_plus"]
    if len(run) == 9:  # the simulator is installed: everything else runs
        assert c["categories"]["light"] == {"selected": 1, "run": 0, "skipped": 1}
        assert c["categories"]["background"] == {"selected": 2, "run": 1, "skipped": 1} and c["run"] == 9
    assert not c["complete"] and c["selected"] == 12
    md = report.plus_markdown(res)
    assert "(partial)" in md and "Partial" in md and "instances run / selected" in md
    assert "| Model | Camera | Robot | Language | Light | Background | Noise | Layout | Total |" in md
    json.dumps(res)


def test_initial_state_files_are_read_without_running_code(clone, tmp_path):
    states = plus.load_states(clone / plus.INIT_DIR / "libero_object" / f"{TASK}.pruned_init")
    assert states.ndim == 2 and states.dtype == np.float64
    one = plus.load_states(clone / plus.INIT_DIR / "libero_newobj" / "libero_object" / f"{TASK}_level2_sample1.pruned_init")
    assert one.shape == (1, states.shape[1])

    class Evil:
        def __reduce__(self):
            return (print, ("ran",))

    import torch

    torch.save(Evil(), tmp_path / "evil.pruned_init")
    with pytest.raises(ValueError, match="only numpy arrays"):
        plus.load_states(tmp_path / "evil.pruned_init")


# ---- in the simulator (the `libero` extra) -------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_env(clone):
    pytest.importorskip("libero.libero", reason="the optional `libero` extra is not installed")
    from worldpilot.sim.libero import LiberoEnv

    env = LiberoEnv(f"libero_object/{TASK}", image_size=64)
    yield env
    env.close()


def _reset(env, inst):
    env.set_perturbation(inst)
    obs, _ = env.reset(seed=0)
    return obs


def _mean_diff(a, b) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def test_instances_in_the_simulator(sim_env, clone):
    """Each category changes what the benchmark changes: the camera the agentview only (LIBERO's own camera, moved
    by the formula), the robot variant the arm's start, a language instance the instruction, noise the agentview
    frames; a layout instance builds its own scene and the next instance the task's again."""
    env, by = sim_env, _by_id(plus.catalog(clone))
    env.set_perturbation(None)
    clean = env.reset(seed=0)[0]
    plain = _reset(env, by[7])  # language: view (0, 0, 100, 0, 0), no robot variant, no noise
    assert plain["instruction"] == REWRITE and env.fixed_agentview
    assert _mean_diff(plain["agentview"], clean["agentview"]) < 2.0  # LIBERO's camera where our free camera is
    # the same scene: moving the camera recomputes only the cameras' poses, so the wrist view is the same to the pixel
    assert np.array_equal(plain["wrist"], clean["wrist"]) and np.allclose(plain["state"], clean["state"], atol=1e-6)
    far = _reset(env, by[4])  # distance x1.5
    assert np.allclose(env.model.cam_pos[env.agent_cam], [1.3449, 0.0, 0.575])
    assert _mean_diff(far["agentview"], plain["agentview"]) > 10 and np.array_equal(far["wrist"], plain["wrist"])
    home = env.joint_pos.copy()
    _reset(env, by[5])  # robot variant 7: the controller starts from its joints, the arm settles toward them
    moved = env.joint_pos - home
    assert np.linalg.norm(moved) > 0.01, moved
    noisy = _reset(env, by[2])  # glass blur, severity 1
    assert noisy["instruction"].endswith("initstate 0 noise 41")
    assert _mean_diff(noisy["agentview"], plain["agentview"]) > 1.0 and np.array_equal(noisy["wrist"], plain["wrist"])
    step = env.step(np.zeros(7))[0]
    assert _mean_diff(step["agentview"], env._renderer.render(env.data, env.agent_cam)[:, ::-1]) > 1.0  # every frame
    styled = _reset(env, by[9])  # background: the floor and walls of its problem class, the same arm and objects
    assert env.scene_file == by[9].bddl and _mean_diff(styled["agentview"], plain["agentview"]) > 5
    assert np.allclose(styled["state"], plain["state"], atol=1e-6)
    layout = by[12]
    assert env.rebuilds_for(layout)
    _reset(env, layout)
    assert env.scene_file == layout.bddl and env.init_states.shape[0] == 1
    assert env.rebuilds_for(by[7]) and not env.rebuilds_for(layout)
    _reset(env, by[7])
    assert env.scene_file is None
    env.set_perturbation(None)
    again = env.reset(seed=0)[0]
    assert not env.fixed_agentview and np.array_equal(again["agentview"], clean["agentview"])
