"""The serving pieces that need no server: the msgpack_numpy wire format, request checking, the chunk broker,
and that the light client imports without torch or MuJoCo."""

import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from worldpilot import msgpack_numpy
from worldpilot.runtime.broker import ActionChunkBroker
from worldpilot.serve.protocol import ObsSpec, RequestError, parse_request, seed_noise

REPO = Path(__file__).resolve().parents[1]


def test_light_client_imports_without_torch_or_mujoco():
    code = ("import sys; import worldpilot.serve.client, worldpilot.runtime.broker, worldpilot.serve.protocol; "
            "heavy = sorted(m for m in ('torch', 'mujoco', 'worldpilot.runtime.policy') if m in sys.modules); "
            "print(heavy); sys.exit(1 if heavy else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_arrays_round_trip_in_openpis_wire_format():
    obs = {"img": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3), "state": np.linspace(0, 1, 4, dtype=np.float32),
           "n": np.int64(7), "flag": True, "text": "hi", "nested": {"x": np.zeros((0, 2), np.float64)}}
    back = msgpack_numpy.unpackb(msgpack_numpy.packb(obs))
    for k in ("img", "state"):
        assert back[k].dtype == obs[k].dtype and np.array_equal(back[k], obs[k])
    assert back["n"] == 7 and back["n"].dtype == np.int64 and back["text"] == "hi" and back["flag"] is True
    assert back["nested"]["x"].shape == (0, 2)
    # openpi's decoder looks the array map up under bin keys; a str-keyed map (other languages) decodes too
    raw = msgpack.unpackb(msgpack_numpy.packb({"a": obs["state"]}))
    assert raw["a"][b"__ndarray__"] is True and raw["a"][b"dtype"] == "<f4" and raw["a"][b"shape"] == [4]
    str_keyed = msgpack.packb({"__ndarray__": True, "data": obs["state"].tobytes(), "dtype": "<f4", "shape": [4]})
    assert np.array_equal(msgpack_numpy.unpackb(str_keyed), obs["state"])


@pytest.mark.parametrize("bad", [
    {b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [1]},  # byte count
    {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]},  # object dtype
    {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "not-a-dtype", b"shape": [1]},
    {b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4", b"shape": [-4]},
    {b"__ndarray__": True, b"data": "text", b"dtype": "<f4", b"shape": [1]},
])
def test_malformed_arrays_are_refused(bad):
    payload = msgpack.packb({"x": bad})
    with pytest.raises(ValueError, match="malformed array"):
        msgpack_numpy.unpackb(payload)
    assert isinstance(msgpack_numpy.unpackb(payload, strict=False)["x"], msgpack_numpy.InvalidArray)
    with pytest.raises(ValueError, match="unsupported dtype"):
        msgpack_numpy.packb({"x": np.array([object()])})


SPEC = ObsSpec(("agentview", "wrist"), (4, 6), 3, 10, 5)


def _obs(**changes):
    obs = {"agentview": np.zeros((4, 6, 3), np.uint8), "wrist": np.ones((4, 6, 3), np.uint8),
           "state": np.arange(3, dtype=np.float64), "prompt": "go"}
    return {k: v for k, v in {**obs, **changes}.items() if v is not None}


def test_parse_request_cleans_a_good_request():
    req = parse_request({b"agentview": _obs()["agentview"], **_obs(agentview=None), "reset": True, "seed": 3}, SPEC)
    assert set(req.obs) == {"agentview", "wrist", "state", "instruction"} and req.obs["instruction"] == "go"
    assert req.obs["state"].dtype == np.float32 and req.obs["state"].flags.writeable  # float64 is accepted, cast
    assert req.reset and np.array_equal(req.noise, seed_noise(3, 10, 5)) and req.noise.shape == (10, 5)
    assert parse_request(_obs(), SPEC).noise is None and not parse_request(_obs(), SPEC).reset


def test_parse_request_names_the_first_bad_field():
    with pytest.raises(RequestError) as info:
        parse_request(_obs(wrist=np.ones((4, 6, 3), np.uint16)), SPEC)
    assert (info.value.field, info.value.code) == ("wrist", "bad_dtype")
    assert info.value.reply() == {"error": {"field": "wrist", "code": "bad_dtype",
                                            "message": "expected uint8 image, found dtype uint16"}}
    with pytest.raises(RequestError, match="seed: give either noise or seed"):
        parse_request(_obs(seed=1, noise=np.zeros((10, 5), np.float32)), SPEC)


