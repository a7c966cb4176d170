"""The LIBERO suite: real LIBERO scenes on robosuite, rendered by the project's renderer; skipped where the optional
`libero` extra is not installed. One env (built once, ~5 s) serves the tests."""

import argparse

import mujoco
import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="the optional `libero` extra is not installed")

from worldpilot.data.reader import LeRobotDataset  # noqa: E402
from worldpilot.sim import collect  # noqa: E402
from worldpilot.sim.libero import DEFAULT_TASKS, LiberoEnv, make_expert, plus, plus_noise  # noqa: E402
from worldpilot.sim.libero import axes as LA  # noqa: E402
from worldpilot.sim.libero import scene as LS  # noqa: E402
from worldpilot.sim.libero.tasks import ALL_TASKS, MAX_STEPS, instruction, paraphrase  # noqa: E402
from worldpilot.sim.perturbations import Perturbation  # noqa: E402
from worldpilot.sim.suites import get_suite  # noqa: E402

TASK = DEFAULT_TASKS[0]  # pick up the alphabet soup and place it in the basket
SIZE = 64


@pytest.fixture(scope="module")
def env():
    e = LiberoEnv(TASK, image_size=SIZE)
    collect._ENVS[("libero", TASK, SIZE, None)] = e  # the collect test rolls out on this env too
    yield e
    collect._ENVS.pop(("libero", TASK, SIZE, None), None)
    e.close()


@pytest.fixture(scope="module")
def clean(env):
    env.set_perturbation(None)
    return env.reset(seed=0)[0]


def _perturbed(env, axis, level, seed=0):
    env.set_perturbation(Perturbation(axis, level, seed=0))
    obs, _ = env.reset(seed=seed)
    env.set_perturbation(None)
    return obs


def _diff(a, b) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def test_reset_and_step_shapes(env, clean):
    assert set(clean) == {"agentview", "wrist", "state", "instruction"}
    for k in ("agentview", "wrist"):
        assert clean[k].shape == (SIZE, SIZE, 3) and clean[k].dtype == np.uint8 and clean[k].std() > 5
    assert clean["state"].shape == (8,) and clean["state"].dtype == np.float32
    assert clean["instruction"] == "pick up the alphabet soup and place it in the basket"
    assert env.action_space.shape == (7,) and env.max_steps == MAX_STEPS["libero_object"] == 280
    # the state is LIBERO's: eef position, axis-angle (the gripper points down: |angle| near pi), finger qpos
    assert abs(np.linalg.norm(clean["state"][3:6]) - np.pi) < 0.2 and clean["state"][6] > 0 > clean["state"][7]
    obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert obs["state"].shape == (8,) and reward == 0.0 and not terminated and not truncated
    assert info["success"] is False and info["task"] == TASK and info["steps"] == 1
    with pytest.raises(ValueError, match="action: expected 7 values"):
        env.step(np.zeros(4))


def test_seed_picks_the_initial_state_and_reproduces_it(env, clean):
    again, info = env.reset(seed=0)
    assert info["init_state"] == 0 and np.array_equal(again["state"], clean["state"])
    assert np.array_equal(again["agentview"], clean["agentview"]) and np.array_equal(again["wrist"], clean["wrist"])
    other, info = env.reset(seed=1)
    assert info["init_state"] == 1 and _diff(other["agentview"], clean["agentview"]) > 0.5
    assert env.reset(seed=53)[1]["init_state"] == 3  # seed mod the benchmark's 50 states
    assert env.reset(seed=7, options={"init_state": 2})[1]["init_state"] == 2
    with pytest.raises(ValueError, match="init_state"):
        env.reset(options={"init_state": 50})


def test_truncated_at_max_steps(env):
    env.reset(seed=0)
    env.max_steps = 2
    try:
        assert not env.step(np.zeros(7))[3] and env.step(np.zeros(7))[3]
    finally:
        env.max_steps = MAX_STEPS["libero_object"]


