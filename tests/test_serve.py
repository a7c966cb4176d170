"""`worldpilot serve` end to end: a real server on a free loopback port, the real light client, and the real
`Policy` from a tiny checkpoint written here (random weights, perturbed off the zero init so that the actions
depend on the images, the state and the noise)."""

import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import websockets
from websockets.sync.client import connect

from worldpilot import msgpack_numpy
from worldpilot.runtime.broker import ActionChunkBroker
from worldpilot.serve.client import ServerError, WebsocketClientPolicy
from worldpilot.serve.protocol import seed_noise
from worldpilot.serve.server import PolicyServer

REPO = Path(__file__).resolve().parents[1]
SIDE, CAMS, TASKS = 32, ("agentview", "wrist"), ["put the red block on the plate", "open the drawer"]
MAX_BYTES = 256 << 10


def make_tiny_checkpoint(directory: Path) -> Path:
    """A loadable baseline-preset run directory (no WAM needed), small enough to load in ~50 ms."""
    from worldpilot.config import make_config
    from worldpilot.data.normalize import Normalizer
    from worldpilot.model.checkpoint import save_policy
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("baseline", backbone={"width": 32, "depth": 1, "heads": 2, "image_size": SIDE, "patch": 8},
                      head={"width": 32, "depth": 1, "heads": 2, "num_queries": 4})
    torch.manual_seed(0)
    model = WorldPilot(cfg)
    with torch.no_grad():
        for p in model.parameters():  # off the zero init, or every chunk would be the action mean
            p.add_(0.2 * torch.randn_like(p))
    stats = {"action": {"mean": np.linspace(-0.2, 0.2, cfg.action_dim), "std": np.full(cfg.action_dim, 0.5)},
             "observation.state": {"mean": np.zeros(cfg.state_dim), "std": np.ones(cfg.state_dim)}}
    save_policy(directory / "checkpoint", model, 0, Normalizer(stats),
                extra={"camera_names": list(CAMS), "image_size": SIDE})
    return directory


def make_obs(i: int) -> dict:
    rng = np.random.default_rng(100 + i)
    obs = {c: rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8) for c in CAMS}
    return {**obs, "state": rng.standard_normal(8).astype(np.float32), "instruction": TASKS[i % 2]}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_checkpoint(tmp_path_factory.mktemp("serve_run"))


def load_policy(run_dir):
    from worldpilot.runtime.policy import Policy

    return Policy.from_checkpoint(run_dir)


@pytest.fixture(scope="module")
def ref(run_dir):
    """The in-process Policy the served replies must equal."""
    return load_policy(run_dir)


@pytest.fixture(scope="module")
def server(run_dir):
    srv = PolicyServer(load_policy(run_dir), port=0, max_message_bytes=MAX_BYTES).start()
    yield srv
    srv.stop()


@pytest.fixture
def client(server):
    with WebsocketClientPolicy(f"ws://127.0.0.1:{server.port}") as c:
        yield c


class Gated:
    """Delegates to a Policy but holds every inference until `gate` is set, so a test can act mid-request."""

    def __init__(self, policy):
        self.policy, self.metadata = policy, policy.metadata
        self.gate, self.entered, self.batch_sizes = threading.Event(), threading.Event(), []

    def infer(self, obs, noise=None, stream=None):
        return self.infer_batch([obs], None if noise is None else noise[None], None if stream is None else [stream])[0]

    def infer_batch(self, obs_list, noise=None, streams=None):
        self.batch_sizes.append(len(obs_list))
        self.entered.set()
        assert self.gate.wait(20)
        return self.policy.infer_batch(obs_list, noise, streams)

    def reset(self):
        self.policy.reset()


