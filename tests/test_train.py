"""Training: exact resume, DDP over gloo with 2 processes, logs and checkpoints."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from worldpilot.cli import main
from worldpilot.errors import UserError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "d"
    assert main(["collect", "--suite", "tabletop", "--episodes", "3", "--out", str(out)]) == 0
    return out


def train(data, out, *extra):
    args = ["train", "--data", str(data), "--preset", "baseline", "--out", str(out), "--batch-size", "4",
            "--log-every", "1", "--warmup", "2", "--threads", "1", "--no-progress", *extra]
    assert main(args) == 0


def test_resume_continues_exactly(data, tmp_path, monkeypatch):
    train(data, tmp_path / "straight", "--steps", "4", "--save-every", "2")
    train(data, tmp_path / "killed", "--steps", "2", "--save-every", "2")
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="--resume"):  # never overwrite a run by accident
        train(data, tmp_path / "killed", "--steps", "4")
    train(data, tmp_path / "killed", "--steps", "4", "--save-every", "2", "--resume")
    a = load_file(tmp_path / "straight" / "state" / "model.safetensors")
    b = load_file(tmp_path / "killed" / "state" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] - b[k]).abs().max() < 1e-6, k
    la = [json.loads(x) for x in (tmp_path / "straight" / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "killed" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lb] == [1, 2, 3, 4]  # the loss curve continues
    for ra, rb in zip(la, lb):
        assert abs(ra["loss"] - rb["loss"]) < 1e-4 * max(1.0, abs(ra["loss"]))
    meta = json.loads((tmp_path / "killed" / "checkpoint" / "config.json").read_text())
    assert meta["step"] == 4 and "action" in meta["normalizer"]["stats"]
    assert list((tmp_path / "killed" / "tb").iterdir())  # TensorBoard event files


def test_snapshots_keep_the_policy_and_its_training_seconds_across_a_resume(data, tmp_path):
    from worldpilot.model.checkpoint import load_policy

    run = tmp_path / "r"
    train(data, run, "--steps", "2", "--snapshot-every", "2")
    train(data, run, "--steps", "4", "--snapshot-every", "2", "--resume")
    snaps = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snaps == ["step_000002", "step_000004"]  # no half-written .tmp left beside them
    meta = [json.loads((run / "snapshots" / s / "snapshot.json").read_text()) for s in snaps]
    assert [m["step"] for m in meta] == [2, 4]
    assert 0 < meta[0]["train_seconds"] < meta[1]["train_seconds"]  # counted across the resume
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert all(a["train_s"] < b["train_s"] for a, b in zip(rows, rows[1:]))
    last = load_file(run / "snapshots" / "step_000004" / "model.safetensors")
    final = load_file(run / "checkpoint" / "model.safetensors")
    first = load_file(run / "snapshots" / "step_000002" / "model.safetensors")
    assert all((last[k] == final[k]).all() for k in final)
    assert any((first[k] != final[k]).any() for k in final if final[k].is_floating_point())
    model, m, _ = load_policy(run / "snapshots" / "step_000002")  # a snapshot is a checkpoint eval can load
    assert m.step == 2


def test_resume_refuses_changed_settings(data, tmp_path):
    train(data, tmp_path / "r", "--steps", "1")
    with pytest.raises(Exception, match="'train'"):
        train(data, tmp_path / "r", "--steps", "2", "--resume", "--lr", "0.1")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes_keep_ranks_identical(data, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
           "-m", "worldpilot.cli", "train", "--data", str(data), "--preset", "baseline", "--out", str(tmp_path / "ddp"),
           "--steps", "2", "--batch-size", "2", "--warmup", "1", "--threads", "1", "--no-progress", "--verify-sync",
           "--device", "cpu"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    sync = json.loads((tmp_path / "ddp" / "sync.json").read_text())
    assert sync["world_size"] == 2 and sync["in_sync"] and sync["checksums"][0] == sync["checksums"][1]
    init = load_file(tmp_path / "ddp" / "state" / "model.safetensors")
    assert init  # the weights were saved after the DDP steps
    assert (tmp_path / "ddp" / "state" / "rng-1.safetensors").is_file()


def test_random_shift_translates_each_view():
    import numpy as np

    from worldpilot.train.loader import random_shift

    img = np.random.default_rng(0).integers(0, 256, (3, 2, 16, 16, 3), dtype=np.uint8)
    out = random_shift(img, 2, np.random.default_rng(1))
    assert out.shape == img.shape and out.dtype == np.uint8
    for i in range(3):
        for j in range(2):  # the interior of a shifted view is the original, moved by at most 2 px
            assert any(np.array_equal(out[i, j, 2:-2, 2:-2], img[i, j, 2 + dy:14 + dy, 2 + dx:14 + dx])
                       for dy in range(-2, 3) for dx in range(-2, 3))
    assert np.array_equal(random_shift(img, 2, np.random.default_rng(1)), out)  # seeded: resumable


def test_one_learning_rate_schedule_for_the_policy_and_the_wam():
    from worldpilot.train.schedule import warmup_cosine_lr
    from worldpilot.train.trainer import TrainConfig
    from worldpilot.train.vae_wam import lr_at

    tc = TrainConfig(steps=100, lr=1e-3, warmup=10, min_lr_ratio=0.1)
    assert [tc.lr_at(s) for s in (0, 9)] == pytest.approx([1e-4, 1e-3])  # linear warmup to the peak
    assert tc.lr_at(55) == pytest.approx(0.55e-3)  # half-way down the cosine
    assert tc.lr_at(100) == tc.lr_at(500) == pytest.approx(1e-4)  # the floor, also past the end
    assert [tc.lr_at(s) for s in range(100)] == [warmup_cosine_lr(s, 100, 1e-3, 10, 0.1) for s in range(100)]
    # the WAM warms up over 5% of its steps
    assert [lr_at(s, 200, 1e-3) for s in range(200)] == [warmup_cosine_lr(s, 200, 1e-3, 10) for s in range(200)]


def test_the_command_line_builds_a_train_run_with_the_library_defaults():
    """`worldpilot train` parses into a TrainRun; `train(TrainRun(...))` from Python gets the same defaults."""
    import argparse

    from worldpilot.train.trainer import TrainConfig, TrainRun, add_arguments, run_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run_from_args(parser.parse_args(["--data", "D", "--out", "O"])) == TrainRun(data="D", out="O")
    job = run_from_args(parser.parse_args(["--data", "D", "--out", "O", "--preset", "baseline", "--steps", "7",
                                           "--online-wam", "--lr", "0.001"]))
    assert (job.preset, job.online_wam, job.optim) == ("baseline", True, TrainConfig(steps=7, lr=0.001))
    assert job.extra_data == ()
    job = run_from_args(parser.parse_args(["--data", "D", "--extra-data", "B", "--extra-data", "C", "--out", "O"]))
    assert (job.data, job.extra_data) == ("D", ("B", "C"))


def test_a_shared_feature_cache_is_reused_and_trains_the_same_policy(data, tmp_path):
    """`--feature-cache DIR` keeps the frozen encoder's outputs for the next run on the same encoder and data (a
    study's cells share one): that run reads the file instead of encoding, and trains the same weights."""
    from worldpilot.experiments.demo import PRETRAINED_ENCODER

    enc = ("--encoder", str(PRETRAINED_ENCODER), "--steps", "2", "--save-every", "2")
    train(data, tmp_path / "plain", *enc)
    train(data, tmp_path / "first", *enc, "--feature-cache", str(tmp_path / "feat"))
    (cached,) = (tmp_path / "feat").glob("features-*.pt")
    stamp = cached.stat().st_mtime_ns
    train(data, tmp_path / "second", *enc, "--feature-cache", str(tmp_path / "feat"))
    assert cached.stat().st_mtime_ns == stamp and len(list((tmp_path / "feat").iterdir())) == 1  # read, not rewritten
    want = load_file(tmp_path / "plain" / "state" / "model.safetensors")
    for run in ("first", "second"):
        got = load_file(tmp_path / run / "state" / "model.safetensors")
        assert all((want[k] - got[k]).abs().max() < 1e-6 for k in want), run
    cached.write_bytes(cached.read_bytes()[:1000])  # a torn file is named, with the fix
    with pytest.raises(ValueError, match=r"--feature-cache .*unreadable.*delete the file"):
        train(data, tmp_path / "third", *enc, "--feature-cache", str(tmp_path / "feat"))


