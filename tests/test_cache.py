"""The prior cache: write -> read equality, online == cached, resume after a kill without touching finished
shards, rank splitting, manifest mismatches and damaged shards, and importing external priors (Tw=16, Aw=7)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures.synthetic_wam import SyntheticDataset, random_wam

from worldpilot.wam import CachedPriors, OnlineWam, PriorCache, PriorCacheError, load_wam, save_wam
from worldpilot.wam import cache as C
from worldpilot.wam.external import import_priors
from worldpilot.wam.precompute import precompute

SHARD = 16


@pytest.fixture(scope="module")
def ds():
    return SyntheticDataset(num_episodes=4, episode_len=15, seed=5)  # 60 frames -> 4 shards of 16


@pytest.fixture(scope="module")
def wam(ds, tmp_path_factory):
    d = tmp_path_factory.mktemp("wam")
    save_wam(d, random_wam(ds, seed=1))
    return load_wam(d)


@pytest.fixture(scope="module")
def cache_dir(ds, wam, tmp_path_factory):
    out = tmp_path_factory.mktemp("priors")
    res = precompute(wam, ds, out, steps=5, latent_step=3, seed=11, batch_size=7, shard_size=SHARD, progress=False)
    assert res == {"written": 4, "skipped": 0, "complete": True}
    return out


def shard_files(root):
    return sorted(p for p in (root / "shards").iterdir())


def test_write_then_read_equals_the_online_wam(ds, wam, cache_dir):
    cache = PriorCache(cache_dir, expect={"dataset_fingerprint": ds.fingerprint, "wam_hash": wam.hash, "steps": 5,
                                              "latent_step": 3})
    m = cache.manifest
    assert m["fields"]["latent"] == {"shape": [32, 16], "dtype": "float32"}
    assert m["fields"]["trajectory"]["shape"] == [16, ds.action_dim] and m["action_free"] is False
    assert len(cache) == len(ds) and len(m["shards"]) == 4
    idx = [59, 0, 17, 33, 16, 2]  # across shards, out of order
    samples = [ds[i] for i in idx]
    cached = CachedPriors(cache).priors(samples)
    online = OnlineWam(wam, steps=5, latent_step=3, seed=11).priors(samples)  # another batch composition
    assert cached.latent.dtype == torch.float32 and cached.latent.shape == (6, 32, 16)
    torch.testing.assert_close(cached.latent, online.latent, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached.trajectory, online.trajectory, atol=1e-5, rtol=1e-5)
    per_sample = OnlineWam(wam, steps=5, latent_step=3, seed=11).priors(samples[:1])  # batch of one
    torch.testing.assert_close(cached.latent[:1], per_sample.latent, atol=1e-5, rtol=1e-5)
    arrays = cache.get_numpy(idx, ["latent"])
    np.testing.assert_array_equal(arrays["latent"], cached.latent.numpy())
    with pytest.raises(PriorCacheError, match="frame index 60"):
        cache.get([60])


def test_manifest_mismatch_names_the_field(ds, wam, cache_dir):
    with pytest.raises(PriorCacheError, match="'dataset_fingerprint'"):
        PriorCache(cache_dir, expect={"dataset_fingerprint": "other"})
    with pytest.raises(PriorCacheError, match="'latent_step' is 3, expected 5"):
        PriorCache(cache_dir, expect={"wam_hash": wam.hash, "latent_step": 5})
    with pytest.raises(PriorCacheError, match="'wam_hash'"):
        PriorCache(cache_dir, expect={"wam_hash": "0" * 64})
    PriorCache(cache_dir, expect={"steps": 5, "latent_step": None})  # None: not checked
    # the writer refuses to resume into a cache made with other settings
    with pytest.raises(PriorCacheError, match="'steps'"):
        precompute(wam, ds, cache_dir, steps=4, latent_step=3, seed=11, shard_size=SHARD, progress=False)


def _rewritten(cache_dir, tmp_path, change) -> Path:
    """A copy of the cache whose manifest.json `change(manifest)` rewrote."""
    out = tmp_path / "copy"
    shutil.copytree(cache_dir, out)
    m = json.loads((out / "manifest.json").read_text())
    change(m)
    (out / "manifest.json").write_text(json.dumps(m))
    return out


def test_the_manifest_is_a_typed_record_and_an_old_one_reads_with_its_defaults(ds, cache_dir, tmp_path):
    rec = C.read_prior_record(cache_dir)
    assert (rec.num_frames, rec.shard_size, rec.num_shards, rec.complete) == (60, SHARD, 4, True)
    assert rec.fields["latent"] == C.CacheField((32, 16), "float32") and rec.shards[3].rows == 60 - 3 * SHARD
    assert (rec.source, rec.steps, rec.latent_step, rec.action_free, rec.trajectory_rate) == ("tiny-wam", 5, 3,
                                                                                              False, 1.0)
    assert PriorCache(cache_dir).record == rec and rec.header == PriorCache(cache_dir).manifest  # as written

    def before_the_keys(m):  # a cache written before those keys existed, and before `wam` was named so
        for k in ("steps", "latent_step", "action_free", "uncertainty_draws", "trajectory_rate"):
            m.pop(k, None)
        m["wam_dir"] = m.pop("wam", None) or "/w"

    old = C.read_prior_record(_rewritten(cache_dir, tmp_path, before_the_keys))
    assert (old.steps, old.latent_step, old.action_free, old.uncertainty_draws, old.wam) == (5, 5, False, 0, "/w")
    assert len(PriorCache(tmp_path / "copy", expect={"dataset_fingerprint": ds.fingerprint})) == 60


@pytest.mark.parametrize(("change", "message"), [
    (lambda m: m.update(shard_size=0), "field 'shard_size': expected an integer >= 1, found 0"),
    (lambda m: m.update(num_frames="60"), "field 'num_frames': expected an integer >= 0, found '60'"),
    (lambda m: m["fields"]["latent"].update(shape=[32, "16"]),
     r"field 'fields.latent.shape': expected a list of sizes \(integers >= 0\), found 'list'"),
    (lambda m: m["fields"]["latent"].update(dtype="float77"),
     "field 'fields.latent.dtype': expected a numpy dtype name, found 'float77'"),
    (lambda m: m["fields"].update(value={"shape": []}), "field 'fields.value': expected a field named one of"),
    (lambda m: m["fields"].pop("index"), "field 'fields': expected a mapping of field names to {shape, dtype}, "
                                         "with 'index', found 'dict'"),
    (lambda m: m["shards"].pop(), "field 'shards': expected 4 shards of 60 rows in all \\(the cache is complete\\), "
                                  "found '3 of 48'"),
    (lambda m: m["shards"][1].pop("files"), r"field 'shards\[1\]': expected {shard: 1, rows, files}, found 'dict'"),
    (lambda m: m.update(steps=0), r"field 'steps': expected an integer >= 1 \(the WAM's denoising steps\), found 0"),
    (lambda m: m.update(action_free="no"), "field 'action_free': expected true or false, found 'no'"),
    (lambda m: m.update(trajectory_rate=-1), "field 'trajectory_rate': expected a positive number"),
])
def test_a_malformed_manifest_names_its_field_what_it_expects_and_what_it_found(cache_dir, tmp_path, change,
                                                                                 message):
    out = _rewritten(cache_dir, tmp_path, change)
    with pytest.raises(PriorCacheError, match=f"{out / 'manifest.json'}: {message}"):
        PriorCache(out)


def test_damaged_shard_is_named(cache_dir, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(cache_dir, root)
    victim = C.shard_path(root, "latent", 2)
    data = bytearray(victim.read_bytes())
    data[-3] ^= 0xFF
    victim.write_bytes(bytes(data))
    cache = PriorCache(root)  # lazy: shards 0, 1, 3 still work
    cache.get([0, 20, 50])
    with pytest.raises(PriorCacheError, match=r"latent-00002\.npy: checksum mismatch"):
        cache.get([35])
    with pytest.raises(PriorCacheError, match=r"latent-00002\.npy"):
        PriorCache(root, verify="open")
    victim.unlink()
    with pytest.raises(PriorCacheError, match=r"latent-00002\.npy: missing"):
        PriorCache(root).get([40])


def test_resume_after_kill_leaves_finished_shards_untouched(ds, wam, cache_dir, tmp_path, monkeypatch):
    out = tmp_path / "priors"
    kw = {"steps": 5, "latent_step": 3, "seed": 11, "batch_size": 7, "shard_size": SHARD, "progress": False}
    res = precompute(wam, ds, out, max_shards=2, **kw)  # stopped after two shards
    assert res == {"written": 2, "skipped": 0, "complete": False}
    with pytest.raises(PriorCacheError, match="incomplete"):
        PriorCache(out)
    # a kill in the middle of shard 2: its first field is on disk, no .done marker
    real = C._write_npy
    calls = []

    def dying(path, arr):
        calls.append(path.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(path, arr)

    monkeypatch.setattr(C, "_write_npy", dying)
    with pytest.raises(KeyboardInterrupt):
        precompute(wam, ds, out, **kw)
    monkeypatch.setattr(C, "_write_npy", real)
    assert not C.done_path(out, 2).exists()
    finished = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in shard_files(out)
                if p.name.endswith(("00000.npy", "00001.npy", "00000.done.json", "00001.done.json"))}
    assert len(finished) == 2 * (len(C.INDEX_FIELDS) + 2) + 2
    res = precompute(wam, ds, out, **kw)
    assert res == {"written": 2, "skipped": 2, "complete": True}
    for p, (data, mtime) in finished.items():
        assert p.read_bytes() == data and p.stat().st_mtime_ns == mtime, p.name
    assert not [p for p in shard_files(out) if ".tmp" in p.name]
    a, b = PriorCache(out), PriorCache(cache_dir)
    every = list(range(len(ds)))
    for f in ("latent", "trajectory", "index", "episode_index", "frame_index"):
        np.testing.assert_array_equal(a.get_numpy(every, [f]).get(f, a.index), b.get_numpy(every, [f]).get(f, b.index))
    assert json.loads((out / "manifest.json").read_text())["shards"] == b.manifest["shards"]


def test_ranks_split_the_shards(ds, wam, cache_dir, tmp_path, monkeypatch):
    out = tmp_path / "priors"
    kw = {"steps": 5, "latent_step": 3, "seed": 11, "batch_size": 16, "shard_size": SHARD, "progress": False}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert precompute(wam, ds, out, **kw) == {"written": 2, "skipped": 0, "complete": False}
    assert sorted(p.name for p in (out / "shards").glob("*.done.json")) == ["00001.done.json", "00003.done.json"]
    monkeypatch.setenv("RANK", "0")
    assert precompute(wam, ds, out, **kw)["complete"]
    every = list(range(len(ds)))
    torch.testing.assert_close(PriorCache(out).get(every).latent, PriorCache(cache_dir).get(every).latent,
                               atol=1e-5, rtol=1e-5)


def test_action_free_and_decoded_images(ds, tmp_path):
    wam = random_wam(ds, seed=2, action_free=True)
    save_wam(tmp_path / "wam", wam)
    wam = load_wam(tmp_path / "wam")
    precompute(wam, ds, tmp_path / "p", decode_images=True, shard_size=32, progress=False)
    cache = PriorCache(tmp_path / "p", expect={"action_free": True, "decode_images": True})
    p = cache.get([3, 40])
    assert p.trajectory is None and p.latent.shape == (2, 32, 16)
    assert p.image.shape == (2, 2, 64, 64, 3) and p.image.dtype == torch.uint8
    torch.testing.assert_close(p.image, wam.decode(p.latent), atol=1, rtol=0)


def test_import_external_priors_of_another_horizon_and_width(ds, tmp_path):
    n, rng = len(ds), np.random.default_rng(0)
    latent = rng.standard_normal((n, 2, 4, 4, 16)).astype(np.float32)  # per-view grids: flattened to 32 tokens
    traj = rng.standard_normal((n, 16, 7)).astype(np.float32)  # Cosmos Policy LIBERO: 16 steps x 7
    mask = rng.random((n, 16)) > 0.2
    src = tmp_path / "cosmos"
    src.mkdir()
    half = 31
    np.savez(src / "part-0.npz", index=np.arange(half), latent=latent[:half], trajectory=traj[:half],
             trajectory_mask=mask[:half])
    ep, fr = ds.episode_index[half:], ds.frame_index[half:]  # the other half keyed by (episode, frame)
    np.savez(src / "part-1.npz", episode_index=ep, frame_index=fr, latent=latent[half:], trajectory=traj[half:],
             trajectory_mask=mask[half:])
    (src / "meta.json").write_text(json.dumps({"source": "cosmos-policy", "steps": 5, "latent_step": 5}))
    import_priors(src, ds, tmp_path / "p", shard_size=SHARD, progress=False)
    cache = PriorCache(tmp_path / "p", expect={"dataset_fingerprint": ds.fingerprint, "source": "cosmos-policy",
                                                    "steps": 5, "latent_step": 5})
    assert cache.shape("trajectory") == (16, 7) and cache.shape("latent") == (32, 16)
    idx = [0, 30, 31, 59]
    p = cache.get(idx)
    np.testing.assert_array_equal(p.latent.numpy(), latent[idx].reshape(4, 32, 16))
    np.testing.assert_array_equal(p.trajectory.numpy(), traj[idx])
    np.testing.assert_array_equal(p.trajectory_mask.numpy(), mask[idx])
    assert cache.manifest["wam_hash"].startswith("external:")
    # every frame must be covered exactly once
    np.savez(tmp_path / "short.npz", index=np.arange(n - 1), trajectory=traj[: n - 1])
    with pytest.raises(PriorCacheError, match="1 of 60 dataset frames have no prior"):
        import_priors(tmp_path / "short.npz", ds, tmp_path / "q", progress=False)
    np.savez(tmp_path / "dup.npz", index=np.r_[np.arange(n), 5], trajectory=traj[np.r_[np.arange(n), 5]])
    with pytest.raises(PriorCacheError, match="appears twice"):
        import_priors(tmp_path / "dup.npz", ds, tmp_path / "r", progress=False)


def test_import_keeps_the_trajectorys_rate_and_align_k_samples_at_it(ds, tmp_path):
    """A 16-step 20 Hz trajectory (Cosmos Policy LIBERO) on a 10 Hz dataset: the cache records 2 trajectory
    steps per frame, the trainer hands that rate to the policy, and Align_K takes every second step (the first 8
    cover a chunk of K = 10 at 0, 2, ..., 14 and 16 + are past the trajectory: invalid), instead of stretching."""
    from worldpilot.model.action_steering import align_k
    from worldpilot.train.priors import open_prior_source

    n = len(ds)
    ramp = np.broadcast_to(np.arange(16, dtype=np.float32)[None, :, None], (n, 16, 7)).copy()  # step t holds t
    np.savez(tmp_path / "cosmos.npz", index=np.arange(n), trajectory=ramp)
    header = import_priors(tmp_path / "cosmos.npz", ds, tmp_path / "p", shard_size=SHARD, progress=False,
                           meta_overrides={"trajectory_fps": 20})
    assert header["trajectory_rate"] == 2.0 and header["dataset_fps"] == ds.fps == 10
    _, info = open_prior_source(ds, priors=str(tmp_path / "p"), wam=None, online=False, need_image=False)
    assert info["trajectory_rate"] == 2.0
    aligned, valid = align_k(torch.from_numpy(ramp[:2]), 10, 5, rate=info["trajectory_rate"])
    assert aligned[0, :8, 0].tolist() == [0, 2, 4, 6, 8, 10, 12, 14] and valid[0, :8].all()
    assert not valid[0, 8:].any()  # steps 16 and 18 lie past the trajectory's 15
    stretched, _ = align_k(torch.from_numpy(ramp[:2]), 10, 5)  # no rate: the paper's stretch over the chunk
    assert stretched[0, -1, 0] == 15 and stretched[0, 1, 0] == pytest.approx(15 / 9)
    # without a rate the manifest says nothing and the trainer stretches
    plain = import_priors(tmp_path / "cosmos.npz", ds, tmp_path / "q", shard_size=SHARD, progress=False)
    assert "trajectory_rate" not in plain
    assert open_prior_source(ds, priors=str(tmp_path / "q"), wam=None, online=False,
                             need_image=False)[1]["trajectory_rate"] is None
    for bad, match in (({"trajectory_fps": 20, "trajectory_rate": 2}, "not both"),
                       ({"trajectory_fps": -5}, "trajectory_fps': expected a positive")):
        with pytest.raises(PriorCacheError, match=match):
            import_priors(tmp_path / "cosmos.npz", ds, tmp_path / "r", progress=False, meta_overrides=bad)