def test_metadata_must_declare_the_shapes():
    with pytest.raises(ValueError, match="missing"):
        ObsSpec.from_metadata({"action_horizon": 10})
    assert ObsSpec.from_metadata({"action_horizon": 10, "action_dim": 5, "camera_names": ["a"], "image_size": 8,
                                  "state_dim": 0}).image_hw == (8, 8)


class CountingPolicy:
    """Chunk n is n * 100 + step, so a test can tell which chunk and which step an action came from."""

    def __init__(self, horizon=6):
        self.horizon, self.calls, self.resets = horizon, 0, 0

    def infer(self, obs):
        chunk = self.calls * 100 + np.arange(self.horizon, dtype=np.float32)[:, None].repeat(2, 1)
        self.calls += 1
        return {"actions": chunk, "server_timing": {"total_ms": 1.0}}

    def reset(self):
        self.resets += 1


def test_broker_hands_out_one_action_per_step_and_replans_every_n():
    policy = CountingPolicy()
    broker = ActionChunkBroker(policy, replan_every=4)
    got = [broker.act({})[0] for _ in range(9)]
    assert got == [0, 1, 2, 3, 100, 101, 102, 103, 200] and policy.calls == 3
    out = broker.infer({})
    assert out["chunk_step"] == 1 and out["server_timing"] == {"total_ms": 1.0} and out["actions"].shape == (2,)
    broker.reset()
    assert policy.resets == 1 and broker.act({})[0] == 300  # the half-used chunk was dropped
    whole = ActionChunkBroker(CountingPolicy())  # default: execute the whole chunk
    assert [whole.act({})[0] for _ in range(7)] == [0, 1, 2, 3, 4, 5, 100]
    with pytest.raises(ValueError, match="exceeds"):
        ActionChunkBroker(CountingPolicy(horizon=3), replan_every=4).act({})
    with pytest.raises(ValueError):
        ActionChunkBroker(policy, replan_every=0)


def test_broker_driven_by_hand_keeps_the_same_schedule():
    """Evaluation computes the chunks itself (one batched call for many envs) and hands them over; the broker
    alone counts the steps, so its needs_chunk falls on the steps where `act` would have asked the policy."""
    policy, broker = CountingPolicy(), ActionChunkBroker(replan_every=4)
    got = []
    for _ in range(9):
        if broker.needs_chunk:
            broker.set_chunk(policy.infer({}))
        got.append(broker.step()["actions"][0])
    assert got == [0, 1, 2, 3, 100, 101, 102, 103, 200] and policy.calls == 3 and broker.num_inferences == 3
    broker.reset()  # no policy to reset
    assert broker.needs_chunk
    with pytest.raises(RuntimeError, match="set_chunk"):
        broker.step()
    with pytest.raises(RuntimeError, match="no policy"):
        broker.act({})
    with pytest.raises(ValueError, match="exceeds"):
        broker.set_chunk(CountingPolicy(horizon=3).infer({}))


def test_serve_and_eval_take_a_batch_policy_and_name_what_a_policy_lacks():
    """`BatchPolicy` (runtime/interface.py) is asked for by its members, not by signatures: `Policy` is one; a
    policy with only `infer` and `reset` is refused by the server and by evaluation, naming what it lacks."""
    from worldpilot.eval.rollout import open_policy
    from worldpilot.runtime.interface import MEMBERS, BatchPolicy
    from worldpilot.runtime.policy import Policy
    from worldpilot.serve.server import PolicyServer

    assert all(hasattr(Policy, m) for m in MEMBERS) and not isinstance(CountingPolicy(), BatchPolicy)
    with pytest.raises(TypeError, match="PolicyServer: CountingPolicy is not a BatchPolicy: it lacks metadata, "
                                        "infer_batch"):
        PolicyServer(CountingPolicy(), port=0)

    class Source:
        server = None

        @staticmethod
        def open():
            return CountingPolicy()

    with pytest.raises(TypeError, match="eval: CountingPolicy is not a BatchPolicy: it lacks metadata, infer_batch"):
        open_policy(Source())