def test_the_staleness_sampler_stays_in_its_episode(data):
    """Stale-prior training takes each sample's prior from k decisions earlier in the same episode, never from the
    one before it: every source frame shares its sample's episode, lies k * stride frames back, k < max_age."""
    import numpy as np

    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.train.loader import stale_sources

    ds = LeRobotDataset(data)
    idx = np.arange(len(ds))
    starts = ds.episode_start(idx)
    src, ages = stale_sources(np.tile(idx, 20), np.tile(starts, 20), 4, 2, np.random.default_rng(0))
    episode = np.array([ds[int(i)]["episode_index"] for i in idx])
    assert (episode[src] == np.tile(episode, 20)).all() and (src >= np.tile(starts, 20)).all()
    assert ((np.tile(idx, 20) - src) == 2 * ages).all() and ages.min() == 0 and ages.max() == 3
    first = np.tile(idx == starts, 20)
    assert (ages[first] == 0).all()  # an episode's first frame has no earlier prior


def test_stale_prior_training_gives_the_model_the_age(data, tmp_path):
    import torch

    from worldpilot.wam.config import WamConfig
    from worldpilot.wam.tiny_wam import TinyWAM, save_wam

    torch.manual_seed(0)
    save_wam(tmp_path / "wam", TinyWAM(WamConfig(width=32, depth=1, heads=2, traj_len=16, action_dim=5)))
    args = ["train", "--data", str(data), "--preset", "full", "--online-wam", "--wam", str(tmp_path / "wam"),
            "--out", str(tmp_path / "run"), "--batch-size", "4", "--steps", "2", "--threads", "1", "--no-progress",
            "--stale-prior", "3", "--lead-steps", "4", "--euler-steps", "2"]
    assert main(args) == 0
    cfg = json.loads((tmp_path / "run" / "checkpoint" / "config.json").read_text())
    assert cfg["model"]["steering"]["max_prior_age"] == 3 and cfg["model"]["flow"]["num_steps"] == 2
    # the checkpoint records how it is meant to run, and a Policy built from it runs so unless told otherwise
    assert cfg["extra"]["run_with"] == {"replan_every": 4, "prior_every": 3}
    from worldpilot.runtime.policy import Policy
    from worldpilot.runtime.prior_plan import PriorPlan

    policy = Policy.from_checkpoint(tmp_path / "run")
    assert policy.plan.every == 3 and policy.metadata["replan_every"] == 4
    assert Policy.from_checkpoint(tmp_path / "run", plan=PriorPlan(every=1)).plan.every == 1
    weights = load_file(tmp_path / "run" / "checkpoint" / "model.safetensors")
    assert weights["age_dyn.weight"].shape[0] == 3 and weights["age_act.weight"].shape[0] == 3