def test_agentview_is_libero_camera_in_the_datasets_orientation(env, clean):
    """The free orbit camera starts where LIBERO's agentview camera is; frames are mirrored left-right from
    mujoco.Renderer's (robosuite's upside-down frames turned by 180 degrees, as in openpi's LIBERO data)."""
    env.reset(seed=0)
    cam = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
    own = env._renderer.render(env.data, cam)
    assert _diff(own[:, ::-1], clean["agentview"]) < 0.05 and _diff(own, clean["agentview"]) > 5


def test_unknown_task_lists_valid_ones():
    suite = get_suite("libero")
    assert suite.default_tasks == DEFAULT_TASKS and len(suite.all_tasks) == 40 and suite.fps == 20
    assert suite.state_names[0] == "eef_x" and len(suite.action_names) == 7
    with pytest.raises(ValueError, match="unknown libero tasks"):
        suite.check_tasks(["pick_up_the_milk_and_place_it_in_the_basket"])  # the suite prefix is part of the name
    with pytest.raises(KeyError, match="expected a LIBERO task"):
        LiberoEnv("libero_object/stack_the_cubes")


# ---- perturbation axes ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("axis", ["camera", "light", "background"])
def test_visual_axes_change_agentview_not_state(env, clean, axis):
    obs = _perturbed(env, axis, 3)
    assert _diff(obs["agentview"], clean["agentview"]) > 2.0, axis
    assert np.array_equal(obs["state"], clean["state"]) and obs["instruction"] == clean["instruction"]
    if axis == "camera":
        assert np.array_equal(obs["wrist"], clean["wrist"])
    env.reset(seed=0)
    assert np.array_equal(env._obs()["agentview"], clean["agentview"])  # the next reset restores the scene


def test_noise_corrupts_agentview_only(env, clean):
    obs = _perturbed(env, "noise", 3)
    assert _diff(obs["agentview"], clean["agentview"]) > 1.0
    assert np.array_equal(obs["wrist"], clean["wrist"]) and np.array_equal(obs["state"], clean["state"])


def test_language_rewords_the_instruction_only(env, clean):
    obs = _perturbed(env, "language", 3)
    assert obs["instruction"] != clean["instruction"] and np.array_equal(obs["agentview"], clean["agentview"])
    assert np.array_equal(obs["state"], clean["state"])
    rng = np.random.default_rng(0)
    assert all(paraphrase(t, lv, rng) != instruction(t) for t in ALL_TASKS for lv in (1, 2, 3, 4, 5))


def test_robot_axis_moves_the_start_joints_more_with_level(env, clean):
    """Official (the default): the arm starts from robot variant I's joints, the benchmark's home + 0.1 L rad; the
    earlier mechanism (axes="worldpilot"): a seeded offset in its level band, without contact."""
    env.reset(seed=0)
    start = env.joint_pos
    assert np.allclose(env._home_qpos, plus.PANDA_HOME)
    shift = {"official": [], "worldpilot": []}
    try:
        for style in shift:
            env.axes = style
            for lv in (1, 3, 5):
                _perturbed(env, "robot", lv)
                shift[style].append(float(np.linalg.norm(env.joint_pos - start)))
                if style == "official":
                    variant = LA.official(Perturbation("robot", lv, 0))["variant"]
                    assert env.official == {"variant": variant} and 100 * (lv - 1) < variant <= 100 * lv
                    assert np.array_equal(env.lib.env.robots[0].init_qpos, plus.robot_init_qpos(variant))
                else:
                    assert env.official == {} and LS.robot_contacts(env.model, env.data) == 0
    finally:
        env.axes = "official"
    for style, got in shift.items():
        assert 0.02 < got[0] < got[1] < got[2] < 0.6, (style, got)


