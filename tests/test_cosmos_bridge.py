"""`--wam cosmos-bridge://HOST:PORT`: the release's Cosmos server as a WAM, and `serve-wam --protocol cosmos-bridge`,
one of our WAMs standing in for it. The stand-in is written from the protocol's field description (docs/wam.md, "The
release's Cosmos server"); the priors through it equal the in-process and protocol-1 ones up to the documented
conversions; a dying server, malformed replies and bad metadata are named."""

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
from fixtures.synthetic_wam import random_wam

from worldpilot import msgpack_numpy
from worldpilot.serve.cosmos_bridge_server import BridgeProtocol
from worldpilot.serve.wam_server import WamServer
from worldpilot.types import Observation
from worldpilot.wam.common import is_remote, wam_location
from worldpilot.wam.cosmos_bridge import (
    CosmosBridgeError,
    CosmosBridgeWam,
    load_action_stats,
    release_image,
    resize_image,
)
from worldpilot.wam.remote import RemoteWam
from worldpilot.wam.tiny_wam import load_wam, save_wam

REPO = Path(__file__).resolve().parents[1]
LOW = np.array([-0.9, -0.8, -0.7, -0.6, -0.5, -0.4, -1.0])
HIGH = np.array([0.9, 1.2, 0.5, 0.6, 0.5, 0.3, 1.0])
META = {"env": "cosmos_advisor", "chunk_size": 16, "action_dim": 7}


@pytest.fixture(scope="module")
def wam_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("wam")
    save_wam(d, random_wam(None, seed=3, state_dim=8, action_dim=5))  # 2 views of 4 x 4 tokens of 16: pool 7
    return d


@pytest.fixture(scope="module")
def stats(tmp_path_factory):
    p = tmp_path_factory.mktemp("stats") / "libero_dataset_statistics.json"
    p.write_text(json.dumps({"actions_min": LOW.tolist(), "actions_max": HIGH.tolist(), "proprio_min": [0] * 9}))
    return p


@pytest.fixture(scope="module")
def standin(wam_dir, stats):
    wam = load_wam(wam_dir)
    srv = WamServer(wam, port=0, protocol=BridgeProtocol(wam, load_action_stats(stats, 7))).start()
    yield srv
    srv.stop()


def _obs(b=3, seed=0):
    rng = np.random.default_rng(seed)
    return Observation(torch.from_numpy(rng.integers(0, 256, (b, 2, 64, 64, 3), dtype=np.uint8)),
                       ["open the drawer", "push the cube", "stack"][:b],
                       torch.from_numpy(rng.standard_normal((b, 8), np.float32)))


def test_priors_through_cosmos_bridge_equal_in_process_and_protocol_1_ones(wam_dir, stats, standin):
    """The client's conversions (images to 224, the stand-in's back to 64; latent laid on Cosmos's grid and pooled
    back; the trajectory to [-1, 1] and back) undo each other: the latent exactly, the trajectory to float32."""
    addr = f"cosmos-bridge://127.0.0.1:{standin.port}?pool=7&proprio=pad&stats={stats}"
    bridge, local = load_wam(addr), load_wam(wam_dir)
    assert isinstance(bridge, CosmosBridgeWam) and is_remote(addr) and bridge.kind == "cosmos-bridge"
    assert (bridge.cfg.num_tokens, bridge.cfg.token_dim, bridge.cfg.traj_len, bridge.cfg.action_dim) == (32, 16, 16, 7)
    assert bridge.hash.startswith("cosmos-bridge:") and bridge.hash == load_wam(addr).hash
    proto1 = WamServer(local, port=0).start()
    try:
        remote = RemoteWam(f"ws://127.0.0.1:{proto1.port}")
        obs = _obs()
        prior = bridge.predict(obs, noise=torch.zeros(3, 1))
        n, steps = local.noise_dim(), local.cfg.num_steps
        noise = torch.randn(1, n, generator=torch.Generator().manual_seed(0))  # the stand-in's fixed draw
        for i in range(3):  # what the stand-in's WAM saw: each view to 224 and back to 64, the state as sent
            seen = torch.from_numpy(np.stack([resize_image(release_image(v), 64) for v in obs.images[i].numpy()]))
            row = Observation(seen[None], [obs.instruction[i]], obs.state[i:i + 1])
            # in process: the latent exactly; through protocol 1 (whose server reads the noise from the wire): to
            # float32 round-off
            for ref, tol in ((local.predict(row, steps, steps, noise=noise), 0.0),
                             (remote.predict(row, steps, steps, noise=noise), 1e-5)):
                torch.testing.assert_close(prior.latent[i:i + 1], ref.latent, rtol=tol, atol=tol)
                torch.testing.assert_close(prior.trajectory[i:i + 1, :, :5], ref.trajectory, rtol=1e-5, atol=1e-5)
        mid = torch.tensor((LOW + HIGH) / 2, dtype=torch.float32)[5:]  # dimensions past the WAM's 5: Cosmos's 0
        torch.testing.assert_close(prior.trajectory[:, :, 5:], mid.expand(3, 16, 2), rtol=0, atol=1e-6)
    finally:
        proto1.stop()
    req = CosmosBridgeWam(f"cosmos-bridge://127.0.0.1:{standin.port}?stats={stats}&flip=1&views=1,0").request(obs, 1)
    assert req["proprio"] is None and req["flip_images"] is True and req["primary"].shape == (224, 224, 3)
    np.testing.assert_array_equal(req["wrist"], release_image(obs.images[1, 0].numpy()))