def test_uncertainty_gated_training_and_its_policy(data, tmp_path, monkeypatch):
    """--uncertainty-gate trains the gate on the WAM's spread (online here: 4 draws) and the checkpoint tells
    the Policy to compute the spread the same way; a preset without a prior is refused, naming the flag."""
    import numpy as np
    import torch

    from worldpilot.runtime.policy import Policy
    from worldpilot.wam.config import WamConfig
    from worldpilot.wam.tiny_wam import TinyWAM, save_wam

    torch.manual_seed(0)
    save_wam(tmp_path / "wam", TinyWAM(WamConfig(width=32, depth=1, heads=2, traj_len=16, action_dim=5)))
    args = ["train", "--data", str(data), "--preset", "full", "--online-wam", "--wam", str(tmp_path / "wam"),
            "--out", str(tmp_path / "run"), "--batch-size", "4", "--steps", "2", "--threads", "1", "--no-progress",
            "--uncertainty-gate"]
    assert main(args) == 0
    cfg = json.loads((tmp_path / "run" / "checkpoint" / "config.json").read_text())
    assert cfg["model"]["steering"]["uncertainty_gate"] and cfg["extra"]["uncertainty_draws"] == 4
    policy = Policy.from_checkpoint(tmp_path / "run")
    rng = np.random.default_rng(0)
    obs = {"agentview": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
           "state": rng.normal(size=8).astype(np.float32), "instruction": "open the drawer"}
    _, wam_obs = policy.to_observations([obs])
    assert policy.prior_for(wam_obs).uncertainty.shape == (1, 2)
    assert policy.infer(obs)["actions"].shape == (10, 5)
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="--uncertainty-gate"):
        train(data, tmp_path / "base", "--steps", "1", "--uncertainty-gate")


