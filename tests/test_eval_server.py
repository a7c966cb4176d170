"""`eval --server ws://HOST:PORT`: the runner driving a policy server instead of a local checkpoint.

Our own `worldpilot serve` behind it on loopback gives the `--checkpoint` run's episodes on LIBERO-Plus instances (a
fixture clone, tests/plus_fixture.py); `--checkpoint` and `--server` exclude each other; a server that stalls or dies
stops the run with one line naming it, its finished episodes kept, and the same command finishes it with the
reference's results. The release's model server (`--server-format worldpilot-release`) is played by a stand-in
written from its protocol (worldpilot/eval/remote_policy.py): the request it gets, the actions we make of its reply.
"""

import json
import pickle
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from websockets.sync.server import serve as ws_serve

from tests.test_eval_suite import make_checkpoint, read_jsonl
from worldpilot import msgpack_numpy
from worldpilot.cli import main
from worldpilot.eval.remote_policy import PolicyServerError, ReleaseClient, ServerOptions, read_release_run
from worldpilot.eval.suite import EvalInterrupted, EvalRun, evaluate
from worldpilot.runtime.policy import Policy
from worldpilot.serve.server import PolicyServer
from worldpilot.sim.libero.plus import PlusSelection

REPO = Path(__file__).resolve().parents[1]
SAME = ("key", "task", "seed", "success", "steps", "instruction")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("server_run"))  # the tabletop's: A = 5, S = 8, 64 px


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _same_episodes(a: Path, b: Path, atol: float = 1e-5) -> None:
    """The same episodes in two evaluations: the same scenes and outcomes, and the same actions where both recorded
    them (a command-line rerun records none)."""
    ra = {r["key"]: r for r in read_jsonl(a / "episodes.jsonl")}
    rb = {r["key"]: r for r in read_jsonl(b / "episodes.jsonl")}
    assert set(ra) == set(rb) and ra
    for k in ra:
        assert {f: ra[k].get(f) for f in SAME} == {f: rb[k].get(f) for f in SAME}, k
        if "actions" in ra[k] and "actions" in rb[k]:
            np.testing.assert_allclose(ra[k]["actions"], rb[k]["actions"], rtol=0, atol=atol, err_msg=k)


# ---- the flags -------------------------------------------------------------------------------------------------


def test_checkpoint_and_server_exclude_each_other(run_dir, tmp_path, capsys):
    out = str(tmp_path / "e")
    assert main(["eval", "--checkpoint", str(run_dir), "--server", "ws://127.0.0.1:1", "--out", out]) == 2
    assert "give --checkpoint RUN (the policy runs here) or --server ws://HOST:PORT" in capsys.readouterr().err
    assert main(["eval", "--out", out]) == 2
    assert "found neither" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not both"):
        evaluate(str(run_dir), EvalRun(out=tmp_path / "e", server="ws://127.0.0.1:1"))
    with pytest.raises(ValueError, match="--wam: only for a --checkpoint policy"):
        evaluate(None, EvalRun(out=tmp_path / "e", server="ws://127.0.0.1:1", wam=str(run_dir)))
    # the release's format needs the release's run; our server's takes none; both named before anything runs
    assert main(["eval", "--server", "ws://127.0.0.1:1", "--server-format", "worldpilot-release", "--out", out]) == 2
    assert "expected --server-run PATH" in capsys.readouterr().err
    assert main(["eval", "--server", "ws://127.0.0.1:1", "--server-run", str(run_dir), "--out", out]) == 2
    assert "only with --server-format worldpilot-release" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()
    source = ServerOptions(server_timeout=5.0).source("ws://127.0.0.1:1")  # what spawned eval workers receive
    assert pickle.loads(pickle.dumps(source)) == source and source.record is None


def test_an_absent_server_is_named_at_once(tmp_path, capsys):
    uri = f"ws://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    assert main(["eval", "--server", uri, "--server-timeout", "1", "--out", str(tmp_path / "e"), "--episodes", "1",
                 "--axes", "camera", "--levels", "1", "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--server {uri}: cannot reach the policy server" in err and "worldpilot serve" in err, err
    assert time.monotonic() - t0 < 30