def _wait_until(cond, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def raw_exchange(ws, payload) -> dict:
    ws.send(payload)
    return msgpack_numpy.unpackb(ws.recv(timeout=20))


# ---- behaviour ---------------------------------------------------------------------------------------------------
def test_metadata_on_connect(client, ref):
    meta = client.metadata
    for key, value in ref.metadata.items():
        assert meta[key] == value, key
    assert meta["action_horizon"] == 10 and meta["camera_names"] == list(CAMS) and meta["image_size"] == [SIDE, SIDE]
    assert meta["server"] == "worldpilot" and meta["batching"] == "infer_batch" and meta["max_message_bytes"] == MAX_BYTES


def test_replies_equal_in_process_policy(client, ref):
    obs = make_obs(0)
    k, a = ref.metadata["action_horizon"], ref.metadata["action_dim"]
    out = client.infer({**obs, "seed": 7})
    assert out["actions"].dtype == np.float32 and out["actions"].shape == (k, a)
    np.testing.assert_array_equal(out["actions"], ref.infer(obs, noise=seed_noise(7, k, a))["actions"])
    noise = np.random.default_rng(3).standard_normal((k, a)).astype(np.float32)
    np.testing.assert_array_equal(client.infer({**obs, "noise": noise})["actions"], ref.infer(obs, noise=noise)["actions"])
    assert not np.allclose(out["actions"], ref.infer(obs, noise=noise)["actions"])  # the noise matters
    # no noise given: after reset both draw from the policy's own seeded generator, step for step
    client.infer(obs)  # advance the server's generator, so only a reset that reaches it can re-align the two
    client.reset()
    ref.reset()
    for i in range(3):
        np.testing.assert_array_equal(client.infer(make_obs(i))["actions"], ref.infer(make_obs(i))["actions"])
    t = out["server_timing"]
    assert {"wam_ms", "vla_ms", "infer_ms", "total_ms", "queue_ms"} <= set(t) and t["total_ms"] >= t["infer_ms"] > 0


def _craft(obs: dict, **changes) -> dict:
    return {k: v for k, v in {**obs, **changes}.items() if v is not None}


BAD_OBS = [  # (request changes, field, code)
    ({"wrist": None}, "wrist", "missing"),
    ({"state": None}, "state", "missing"),
    ({"instruction": None}, "instruction", "missing"),
    ({"agentview": np.zeros((SIDE, SIDE, 3), np.float32)}, "agentview", "bad_dtype"),
    ({"wrist": np.zeros((16, SIDE, 3), np.uint8)}, "wrist", "bad_shape"),
    ({"state": np.zeros(8, np.int32)}, "state", "bad_dtype"),
    ({"state": np.zeros(7, np.float32)}, "state", "bad_shape"),
    ({"state": [0.0] * 8}, "state", "bad_type"),
    ({"state": np.array([0, 0, np.nan, 0, 0, 0, 0, 0], np.float32)}, "state", "not_finite"),
    ({"noise": np.full((10, 5), np.inf, np.float32)}, "noise", "not_finite"),
    ({"noise": np.zeros((10, 4), np.float32)}, "noise", "bad_shape"),
    ({"cam_high": np.zeros((SIDE, SIDE, 3), np.uint8)}, "cam_high", "unknown_camera"),
    ({"gripper": 1.0}, "gripper", "unknown_key"),
    ({"instruction": 3}, "instruction", "bad_type"),
    ({"prompt": "something else"}, "prompt", "conflict"),
    ({"reset": "yes"}, "reset", "bad_type"),
    ({"seed": -1}, "seed", "bad_type"),
]


def test_bad_requests_name_the_field_and_the_connection_stays_usable(server):
    good = make_obs(1)
    broken_array = msgpack.packb({**{k: v for k, v in good.items() if k != "wrist"},
                                  "wrist": {b"__ndarray__": True, b"data": b"\0" * 10, b"dtype": "|u1",
                                            b"shape": [SIDE, SIDE, 3]}}, default=msgpack_numpy.pack_array)
    raw = [(msgpack_numpy.packb(_craft(good, **ch)), field, code) for ch, field, code in BAD_OBS] + [
        (broken_array, "wrist", "bad_array"),
        (b"\xc1 this is not msgpack", "message", "not_msgpack"),
        (msgpack_numpy.packb([1, 2, 3]), "message", "bad_message"),
        ("a text frame", "message", "not_binary"),
        (b"\x00" * (MAX_BYTES + 1), "message", "too_large"),
    ]
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        ws.recv(timeout=20)  # metadata
        for payload, field, code in raw:
            err = raw_exchange(ws, payload)["error"]
            assert (err["field"], err["code"]) == (field, code) and err["message"], err
            assert raw_exchange(ws, msgpack_numpy.packb(good))["actions"].shape == (10, 5)  # still usable
    # the client raises ServerError carrying the field
    with WebsocketClientPolicy(f"ws://127.0.0.1:{server.port}") as c:
        with pytest.raises(ServerError) as info:
            c.infer(_craft(good, wrist=None))
        assert info.value.field == "wrist" and "wrist" in str(info.value)
        assert c.infer(good)["actions"].shape == (10, 5)


def test_message_past_the_hard_cap_closes_only_that_connection(server):
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        ws.recv(timeout=20)
        with pytest.raises(websockets.ConnectionClosed) as info:
            ws.send(b"\x00" * (4 * MAX_BYTES + (2 << 20)))  # may already fail here, the server hung up
            ws.recv(timeout=20)
        assert info.value.rcvd.code == 1009  # message too big
    with WebsocketClientPolicy(f"ws://127.0.0.1:{server.port}") as c:
        assert c.infer(make_obs(0))["actions"].shape == (10, 5)


def test_concurrent_clients_all_get_their_own_replies(server, ref):
    k, a = 10, 5

    def worker(t):
        with WebsocketClientPolicy(f"ws://127.0.0.1:{server.port}") as c:
            return [(i, c.infer({**make_obs(i), "seed": 1000 * t + i})["actions"]) for i in range(t, t + 5)]

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(worker, range(4)))
    for t, replies in enumerate(results):
        for i, actions in replies:
            want = ref.infer(make_obs(i), noise=seed_noise(1000 * t + i, k, a))["actions"]
            np.testing.assert_allclose(actions, want, rtol=1e-5, atol=1e-5)