@pytest.fixture(scope="module")
def data_b(tmp_path_factory):
    """A second dataset with the same features: the demonstrations again under visual randomization."""
    out = tmp_path_factory.mktemp("data_b") / "b"
    assert main(["collect", "--suite", "tabletop", "--episodes", "2", "--seed", "7", "--randomize", "visual",
                 "--out", str(out)]) == 0
    return out


def test_two_datasets_are_one_union_of_frames_and_no_chunk_crosses_between_them(data, data_b):
    """`--extra-data`'s ConcatDataset: every position reads its own dataset's frame (A's, then B's), an action chunk
    ends with its episode at the boundary, batches draw from both, and the statistics are those of the union."""
    import numpy as np

    from worldpilot.data.concat import ConcatDataset
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.train.loader import batch_indices

    a, b = LeRobotDataset(data), LeRobotDataset(data_b)
    ds = ConcatDataset([a, b], [str(data), str(data_b)])
    n = len(a)
    assert len(ds) == n + len(b)
    for i in range(len(ds)):
        src, k = (a, i) if i < n else (b, i - n)
        got, want = ds[i], src[k]
        assert (got["actions"] == want["actions"]).all() and (got["action_mask"] == want["action_mask"]).all(), i
        assert (got["images"] == want["images"]).all() and got["dataset"] == int(i >= n), i
        start, end = ds.episode_start(i), ds.future_frame_index(i, ds.action_horizon)
        assert (start < n) == (i < n) and (end < n) == (i < n), i  # never into the other dataset
    last = ds[n - 1]  # A's last frame: its chunk repeats A's last action, masked, and never reads B's first
    assert last["action_mask"].tolist() == [True] + [False] * (ds.action_horizon - 1)
    assert (last["actions"] == a[n - 1]["actions"][0]).all() and not (last["actions"] == b[0]["actions"][0]).all()
    assert ds.episode_start(n) == n and ds.episode_start(n - 1) < n
    drawn = np.concatenate([batch_indices(len(ds), 32, step, seed=0) for step in range(20)])
    assert (drawn < n).any() and (drawn >= n).any() and drawn.max() < len(ds)
    actions = np.stack([ds[i]["actions"][0] for i in range(len(ds))])
    assert np.allclose(ds.stats["action"]["mean"], actions.mean(0), atol=1e-4)
    assert np.allclose(ds.stats["action"]["std"], actions.std(0), atol=1e-4)
    assert int(ds.stats["action"]["count"][0]) == len(ds)


def test_training_on_extra_data_uses_its_frames_and_its_own_feature_cache(data, data_b, tmp_path, capsys):
    """`train --data A --extra-data B` trains another policy than A alone, records B, keys its feature cache by
    both datasets (A's cache is not reused for A + B), and a --resume must name the same extra datasets."""
    from worldpilot.experiments.demo import PRETRAINED_ENCODER

    enc = ("--encoder", str(PRETRAINED_ENCODER), "--steps", "2", "--feature-cache", str(tmp_path / "feat"))
    train(data, tmp_path / "a", *enc)
    (only_a,) = (tmp_path / "feat").glob("features-*.pt")
    train(data, tmp_path / "ab", *enc, "--extra-data", str(data_b))
    files = sorted((tmp_path / "feat").glob("features-*.pt"))
    assert len(files) == 2 and only_a in files
    import torch

    from worldpilot.data.reader import LeRobotDataset

    (both,) = [f for f in files if f != only_a]
    frames = len(LeRobotDataset(data)) + len(LeRobotDataset(data_b))
    feats_ab = torch.load(both, weights_only=True)["features"]
    assert len(feats_ab) == frames
    feats_a = torch.load(only_a, weights_only=True)["features"]  # A's frames keep their features (and positions)
    assert torch.allclose(feats_ab[:len(feats_a)].float(), feats_a.float(), atol=1e-2)
    wa = load_file(tmp_path / "a" / "state" / "model.safetensors")
    wab = load_file(tmp_path / "ab" / "state" / "model.safetensors")
    assert any((wa[k] - wab[k]).abs().max() > 1e-6 for k in wa if wa[k].is_floating_point())
    cfg = json.loads((tmp_path / "ab" / "checkpoint" / "config.json").read_text())
    assert cfg["extra"]["extra_datasets"] == [str(data_b)] and cfg["extra"]["dataset"] == str(data)
    assert "extra_datasets" not in json.loads((tmp_path / "a" / "checkpoint" / "config.json").read_text())["extra"]
    capsys.readouterr()
    resume = ["train", "--data", str(data), "--preset", "baseline", "--out", str(tmp_path / "ab"), "--encoder",
              str(PRETRAINED_ENCODER), "--steps", "3", "--batch-size", "4", "--warmup", "2", "--no-progress", "--resume"]  # no B
    assert main(resume) == 2
    assert f"cannot resume: setting 'extra_data' was ['{data_b}'], now None" in capsys.readouterr().err