# ---- LIBERO-Plus through our own server --------------------------------------------------------------------------


def libero_checkpoint(directory: Path) -> Path:
    """A loadable baseline RUN for the LIBERO envs (A = 7, S = 8, two 64 px cameras), random weights."""
    from worldpilot.config import make_config
    from worldpilot.data.normalize import Normalizer
    from worldpilot.model.checkpoint import save_policy
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("baseline", action_dim=7, state_dim=8,
                      backbone={"width": 32, "depth": 1, "heads": 2, "image_size": 64, "patch": 8},
                      head={"width": 32, "depth": 1, "heads": 2, "num_queries": 4})
    torch.manual_seed(1)
    model = WorldPilot(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    stats = {"action": {"mean": np.zeros(7), "std": np.full(7, 0.3)},
             "observation.state": {"mean": np.zeros(8), "std": np.ones(8)}}
    save_policy(directory / "checkpoint", model, 0, Normalizer(stats),
                extra={"camera_names": ["agentview", "wrist"], "image_size": 64})
    return directory


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    pytest.importorskip("libero.libero", reason="the optional `libero` extra is not installed")
    from tests.plus_fixture import make_clone

    return make_clone(tmp_path_factory.mktemp("libero-plus"))


PLUS = {"suite": "libero-plus", "max_steps": 4, "replan_every": 2, "workers": 1, "videos": 0, "no_progress": True}


def test_libero_plus_through_our_server_equals_the_checkpoint(clone, tmp_path):
    run = libero_checkpoint(tmp_path / "run")
    sel = PlusSelection(libero_plus_root=clone, categories=("camera", "robot", "noise"), limit=1)
    local = evaluate(str(run), EvalRun(out=tmp_path / "local", envs_per_worker=1, plus=sel, **PLUS),
                     record_actions=True)
    with PolicyServer(Policy.from_checkpoint(run), port=0) as srv:  # `worldpilot serve`'s server, on loopback
        remote = evaluate(None, EvalRun(out=tmp_path / "remote", server=f"ws://127.0.0.1:{srv.port}",
                                        envs_per_worker=2, plus=sel, **PLUS), record_actions=True)
    assert remote["episodes"] == local["episodes"] == 3
    assert remote["libero_plus"]["categories"] == local["libero_plus"]["categories"]
    for g in ("camera", "robot", "noise"):
        assert remote["groups"][g]["successes"] == local["groups"][g]["successes"]
    assert remote["total"] == local["total"] and "roundtrip_ms" in remote["timing"]
    _same_episodes(tmp_path / "local", tmp_path / "remote")
    keys = {r["key"] for r in read_jsonl(tmp_path / "remote" / "episodes.jsonl")}
    assert keys == {"plus/libero_object/1", "plus/libero_object/3", "plus/libero_object/5"}


# ---- a server that stalls or dies: one line, the finished episodes kept, the same command finishes -----------------

TABLE = {"episodes": 1, "axes": ("camera", "light"), "levels": (1, 2), "max_steps": 20, "replan_every": 2,
         "workers": 1, "envs_per_worker": 1, "videos": 0, "no_progress": True}


def _table(policy, out: Path, **kw) -> dict:
    """`policy` (a RUN, or None with server=) evaluated as TABLE says (and `kw`), recording the actions."""
    return evaluate(policy, EvalRun(out=out, **TABLE, **kw), record_actions=True)


class Stalling:
    """A policy that answers `after` batches, then hangs until released (a stalled server)."""

    def __init__(self, policy, after: int):
        self.policy, self.after, self.calls, self.release = policy, after, 0, threading.Event()
        self.metadata = policy.metadata

    def infer(self, obs, noise=None, stream=None):
        return self.infer_batch([obs], None if noise is None else noise[None], [stream])[0]

    def infer_batch(self, obs_list, noise=None, streams=None):
        self.calls += 1
        if self.calls > self.after:
            self.release.wait(60)
        return self.policy.infer_batch(obs_list, noise=noise, streams=streams)

    def reset(self):
        self.policy.reset()


def test_a_stalled_server_stops_the_run_naming_it_and_the_same_command_finishes_it(run_dir, tmp_path):
    reference = _table(str(run_dir), tmp_path / "reference")
    stalling = Stalling(Policy.from_checkpoint(run_dir), after=25)  # ~2.5 episodes of 10 decisions
    srv = PolicyServer(stalling, port=0).start()
    uri, opts = f"ws://127.0.0.1:{srv.port}", ServerOptions(server_timeout=2.0)
    try:
        with pytest.raises(EvalInterrupted, match=rf"--server {re.escape(uri)}: no reply from {re.escape(uri)} within "
                                                  r"2 s .*episodes finished and kept in .*; run the same command"):
            _table(None, tmp_path / "eval", server=uri, remote=opts)
    finally:
        stalling.release.set()
        srv.stop()
    kept = read_jsonl(tmp_path / "eval" / "episodes.jsonl")
    assert 0 < len(kept) < reference["episodes"]
    with PolicyServer(Policy.from_checkpoint(run_dir), port=srv.port):  # back, on the same address
        again = _table(None, tmp_path / "eval", server=uri, remote=opts)
    assert again["total"] == reference["total"] and again["groups"] == reference["groups"]
    assert [json.dumps(r) for r in read_jsonl(tmp_path / "eval" / "episodes.jsonl")[:len(kept)]] == \
        [json.dumps(r) for r in kept]  # the finished ones kept as they were, not rerun
    _same_episodes(tmp_path / "reference", tmp_path / "eval")


def _serve(run: Path, port: int) -> tuple[subprocess.Popen, str]:
    """`worldpilot serve` in its own process; its address from its log line."""
    proc = subprocess.Popen([sys.executable, "-m", "worldpilot.cli", "serve", "--checkpoint", str(run), "--port",
                             str(port), "--threads", "1"], cwd=REPO, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while True:
        line = proc.stderr.readline()
        assert line or proc.poll() is None, "serve exited before serving"
        if m := re.search(r"on (ws://[\d.]+:\d+)", line):
            threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep draining its log
            return proc, m.group(1)
        assert time.monotonic() < deadline, "serve did not start"


def test_a_server_killed_mid_run_stops_it_naming_the_server_and_a_rerun_finishes_it(run_dir, tmp_path):
    reference = _table(str(run_dir), tmp_path / "reference")
    proc, uri = _serve(run_dir, 0)
    port, out = int(uri.rsplit(":", 1)[1]), tmp_path / "eval"
    jsonl = out / "episodes.jsonl"

    def kill_after_the_first_episode():
        while proc.poll() is None:
            if jsonl.is_file() and jsonl.read_text().count("\n") >= 1:
                proc.kill()  # SIGKILL: no goodbye on the open connections
                return
            time.sleep(0.005)

    killer = threading.Thread(target=kill_after_the_first_episode, daemon=True)
    killer.start()
    # a generous reply timeout: a killed server closes the connection at once, and a loaded machine may take
    # seconds to answer the first request
    argv = ["eval", "--server", uri, "--server-timeout", "30", "--out", str(out), "--episodes", "1", "--axes",
            "camera,light", "--levels", "1,2", "--max-steps", "20", "--replan-every", "2", "--workers", "1",
            "--envs-per-worker", "1", "--videos", "0", "--no-progress"]
    try:
        with pytest.raises(EvalInterrupted, match=rf"--server {re.escape(uri)}: (the policy server went away|cannot "
                                                  r"reach).*episodes finished and kept in"):
            _table(None, out, server=uri, remote=ServerOptions(server_timeout=30.0))
    finally:
        killer.join(30)
        proc.kill()
        proc.wait(30)
    kept = read_jsonl(jsonl)
    assert 0 < len(kept) < reference["episodes"]
    proc, uri2 = _serve(run_dir, port)  # restarted on the same port; the command line resumes
    try:
        assert uri2 == uri and main(argv) == 0
    finally:
        proc.terminate()
        proc.wait(30)
    again = json.loads((out / "results.json").read_text())
    assert again["total"] == reference["total"] and again["groups"] == reference["groups"]
    _same_episodes(tmp_path / "reference", out)


# ---- the release's model server ---------------------------------------------------------------------------------


def release_run(directory: Path, chunk: int = 10) -> Path:
    """The files of a release run the client reads: RUN/config.yaml, RUN/dataset_statistics.json and the checkpoint
    path RUN/checkpoints/steps_N_pytorch_model.pt (empty: only the server would load it)."""
    (directory / "checkpoints").mkdir(parents=True)
    (directory / "checkpoints" / "steps_10_pytorch_model.pt").write_bytes(b"")
    (directory / "config.yaml").write_text(f"framework:\n  action_model:\n    action_dim: 14\n"
                                           f"    future_action_window_size: {chunk - 1}\n")
    stats = {"franka": {"action": {"min": [-0.9, -0.8, -0.7, -0.1, -0.2, -0.3, 0.0],
                                   "max": [0.9, 0.8, 0.7, 0.1, 0.2, 0.3, 1.0],
                                   "mask": [True] * 6 + [False]},
                        "num_transitions": 10},
             "other": {"action": {"min": [0.0] * 7, "max": [1.0] * 7}}}
    (directory / "dataset_statistics.json").write_text(json.dumps(stats))
    return directory


class ReleaseStandIn:
    """The release's `deployment/model_server` as its protocol reads (eval/remote_policy.py's docstring): metadata
    `{"env": "simpler_env"}`, then `{"status": "ok", "data": {"normalized_actions": (1, T, 14)}}` per request, made
    from the request's images so that they follow the scene; `mode` "error" answers an error reply, "raise" a
    traceback as a text frame and closes the connection, as the release's handler does."""

    def __init__(self, chunk: int = 10, mode: str = "ok"):
        self.chunk, self.mode, self.requests = chunk, mode, []
        self._srv = ws_serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = self._srv.socket.getsockname()[1]
        threading.Thread(target=self._srv.serve_forever, daemon=True).start()

    @staticmethod
    def normalized(request: dict, chunk: int) -> np.ndarray:
        img = request["examples"][0]["image"][0].astype(np.float64) / 255.0
        t = np.linspace(-1.0, 1.0, chunk)[:, None]
        a = np.tanh(3 * (img.mean() - 0.5) + t * np.linspace(0.2, 1.4, 14)[None])  # (T, 14)
        return a[None].astype(np.float32)

    def _handle(self, ws):
        ws.send(msgpack_numpy.packb({"env": "simpler_env"}))
        for message in ws:
            req = msgpack_numpy.unpackb(message)
            self.requests.append(req)
            if self.mode == "raise":
                ws.send("Traceback (most recent call last):\n  ...\nRuntimeError: CUDA out of memory")
                ws.close(1011, "Internal server error. Traceback included in previous frame.")
                return
            if self.mode == "error":
                ws.send(msgpack_numpy.packb({"status": "error", "ok": False, "type": "inference_result",
                                             "request_id": "default", "error": {"message": "bad examples"}}))
                continue
            ws.send(msgpack_numpy.packb({"status": "ok", "ok": True, "type": "inference_result",
                                         "request_id": "default",
                                         "data": {"normalized_actions": self.normalized(req, self.chunk)}}))

    def close(self):
        self._srv.shutdown()


def test_the_release_server_gets_its_request_and_its_actions_are_unnormalized_as_its_client_does(tmp_path):
    run = release_run(tmp_path / "release")
    stats, chunk = read_release_run(run / "checkpoints" / "steps_10_pytorch_model.pt", "franka")
    assert chunk == 10 and stats["mask"].tolist() == [True] * 6 + [False]
    stand_in = ReleaseStandIn()
    try:
        client = ReleaseClient(f"ws://127.0.0.1:{stand_in.port}", str(run), "franka", timeout_s=5)
        meta = client.metadata
        assert (meta["action_horizon"], meta["action_dim"], meta["replan_every"]) == (10, 7, 10)
        assert meta["image_size"] == [256, 256] and meta["server_metadata"] == {"env": "simpler_env"}
        rng = np.random.default_rng(0)
        obs = {"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
               "wrist": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), "state": np.zeros(8, np.float32),
               "instruction": "pick up the alphabet soup and place it in the basket view 0 0 100 0 0 initstate 7"}
        out = client.infer({**obs, "noise": np.zeros((10, 7), np.float32)})
        req = stand_in.requests[-1]
        assert set(req) == {"examples", "do_sample", "use_ddim", "num_ddim_steps"} and req["do_sample"] is False
        ex = req["examples"][0]
        assert set(ex) == {"image", "cosmos_image", "lang", "proprio"} and ex["proprio"] is None
        assert ex["lang"] == obs["instruction"]
        for views in (ex["image"], ex["cosmos_image"]):
            assert len(views) == 2 and all(v.shape == (224, 224, 3) and v.dtype == np.uint8 for v in views)
        # `image` is our frame (turned 180 degrees), `cosmos_image` the upright one (ours mirrored)
        from PIL import Image

        flat = np.zeros((256, 256, 3), np.uint8)
        flat[:, :128] = 200  # the left half bright in our frame: the right half in the upright one
        client.infer({**obs, "agentview": flat})
        ex = stand_in.requests[-1]["examples"][0]
        assert ex["image"][0][:, :100].mean() > 190 and ex["image"][0][:, 124:].mean() < 10
        assert ex["cosmos_image"][0][:, 124:].mean() > 190 and ex["cosmos_image"][0][:, :100].mean() < 10
        expected = np.asarray(Image.fromarray(flat).resize((224, 224), Image.Resampling.BOX))
        assert np.array_equal(ex["image"][0], expected)
        # the actions: the last 7 of 14, clipped, the 6 masked ones mapped onto [min, max], the gripper snapped
        raw = np.clip(ReleaseStandIn.normalized(stand_in.requests[0], 10)[0, :, -7:].astype(np.float64), -1, 1)
        lo, hi = np.array([-0.9, -0.8, -0.7, -0.1, -0.2, -0.3]), np.array([0.9, 0.8, 0.7, 0.1, 0.2, 0.3])
        acts = out["actions"]
        assert acts.shape == (10, 7) and acts.dtype == np.float32
        np.testing.assert_allclose(acts[:, :6], 0.5 * (raw[:, :6] + 1) * (hi - lo) + lo, rtol=0, atol=1e-6)
        assert np.array_equal(acts[:, 6], np.where(raw[:, 6] >= 0.5, -1.0, 1.0))  # 1 = open -> LIBERO's -1
        assert {-1.0, 1.0} == set(acts[:, 6].tolist())
        client.close()
    finally:
        stand_in.close()


def test_the_release_servers_failures_and_a_bad_run_are_named(tmp_path):
    run = release_run(tmp_path / "release")
    obs = {"agentview": np.zeros((256, 256, 3), np.uint8), "wrist": np.zeros((256, 256, 3), np.uint8),
           "instruction": "x"}
    for mode, words in (("error", "the release's model server failed: bad examples"),
                        ("raise", "the release's model server failed: RuntimeError: CUDA out of memory")):
        stand_in = ReleaseStandIn(mode=mode)
        try:
            client = ReleaseClient(f"ws://127.0.0.1:{stand_in.port}", str(run), "franka", timeout_s=5)
            with pytest.raises(PolicyServerError, match=re.escape(f"--server ws://127.0.0.1:{stand_in.port}: {words}")):
                client.infer(obs)
        finally:
            stand_in.close()
    stand_in = ReleaseStandIn(chunk=8)  # a run whose config.yaml says 10: the reply's shape is named
    try:
        client = ReleaseClient(f"ws://127.0.0.1:{stand_in.port}", str(run), "franka", timeout_s=5)
        with pytest.raises(PolicyServerError, match=r"data.normalized_actions: expected an array of shape \(1, 10, "
                                                    r">= 7\) .*found \(1, 8, 14\)"):
            client.infer(obs)
    finally:
        stand_in.close()
    with pytest.raises(PolicyServerError, match=r"holds \['franka', 'other'\]; expected --server-unnorm-key"):
        read_release_run(run)
    with pytest.raises(PolicyServerError, match=r"--server-unnorm-key: expected one of .*found 'bridge'"):
        read_release_run(run, "bridge")
    (run / "config.yaml").write_text("framework:\n  action_model: {}\n")
    with pytest.raises(PolicyServerError, match=r"config.yaml: field framework.action_model.future_action_window_size"):
        read_release_run(run, "franka")
    (run / "config.yaml").unlink()
    with pytest.raises(PolicyServerError, match=r"expected config.yaml in .*release"):
        read_release_run(run, "franka")
    bad = json.loads((run / "dataset_statistics.json").read_text())
    bad["franka"]["action"]["min"] = [0.0] * 6
    (run / "dataset_statistics.json").write_text(json.dumps(bad))
    (run / "config.yaml").write_text("framework:\n  action_model:\n    future_action_window_size: 9\n")
    with pytest.raises(PolicyServerError, match=r"field franka.action.min: expected a list of 7 numbers, found \[0.0"):
        read_release_run(run, "franka")


def test_libero_plus_through_the_release_server(clone, tmp_path):
    """The whole runner on the release's protocol: 256 px renders, the chunk executed whole (the server's metadata),
    the format recorded with the evaluation, so that a rerun with another is refused."""
    run = release_run(tmp_path / "release")
    stand_in = ReleaseStandIn()
    uri = f"ws://127.0.0.1:{stand_in.port}"
    sel = PlusSelection(libero_plus_root=clone, categories=("camera", "language"), limit=1)
    opts = ServerOptions(server_format="worldpilot-release", server_run=str(run), server_unnorm_key="franka",
                         server_timeout=10.0)
    kw = {**PLUS, "max_steps": 12, "replan_every": None, "envs_per_worker": 2}
    try:
        res = evaluate(None, EvalRun(out=tmp_path / "eval", server=uri, remote=opts, plus=sel, **kw), record_actions=True)
        other = ServerOptions(server_format="worldpilot-release", server_run=str(run), server_unnorm_key="other")
        with pytest.raises(ValueError, match="server_format: .*'unnorm_key': 'franka'.* vs .*'unnorm_key': 'other'"):
            evaluate(None, EvalRun(out=tmp_path / "eval", server=uri, remote=other, plus=sel, **kw))
        with pytest.raises(PolicyServerError, match="looks like the release's deployment/model_server: add "
                                                    "--server-format worldpilot-release"):
            evaluate(None, EvalRun(out=tmp_path / "plain", server=uri, plus=sel, **kw))
    finally:
        stand_in.close()
    assert res["episodes"] == 2 and res["preset"] == "worldpilot-release"
    cfg = json.loads((tmp_path / "eval" / "eval_config.json").read_text())
    assert cfg["replan_every"] == 10 and cfg["server"] == uri
    assert cfg["server_format"] == {"format": "worldpilot-release", "run": str(run.resolve()), "unnorm_key": "franka"}
    assert len(stand_in.requests) == 4  # two episodes of 12 steps, a chunk of 10 each: 2 requests each
    langs = {r["examples"][0]["lang"] for r in stand_in.requests}
    assert "Could you please grab the alphabet soup and put it in the basket" in langs  # the language instance's own
    recs = read_jsonl(tmp_path / "eval" / "episodes.jsonl")
    assert all(len(r["actions"]) == 12 and all(a[6] in (-1.0, 1.0) for a in r["actions"]) for r in recs)