def test_official_camera_and_noise_are_the_benchmarks_and_worldpilot_keeps_the_earlier(env, clean):
    """The official camera moves LIBERO's own agentview by `plus.camera_pose` of the drawn view (the wrist view and
    the state untouched); the official noise is `plus_noise.corrupt` of the drawn _noise_N on the clean frame, with
    the episode's generator. axes="worldpilot": the free camera orbits by `Perturbation.camera_pose`, the noise is
    image_noise's."""
    from worldpilot.sim import image_noise

    cam = Perturbation("camera", 3, seed=0)
    obs = _perturbed(env, "camera", 3)
    pos, quat = plus.camera_pose(*env._agent_default, LA.official(cam)["view"])
    assert env.fixed_agentview and np.allclose(env.model.cam_pos[env.agent_cam], pos)
    assert np.allclose(env.model.cam_quat[env.agent_cam], quat) and np.allclose(env.data.cam_xpos[env.agent_cam], pos)
    assert np.array_equal(obs["wrist"], clean["wrist"]) and np.array_equal(obs["state"], clean["state"])
    noise = Perturbation("noise", 3, seed=0)
    obs = _perturbed(env, "noise", 3)
    n = LA.official(noise)["noise"]
    assert np.array_equal(obs["agentview"], plus_noise.corrupt(clean["agentview"], n, np.random.default_rng([0, 11, 0])))
    env.axes = "worldpilot"
    try:
        obs = _perturbed(env, "camera", 3)
        assert not env.fixed_agentview and env.camera_pose == cam.camera_pose(env.base_pose)
        assert _diff(obs["agentview"], clean["agentview"]) > 2.0 and np.array_equal(obs["wrist"], clean["wrist"])
        obs = _perturbed(env, "noise", 3)
        want = image_noise.corrupt(clean["agentview"], noise.params["kind"], 3, noise.params["angle"],
                                   np.random.default_rng([0, 11, 0]))
        assert np.array_equal(obs["agentview"], want)
    finally:
        env.axes = "official"


def _segmentation(env) -> np.ndarray:
    """MuJoCo's segmentation render of the agentview: a geom id per pixel, mirrored as the images are."""
    r = env._renderer.renderer
    r.enable_segmentation_rendering()
    try:
        r.update_scene(env.data, camera=env._renderer.free_cam, scene_option=env._renderer.option)
        return r.render()[:, ::-1, 0]
    finally:
        r.disable_segmentation_rendering()


def _shows(env, seg, name) -> int:
    body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
    return int(np.isin(seg, np.flatnonzero(env.model.geom_bodyid == body)).sum())


def test_layout_axis_adds_objects_and_moves_them_not_the_robot(env, clean):
    env.reset(seed=0)
    names = [n for n, _ in env.objects]
    before, joints = np.stack([env.object_pos(n) for n in names]), env.joint_pos
    obs = _perturbed(env, "layout", 3)  # the scene rebuilt with two added objects
    added = env.added_names
    assert len(added) == 2 and [n for n, _ in env.objects if n not in added] == names
    moved = np.linalg.norm((np.stack([env.object_pos(n) for n in names]) - before)[:, :2], axis=1)
    # from the same initial state, displaced by 1.5-3 L cm (official: the benchmark's region shift of up to 3L cm)
    assert np.all(moved > 0.04) and np.all(moved < 0.1), moved
    assert np.abs(env.joint_pos - joints).max() < 0.02 and _diff(obs["agentview"], clean["agentview"]) > 1.0
    seg = _segmentation(env)
    for a in added:  # on the floor among the others, in view, apart from every other object
        assert abs(env.object_pos(a)[2] - before[:, 2].min()) < 0.1 and _shows(env, seg, a) > 3, a
        for n, _ in env.objects:
            gap = np.linalg.norm(env.object_pos(a)[:2] - env.object_pos(n)[:2]) - env._radius[a] - env._radius[n]
            assert n == a or gap > 0.0, (a, n, gap)
    assert not env.success()
    env.reset(seed=0)  # no perturbation: the task's own scene again, exactly
    assert env.added == () and np.array_equal(env._obs()["agentview"], clean["agentview"])