def test_a_mismatched_extra_dataset_is_refused_naming_the_field(data, tmp_path, capsys):
    small = tmp_path / "small"
    assert main(["collect", "--suite", "tabletop", "--episodes", "1", "--image-size", "32", "--out", str(small)]) == 0
    capsys.readouterr()
    args = ["train", "--data", str(data), "--extra-data", str(small), "--preset", "baseline", "--out",
            str(tmp_path / "run"), "--steps", "1", "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--extra-data {small}: image shape expected (64, 64, 3) (as in --data {data}), found (32, 32, 3)" in err
    assert not (tmp_path / "run").exists()


def test_extra_data_is_refused_with_priors_and_twice_the_same_dataset(data, data_b, tmp_path, monkeypatch):
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match=r"--extra-data: preset 'baseline' reads no WAM prior; drop --priors"):
        train(data, tmp_path / "p", "--extra-data", str(data_b), "--priors", str(tmp_path / "priors"))
    with pytest.raises(UserError, match=r"expected --priors for --data and one --extra-priors per --extra-data \(1, "
                                         r"in the same order\), found no --priors and 0 --extra-priors"):
        train(data, tmp_path / "f", "--extra-data", str(data_b), "--preset", "full")
    with pytest.raises(UserError, match=r"found --online-wam"):
        train(data, tmp_path / "o", "--extra-data", str(data_b), "--preset", "full", "--online-wam")
    with pytest.raises(UserError, match=r"the same directory as --data"):
        train(data, tmp_path / "twice", "--extra-data", str(data))
    assert not any((tmp_path / d).exists() for d in ("p", "f", "o", "twice"))


def test_a_steered_policy_trains_on_extra_data_with_each_datasets_own_priors(data, data_b, tmp_path, monkeypatch):
    """`train --extra-data B --priors PA --extra-priors PB`: each sample's prior is its own dataset's cache row; a
    cache of another WAM is refused naming the field; the run records both caches."""
    import torch

    from worldpilot.data.concat import ConcatDataset
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.train.priors import open_concat_priors
    from worldpilot.wam.cache import PriorCache, PriorCacheError
    from worldpilot.wam.config import WamConfig
    from worldpilot.wam.precompute import precompute
    from worldpilot.wam.tiny_wam import TinyWAM, save_wam

    torch.manual_seed(0)
    wams = []
    for name in ("wam", "other"):
        save_wam(tmp_path / name, TinyWAM(WamConfig(width=32, depth=1, heads=2, traj_len=16, action_dim=5)))
        wams.append(tmp_path / name)
    from worldpilot.wam.tiny_wam import load_wam

    a, b = LeRobotDataset(data, action_horizon=10), LeRobotDataset(data_b, action_horizon=10)
    for ds, out, w in ((a, "pa", wams[0]), (b, "pb", wams[0]), (b, "pb-other", wams[1])):
        precompute(load_wam(w), ds, tmp_path / out, steps=2, latent_step=2, seed=0, progress=False)
    both = ConcatDataset([a, b], [str(data), str(data_b)])
    source, info = open_concat_priors(both, (str(tmp_path / "pa"), str(tmp_path / "pb")), None, False, False)
    picks = [0, len(a) + 3, 5, len(a)]
    got = source.priors([both[i] for i in picks])
    pa, pb = PriorCache(tmp_path / "pa"), PriorCache(tmp_path / "pb")
    want = [pa.get([0]), pb.get([3]), pa.get([5]), pb.get([0])]
    for k, w in enumerate(want):
        assert torch.equal(got.latent[k], w.latent[0]) and torch.equal(got.trajectory[k], w.trajectory[0])
    with pytest.raises(PriorCacheError, match=r"--extra-priors .*pb-other: 'wam_hash' expected"):
        open_concat_priors(both, (str(tmp_path / "pa"), str(tmp_path / "pb-other")), None, False, False)
    train(data, tmp_path / "run", "--preset", "full", "--steps", "2", "--priors", str(tmp_path / "pa"),
          "--extra-data", str(data_b), "--extra-priors", str(tmp_path / "pb"))
    cfg = json.loads((tmp_path / "run" / "checkpoint" / "config.json").read_text())
    assert cfg["extra"]["extra_priors"] == [str(tmp_path / "pb")]


