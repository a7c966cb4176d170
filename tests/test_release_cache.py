"""The World Pilot authors' precomputed Cosmos Policy cache through `worldpilot import-priors --format
worldpilot-release`, and the trajectory's units honoured on the policy's side.

A fake release (real per-frame shapes, three short episodes, numpy's np.savez into dataset folders) beside a tiny
LeRobot LIBERO dataset read through `--key-map libero`: the real command imports it (latents as one token per
camera, the [-1, 1] chunk recorded as normalized with Cosmos's min/max statistics, rate 1); every bad input is
refused naming the file, the field, the expected and the found. The same trajectory imported in raw units and in the
release's units then reaches wam-only, flow-init, per-step and raw-prior as the same Ã.
"""

import json
import shutil

import numpy as np
import pytest
import torch

from worldpilot.cli import main
from worldpilot.config import make_config
from worldpilot.data.normalize import (
    NormalizationError,
    Normalizer,
    normalize_prior,
    source_normalization,
    trajectory_units,
)
from worldpilot.data.reader import LeRobotDataset
from worldpilot.data.writer import LeRobotWriter
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.train.loader import BatchLoader
from worldpilot.wam import CachedPriors, PriorCache
from worldpilot.wam.external import import_priors

torch.set_num_threads(1)

NAME = "libero_spatial_no_noops_1.0.0_lerobot"  # the release's folders are named after the LeRobot datasets
LENGTHS = (4, 6, 5)
SIDE = 16
# Cosmos Policy's dataset statistics (its min/max normalization to [-1, 1]); the gripper spans -1..1 already
ACT_MIN = np.array([-0.9, -0.8, -0.95, -0.2, -0.3, -0.4, -1.0])
ACT_MAX = np.array([0.9, 0.85, 0.95, 0.25, 0.3, 0.35, 1.0])


def write_dataset(root):
    """A LeRobot v3.0 LIBERO conversion in miniature (images in the parquet files): 3 episodes, 15 frames."""
    cam = {"dtype": "image", "shape": [SIDE, SIDE, 3], "names": ["height", "width", "rgb"]}
    feats = {"observation.images.image": cam, "observation.images.wrist_image": dict(cam),
             "observation.state": {"dtype": "float32", "shape": [8], "names": None},
             "action": {"dtype": "float32", "shape": [7], "names": None}}
    rng = np.random.default_rng(0)
    with LeRobotWriter.create(root, 10, feats, robot_type="panda", use_videos=False) as w:
        for ep, n in enumerate(LENGTHS):
            for _ in range(n):
                w.add_frame({"observation.images.image": rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
                             "observation.images.wrist_image": rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
                             "observation.state": rng.normal(size=8).astype(np.float32),
                             "action": rng.uniform(ACT_MIN, ACT_MAX).astype(np.float32)})
            w.save_episode(f"task {ep}")
    return root


def release_arrays(ep: int, n: int) -> dict[str, np.ndarray]:
    """One episode file of the release: float16 latents and chunk (the chunk min/max-normalized), float32 value."""
    rng = np.random.default_rng(100 + ep)
    raw = rng.uniform(ACT_MIN, ACT_MAX, size=(n, 16, 7))
    chunk = 2 * (raw - ACT_MIN) / (ACT_MAX - ACT_MIN) - 1
    return {"future_image_latents": rng.normal(size=(n, 2, 16, 28, 28)).astype(np.float16),
            "action_chunk": chunk.astype(np.float16), "value": rng.uniform(0, 1, n).astype(np.float32)}