def test_layout_objects_stand_on_a_table_scene_and_stay_there():
    """On a table scene (libero_spatial) the added objects stand on the table top where a ray down meets it first,
    at their own resting height, and do not fall or sink over 10 steps."""
    task = next(t for t in ALL_TASKS if t.startswith("libero_spatial"))
    e = LiberoEnv(task, image_size=32, perturbation=Perturbation("layout", 5, seed=0))
    try:
        e.reset(seed=0)
        assert len(e.added_names) == 3
        table = min(float(e.object_pos(n)[2]) for n, _ in e.objects if n not in e.added_names)
        start = np.array([e.object_pos(n) for n in e.added_names])
        for _ in range(10):
            e.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        end = np.array([e.object_pos(n) for n in e.added_names])
        assert np.all(np.abs(start[:, 2] - table) < 0.1), (start[:, 2], table)  # on the table, not the floor
        assert np.abs(end - start).max() < 0.01, end - start
    finally:
        e.close()


def test_layout_bddl_adds_objects_on_the_scene_fixture():
    from libero.libero import get_libero_path

    from worldpilot.sim.libero import distractors as LD
    from worldpilot.sim.libero.env import _bddl_path

    assert get_libero_path("bddl_files") in _bddl_path(TASK)
    for task, fixture in ((TASK, "floor"), (next(t for t in ALL_TASKS if t.startswith("libero_spatial")), "main_table")):
        text = open(_bddl_path(task)).read()
        cats = LD.added_categories(task, 5, LD.scene_categories(text))
        assert len(cats) == 3 and not set(cats) & LD.scene_categories(text)
        assert [LD.added_categories(task, lv, LD.scene_categories(text)) for lv in (1, 3)] == [cats[:1], cats[:2]]
        out = LD.add_objects(text, cats)
        assert LD.scene_categories(out) == LD.scene_categories(text) | set(cats)
        assert LD.support_fixture(text) == fixture and all(f"(On {c}_1 {fixture}_wp_distractor_" in out for c in cats)
    with pytest.raises(ValueError, match="level: expected 1..5"):
        LD.added_categories(TASK, 6)


def test_layout_footprints_bound_the_objects(env):
    """The layout axis keeps objects apart by radii read off their collision geoms: the basket's spans its 14 cm
    (robosuite's horizontal_radius says 2.5 cm), and no collision geom reaches past its object's radius."""
    env.reset(seed=0)
    m, d = env.model, env.data
    assert env._radius["basket_1"] > 0.06, env._radius
    for name, _ in env.objects:
        root = LS.object_root(m, name)
        for g in np.flatnonzero((m.body_rootid[m.geom_bodyid] == root) & (m.geom_contype != 0)):
            reach = np.linalg.norm(d.geom_xpos[g][:2] - d.xpos[root][:2])
            assert reach <= env._radius[name] + 1e-9, (name, g, reach, env._radius[name])


def test_layout_distractors_stand_in_no_scene_of_the_four_suites():
    """The zero-shot protocol's distractor split: the layout axis adds only objects that no scene of LIBERO-Spatial,
    -Object, -Goal or -10 holds, so no policy trained on any of them has seen one."""
    from worldpilot.sim.libero import distractors as LD
    from worldpilot.sim.libero.env import _bddl_path

    for task in ALL_TASKS:
        shown = LD.scene_categories(open(_bddl_path(task)).read())
        assert not shown & set(LD.CATEGORIES), (task, shown & set(LD.CATEGORIES))


def test_wrist_view_skips_the_arm_links_with_the_same_pixels(env):
    env.reset(seed=0)
    full = mujoco.MjvOption()
    full.geomgroup[:] = env._renderer.option.geomgroup
    for _ in range(2):
        r = env._renderer
        r.renderer.update_scene(env.data, camera=env.wrist_cam, scene_option=full)
        for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            r.renderer.scene.flags[f] = 0
        assert np.array_equal(r.renderer.render(), r.render(env.data, env.wrist_cam))
        for _ in range(12):
            env._advance(np.array([0.6, -0.5, -0.4, 0.0, 0.0, 0.3, 0.0]))


