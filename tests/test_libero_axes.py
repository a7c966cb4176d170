"""`--suite libero`'s seeded axes under the official mechanisms (worldpilot/sim/libero/axes.py), without a simulator:
the level -> parameter mapping of camera, robot, noise and layout against the benchmark's formulas (numbers worked
by hand here), growing with the level, fixed by the seed; the `worldpilot` style's parameters unchanged; the
`--libero-axes` setting from the command line to the envs, and into an evaluation's resume keys."""

import json

import mujoco
import numpy as np
import pytest

from worldpilot.errors import UserError
from worldpilot.eval import suite as eval_suite
from worldpilot.eval.rollout import EnvPool, RolloutSettings
from worldpilot.sim.libero import axes as LA
from worldpilot.sim.libero import plus, plus_noise
from worldpilot.sim.perturbations import Perturbation

SEEDS = range(40)
# a tabletop scene's agentview (pos, quat (w, x, y, z)), as the benchmark starts from
POS, QUAT = np.array([0.659, 0.0, 1.610]), np.array([0.6533, 0.2706, 0.2706, 0.6533])


def _official(axis, level, seed=0) -> dict:
    return LA.official(Perturbation(axis, level, seed))


def _first(axis, level, family) -> dict:
    """The first seed's parameters whose camera family is `family`."""
    return next(o for o in (_official(axis, level, s) for s in SEEDS) if o["family"] == family)


def _quat(axis, deg) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float), np.radians(deg))
    return q


def _mul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _same_rotation(a, b, atol=2e-4) -> bool:
    return np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol)


def test_robot_level_draws_a_variant_of_its_block_offset_0_1_L_rad():
    home = plus.PANDA_HOME
    for lv in (1, 2, 3, 4, 5):
        variants = {_official("robot", lv, s)["variant"] for s in SEEDS}
        assert min(variants) > 100 * (lv - 1) and max(variants) <= 100 * lv and len(variants) > 20, (lv, variants)
        for i in sorted(variants)[:3]:
            d = np.random.RandomState(42).randn(i, 7)[-1]  # the benchmark's I-th direction, worked here
            offset = plus.robot_init_qpos(i) - home
            assert abs(np.linalg.norm(offset) - 0.1 * lv) < 1e-12
            assert np.allclose(offset, d / np.linalg.norm(d) * 0.1 * lv, atol=1e-12)
    assert _official("robot", 3, 0) == {"variant": 240} == _official("robot", 3, 0)  # the seed fixes it
    assert _official("robot", 3, 1) != _official("robot", 3, 0)


def test_camera_families_and_their_bands_grow_with_the_level():
    for lv in (1, 2, 3, 4, 5):
        drawn = [_official("camera", lv, s) for s in range(200)]
        assert {o["family"] for o in drawn} == set(LA.CAMERA_FAMILIES)
        for o in drawn:
            h, v, s, er, ev = o["view"]
            if o["family"] in ("azimuth", "azimuth_elevation"):  # |H| in (15 (L-1), 15 L], level 1 from 4 / 1
                low = max(15 * (lv - 1) + 1, 4 if o["family"] == "azimuth" else 1)
                assert low <= abs(h) <= 15 * lv and v == (15 if o["family"] == "azimuth_elevation" else 0)
                assert (s, er, ev) == (100, 0, 0)
            elif o["family"] == "distance":  # S in [115, 132] at level 1, then (115 + 17 (L-1), 115 + 17 L]
                assert (115 if lv == 1 else 115 + 17 * (lv - 1) + 1) <= s <= 115 + 17 * lv and (h, v, er, ev) == (0,) * 4
            else:  # one of ER / EV is +-2L, the other even, nonzero, at most 2L
                mags = sorted((abs(er), abs(ev)))
                assert mags[1] == 2 * lv and mags[0] in range(2, 2 * lv + 1, 2) and (h, v, s) == (0, 0, 100)
        assert {np.sign(o["view"][0]) for o in drawn if o["family"] == "azimuth"} == {-1, 1}
    # every family's view moves the camera farther (or turns it more) as the level rises, over the seeds
    for family in LA.CAMERA_FAMILIES:
        moved = []
        for lv in (1, 2, 3, 4, 5):
            views = [o["view"] for o in (_official("camera", lv, s) for s in range(200)) if o["family"] == family]
            poses = [plus.camera_pose(POS, QUAT, v) for v in views]
            moved.append(np.mean([np.linalg.norm(p - POS) + 2 * np.arccos(min(1.0, abs(q @ (QUAT / np.linalg.norm(QUAT)))))
                                  for p, q in poses]))
        assert all(a < b for a, b in zip(moved, moved[1:])), (family, moved)