def write_release(root, lengths=LENGTHS, name=NAME):
    folder = root / name
    folder.mkdir(parents=True)
    for ep, n in enumerate(lengths):
        np.savez(folder / f"episode_{ep:06d}.npz", **release_arrays(ep, n))
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("release")
    data = write_dataset(base / NAME)
    cache = write_release(base / "cosmos_cache")
    write_release(base / "cosmos_cache", (3,), "libero_object_no_noops_1.0.0_lerobot")  # another suite's folder
    stats = base / "libero_dataset_statistics.json"
    stats.write_text(json.dumps({"actions_min": ACT_MIN.tolist(), "actions_max": ACT_MAX.tolist(),
                                 "proprio_min": [0.0] * 9, "proprio_max": [1.0] * 9}))
    out = base / "priors"
    code = main(["import-priors", "--format", "worldpilot-release", "--src", str(cache), "--data", str(data),
                 "--key-map", "libero", "--trajectory-stats", str(stats), "--out", str(out), "--shard-size", "4",
                 "--no-progress"])
    assert code == 0
    return {"base": base, "data": data, "cache": cache, "stats": stats, "out": out,
            "ds": LeRobotDataset(data, key_map="libero")}


def release_args(world, src, out, *extra):
    return ["import-priors", "--format", "worldpilot-release", "--src", str(src), "--data", str(world["data"]),
            "--key-map", "libero", "--out", str(out), "--no-progress", *extra]


def test_the_release_imports_into_an_ordinary_cache(world):
    ds = world["ds"]
    cache = PriorCache(world["out"], expect={"dataset_fingerprint": ds.fingerprint, "source": "cosmos-policy"})
    assert cache.shape("latent") == (2, 16 * 28 * 28) and cache.shape("trajectory") == (16, 7)
    assert "value" not in cache.manifest["fields"] and len(cache) == sum(LENGTHS)
    m = cache.manifest
    assert m["trajectory_units"] == "normalized" and m["trajectory_rate"] == 1.0 and m["dataset_fps"] == 10
    spec = m["trajectory_normalization"]
    assert spec["mode"] == "min_max" and spec["file"] == "libero_dataset_statistics.json"
    np.testing.assert_allclose(spec["min"], ACT_MIN) and np.testing.assert_allclose(spec["max"], ACT_MAX)
    assert m["release"] == {"dataset": NAME, "episodes": 3}
    assert m["imported_from"]["files"] == [f"{NAME}/episode_{e:06d}.npz" for e in range(3)]
    # every frame's row of its episode's file, the latent one token per camera ([wrist, primary] kept)
    for ep, start in ((0, 0), (1, 4), (2, 10)):
        want = release_arrays(ep, LENGTHS[ep])
        got = cache.get(list(range(start, start + LENGTHS[ep])))
        np.testing.assert_array_equal(got.latent.numpy(), want["future_image_latents"].astype(np.float32)
                                      .reshape(LENGTHS[ep], 2, -1))
        np.testing.assert_array_equal(got.trajectory.numpy(), want["action_chunk"].astype(np.float32))
        # the online client (`--wam cosmos-bridge://`, its default layout) hands a policy the same tokens
        from worldpilot.wam.cosmos_bridge import tokens_from_release

        np.testing.assert_array_equal(tokens_from_release(want["future_image_latents"][0], 0), got.latent.numpy()[0])
    # the trainer opens it and hands the policy the rate: one trajectory step per dataset frame
    from worldpilot.train.priors import open_prior_source

    _, info = open_prior_source(ds, priors=str(world["out"]), wam=None, online=False, need_image=False)
    assert info["trajectory_rate"] == 1.0 and info["latent_dim"] == 16 * 28 * 28


def test_the_dataset_folder_is_picked_by_name_or_flag(world, tmp_path, capsys):
    """Two suites' folders: the one named as --data's folder is read; --release-dataset names another; a folder of
    the release can also be given itself."""
    other = "libero_object_no_noops_1.0.0_lerobot"
    assert main(release_args(world, world["cache"], tmp_path / "a", "--trajectory-stats", str(world["stats"]),
                             "--release-dataset", other)) == 2
    assert "2 of 3 episodes of the dataset have no file (first: episode_000001.npz" in capsys.readouterr().err
    assert main(release_args(world, world["cache"] / NAME, tmp_path / "b", "--trajectory-stats",
                             str(world["stats"]))) == 0
    assert "normalized units (min_max of libero_dataset_statistics.json)" in capsys.readouterr().out
    two = tmp_path / "two"
    for name in ("libero_goal", "libero_10"):
        write_release(two, LENGTHS, name)
    assert main(release_args(world, two, tmp_path / "c", "--trajectory-stats", str(world["stats"]))) == 2
    assert "pick one with --release-dataset NAME" in capsys.readouterr().err


