"""A WAM in another process: `worldpilot serve-wam` and `--wam ws://HOST:PORT`. The TinyWAM served from a
subprocess gives the in-process priors exactly, so the prior cache and a steered evaluation are the same; a server
that stalls or dies stops an evaluation with one line, its finished episodes kept, and a rerun resumes."""

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures.synthetic_wam import SyntheticDataset, random_wam

from worldpilot.eval.suite import EvalInterrupted, EvalRun, evaluate
from worldpilot.serve.wam_server import WamServer
from worldpilot.types import Observation
from worldpilot.wam.precompute import precompute
from worldpilot.wam.remote import RemoteWam, WamServerError
from worldpilot.wam.tiny_wam import load_wam, save_wam

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wam_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("wam")
    save_wam(d, random_wam(None, seed=3, state_dim=8, action_dim=5))  # the tabletop's widths, two 64 px views
    return d


@pytest.fixture(scope="module")
def served(wam_dir):
    """`worldpilot serve-wam` in its own process, on a free port read from its log line."""
    proc = subprocess.Popen([sys.executable, "-m", "worldpilot.cli", "serve-wam", "--wam", str(wam_dir), "--port", "0",
                             "--threads", "1"], cwd=REPO, stderr=subprocess.PIPE, text=True)
    deadline, uri = time.monotonic() + 120, None
    while uri is None:
        line = proc.stderr.readline()
        assert line or proc.poll() is None, "serve-wam exited before serving"
        if m := re.search(r"on (ws://[\d.]+:\d+)", line):
            uri = m.group(1)
        assert time.monotonic() < deadline, "serve-wam did not start"
    threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep draining its log
    yield uri
    proc.terminate()
    proc.wait(30)


def test_remote_priors_equal_in_process_ones(wam_dir, served):
    local, remote = load_wam(wam_dir), load_wam(served)
    assert isinstance(remote, RemoteWam) and remote.hash == local.hash and remote.kind == "vae"
    assert remote.noise_dim() == local.noise_dim() and remote.cfg.num_tokens == local.cfg.num_tokens
    rng = np.random.default_rng(0)
    obs = Observation(torch.from_numpy(rng.integers(0, 256, (3, 2, 64, 64, 3), dtype=np.uint8)),
                      ["open the drawer", "push the cube", "stack"], torch.from_numpy(rng.standard_normal((3, 8),
                                                                                                         np.float32)))
    noise = local.indexed_noise([4, 5, 6], seed=2)
    torch.testing.assert_close(remote.indexed_noise([4, 5, 6], seed=2), noise, rtol=0, atol=0)
    for kw in ({"steps": 3, "latent_step": 2}, {"steps": 3, "latent_step": 3, "stop_step": 2}):
        a, b = local.predict(obs, noise=noise, **kw), remote.predict(obs, noise=noise, **kw)
        torch.testing.assert_close(b.latent, a.latent, rtol=0, atol=0)
        torch.testing.assert_close(b.trajectory, a.trajectory, rtol=0, atol=0)
    torch.testing.assert_close(remote.decode(a.latent), local.decode(a.latent), rtol=0, atol=0)


def test_precompute_through_the_server_writes_the_same_cache(wam_dir, served, tmp_path):
    ds = SyntheticDataset(num_episodes=2, episode_len=10, seed=1)
    kw = {"steps": 2, "latent_step": 2, "seed": 7, "shard_size": 8, "progress": False}
    precompute(load_wam(wam_dir), ds, tmp_path / "local", wam_ref=wam_dir, **kw)
    precompute(load_wam(served), ds, tmp_path / "remote", wam_ref=served, **kw)
    ml, mr = (json.loads((tmp_path / d / "manifest.json").read_text()) for d in ("local", "remote"))
    assert ml["wam_hash"] == mr["wam_hash"] and mr["wam"] == served and mr["complete"]
    for shard in sorted((tmp_path / "local").glob("shard-*")):
        a, b = np.load(shard), np.load(tmp_path / "remote" / shard.name)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{shard.name}:{k}")