def test_requests_waiting_together_run_as_one_batch(run_dir, ref):
    gated = Gated(load_policy(run_dir))
    with PolicyServer(gated, port=0) as srv:
        clients = [WebsocketClientPolicy(f"ws://127.0.0.1:{srv.port}") for _ in range(4)]
        with ThreadPoolExecutor(4) as pool:
            first = pool.submit(clients[0].infer, {**make_obs(0), "seed": 0})
            assert gated.entered.wait(20)  # the worker is busy with request 0 ...
            rest = [pool.submit(c.infer, {**make_obs(i), "seed": i}) for i, c in enumerate(clients[1:], 1)]
            _wait_until(lambda: srv._batcher.queue.qsize() == 3)  # ... while 1-3 queue up
            gated.gate.set()
            replies = [first.result(20)] + [f.result(20) for f in rest]
        for c in clients:
            c.close()
    assert gated.batch_sizes == [1, 3]
    assert [r["server_timing"]["batch_size"] for r in replies] == [1, 3, 3, 3]
    for i, r in enumerate(replies):
        np.testing.assert_allclose(r["actions"], ref.infer(make_obs(i), noise=seed_noise(i, 10, 5))["actions"],
                                   rtol=1e-5, atol=1e-5)


def test_client_vanishing_mid_request_leaves_others_served(run_dir):
    gated = Gated(load_policy(run_dir))
    with PolicyServer(gated, port=0) as srv:
        uri = f"ws://127.0.0.1:{srv.port}"
        doomed = connect(uri, compression=None, max_size=None, legacy=True)
        doomed.recv(timeout=20)
        doomed.send(msgpack_numpy.packb(make_obs(0)))
        assert gated.entered.wait(20)
        doomed.socket.shutdown(socket.SHUT_RDWR)  # gone without a closing handshake, reply still pending
        doomed.socket.close()
        gated.gate.set()
        with WebsocketClientPolicy(uri) as other:
            for i in range(3):
                assert other.infer(make_obs(i))["actions"].shape == (10, 5)
        assert srv.stats["connections"] == 2


class Exploding(Gated):
    """Raises inside the policy for one instruction."""

    def infer_batch(self, obs_list, noise=None, streams=None):
        if any(o["instruction"] == "explode" for o in obs_list):
            raise RuntimeError("boom")
        return self.policy.infer_batch(obs_list, noise, streams)


def test_a_request_that_breaks_the_policy_fails_alone(run_dir):
    with PolicyServer(Exploding(load_policy(run_dir)), port=0) as srv, \
            WebsocketClientPolicy(f"ws://127.0.0.1:{srv.port}") as c:
        with pytest.raises(ServerError) as info:
            c.infer({**make_obs(0), "instruction": "explode"})
        assert (info.value.field, info.value.code) == ("policy", "policy_error") and "boom" in info.value.message
        assert c.infer(make_obs(0))["actions"].shape == (10, 5)


def test_api_key_is_required_when_set(run_dir):
    with PolicyServer(load_policy(run_dir), port=0, api_key="s3cret") as srv:
        uri = f"ws://127.0.0.1:{srv.port}"
        for key in (None, "wrong"):
            with pytest.raises(PermissionError, match="API key"):
                WebsocketClientPolicy(uri, api_key=key, connect_timeout_s=2)
        with WebsocketClientPolicy(uri, api_key="s3cret") as c:
            assert c.infer(make_obs(0))["actions"].shape == (10, 5)
        assert _get(f"http://127.0.0.1:{srv.port}/healthz") == (200, "OK\n")  # probes need no key


def _get(url):
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, r.read().decode()


def test_healthz(server):
    assert _get(f"http://127.0.0.1:{server.port}/healthz") == (200, "OK\n")


def test_stop_answers_in_flight_requests_then_closes(run_dir):
    gated = Gated(load_policy(run_dir))
    srv = PolicyServer(gated, port=0).start()
    c = WebsocketClientPolicy(f"ws://127.0.0.1:{srv.port}", connect_timeout_s=1)
    with ThreadPoolExecutor(2) as pool:
        reply = pool.submit(c.infer, make_obs(0))
        assert gated.entered.wait(20)
        stopping = pool.submit(srv.stop)
        _wait_until(lambda: _refused(srv.port))  # no longer accepting ...
        assert not stopping.done()  # ... but waiting for the in-flight request
        gated.gate.set()
        assert reply.result(20)["actions"].shape == (10, 5)
        stopping.result(20)
    with pytest.raises(ConnectionError):
        c.infer(make_obs(1))