def _damaged(world, tmp_path, ep: int, **arrays):
    """A copy of the release with episode `ep`'s file rewritten (arrays None: dropped; no arrays: file removed)."""
    root = tmp_path / "damaged"
    shutil.copytree(world["cache"] / NAME, root / NAME)
    path = root / NAME / f"episode_{ep:06d}.npz"
    if not arrays:
        path.unlink()
        return root
    content = {**release_arrays(ep, LENGTHS[ep]), **arrays}
    np.savez(path, **{k: v for k, v in content.items() if v is not None})
    return root


def _nan_chunk():
    chunk = release_arrays(1, 6)["action_chunk"]
    chunk[3, 2, 1] = np.nan
    return chunk


BAD = {
    "missing episode": ({}, "1 of 3 episodes of the dataset have no file (first: episode_000001.npz, expected "),
    "missing field": ({"value": None}, "episode_000001.npz: field 'value' missing (found ['action_chunk', "),
    "wrong shape": ({"future_image_latents": np.zeros((6, 2, 16, 28, 27), np.float16)},
                    "episode_000001.npz: field 'future_image_latents' has shape (6, 2, 16, 28, 27), expected "
                    "(T, 2, 16, 28, 28)"),
    "wrong rows": ({"action_chunk": np.zeros((5, 16, 7), np.float16)},
                   "episode_000001.npz: field 'action_chunk' has 5 rows, expected 6 (one per frame"),
    "not float": ({"value": np.zeros(6, np.int64)}, "field 'value' has dtype int64, expected a float array"),
    "NaN": ({"action_chunk": _nan_chunk()}, "episode_000001.npz: field 'action_chunk' holds NaN or Inf (1 values, "
                                            "first in row 3); expected finite values"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_release_is_refused_naming_file_field_expected_and_found(world, tmp_path, capsys, case):
    arrays, message = BAD[case]
    src = _damaged(world, tmp_path, 1, **arrays)
    code = main(release_args(world, src, tmp_path / "p", "--trajectory-stats", str(world["stats"])))
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert err.count("\n") == 2  # one line, and the traceback hint


def test_the_release_needs_cosmos_statistics_and_its_own_rate(world, tmp_path, capsys):
    assert main(release_args(world, world["cache"], tmp_path / "p")) == 2
    assert "--trajectory-stats FILE (Cosmos Policy's dataset statistics JSON" in capsys.readouterr().err
    assert main(release_args(world, world["cache"], tmp_path / "q", "--trajectory-stats", str(world["stats"]),
                             "--trajectory-fps", "20")) == 2
    assert "steps one dataset frame at a time (rate 1" in capsys.readouterr().err
    bad = tmp_path / "bad_stats.json"
    bad.write_text(json.dumps({"proprio_min": [0], "proprio_max": [1]}))
    assert main(release_args(world, world["cache"], tmp_path / "r", "--trajectory-stats", str(bad))) == 2
    assert "expected action statistics as actions_min/actions_max" in capsys.readouterr().err
    assert main(release_args(world, world["cache"], tmp_path / "s", "--trajectory-stats", str(world["stats"]),
                             "--array-map", "latent=z")) == 2
    assert "the release's arrays are fixed" in capsys.readouterr().err


def test_array_map_reads_another_layout(world, tmp_path, capsys):
    ds, n = world["ds"], sum(LENGTHS)
    rng = np.random.default_rng(3)
    z, a = rng.normal(size=(n, 4, 8)).astype(np.float32), rng.normal(size=(n, 12, 7)).astype(np.float32)
    np.savez(tmp_path / "other.npz", frame=np.arange(n)[::-1], tokens=z[::-1], plan=a[::-1])
    args = ["import-priors", "--src", str(tmp_path / "other.npz"), "--data", str(world["data"]), "--key-map", "libero",
            "--no-progress", "--array-map", "index=frame,latent=tokens,trajectory=plan"]
    assert main([*args, "--out", str(tmp_path / "p")]) == 0
    cache = PriorCache(tmp_path / "p", expect={"dataset_fingerprint": ds.fingerprint, "trajectory_units": "raw"})
    got = cache.get([0, 7, n - 1])
    np.testing.assert_array_equal(got.latent.numpy(), z[[0, 7, n - 1]])
    np.testing.assert_array_equal(got.trajectory.numpy(), a[[0, 7, n - 1]])
    assert main([*args[:-1], "index=frame,latent=tokens,trajectory=actions", "--out", str(tmp_path / "q")]) == 2
    assert "--array-map names ['trajectory=actions'], found arrays ['frame', 'plan', 'tokens']" in \
        capsys.readouterr().err
    assert main([*args[:-1], "latents=tokens", "--out", str(tmp_path / "r")]) == 2
    assert "expected FIELD=ARRAY pairs with FIELD one of" in capsys.readouterr().err


# ---- the units on the policy's side ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def raw_twin(world):
    """The release's exact trajectory (its float16 chunk mapped back with Cosmos's statistics) and latent, imported in
    raw units through the default format."""
    ds = world["ds"]
    cache = PriorCache(world["out"])
    every = cache.get(list(range(len(ds))))
    raw = (every.trajectory.numpy().astype(np.float64) + 1) / 2 * (ACT_MAX - ACT_MIN) + ACT_MIN
    src = world["base"] / "raw.npz"
    np.savez(src, index=np.arange(len(ds)), latent=every.latent.numpy(), trajectory=raw.astype(np.float32),
             meta=np.array(json.dumps({"source": "cosmos-policy", "trajectory_units": "raw", "trajectory_rate": 1})))
    out = world["base"] / "raw-priors"
    import_priors(src, ds, out, shard_size=4, progress=False)
    return PriorCache(out)


def _loader(ds, cache, normalizer):
    return BatchLoader(ds, normalizer, CachedPriors(cache, ("latent", "trajectory")), batch_size=6, seed=3,
                       action_dim=7, state_dim=8)


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
@pytest.mark.parametrize("preset", ["wam-only", "flow-init", "per-step", "raw-prior"])
def test_each_preset_that_reads_the_trajectory_sees_the_same_one_in_either_units(world, raw_twin, preset, mode):
    ds = world["ds"]
    normalizer = Normalizer.from_dataset_stats(ds.stats, {"action": mode, "observation.state": "mean_std"})
    released = _loader(ds, PriorCache(world["out"]), normalizer)(0)
    raw = _loader(ds, raw_twin, normalizer)(0)
    assert released.prior.trajectory.shape == (6, 16, 7)
    torch.testing.assert_close(released.prior.trajectory, raw.prior.trajectory, atol=2e-5, rtol=1e-5)
    # what each preset makes of it: the executed chunk, the flow's start, the prior's tokens
    torch.manual_seed(0)
    model = WorldPilot(make_config(preset, action_dim=7, state_dim=8, steering=dict(trajectory_rate=1.0))).eval()
    no_drop = torch.zeros(6, dtype=torch.bool)

    def use(batch):
        if preset == "wam-only":
            return model.sample_actions(batch.obs, batch.prior)
        if preset == "flow-init":
            return model.flow_source(torch.zeros(6, 10, 7), batch.prior, no_drop)
        with torch.no_grad():
            return model.prior_tokens(batch.prior, 6, no_drop)

    a, b = use(released), use(raw)
    assert a.shape[0] == 6 and a.abs().sum() > 0
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    # the units are what makes them agree: the release's chunk read as raw (the old behaviour) is another Ã
    as_raw = normalize_prior(PriorCache(world["out"]).get([0, 1]), normalizer, 7).trajectory
    assert (as_raw - normalize_prior(raw_twin.get([0, 1]), normalizer, 7).trajectory).abs().max() > 0.1


def test_trajectory_units_read_from_a_manifest():
    assert trajectory_units(None) == {"units": "raw", "normalization": None}
    assert trajectory_units({"trajectory_units": "raw", "trajectory_normalization": {"mode": "min_max"}})[
        "normalization"] is None  # a raw one (e.g. an oracle made from a release cache's header) needs none
    spec = trajectory_units({"trajectory_units": "normalized",
                             "trajectory_normalization": {"mode": "mean_std", "mean": [0, 1], "std": [2, 4]}})
    assert spec["normalization"] == {"mode": "mean_std", "mean": [0.0, 1.0], "std": [2.0, 4.0]}
    for bad, match in (({"trajectory_units": "cosmos"}, "expected one of"),
                       ({"trajectory_units": "normalized", "trajectory_normalization": {"mode": "minmax"}},
                        "mode': expected one of"),
                       ({"trajectory_units": "normalized", "trajectory_normalization": {"mode": "min_max",
                                                                                         "min": [0, 1], "max": [1]}},
                        "finite vectors of one width")):
        with pytest.raises(NormalizationError, match=match):
            trajectory_units(bad)
    assert source_normalization({"action": {"q01": [-1], "q99": [3]}})["mode"] == "quantile"  # LeRobot's stats.json


def test_a_trajectory_already_in_the_policys_units_passes_through():
    from worldpilot.types import WamPrior

    stats = {"action": {"mean": np.full(7, 0.2), "std": np.full(7, 0.5)}}
    normalizer = Normalizer(stats)
    raw = torch.linspace(-1, 1, 2 * 16 * 7).reshape(2, 16, 7)
    want = normalize_prior(WamPrior(trajectory=raw), normalizer, 7).trajectory
    ours = normalize_prior(WamPrior(trajectory=want.clone()), normalizer, 7,
                           units={"units": "normalized", "normalization": None}).trajectory
    torch.testing.assert_close(ours, want)
    cosmos = {"mode": "min_max", "min": [-2.0] * 7, "max": [2.0] * 7}
    theirs = normalize_prior(WamPrior(trajectory=raw / 2), normalizer, 7,
                             units={"units": "normalized", "normalization": cosmos}).trajectory
    torch.testing.assert_close(theirs, want)
    with pytest.raises(NormalizationError, match="statistics of width 7, found a trajectory of width 5"):
        normalize_prior(WamPrior(trajectory=raw[..., :5]), normalizer, 7,
                        units={"units": "normalized", "normalization": cosmos})


def test_trajectory_stats_mark_a_default_format_import_as_normalized(world, tmp_path, capsys):
    n = sum(LENGTHS)
    chunk = np.random.default_rng(4).uniform(-1, 1, (n, 16, 7)).astype(np.float32)
    np.savez(tmp_path / "n.npz", index=np.arange(n), trajectory=chunk)
    args = ["import-priors", "--src", str(tmp_path / "n.npz"), "--data", str(world["data"]), "--key-map", "libero",
            "--trajectory-stats", str(world["stats"]), "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "p")]) == 0
    m = PriorCache(tmp_path / "p").manifest
    assert m["trajectory_units"] == "normalized" and m["trajectory_normalization"]["mode"] == "min_max"
    assert "trajectory_rate" not in m  # the default format keeps its own timing rules
    np.savez(tmp_path / "r.npz", index=np.arange(n), trajectory=chunk,
             meta=np.array(json.dumps({"trajectory_units": "raw"})))
    assert main([*args[:2], str(tmp_path / "r.npz"), *args[3:], "--out", str(tmp_path / "q")]) == 2
    assert "meta.json's trajectory_units is 'raw'" in capsys.readouterr().err