# ---- expert, collect, eval --------------------------------------------------------------------------------------


def test_expert_puts_the_soup_in_the_basket(env):
    env.reset(seed=0)
    expert = make_expert(env, noise=0.1, seed=0)
    for _ in range(env.max_steps):
        executed, clean = expert.act_pair()
        assert np.all(np.abs(executed) <= 1.0) and clean[6] in (-1.0, 1.0)
        if env._advance(executed):
            break
    assert env.success() and expert.phase in ("lower", "release")


def _args(out, **kw):
    p = argparse.ArgumentParser()
    collect.add_arguments(p)
    argv = ["--suite", "libero", "--out", str(out), "--tasks", TASK, "--episodes", "1", "--no-progress",
            "--image-size", str(SIZE), "--noise", "0.05"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


@pytest.fixture(scope="module")
def demos(env, tmp_path_factory):
    """One expert episode of TASK, written by `collect --suite libero` (on the module's env, set to start as
    collect's own envs do: `Suite.train_env`, a sampled scene rather than a saved initial state)."""
    out = tmp_path_factory.mktemp("libero-demos") / "libero"
    assert get_suite("libero").train_env == {"starts": "sampled"}
    env.starts = "sampled"
    try:
        assert collect.run(_args(out)) == 0
        assert env.init_index == -1  # the episode started from no saved state
    finally:
        env.starts = "benchmark"
    return out


def test_collect_writes_a_lerobot_dataset_the_reader_takes(demos, tmp_path):
    out = demos
    ds = LeRobotDataset(out, action_horizon=4)
    assert ds.meta.info["fps"] == 20 and ds.meta.info["robot_type"] == "panda"
    assert ds.meta.info["total_episodes"] == 1
    assert ds.meta.info["features"]["action"]["names"] == list(get_suite("libero").action_names)
    s = ds[0]
    assert s["images"].shape == (2, SIZE, SIZE, 3) and tuple(s["state"].shape) == (8,)
    assert tuple(s["actions"].shape) == (4, 7) and s["instruction"] == instruction(TASK)
    assert collect.run(_args(tmp_path / "bad", tasks="libero_goal/turn_on_the_stove,stack")) == 2


def test_eval_cli_runs_a_checkpoint_trained_on_collected_libero_demos(demos, tmp_path):
    """collect -> train (a few steps, on the expert's LIBERO episode) -> `worldpilot eval --suite libero`."""
    import json

    from worldpilot.cli import main

    run, out = tmp_path / "run", tmp_path / "eval"
    assert main(["train", "--data", str(demos), "--preset", "baseline", "--out", str(run), "--batch-size", "4",
                 "--steps", "3", "--threads", "1", "--no-progress"]) == 0
    cfg = json.loads((run / "checkpoint" / "config.json").read_text())
    assert cfg["step"] == 3 and cfg["model"]["action_dim"] == 7 and cfg["model"]["state_dim"] == 8
    argv = ["eval", "--checkpoint", str(run), "--suite", "libero", "--out", str(out), "--tasks", TASK,
            "--episodes", "1", "--axes", "camera", "--levels", "1", "--max-steps", "4", "--workers", "1",
            "--envs-per-worker", "1", "--videos", "1", "--no-progress"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["suite"] == "libero" and res["episodes"] == 2 and len(res["videos"]) == 1
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert {r["group"] for r in records} == {"id", "camera"} and all(r["steps"] == 4 for r in records)
    assert all(r["instruction"] == instruction(TASK) for r in records)
    assert json.loads((out / "eval_config.json").read_text())["libero_axes"] == "official"  # the default
    with pytest.raises(ValueError, match="libero_axes: 'official' vs 'worldpilot'"):  # its episodes ran the official
        main([*argv, "--libero-axes", "worldpilot"])
    assert main([*argv, "--libero-axes", "official"]) == 0  # the same setting resumes: nothing left to run
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 2


def test_eval_runs_libero_plus_instances_and_reports_the_skipped(demos, tmp_path):
    """`eval --suite libero-plus` on a fixture clone (tests/plus_fixture.py), three of its categories: one trial per
    runnable instance (a layout instance on a scene of its own), the light and `_add_` instances skipped and counted,
    the leaderboard table marked partial; a re-run resumes (nothing left to do); another selection is refused. (Every
    category's effect in the simulator: tests/test_libero_plus.py.)"""
    import json

    from tests.plus_fixture import make_clone
    from worldpilot.cli import main

    clone, run, out = make_clone(tmp_path / "clone"), tmp_path / "run", tmp_path / "eval"
    assert main(["train", "--data", str(demos), "--preset", "baseline", "--out", str(run), "--batch-size", "4",
                 "--steps", "2", "--threads", "1", "--no-progress"]) == 0
    cmd = ["eval", "--checkpoint", str(run), "--suite", "libero-plus", "--libero-plus-root", str(clone), "--out",
           str(out), "--categories", "camera,light,layout", "--max-steps", "3", "--workers", "1",
           "--envs-per-worker", "2", "--videos", "1", "--no-progress"]
    assert main(cmd) == 0
    res = json.loads((out / "results.json").read_text())
    c = res["libero_plus"]
    assert (c["run"], c["skipped"], c["selected"], c["complete"]) == (3, 2, 5, False)
    assert c["categories"]["camera"] == {"selected": 2, "run": 2, "skipped": 0}
    assert c["categories"]["layout"] == {"selected": 2, "run": 1, "skipped": 1}
    assert c["categories"]["robot"] == {"selected": 0, "run": 0, "skipped": 0}
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 3 and all(r["key"].startswith("plus/libero_object/") for r in records)
    by = {r["key"]: r for r in records}
    assert by["plus/libero_object/4"]["instruction"].endswith("view 0 0 150 0 0 initstate 0")
    assert res["total"]["episodes"] == 3 and len(res["videos"]) == 1
    table = (out / "table.md").read_text()
    assert "3 / 5 (partial)" in table and "| Model | Camera |" in table
    assert main(cmd) == 0  # resumes: every instance has its record
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3
    with pytest.raises(ValueError, match="libero_plus: limit None vs 1 .3 vs 2 instances"):
        main(cmd + ["--limit", "1"])  # another selection in the same --out: refused, nothing lost
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3
    # `compare` pairs two evaluations by instance (here the same one twice: every difference 0)
    assert main(["compare", str(out), str(out), "--json", str(tmp_path / "cmp.json")]) == 0
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    assert cmp["episodes"] == 3 and "id" not in cmp["a"] and cmp["diff"]["total"]["diff"] == 0.0


def test_collect_on_libero_plus_instances(tmp_path):
    """`collect --suite libero-plus`: expert demonstrations under the fixture's camera and robot instances, one per
    slot in the catalog's order, each with the instruction the benchmark gives; the instances are the dataset's
    recorded setting, and a bad selection is named."""
    import json

    from tests.plus_fixture import make_clone
    from worldpilot.cli import main

    clone, out = make_clone(tmp_path / "clone"), tmp_path / "plus-demos"
    args = ["collect", "--suite", "libero-plus", "--libero-plus-root", str(clone), "--categories", "camera,robot",
            "--limit", "1", "--episodes", "2", "--out", str(out), "--image-size", str(SIZE), "--noise", "0",
            "--no-progress"]
    assert main(args) == 0
    ds = LeRobotDataset(out, action_horizon=4)
    assert ds.meta.info["total_episodes"] == 2 and ds.meta.info["robot_type"] == "panda"
    cfg = json.loads((out / collect.CONFIG_FILE).read_text())
    assert cfg["suite"] == "libero-plus" and cfg["tasks"] == ["plus/libero_object/3", "plus/libero_object/5"]
    instructions = {ds[i]["instruction"] for i in range(0, len(ds), 7)} | {ds[len(ds) - 1]["instruction"]}
    base = "pick up the alphabet soup and place it in the basket"
    assert instructions == {f"{base} view 30 15 100 0 0 initstate 0", f"{base} view 0 0 100 0 0 initstate 7"}
    assert main(["collect", "--suite", "libero-plus", "--episodes", "1", "--out", str(tmp_path / "x")]) == 2


# ---- the render's simplified meshes, the grounding set ------------------------------------------------------------


def test_simplified_meshes_draw_the_same_scene_and_leave_the_physics_alone(env):
    """The default env draws its meshes simplified (`mesh_cell`); against the full meshes: far fewer faces, the
    colliding meshes untouched, nearly the same pixels, and the same physics step for step."""
    full = LiberoEnv(TASK, image_size=SIZE, mesh_cell=0.0)
    try:
        assert full.mesh_faces[0] == full.mesh_faces[1] == env.mesh_faces[0]
        assert env.mesh_faces[1] < 0.4 * env.mesh_faces[0], env.mesh_faces
        m = env.model
        colliding = {int(m.geom_dataid[g]) for g in range(m.ngeom)
                     if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and (m.geom_contype[g] or m.geom_conaffinity[g])}
        assert colliding and all(m.mesh_facenum[i] == full.model.mesh_facenum[i] for i in colliding)
        a, b = env.reset(seed=3)[0], full.reset(seed=3)[0]
        for view in ("agentview", "wrist"):
            assert 0.0 < _diff(a[view], b[view]) < 5.0, view
        act = np.array([0.5, -0.3, -0.4, 0.0, 0.0, 0.2, 1.0])
        for _ in range(5):
            env._advance(act)
            full._advance(act)
        assert np.allclose(env.data.qpos, full.data.qpos, atol=1e-9)
    finally:
        full.close()


def test_grounding_labels_the_named_object_and_the_basket_where_they_show(env):
    """The labels' disks sit on the target's and the basket's pixels in the mirrored agentview (MuJoCo's
    segmentation render says which pixels show which body)."""
    from worldpilot.sim.libero import grounding as LG

    env.reset(seed=0)
    images, heat, fine = LG.label_scene(env, grid=SIZE // 8)
    obs = env._obs()
    assert np.array_equal(images[0], obs["agentview"]) and np.array_equal(images[1], obs["wrist"])
    seg = _segmentation(env)
    f = SIZE // 2
    for k, name in enumerate(env.lib.env.obj_of_interest[:2]):
        body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
        shows = np.isin(seg, np.flatnonzero(env.model.geom_bodyid == body))
        assert shows.sum() > 3 and heat[0, k].sum() > 0, name
        rows, cols = np.nonzero(fine[0, k].reshape(f, f))
        centre = np.array([rows.mean(), cols.mean()]) * 2 + 1  # 2 x 2 blocks -> pixels
        seen = np.argwhere(shows).mean(0)
        assert np.linalg.norm(centre - seen) < 4.0, (name, centre, seen)
    g = LG.geometry(env)
    target, goal = LG.points(env)
    assert np.allclose(g[8:11], target * 10) and np.allclose(g[:3], (target - env.eef_pos) * 10)


def test_grounding_shard_is_expert_frames_of_the_tasks(env):
    from worldpilot.sim.libero import grounding as LG

    shard = LG.make_shard(0, 8, 0, SIZE, SIZE // 8, [TASK], shard_size=8)
    assert shard["images"].shape == (8, 2, SIZE, SIZE, 3) and shard["trajectory"].all()
    assert set(shard["task"]) == {TASK} and shard["has_goal"].all()
    assert (shard["heat"][:, 0].astype(np.float32).sum(-1) > 0).all()  # both points in every agentview
    assert len({float(s[2]) for s in shard["state"]}) > 4  # the arm moves along the episode