def test_view_swap_gives_a_share_of_samples_another_samples_view_and_keeps_the_rest(data, monkeypatch):
    """`train --view-swap P`: a swapped sample sees another sample's encoding (and images); its instruction tokens,
    state, actions and priors stay its own; the draw is seeded by the step, so a resumed run sees the same."""
    import numpy as np
    import torch

    from worldpilot.data.normalize import Normalizer
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.model.backbone import EncoderOutput
    from worldpilot.train.loader import VIEW_FIELDS, BatchLoader

    ds = LeRobotDataset(data, action_horizon=10)
    n, g = len(ds), torch.Generator().manual_seed(0)
    feats = EncoderOutput(torch.randn(n, 2, 4, 3, 3, generator=g), torch.randn(n, 2, 2, 10, generator=g),
                          torch.randn(n, 14, generator=g), torch.randn(n, 5, 8, generator=g),
                          torch.ones(n, 5, dtype=torch.bool), torch.randn(n, 2, 2, 3, generator=g))
    norm = Normalizer.from_dataset_stats(ds.stats, {"action": "mean_std", "observation.state": "mean_std"})
    plain = BatchLoader(ds, norm, None, 64, 0, 5, 8, features=feats)
    swapped = BatchLoader(ds, norm, None, 64, 0, 5, 8, features=feats, view_swap=0.5)
    a, b = plain(3), swapped(3)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.obs.state, b.obs.state)
    assert torch.equal(a.obs.encoded.text, b.obs.encoded.text) and a.obs.instruction == b.obs.instruction
    own = torch.stack([(a.obs.encoded.features[i] == b.obs.encoded.features[i]).all() for i in range(64)])
    assert 16 <= int((~own).sum()) <= 48  # about half the samples see another view
    for i in np.flatnonzero(~own.numpy()):  # ... one of the batch's others, every visual field from the same one
        (j,) = [j for j in range(64) if j != i and torch.equal(b.obs.encoded.features[i], a.obs.encoded.features[j])][:1]
        for k in VIEW_FIELDS:
            assert torch.equal(getattr(b.obs.encoded, k)[i], getattr(a.obs.encoded, k)[j]), k
        assert torch.equal(b.obs.images[i], a.obs.images[j])
    assert torch.equal(swapped(3).obs.encoded.features, b.obs.encoded.features)  # seeded by the step
    # --view-swap-views agentview: only the first view (and its geometry) moves; the wrist view stays the sample's
    c = BatchLoader(ds, norm, None, 64, 0, 5, 8, features=feats, view_swap=0.5, swap_views="agentview")(3)
    moved = ~own.numpy()
    assert torch.equal(c.obs.encoded.features[:, 0], b.obs.encoded.features[:, 0])  # the same draw as "all"
    assert torch.equal(c.obs.encoded.geometry, b.obs.encoded.geometry)
    assert torch.equal(c.obs.encoded.features[:, 1], a.obs.encoded.features[:, 1])
    assert torch.equal(c.obs.images[:, 1], a.obs.images[:, 1]) and torch.equal(c.obs.images[:, 0], b.obs.images[:, 0])
    assert moved.any() and torch.equal(c.obs.encoded.keypoints[:, 1], a.obs.encoded.keypoints[:, 1])
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match=r"--view-swap: expected a share in \[0, 1\), found 1.5"):
        train(data, "unused", "--steps", "1", "--view-swap", "1.5")


