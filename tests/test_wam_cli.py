"""The WAM's commands end to end on a real (tiny) LeRobot dataset: train-wam -> precompute -> PriorCache, and
import-priors; the cache then matches the dataset and the WAM it was made with."""

import json

import numpy as np
import pytest
import torch

from worldpilot.cli import main
from worldpilot.wam import OnlineWam, PriorCache, PriorCacheError, load_wam


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "d"
    assert main(["collect", "--suite", "tabletop", "--episodes", "3", "--out", str(out), "--no-progress"]) == 0
    return out


def test_train_wam_precompute_and_import(data, tmp_path, capsys):
    from worldpilot.data.reader import LeRobotDataset

    ds = LeRobotDataset(data)
    wam_dir, priors = tmp_path / "wam", tmp_path / "priors"
    assert main(["train-wam", "--kind", "vae", "--data", str(data), "--out", str(wam_dir), "--steps", "6", "--threads", "1",
                 "--no-progress"]) == 0
    assert "held-out: future-latent mse" in capsys.readouterr().out
    report = json.loads((wam_dir / "report.json").read_text())
    assert report["options"]["vae_steps"] + report["options"]["pretrain_steps"] + report["options"][
        "posttrain_steps"] == 6
    wam = load_wam(wam_dir)
    assert (wam.cfg.action_dim, wam.cfg.state_dim, wam.cfg.traj_len) == (ds.action_dim, ds.state_dim, 16)

    assert main(["precompute", "--wam", str(wam_dir), "--data", str(data), "--out", str(priors), "--shard-size",
                 "50", "--latent-step", "3", "--threads", "1", "--no-progress"]) == 0
    cache = PriorCache(priors, expect={"dataset_fingerprint": ds.fingerprint, "wam_hash": wam.hash, "steps": 5,
                                       "latent_step": 3})
    assert cache.manifest["wam"] == str(wam_dir.resolve())
    idx = [0, len(ds) // 2, len(ds) - 1]
    samples = [ds[i] for i in idx]
    online = OnlineWam(wam, 5, 3, seed=0).priors(samples)
    torch.testing.assert_close(cache.get(idx).latent, online.latent, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cache.get(idx).trajectory, online.trajectory, atol=1e-5, rtol=1e-5)
    # a re-run finds every shard done
    assert main(["precompute", "--wam", str(wam_dir), "--data", str(data), "--out", str(priors), "--shard-size",
                 "50", "--latent-step", "3", "--no-progress"]) == 0
    assert "0 shards written" in capsys.readouterr().out

    n = len(ds)
    src = tmp_path / "ext.npz"
    np.savez(src, index=np.arange(n), trajectory=np.zeros((n, 16, 7), np.float32),
             meta=np.array(json.dumps({"source": "cosmos-policy"})))
    assert main(["import-priors", "--src", str(src), "--data", str(data), "--out", str(tmp_path / "ext"),
                 "--no-progress"]) == 0
    ext = PriorCache(tmp_path / "ext", expect={"dataset_fingerprint": ds.fingerprint, "source": "cosmos-policy"})
    assert ext.shape("trajectory") == (16, 7) and ext.shape("latent") is None
    with pytest.raises(PriorCacheError, match="'steps'"):
        PriorCache(tmp_path / "ext", expect={"steps": 5})  # an external cache without step information