def steered_checkpoint(directory: Path, wam_dir: Path) -> Path:
    """A loadable `full` RUN for the tabletop env (random weights off the zero init), steered by `wam_dir`."""
    from worldpilot.config import make_config
    from worldpilot.data.normalize import Normalizer
    from worldpilot.model.checkpoint import save_policy
    from worldpilot.model.world_pilot import WorldPilot

    wam = load_wam(wam_dir)
    cfg = make_config("full", action_dim=5, state_dim=8,
                      backbone={"width": 32, "depth": 1, "heads": 2, "image_size": 64, "patch": 8},
                      head={"width": 32, "depth": 1, "heads": 2, "num_queries": 4},
                      steering={"latent_dim": wam.cfg.token_dim})
    torch.manual_seed(0)
    model = WorldPilot(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    stats = {"action": {"mean": np.zeros(5), "std": np.ones(5)},
             "observation.state": {"mean": np.zeros(8), "std": np.ones(8)}}
    save_policy(directory / "checkpoint", model, 0, Normalizer(stats),
                extra={"camera_names": ["agentview", "wrist"], "image_size": 64, "wam_dir": str(wam_dir),  # the old key
                       "wam_steps": 2, "latent_step": 2})
    return directory


EVAL = {"episodes": 1, "axes": ("camera",), "levels": (1, 2), "max_steps": 6, "replan_every": 3, "workers": 1,
        "envs_per_worker": 2, "videos": 0, "no_progress": True}


def _eval(run: Path, out: Path, **kw) -> dict:
    """`run` evaluated as EVAL says (and `kw`), recording the actions."""
    return evaluate(str(run), EvalRun(out=out, **EVAL, **kw), record_actions=True)


def _actions(d: Path) -> dict:
    recs = [json.loads(x) for x in (d / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return {r["key"]: r["actions"] for r in recs}


def test_an_evaluation_steered_through_the_server_equals_the_in_process_one(wam_dir, served, tmp_path):
    run = steered_checkpoint(tmp_path / "run", wam_dir)
    local = _eval(run, tmp_path / "local")
    remote = _eval(run, tmp_path / "remote", wam=served)
    assert local["total"] == remote["total"]
    a, b = _actions(tmp_path / "local"), _actions(tmp_path / "remote")
    assert set(a) == set(b) and len(a) == 4
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


class Stalling:
    """A WAM that answers `after` predictions, then hangs until released (a stalled server)."""

    def __init__(self, wam, after: int):
        self.wam, self.after, self.calls, self.release = wam, after, 0, threading.Event()
        self.cfg, self.hash, self.kind = wam.cfg, wam.hash, "vae"

    def noise_dim(self, with_actions=None):
        return self.wam.noise_dim(with_actions)

    def predict(self, *a, **kw):
        self.calls += 1
        if self.calls > self.after:
            self.release.wait(30)
        return self.wam.predict(*a, **kw)

    def decode(self, latent):
        return self.wam.decode(latent)


def test_a_stalled_or_dead_wam_server_stops_the_evaluation_in_one_line_and_a_rerun_resumes(wam_dir, tmp_path):
    run = steered_checkpoint(tmp_path / "run", wam_dir)
    full = _eval(run, tmp_path / "reference")  # in process, uninterrupted
    stalling = Stalling(load_wam(wam_dir), after=3)  # a first call, then the first two episodes
    srv = WamServer(stalling, port=0).start()
    uri = f"ws://127.0.0.1:{srv.port}?timeout=2"
    t0 = time.monotonic()
    try:
        with pytest.raises(EvalInterrupted, match=r"no reply within 2 s .* episodes finished and kept in .*; run the "
                                                  r"same command to resume"):
            _eval(run, tmp_path / "eval", wam=uri)
        assert time.monotonic() - t0 < 60
    finally:
        stalling.release.set()
        srv.stop()
    kept = _actions(tmp_path / "eval")
    assert 0 < len(kept) < 4  # the episodes that finished before the stall
    # a dead server: refused at once, naming the fix
    with pytest.raises(WamServerError, match="cannot connect to the WAM server.*serve-wam"):
        RemoteWam(uri)
    # the server back on the same address: the rerun runs only the rest, and the whole equals the reference
    port = int(uri.split(":")[2].split("?")[0])
    srv = WamServer(load_wam(wam_dir), port=port).start()
    try:
        again = _eval(run, tmp_path / "eval", wam=uri)
    finally:
        srv.stop()
    assert again["total"] == full["total"]
    done = _actions(tmp_path / "eval")
    ref = _actions(tmp_path / "reference")
    assert set(done) == set(ref)
    for k in ref:
        np.testing.assert_array_equal(done[k], ref[k], err_msg=k)


def test_the_wam_server_names_a_bad_request_and_stays_up(wam_dir):
    from websockets.sync.client import connect

    from worldpilot import msgpack_numpy

    srv = WamServer(load_wam(wam_dir), port=0).start()
    try:
        with connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None) as ws:
            hello = msgpack_numpy.unpackb(ws.recv(timeout=20))
            assert hello["server"] == "worldpilot-wam" and hello["config"]["num_views"] == 2
            for req, field, code in (({"op": "fly"}, "op", "unknown_op"),
                                     ({"op": "predict", "instruction": ["x"]}, "images", "missing"),
                                     ({"op": "predict", "images": np.zeros((1, 2, 64, 64, 3), np.float32),
                                       "instruction": ["x"]}, "images", "bad_dtype"),
                                     ({"op": "predict", "images": np.zeros((1, 2, 64, 64, 3), np.uint8),
                                       "instruction": "x"}, "instruction", "bad_type")):
                ws.send(msgpack_numpy.packb(req))
                err = msgpack_numpy.unpackb(ws.recv(timeout=20))["error"]
                assert (err["field"], err["code"]) == (field, code), err
            ws.send(msgpack_numpy.packb({"op": "predict", "images": np.zeros((1, 2, 64, 64, 3), np.uint8),
                                         "instruction": ["x"], "state": np.zeros((1, 8), np.float32),
                                         "steps": 2, "latent_step": 2}))
            assert msgpack_numpy.unpackb(ws.recv(timeout=20))["latent"].shape[0] == 1
    finally:
        srv.stop()


def test_training_online_through_the_server_sees_the_in_process_priors(wam_dir, served):
    """`train --online-wam --wam ws://...`: the prior source's priors equal the local WAM's for the same samples,
    and the run records the address as its WAM."""
    from worldpilot.train.priors import open_prior_source

    ds = SyntheticDataset(num_episodes=1, episode_len=6, seed=2)
    local, _ = open_prior_source(ds, priors=None, wam=str(wam_dir), online=True, need_image=False)
    remote, info = open_prior_source(ds, priors=None, wam=served, online=True, need_image=False)
    assert info["wam"] == served and isinstance(remote.wam, RemoteWam)
    samples = [ds[i] for i in range(4)]
    a, b = local.priors(samples), remote.priors(samples)
    torch.testing.assert_close(b.latent, a.latent, rtol=0, atol=0)
    torch.testing.assert_close(b.trajectory, a.trajectory, rtol=0, atol=0)