def test_camera_pose_of_each_drawn_family_is_the_benchmarks_formula():
    """The drawn view through `plus.camera_pose` against the formula worked by hand: pivot (0, 0, 0.8); V about the
    world y axis through it, H about the world z axis, S scales the distance from it, ER / EV turn only the
    orientation (ER about world z, then EV about world y); 4 decimals as the benchmark rounds."""
    q0 = QUAT / np.linalg.norm(QUAT)
    h = _first("camera", 2, "azimuth")["view"][0]
    pos, quat = plus.camera_pose(POS, QUAT, (h, 0, 100, 0, 0))
    c, s = np.cos(np.radians(h)), np.sin(np.radians(h))
    assert np.allclose(pos, [0.659 * c, 0.659 * s, 1.610], atol=1e-4)
    assert _same_rotation(quat, _mul(_quat((0, 0, 1), h), q0))
    h, v = _first("camera", 4, "azimuth_elevation")["view"][:2]
    pos, quat = plus.camera_pose(POS, QUAT, (h, v, 100, 0, 0))
    # 15 deg up about y through the pivot: x = 0.659 cos 15 - 0.81 sin 15, z = 0.8 + 0.659 sin 15 + 0.81 cos 15
    x, z = 0.659 * np.cos(np.radians(15)) - 0.81 * np.sin(np.radians(15)), \
        0.8 + 0.659 * np.sin(np.radians(15)) + 0.81 * np.cos(np.radians(15))
    c, s = np.cos(np.radians(h)), np.sin(np.radians(h))
    assert v == 15 and np.allclose(pos, [x * c, x * s, z], atol=2e-4) and z > 1.610  # it rises
    assert _same_rotation(quat, _mul(_quat((0, 0, 1), h), _mul(_quat((0, 1, 0), -15), q0)), atol=4e-4)
    scale = _first("camera", 5, "distance")["view"][2]
    pos, quat = plus.camera_pose(POS, QUAT, (0, 0, scale, 0, 0))
    assert 184 <= scale <= 200
    assert np.allclose(pos, [0.659 * scale / 100, 0.0, 0.8 + 0.81 * scale / 100], atol=1e-4)
    assert _same_rotation(quat, q0)
    er, ev = _first("camera", 3, "orientation")["view"][3:]
    pos, quat = plus.camera_pose(POS, QUAT, (0, 0, 100, er, ev))
    assert np.allclose(pos, POS) and _same_rotation(quat, _mul(_quat((0, 1, 0), -ev), _mul(_quat((0, 0, 1), er), q0)))
    assert _first("camera", 3, "orientation") == _first("camera", 3, "orientation")