class FakeCosmos:
    """A server speaking the release's protocol from its field description: `meta` on connect, then `reply(msg,
    count)` per request: a dict (sent as msgpack), a str (sent as a text frame) or CLOSE (the connection dropped)."""

    CLOSE = object()

    def __init__(self, reply, meta=META):
        from websockets.sync.server import serve

        self.reply, self.meta, self.count = reply, meta, 0
        self.server = serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = self.server.socket.getsockname()[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def _handle(self, ws):
        ws.send(msgpack_numpy.packb(self.meta))
        for message in ws:
            self.count += 1
            out = self.reply(msgpack_numpy.unpackb(message), self.count)
            if out is FakeCosmos.CLOSE:
                ws.close()
                return
            ws.send(out if isinstance(out, str) else msgpack_numpy.packb(out))

    def stop(self):
        self.server.shutdown()


def good(msg, count):
    assert msg["type"] == "infer" and msg["primary"].shape == (224, 224, 3) and isinstance(msg["lang"], str)
    z = np.full((2, 16, 28, 28), float(count), np.float32)
    z[0] = -1.0  # the wrist camera comes first in the release's order
    return {"status": "ok", "type": "inference_result", "request_id": count,
            "data": {"action_chunk": np.ones((16, 7), np.float32), "future_image_latents": z,
                     "future_primary": np.zeros((1,), np.uint8), "future_wrist": np.zeros((1,), np.uint8),
                     "value": 0.5}}


def test_a_dropped_connection_is_reopened_once_and_a_dead_server_is_named(stats):
    fake = FakeCosmos(lambda m, c: FakeCosmos.CLOSE if c == 2 else good(m, c))
    addr = f"cosmos-bridge://127.0.0.1:{fake.port}?stats={stats}&timeout=5"
    try:
        wam = load_wam(addr)
        prior = wam.predict(_obs(2))  # request 2 drops: reconnect, request 3 answers it
        # the default layout: one token per camera, [wrist, primary] as the release (and the imported cache) orders them
        assert fake.count == 3 and prior.latent.shape == (2, 2, 16 * 28 * 28)
        assert (prior.latent[:, 0] == -1).all() and (prior.latent[0, 1] == 1).all() and (prior.latent[1, 1] == 3).all()
        torch.testing.assert_close(prior.trajectory[0, 0], torch.tensor(HIGH, dtype=torch.float32))
    finally:
        fake.stop()
    with pytest.raises(CosmosBridgeError, match=rf"--wam {re.escape(addr)}: cannot connect to the Cosmos server at "
                                                rf"ws://127.0.0.1:{fake.port}"):
        wam.predict(_obs(1))
    fake = FakeCosmos(lambda m, c: FakeCosmos.CLOSE)  # drops every time: one retry, then the error
    try:
        with pytest.raises(CosmosBridgeError, match="closed the connection again after a reconnect"):
            load_wam(f"cosmos-bridge://127.0.0.1:{fake.port}?stats={stats}").predict(_obs(1))
        assert fake.count == 2
    finally:
        fake.stop()
    fake = FakeCosmos(lambda m, c: (time.sleep(3), good(m, c))[1])
    try:
        with pytest.raises(CosmosBridgeError, match=r"no reply within 0.5 s"):
            load_wam(f"cosmos-bridge://127.0.0.1:{fake.port}?stats={stats}&timeout=0.5").predict(_obs(1))
    finally:
        fake.stop()


def _with(**data):
    def reply(msg, count):
        r = good(msg, count)
        r["data"].update(data)
        return r
    return reply


@pytest.mark.parametrize("reply, message", [
    (lambda m, c: {"status": "ok", "type": "inference_result"}, r"reply field 'data': expected a map, found nothing"),
    (_with(action_chunk=np.ones((8, 7), np.float32)),
     r"reply field 'data.action_chunk': expected a float array of shape \(16, 7\), found float32 \(8, 7\)"),
    (_with(action_chunk=np.ones((16, 7), np.int64)),
     r"reply field 'data.action_chunk': expected a float array of shape \(16, 7\), found int64 \(16, 7\)"),
    (_with(action_chunk=[[0.0] * 7] * 16), r"reply field 'data.action_chunk': expected a float array .*, found list"),
    (_with(future_image_latents=np.ones((2, 16, 14, 14), np.float32)),
     r"reply field 'data.future_image_latents': expected a float array of shape \(2, 16, 28, 28\), found float32 \(2, 16, 14, 14\)"),
    (_with(action_chunk=np.full((16, 7), np.nan, np.float32)), r"reply field 'data.action_chunk': contains NaN"),
    (lambda m, c: {"status": "error", "error": {"message": "CUDA out of memory"}},
     r"refused the request \(status 'error'\): CUDA out of memory"),
    (lambda m, c: {"type": "error", "message": "bad lang"}, r"refused the request .*: bad lang"),
    (lambda m, c: "Traceback (most recent call last):\n  ...\nKeyError: 'primary'\n",
     r"answered with a text frame.*KeyError: 'primary'"),
    (lambda m, c: {"status": "ok", "type": "pong", "data": {}},
     r"reply field 'type': expected 'inference_result', found 'pong'"),
])
def test_a_malformed_reply_names_the_field_expected_and_found(stats, reply, message):
    fake = FakeCosmos(reply)
    try:
        addr = f"cosmos-bridge://127.0.0.1:{fake.port}?stats={stats}"
        with pytest.raises(CosmosBridgeError, match=rf"--wam {re.escape(addr)}: (the Cosmos server )?{message}"):
            load_wam(addr).predict(_obs(1))
    finally:
        fake.stop()


@pytest.mark.parametrize("meta, message", [
    ({**META, "env": "libero"}, r"metadata field 'env' on connect: expected 'cosmos_advisor', found 'libero'"),
    ({**META, "chunk_size": 8}, r"metadata field 'chunk_size' on connect: expected 16, found 8 \(set \?chunk_size=8"),
    ({"env": "cosmos_advisor", "chunk_size": 16}, r"metadata field 'action_dim' on connect: expected 7, found None"),
    ({"server": "worldpilot-wam", "protocol_version": 1}, r"a `worldpilot serve-wam` server of protocol 1: use --wam ws://"),
])
def test_bad_metadata_on_connect_is_named(stats, meta, message):
    fake = FakeCosmos(good, meta=meta)
    try:
        with pytest.raises(CosmosBridgeError, match=message):
            load_wam(f"cosmos-bridge://127.0.0.1:{fake.port}?stats={stats}")
    finally:
        fake.stop()
    if meta.get("chunk_size") == 8:  # told to expect it, the client takes it
        fake = FakeCosmos(good, meta=meta)
        try:
            assert load_wam(f"cosmos-bridge://127.0.0.1:{fake.port}?chunk_size=8&trajectory=0").cfg.traj_len == 8
        finally:
            fake.stop()


def test_the_address_and_the_statistics_are_checked_before_connecting(stats, tmp_path, monkeypatch):
    monkeypatch.delenv("WORLDPILOT_COSMOS_STATS", raising=False)
    with pytest.raises(CosmosBridgeError, match=r"needs the action statistics: add \?stats=PATH .*WORLDPILOT_COSMOS_STATS"):
        load_wam("cosmos-bridge://127.0.0.1:1")
    with pytest.raises(CosmosBridgeError, match=r"unknown option\(s\) \['seed'\]"):
        load_wam("cosmos-bridge://127.0.0.1:1?seed=3")
    with pytest.raises(CosmosBridgeError, match=r"\?pool= must divide 28 .*found 5"):
        load_wam("cosmos-bridge://127.0.0.1:1?pool=5")
    bad = tmp_path / "stats.json"
    bad.write_text(json.dumps({"action": {"mean": [0] * 7}}))
    with pytest.raises(CosmosBridgeError, match=r"expected actions_min/actions_max, or action.min/max"):
        load_action_stats(bad, 7)
    bad.write_text(json.dumps({"action": {"q01": [0] * 6, "q99": [1] * 6}}))
    with pytest.raises(CosmosBridgeError, match=r"action.q01/q99 expected 7 values each, found 6 and 6"):
        load_action_stats(bad, 7)
    bad.write_text(json.dumps({"norm_stats": {"actions": {"q01": [-2] * 7, "q99": [2] * 7}}}))
    np.testing.assert_allclose(load_action_stats(bad, 7).to_raw(np.full((1, 7), 0.5)), 1.0)
    monkeypatch.setenv("WORLDPILOT_COSMOS_STATS", str(stats))
    with pytest.raises(CosmosBridgeError, match=r"cannot connect to the Cosmos server at ws://127.0.0.1:1 "):
        load_wam("cosmos-bridge://127.0.0.1:1")
    monkeypatch.chdir(stats.parent)
    assert wam_location(f"cosmos-bridge://h:8002?pool=7&stats={stats.name}") == \
        f"cosmos-bridge://h:8002?pool=7&stats={stats}"


class Dying:
    """A WAM whose server goes away after `after` predictions (the next connection is refused)."""

    def __init__(self, wam, after: int):
        self.wam, self.after, self.calls, self.server = wam, after, 0, None
        self.cfg, self.hash = wam.cfg, wam.hash

    def noise_dim(self, with_actions=None):
        return self.wam.noise_dim(with_actions)

    def predict(self, *a, **kw):
        self.calls += 1
        if self.calls == self.after:
            self.server._loop.call_soon_threadsafe(self.server._stop.set)
        return self.wam.predict(*a, **kw)


def test_a_cosmos_server_dying_mid_evaluation_stops_it_naming_the_server_and_a_rerun_finishes(wam_dir, stats,
                                                                                             tmp_path):
    from test_remote_wam import _actions, _eval, steered_checkpoint

    from worldpilot.eval.suite import EvalInterrupted

    run = steered_checkpoint(tmp_path / "run", wam_dir)
    dying = Dying(load_wam(wam_dir), after=6)  # a first request, the first two episodes (2 decisions x 2 envs), one more
    srv = WamServer(dying, port=0, protocol=BridgeProtocol(dying, load_action_stats(stats, 7))).start()
    dying.server = srv
    addr = f"cosmos-bridge://127.0.0.1:{srv.port}?pool=7&stats={stats}"
    with pytest.raises(EvalInterrupted, match=rf"--wam {re.escape(addr)}: .*Cosmos server.* episodes finished and "
                                              r"kept in .*; run the same command to resume"):
        _eval(run, tmp_path / "eval", wam=addr)
    srv.stop()
    kept = _actions(tmp_path / "eval")
    assert 0 < len(kept) < 4
    wam = load_wam(wam_dir)
    srv = WamServer(wam, port=srv.port, protocol=BridgeProtocol(wam, load_action_stats(stats, 7))).start()
    try:
        again = _eval(run, tmp_path / "eval", wam=addr)
        reference = _eval(run, tmp_path / "reference", wam=addr)  # uninterrupted
    finally:
        srv.stop()
    assert json.loads((tmp_path / "eval" / "eval_config.json").read_text())["wam"] == addr
    done, ref = _actions(tmp_path / "eval"), _actions(tmp_path / "reference")
    assert len(done) == 4 and all(done[k] == kept[k] for k in kept)  # none lost, none run twice
    assert len((tmp_path / "eval" / "episodes.jsonl").read_text().splitlines()) == 4
    assert again["total"] == reference["total"] and set(done) == set(ref)
    for k in ref:
        np.testing.assert_array_equal(done[k], ref[k], err_msg=k)


def test_serve_wam_protocol_cosmos_bridge_from_the_command_line(wam_dir, stats):
    proc = subprocess.Popen([sys.executable, "-m", "worldpilot.cli", "serve-wam", "--protocol", "cosmos-bridge",
                             "--wam", str(wam_dir), "--stats", str(stats), "--port", "0", "--threads", "1"], cwd=REPO,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline, addr = time.monotonic() + 120, None
        while addr is None:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "serve-wam exited before serving"
            if m := re.search(r"--wam '(cosmos-bridge://[\d.]+:\d+\?pool=7)&stats=STATS.json'", line):
                addr = m.group(1)
            assert time.monotonic() < deadline, "serve-wam did not start"
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        prior = load_wam(f"{addr}&stats={stats}").predict(_obs(1))
        assert prior.latent.shape == (1, 32, 16) and prior.trajectory.shape == (1, 16, 7)
    finally:
        proc.terminate()
        proc.wait(30)


def test_the_example_checks_a_cosmos_bridge_server(standin, stats, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("cosmos_wam_server", REPO / "examples" / "cosmos_wam_server.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.check(f"cosmos-bridge://127.0.0.1:{standin.port}?pool=7&stats={stats}") == 0
    out = capsys.readouterr().out
    assert "'env': 'cosmos_advisor'" in out and "latent (1, 32, 16)" in out and "trajectory (1, 16, 7)" in out
    assert mod.check("cosmos-bridge://127.0.0.1:1?trajectory=0") == 2
    assert "cannot connect to the Cosmos server" in capsys.readouterr().err