def test_grad_accum_equals_the_larger_batch():
    """`--grad-accum N`: N micro-batches of B make one optimizer step equal to a step on their union (batch N*B):
    each micro-batch's mean loss is scaled by 1/N, the gradients add, the logs are averaged."""
    import contextlib
    from types import SimpleNamespace

    import torch

    from worldpilot.train.strategy import Ddp
    from worldpilot.train.trainer import TrainConfig, _optimizer_step

    class Micro:  # what the loader hands out: a batch that moves to a device
        def __init__(self, x, y):
            self.x, self.y = x, y

        def to(self, device):
            return self

    class Loss(torch.nn.Module):  # a deterministic per-sample-mean loss, as the policy's is in expectation
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, 2)

        def forward(self, b):
            loss = ((self.lin(b.x) - b.y) ** 2).mean()
            return loss, {"loss": loss.item()}

    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(8, 3, generator=g), torch.randn(8, 2, generator=g)
    info = SimpleNamespace(device="cpu", enabled=False)
    out = {}
    for accum, loader in ((1, lambda step, micro: Micro(x, y)),
                          (2, lambda step, micro: Micro(x[4 * micro:4 * micro + 4], y[4 * micro:4 * micro + 4]))):
        torch.manual_seed(1)
        f = Loss()
        opt = torch.optim.SGD(f.parameters(), lr=0.1)
        tc = TrainConfig(steps=1, batch_size=8 // accum, grad_accum=accum, clip=1e9)
        logs, norm = _optimizer_step(Ddp(None, info), f, loader, opt, list(f.parameters()), 0, tc, info,
                                     contextlib.nullcontext())
        out[accum] = ([p.detach().clone() for p in f.parameters()], logs["loss"], norm)
    for a, b in zip(out[1][0], out[2][0]):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    assert abs(out[1][1] - out[2][1]) < 1e-6 and abs(out[1][2] - out[2][2]) < 1e-5


def test_the_release_recipe_trains_with_its_own_dropout_and_optimizer(data, tmp_path):
    """`train --preset full@release` takes the variant's prior dropout (0.2, per batch) unless a flag says
    otherwise; `--backbone-lr` gives the backbone its own group on the schedule and `--beta2` AdamW's beta2."""
    import torch

    from worldpilot.wam.config import WamConfig
    from worldpilot.wam.tiny_wam import TinyWAM, save_wam

    torch.manual_seed(0)
    save_wam(tmp_path / "wam", TinyWAM(WamConfig(width=32, depth=1, heads=2, traj_len=16, action_dim=5)))
    online = ("--online-wam", "--wam", str(tmp_path / "wam"), "--steps", "1")
    train(data, tmp_path / "rel", "--preset", "full@release", *online, "--backbone-lr", "3e-5", "--lr", "1e-4",
          "--beta2", "0.95", "--save-every", "1")
    cfg = json.loads((tmp_path / "rel" / "checkpoint" / "config.json").read_text())
    steer, head = cfg["model"]["steering"], cfg["model"]["head"]
    assert cfg["model"]["preset"] == "full@release" and (steer["dropout"], steer["dropout_mode"]) == (0.2, "per-batch")
    assert (head["width"], head["block_layout"]) == (768, "alternating")
    groups = json.loads((tmp_path / "rel" / "state" / "state.json").read_text())["param_groups"]
    assert [g["betas"] for g in groups] == [[0.9, 0.95]] * 2
    assert [round(g["lr_scale"], 6) for g in groups] == [0.3, 1.0] and len(groups[0]["params"]) > 0
    train(data, tmp_path / "flag", "--preset", "full@release", *online, "--dropout", "0.1")
    steer = json.loads((tmp_path / "flag" / "checkpoint" / "config.json").read_text())["model"]["steering"]
    assert (steer["dropout"], steer["dropout_mode"]) == (0.1, "per-batch")
    train(data, tmp_path / "plain", "--steps", "1")  # the old options' record is unchanged by the new ones
    rec = json.loads((tmp_path / "plain" / "checkpoint" / "config.json").read_text())["extra"]["train"]
    assert "beta2" not in rec and "backbone_lr" not in rec