def _checker(size=128) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size]
    img = (((yy // 4 + xx // 4) % 2) * 200 + 30).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def test_noise_picks_an_official_family_at_severity_2L_minus_1_or_2L():
    img = _checker()
    change = {f: [] for f in plus_noise.FAMILIES}
    for lv in (1, 2, 3, 4, 5):
        drawn = [_official("noise", lv, s) for s in range(60)]
        assert {o["family"] for o in drawn} == set(plus_noise.FAMILIES)
        assert {o["severity"] for o in drawn} == {2 * lv - 1, 2 * lv}
        for o in drawn:  # N names the benchmark's _noise_N: family (N - 1) // 10, severity (N - 1) % 10 + 1
            n = o["noise"]
            assert plus_noise.FAMILIES[(n - 1) // 10] == o["family"] and (n - 1) % 10 + 1 == o["severity"]
        for f in plus_noise.FAMILIES:
            sev = [plus_noise.corrupt(img, 10 * plus_noise.FAMILIES.index(f) + k, np.random.default_rng(0))
                   for k in (2 * lv - 1, 2 * lv)]
            change[f].append(np.mean([np.abs(x.astype(int) - img).mean() for x in sev]))
    for f in ("motion_blur", "gaussian_blur", "fog"):  # the frame loses more of its detail level by level
        assert all(a < b for a, b in zip(change[f], change[f][1:])), (f, change[f])
    assert all(change[f][0] < change[f][-1] for f in ("zoom_blur", "glass_blur")), change
    # Gaussian blur's sigma is the severity in pixels of a 256 px frame: level 3 -> sigma 5 or 6
    assert plus_noise.GAUSSIAN[5 - 1] == 5.0 and plus_noise.GAUSSIAN[6 - 1] == 6.0
    assert _official("noise", 3, 0) == _official("noise", 3, 0) == {"noise": 36, "family": "fog", "severity": 6}


def test_layout_shift_follows_the_region_shift_and_the_other_axes_have_no_official_draw():
    assert [_official("layout", lv)["max_shift"] for lv in (1, 2, 3, 4, 5)] == pytest.approx([0.03, 0.06, 0.09,
                                                                                             0.12, 0.15])
    for axis in ("language", "light", "background"):
        assert _official(axis, 3) == {}
    assert LA.official(None) == {} and LA.official(Perturbation("camera", 0, 0)) == {}


def test_the_worldpilot_style_keeps_the_earlier_draws():
    """The earlier mechanisms' parameters (`Perturbation.params`, which `axes="worldpilot"` uses) are those of
    before: the camera's orbit bands, the noise kinds of image_noise."""
    p = Perturbation("camera", 3, 0).params
    assert 30 <= abs(p["d_azimuth"]) <= 45 and 6 <= abs(p["d_elevation"]) <= 9 and 1.4 <= p["distance_scale"] <= 1.6
    from worldpilot.sim import image_noise

    assert Perturbation("noise", 3, 0).params["kind"] in image_noise.KINDS


def test_style_errors_name_the_flag_expected_and_found():
    assert LA.check_style("official") == "official" and LA.check_style("worldpilot") == "worldpilot"
    with pytest.raises(UserError, match=r"--libero-axes: expected one of \['official', 'worldpilot'\].*found 'plus'"):
        LA.check_style("plus", "--libero-axes")
    assert LA.style_for("libero", None) == "official"
    assert LA.style_for("libero", "worldpilot") == "worldpilot"
    assert LA.style_for("tabletop", None) is None
    with pytest.raises(UserError, match="--libero-axes: only --suite libero.*found 'worldpilot'"):
        LA.style_for("tabletop", "worldpilot")
    with pytest.raises(UserError, match="--libero-axes: expected one of"):
        eval_suite.evaluate(lambda: None, eval_suite.EvalRun(out="unused", suite="libero", libero_axes="official-ish"))


def test_the_demo_hands_the_style_to_its_evaluations_and_checks_it_first(tmp_path, monkeypatch):
    from worldpilot.cli import main
    from worldpilot.experiments import demo
    from worldpilot.experiments.recipe import command

    def words(suite, style):  # the demo's evaluation flags for the style, as its eval commands write them
        return command("eval", **demo._libero_style(suite, style))[1:]

    assert words("libero", None) == ["--libero-axes", "official"]
    assert words("libero", "worldpilot") == ["--libero-axes", "worldpilot"]
    assert words("metaworld", None) == []
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="demo: --libero-axes: expected one of.*found 'both'"):
        main(["demo", "--suite", "libero", "--recipe", "smoke", "--libero-axes", "both", "--out", str(tmp_path / "d")])
    assert not (tmp_path / "d" / "data").exists()  # nothing collected


def test_the_setting_reaches_the_envs_and_the_help():
    from worldpilot.cli import build_parser

    args = build_parser("eval").parse_args(["eval", "--checkpoint", "RUN", "--suite", "libero", "--out", "E",
                                            "--libero-axes", "worldpilot"])
    assert args.libero_axes == "worldpilot"
    sub = next(a for a in build_parser("eval")._actions if a.__class__.__name__ == "_SubParsersAction")
    assert "worldpilot" in sub.choices["eval"].format_help() and "--libero-axes" in sub.choices["eval"].format_help()
    assert RolloutSettings(suite="libero", libero_axes="worldpilot").env_options == {"axes": "worldpilot"}
    assert RolloutSettings(suite="libero").env_options == {}
    with pytest.raises(ValueError, match="libero_axes"):
        RolloutSettings(suite="tabletop", libero_axes="official")
    with pytest.raises(ValueError, match="replan_every"):  # the other settings are still checked
        RolloutSettings(suite="libero", libero_axes="official", replan_every=0)
    made = []
    pool = EnvPool(32, "tabletop", env_options={"marker": 1})
    pool.suite = type("S", (), {"make_env": staticmethod(lambda task, **kw: made.append((task, kw)))})()
    pool.get("t", None)
    assert made == [("t", {"image_size": 32, "perturbation": None, "marker": 1})]


def test_a_resumed_evaluation_with_another_axes_style_is_refused(tmp_path):
    path = tmp_path / "eval_config.json"
    config = {"suite": "libero", "checkpoint": "RUN", "tasks": ["t"], "libero_axes": "official"}
    path.write_text(json.dumps(config))
    assert eval_suite._check_resume(path, dict(config))["libero_axes"] == "official"
    with pytest.raises(ValueError, match="libero_axes: 'official' vs 'worldpilot'"):
        eval_suite._check_resume(path, {**config, "libero_axes": "worldpilot"})
    # written before the setting existed: a LIBERO evaluation of the earlier mechanisms
    path.write_text(json.dumps({k: v for k, v in config.items() if k != "libero_axes"}))
    with pytest.raises(ValueError, match="libero_axes: 'worldpilot' vs 'official'"):
        eval_suite._check_resume(path, dict(config))
    assert eval_suite._check_resume(path, {**config, "libero_axes": "worldpilot"})["libero_axes"] == "worldpilot"
    tabletop = {"suite": "tabletop", "checkpoint": "RUN", "tasks": ["t"]}
    path.write_text(json.dumps(tabletop))
    assert eval_suite._check_resume(path, {**tabletop, "libero_axes": None})["libero_axes"] is None
