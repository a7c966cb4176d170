"""The Policy wrapper: numpy in and out, normalization and the online WAM inside, clear input errors."""

import numpy as np
import pytest
from helpers import write_full_run

from worldpilot.runtime.policy import ObservationError, Policy


@pytest.fixture(scope="module")
def policy_dirs(tmp_path_factory):
    return write_full_run(tmp_path_factory.mktemp("policy"))


def obs(seed=0, text="put the red block on the blue plate"):
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "instruction": text}


def test_infer_runs_the_wam_online_and_unnormalizes(policy_dirs):
    policy = Policy.from_checkpoint(policy_dirs / "run")  # a RUN directory finds RUN/checkpoint
    assert policy.wam is not None and policy.metadata["preset"] == "full"
    out = policy.infer(obs())
    assert out["actions"].shape == (10, 5) and out["actions"].dtype == np.float32
    assert out["timing"]["wam_ms"] > 0 and out["timing"]["vla_ms"] > 0
    noise = np.zeros((1, 10, 5), np.float32)
    a = policy.infer(obs(), noise=noise)["actions"]
    b = policy.infer(obs(text="open the drawer"), noise=noise)["actions"]
    assert not np.allclose(a, b)  # the instruction matters


def test_a_sample_gets_the_same_actions_whatever_shares_its_batch(policy_dirs):
    policy = Policy.from_checkpoint(policy_dirs / "run")
    noise = np.random.default_rng(0).normal(size=(3, 10, 5)).astype(np.float32)
    batch = policy.infer_batch([obs(0), obs(1), obs(2)], noise=noise)
    alone = policy.infer(obs(1), noise=noise[1:2])
    np.testing.assert_allclose(batch[1]["actions"], alone["actions"], atol=1e-4)


def test_bad_observations_name_the_field(policy_dirs):
    policy = Policy.from_checkpoint(policy_dirs / "run")
    cases = {"wrist": {k: v for k, v in obs().items() if k != "wrist"},
             "agentview": {**obs(), "agentview": np.zeros((32, 32, 3), np.uint8)},
             "state": {**obs(), "state": np.full(8, np.nan, np.float32)},
             "instruction": {**obs(), "instruction": 3}}
    for field, bad in cases.items():
        with pytest.raises(ObservationError) as e:
            policy.infer(bad)
        assert e.value.field == field


def test_a_preset_that_needs_a_wam_refuses_to_run_without_one(policy_dirs):
    from worldpilot.model.checkpoint import load_policy

    model, _, norm = load_policy(policy_dirs / "run" / "checkpoint")
    with pytest.raises(ValueError, match="needs a WAM"):
        Policy(model, norm, wam=None)
