"""Cross-fitted priors (train-wam --cross-fit K, precompute): each demonstration's training priors come from a fold
WAM that never saw its episode, so the policy trains on out-of-sample priors as it gets online. Trained tiny on
real collected data."""

import json
import shutil

import numpy as np
import pytest
import torch

from worldpilot.cli import main
from worldpilot.data.reader import LeRobotDataset
from worldpilot.wam import load_wam
from worldpilot.wam.cache import PriorCache
from worldpilot.wam.source import samples_to_observation

ENCODER = "worldpilot/pretrained/tabletop_encoder"
TINY = ["--world-steps", "30", "--world-batch", "32", "--inverse-steps", "60", "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("xfit")
    data, free, other = root / "demos", root / "corpus", root / "other"
    for out, n, seed, extra in ((data, 4, 3, []), (free, 2, 4, ["--randomize", "visual"]), (other, 2, 9, [])):
        assert main(["collect", "--suite", "tabletop", "--episodes", str(n), "--out", str(out), "--seed", str(seed),
                     *extra, "--no-progress"]) == 0
    assert main(["train-wam", "--data", str(data), "--pretrain-data", str(free), "--trajectory", "inverse",
                 "--cross-fit", "2", "--out", str(root / "wam"), "--encoder", ENCODER, *TINY]) == 0
    return root


def _trajectories(wam, ds, frames):
    return wam.predict(samples_to_observation([ds[int(i)] for i in frames])).trajectory


def _fold_frames(wam_dir, record, ds):
    """Per fold: its WAM and a few frames of the first episode it left out (every fifth of the episode)."""
    for k, episodes in enumerate(record["fold_episodes"]):
        ep = next(e for e in ds.episodes if e["episode_index"] == episodes[0])
        frames = np.arange(ep["from"], ep["to"])[:: max(1, (ep["to"] - ep["from"]) // 5)]
        yield load_wam(wam_dir / "cross_fit" / f"fold_{k}"), frames


def test_folds_partition_the_episodes_and_leave_theirs_out(fitted):
    record = json.loads((fitted / "wam" / "cross_fit.json").read_text())
    ds = LeRobotDataset(fitted / "demos")
    assert record["folds"] == 2 and record["dataset_fingerprint"] == ds.fingerprint
    eps = sorted(e for fold in record["fold_episodes"] for e in fold)
    assert eps == sorted(int(e["episode_index"]) for e in ds.episodes)  # every episode in exactly one fold
    assert all(len(f) == 2 for f in record["fold_episodes"])
    for k in range(2):
        fold = load_wam(fitted / "wam" / "cross_fit" / f"fold_{k}")
        assert fold.hash == record["fold_hashes"][k]
    report = json.loads((fitted / "wam" / "report.json").read_text())["cross_fit"]["folds"]
    assert [r["fold"] for r in report] == [0, 1] and all(r["frames"] > 0 for r in report)
    # the WAM trained on every episode fits a fold's frames better than the fold WAM that left them out
    assert np.mean([r["chunk_mse_in_sample"] for r in report]) < np.mean([r["chunk_mse_out_of_fold"] for r in report])


def test_precompute_gives_each_episode_the_fold_that_left_it_out(fitted, tmp_path):
    wam_dir = fitted / "wam"
    record = json.loads((wam_dir / "cross_fit.json").read_text())
    ds = LeRobotDataset(fitted / "demos")
    assert main(["precompute", "--wam", str(wam_dir), "--data", str(fitted / "demos"), "--out", str(tmp_path / "x"),
                 "--shard-size", "50", "--no-progress"]) == 0
    assert main(["precompute", "--wam", str(wam_dir), "--data", str(fitted / "demos"), "--out", str(tmp_path / "own"),
                 "--no-cross-fit", "--no-progress"]) == 0
    xfit, own = PriorCache(tmp_path / "x"), PriorCache(tmp_path / "own")
    main_wam = load_wam(wam_dir)
    assert xfit.manifest["wam_hash"] == own.manifest["wam_hash"] == main_wam.hash  # a policy on it runs the main WAM
    assert xfit.manifest["cross_fit"]["fold_hashes"] == record["fold_hashes"] and "cross_fit" not in own.manifest
    for fold, frames in _fold_frames(wam_dir, record, ds):
        cached = torch.from_numpy(xfit.get_numpy(frames)["trajectory"]).float()
        torch.testing.assert_close(cached, _trajectories(fold, ds, frames).float(), atol=1e-4, rtol=1e-4)
        plain = torch.from_numpy(own.get_numpy(frames)["trajectory"]).float()
        torch.testing.assert_close(plain, _trajectories(main_wam, ds, frames).float(), atol=1e-4, rtol=1e-4)
        assert (cached - plain).abs().max() > 1e-3  # the fold's priors are not the main WAM's


def test_another_dataset_gets_the_wams_own_priors(fitted, tmp_path, capsys):
    assert main(["precompute", "--wam", str(fitted / "wam"), "--data", str(fitted / "other"), "--out",
                 str(tmp_path / "c"), "--no-progress"]) == 0
    assert "was fitted on dataset" in capsys.readouterr().out
    assert "cross_fit" not in PriorCache(tmp_path / "c").manifest


def test_resume_trains_only_missing_folds_and_export_carries_them(fitted, tmp_path):
    from worldpilot.train.feature_wam import export_cross_fit, export_wam

    work = tmp_path / "wam"
    shutil.copytree(fitted / "wam", work)
    before = json.loads((work / "cross_fit.json").read_text())["fold_hashes"]
    shutil.rmtree(work / "cross_fit" / "fold_1")
    main_hash = json.loads((work / "wam.json").read_text())["hash"]
    assert main(["train-wam", "--data", str(fitted / "demos"), "--pretrain-data", str(fitted / "corpus"),
                 "--trajectory", "inverse", "--cross-fit", "2", "--resume", "--out", str(work), "--encoder", ENCODER,
                 *TINY]) == 0
    after = json.loads((work / "cross_fit.json").read_text())["fold_hashes"]
    assert json.loads((work / "wam.json").read_text())["hash"] == main_hash  # the finished WAM is kept
    assert after[0] == before[0] and after[1] is not None
    dst = tmp_path / "exported"
    export_wam(work, dst)
    exported = json.loads((dst / "cross_fit.json").read_text())
    assert exported["fold_episodes"] == json.loads((work / "cross_fit.json").read_text())["fold_episodes"]
    for k in range(2):
        assert load_wam(dst / "cross_fit" / f"fold_{k}").hash == exported["fold_hashes"][k]
    beside = tmp_path / "shipped"  # the folds put beside a shipped WAM leave its own files as they are
    beside.mkdir()
    for name in ("model.safetensors", "wam.json"):
        shutil.copy(work / name, beside / name)
    before = {n: (beside / n).read_bytes() for n in ("model.safetensors", "wam.json")}
    assert export_cross_fit(work, beside) == json.loads((beside / "cross_fit.json").read_text())["fold_hashes"]
    assert {n: (beside / n).read_bytes() for n in before} == before


def test_bad_cross_fit_requests_name_the_flag(fitted, tmp_path, capsys):
    assert main(["train-wam", "--data", str(fitted / "demos"), "--cross-fit", "2", "--out", str(tmp_path / "w"),
                 "--no-progress"]) == 2
    assert "--cross-fit" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(fitted / "wam", broken)
    rec = json.loads((broken / "cross_fit.json").read_text())
    rec["fold_hashes"][0] = "0" * 64
    (broken / "cross_fit.json").write_text(json.dumps(rec))
    assert main(["precompute", "--wam", str(broken), "--data", str(fitted / "demos"), "--out", str(tmp_path / "p"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "fold_hashes" in err and "--no-cross-fit" in err


def test_the_same_demonstrations_rendered_again_keep_their_folds(fitted, tmp_path, capsys):
    """`precompute --folds-of`: the demonstrations collected again under the training pool's visual randomization
    (same seed: the same episodes and actions, other pixels) get each episode's priors from the fold that left it
    out, computed on the new frames; another dataset is refused, naming what differs."""
    wam_dir, again = fitted / "wam", tmp_path / "again"
    assert main(["collect", "--suite", "tabletop", "--episodes", "4", "--out", str(again), "--seed", "3",
                 "--randomize", "visual", "--no-progress"]) == 0
    ds, ds0 = LeRobotDataset(again), LeRobotDataset(fitted / "demos")
    assert ds.fingerprint != ds0.fingerprint and np.array_equal(ds._actions, ds0._actions)
    assert not np.array_equal(ds.frame_images(5), ds0.frame_images(5))  # the same episode, seen otherwise
    assert main(["precompute", "--wam", str(wam_dir), "--data", str(again), "--folds-of", str(fitted / "demos"),
                 "--out", str(tmp_path / "x"), "--no-progress"]) == 0
    record = json.loads((wam_dir / "cross_fit.json").read_text())
    cache = PriorCache(tmp_path / "x")
    assert cache.manifest["cross_fit"]["fold_hashes"] == record["fold_hashes"]
    for fold, frames in _fold_frames(wam_dir, record, ds):
        cached = torch.from_numpy(cache.get_numpy(frames)["trajectory"]).float()
        torch.testing.assert_close(cached, _trajectories(fold, ds, frames).float(), atol=1e-4, rtol=1e-4)
    assert main(["precompute", "--wam", str(wam_dir), "--data", str(fitted / "other"), "--folds-of",
                 str(fitted / "demos"), "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "field 'episodes'" in capsys.readouterr().err
    assert main(["precompute", "--wam", str(wam_dir), "--data", str(again), "--folds-of", str(fitted / "demos"),
                 "--no-cross-fit", "--out", str(tmp_path / "bad2"), "--no-progress"]) == 2
    assert "needs a cross-fitted WAM" in capsys.readouterr().err