def _refused(port) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    except (ConnectionRefusedError, ConnectionResetError):  # a listener closing mid-handshake resets instead
        return True
    return False


def test_broker_over_the_wire(client, ref):
    broker = ActionChunkBroker(client, replan_every=4)
    broker.reset()
    ref.reset()
    chunk = ref.infer(make_obs(0))["actions"]
    steps = [broker.act(make_obs(0)) for _ in range(4)]
    np.testing.assert_array_equal(np.stack(steps), chunk[:4])
    assert broker.num_inferences == 1
    broker.act(make_obs(0))
    assert broker.num_inferences == 2


def test_sigterm_shuts_the_cli_server_down_gracefully(run_dir):
    proc = subprocess.Popen([sys.executable, "-m", "worldpilot.cli", "serve", "--checkpoint", str(run_dir),
                             "--port", "0", "--threads", "1"],
                            cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        port, log = None, []
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            log.append(line)
            m = re.search(r"serving .* on ws://[\d.]+:(\d+)", line)
            port = int(m.group(1)) if m else None
        assert port, "".join(log)
        assert _get(f"http://127.0.0.1:{port}/healthz")[0] == 200
        with WebsocketClientPolicy(f"ws://127.0.0.1:{port}") as c:
            assert c.metadata["preset"] == "baseline"
            assert c.infer(make_obs(0))["actions"].shape == (10, 5)
            proc.send_signal(signal.SIGTERM)
            rest = proc.communicate(timeout=30)[1]
        assert proc.returncode == 0, "".join(log) + rest
        assert "server stopped" in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _openpi_infer(ws, obs: dict) -> dict:
    """What openpi's own client (openpi_client.websocket_client_policy.WebsocketClientPolicy.infer) does with a
    reply: a text frame is an error it raises, anything else is unpacked."""
    ws.send(msgpack_numpy.packb(obs))
    response = ws.recv(timeout=20)
    if isinstance(response, str):
        raise RuntimeError(f"Error in inference server:\n{response}")
    return msgpack_numpy.unpackb(response)


def test_openpi_libero_client_messages_and_its_error_mode(run_dir, ref):
    """`serve --request-keys openpi-libero --error-mode openpi`: the exact keys openpi's LIBERO example client
    sends (its 8-D float64 state included) are answered as ours are; a bad one reaches that client as a text
    frame it raises, naming the key it sent, and the connection goes on."""
    srv = PolicyServer(load_policy(run_dir), port=0, request_keys="openpi-libero", error_mode="openpi").start()
    try:
        obs = make_obs(2)
        k, a = ref.metadata["action_horizon"], ref.metadata["action_dim"]
        openpi = {"observation/image": obs["agentview"], "observation/wrist_image": obs["wrist"],
                  "observation/state": obs["state"].astype(np.float64), "prompt": obs["instruction"]}
        with connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None) as ws:
            meta = msgpack_numpy.unpackb(ws.recv(timeout=20))
            assert meta["request_keys"] == {"observation/image": "agentview", "observation/wrist_image": "wrist",
                                            "observation/state": "state"} and meta["error_mode"] == "openpi"
            out = _openpi_infer(ws, {**openpi, "seed": 5})
            np.testing.assert_array_equal(out["actions"], ref.infer(obs, noise=seed_noise(5, k, a))["actions"])
            with pytest.raises(RuntimeError, match=r"field 'observation/state'.*\[bad_shape\].*\(8,\)"):
                _openpi_infer(ws, {**openpi, "observation/state": np.zeros(7)})
            with pytest.raises(RuntimeError, match=r"field 'observation/wrist_image'.*\[missing\]"):
                _openpi_infer(ws, {k_: v for k_, v in openpi.items() if k_ != "observation/wrist_image"})
            with pytest.raises(RuntimeError, match=r"\[conflict\]"):  # both names of one field
                _openpi_infer(ws, {**openpi, "state": obs["state"]})
            assert _openpi_infer(ws, openpi)["actions"].shape == (k, a)  # still usable
    finally:
        srv.stop()


def test_request_key_maps_are_checked():
    from worldpilot.serve.protocol import KeyMapError, request_key_map

    assert request_key_map("img=agentview,s=state", CAMS) == {"img": "agentview", "s": "state"}
    assert request_key_map("openpi-libero", ("front",)) == {"observation/image": "front", "observation/state": "state"}
    assert request_key_map(None, CAMS) == {}
    for bad, match in (("img", "KEY=FIELD"), ("img=top", "FIELD must be one of"), ("a=state,a=wrist", "twice"),
                       ("a=state,b=state", "two keys map to one field")):
        with pytest.raises(KeyMapError, match=match):
            request_key_map(bad, CAMS)
