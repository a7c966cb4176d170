"""Adaptive WAM querying: a held prior is the prior the WAM gave, streams stay apart, the WAM runs when due."""

import dataclasses

import numpy as np
import pytest
import torch
from helpers import write_full_run

from worldpilot.runtime.policy import Policy
from worldpilot.runtime.prior_plan import PriorPlan
from worldpilot.runtime.prior_reuse import PriorReuse


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return write_full_run(tmp_path_factory.mktemp("reuse")) / "run"


def obs(seed=0, state_shift=0.0):
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "state": (rng.normal(size=8) + state_shift).astype(np.float32), "instruction": "open the drawer"}


def test_a_reused_prior_gives_the_chunk_of_passing_that_prior_explicitly(run_dir):
    policy = Policy.from_checkpoint(run_dir, plan=PriorPlan(every=3))
    noise = np.random.default_rng(1).normal(size=(2, 1, 10, 5)).astype(np.float32)
    first = policy.infer(obs(0), noise=noise[0], stream="robot")
    held = policy.reuse._held["robot"].prior  # what the WAM said at the first decision
    later = policy.infer(obs(5), noise=noise[1], stream="robot")  # another scene: the held prior is reused
    assert first["prior"] == {"queried": True, "age": 0} and later["prior"] == {"queried": False, "age": 1}
    o, _ = policy.to_observations([obs(5)])
    with torch.no_grad():
        explicit = policy.model.sample_actions(o, held, noise=torch.from_numpy(noise[1]))
    want = policy.normalizer.unnormalize("action", explicit.float()).numpy()[0]
    np.testing.assert_allclose(later["actions"], want, atol=1e-5)
    _, w = policy.to_observations([obs(5)])
    fresh = policy.prior_for(w)  # what the WAM would have said now: not the held prior
    assert (fresh.latent - held.latent).abs().mean() > 1e-3   # (the untrained WAM's trajectory head is zero-init)


def test_streams_hold_their_own_priors_and_requery_when_due(run_dir):
    policy = Policy.from_checkpoint(run_dir, plan=PriorPlan(every=2))
    noise = np.zeros((2, 10, 5), np.float32)
    pattern = []
    for step in range(4):
        outs = policy.infer_batch([obs(step), obs(10 + step)], noise=noise, streams=["a", "b"])
        pattern.append([o["prior"]["queried"] for o in outs])
    assert pattern == [[True, True], [False, False], [True, True], [False, False]]
    # a new stream (a new episode) starts fresh while the other one keeps its prior
    outs = policy.infer_batch([obs(20), obs(21)], noise=noise, streams=["a", "c"])
    assert [o["prior"]["queried"] for o in outs] == [True, True]
    outs = policy.infer_batch([obs(22), obs(23)], noise=noise, streams=["a", "c"])
    assert [o["prior"]["queried"] for o in outs] == [False, False]
    # stream "b"'s prior, held from decision 2, is not changed by the others'
    alone = Policy.from_checkpoint(run_dir, plan=PriorPlan(every=2))
    alone.infer(obs(12), noise=noise[1], stream="b")
    torch.testing.assert_close(policy.reuse._held["b"].prior.latent, alone.reuse._held["b"].prior.latent, atol=1e-5,
                               rtol=1e-5)
    with pytest.raises(ValueError, match="streams: .*one stream id per observation"):
        policy.infer_batch([obs(0), obs(1)], noise=noise)
    with pytest.raises(ValueError, match="streams: each sample .*own stream id"):
        policy.infer_batch([obs(0), obs(1)], noise=noise, streams=["a", "a"])


def test_a_moved_state_triggers_a_fresh_prior(run_dir):
    policy = Policy.from_checkpoint(run_dir, plan=PriorPlan(every=100, trigger=1.0))
    noise = np.zeros((10, 5), np.float32)
    assert policy.infer(obs(0), noise=noise, stream="r")["prior"]["queried"]
    assert not policy.infer(obs(0), noise=noise, stream="r")["prior"]["queried"]  # same state: reuse
    assert policy.infer(obs(0, state_shift=2.0), noise=noise, stream="r")["prior"]["queried"]  # moved 2*sqrt(8)
    assert policy.metadata["prior_reuse"] == {"every": 100, "trigger": 1.0}
    assert "prior_reuse" not in Policy.from_checkpoint(run_dir).metadata  # the paper's setting says nothing new


def test_bad_reuse_settings_name_the_flag():
    with pytest.raises(ValueError, match="prior_every: expected an integer >= 1"):
        PriorReuse(0)
    with pytest.raises(ValueError, match="prior_trigger"):
        PriorReuse(2, -1.0)
    with pytest.raises(ValueError, match="prior_feature_trigger"):
        PriorPlan(2, feature_trigger=0.0)
    with pytest.raises(ValueError, match="wam_stop_step"):
        PriorPlan(stop_step=0)
    with pytest.raises(ValueError, match="prior_async"):
        PriorPlan(every=2, asynchronous=True)
    assert PriorPlan().record is None and PriorPlan(every=4).record == {"every": 4, "trigger": None}
    assert PriorPlan(stop_step=1).record == {"every": 1, "trigger": None, "stop_step": 1}


def test_eval_counts_wam_calls_and_records_the_reuse(run_dir, tmp_path):
    from worldpilot.eval.suite import EvalRun, evaluate

    kw = dict(episodes=1, axes=(), levels=(1,), tasks=("open_drawer", "push"), replan_every=1, workers=1,
              envs_per_worker=2, videos=0, max_steps=6, no_progress=True)
    res = evaluate(run_dir, EvalRun(out=tmp_path / "reuse", prior=PriorPlan(every=3), **kw))
    assert res["timing"]["decisions_per_episode"] == 6 and res["timing"]["wam_calls_per_episode"] == 2
    every = evaluate(run_dir, EvalRun(out=tmp_path / "every", **kw))
    assert every["timing"]["wam_calls_per_episode"] == 6
    with pytest.raises(ValueError, match="other settings.*prior_reuse"):  # a resumed eval keeps its reuse setting
        evaluate(run_dir, EvalRun(out=tmp_path / "reuse", prior=PriorPlan(every=2), **kw))


def test_the_server_holds_one_prior_per_connection(run_dir):
    import time

    from worldpilot.serve.client import WebsocketClientPolicy
    from worldpilot.serve.server import PolicyServer

    policy = Policy.from_checkpoint(run_dir, plan=PriorPlan(every=2))
    with PolicyServer(policy, port=0) as srv:
        a, b = (WebsocketClientPolicy(f"ws://127.0.0.1:{srv.port}") for _ in range(2))
        seen = {"a": [], "b": []}
        for step in range(3):
            for name, c in (("a", a), ("b", b)):
                seen[name].append(c.infer(obs(step))["prior"]["queried"])
        assert seen == {"a": [True, False, True], "b": [True, False, True]}
        assert a.metadata["prior_reuse"] == {"every": 2, "trigger": None}
        a.close()
        deadline = time.time() + 10
        while len(policy.reuse._held) > 1 and time.time() < deadline:  # a closed connection's prior is dropped
            time.sleep(0.05)
        assert len(policy.reuse._held) == 1
        b.close()


def test_a_held_prior_keeps_every_field():
    """select / stack keep each field in place (the WAM's uncertainty too: a reusing gated policy stays gated)."""
    from worldpilot.runtime.prior_reuse import PRIOR_FIELDS, select_prior, stack_priors
    from worldpilot.types import WamPrior

    g = torch.Generator().manual_seed(0)
    p = WamPrior(latent=torch.randn(3, 4, 2, generator=g), trajectory=torch.randn(3, 6, 5, generator=g),
                 trajectory_mask=torch.rand(3, 6, generator=g) > 0.5,
                 image=torch.randint(0, 255, (3, 1, 8, 8, 3), dtype=torch.uint8, generator=g),
                 uncertainty=torch.rand(3, 2, generator=g))
    back = stack_priors([select_prior(p, [2]), select_prior(p, [0])])
    for f in PRIOR_FIELDS:
        torch.testing.assert_close(getattr(back, f), getattr(p, f)[[2, 0]])


def test_the_wam_beside_the_policy_serves_the_freshest_finished_prior(run_dir):
    """prior_async: a stream's first decision waits for its prior; later ones take the freshest finished prior at
    once (its age counted from the observation it was computed on) while the WAM works on the current one."""
    policy = Policy.from_checkpoint(run_dir, plan=PriorPlan(asynchronous=True))
    noise = np.random.default_rng(2).normal(size=(3, 10, 5)).astype(np.float32)
    first = policy.infer(obs(0), noise=noise[0], stream="r")
    assert first["prior"] == {"queried": True, "age": 0}
    second = policy.infer(obs(1), noise=noise[1], stream="r")  # does not wait: decision 0's prior, one decision old
    assert second["prior"] == {"queried": False, "age": 1}
    policy.async_priors.wait()
    held, decision = policy.async_priors._held["r"]
    assert decision == 1  # the prior now held was computed on decision 1's observation
    _, w = policy.to_observations([obs(1)])
    import zlib

    want = policy.prior_for(w, [zlib.crc32(noise[1].tobytes())])  # the WAM on that observation with its noise
    torch.testing.assert_close(held.latent, want.latent, atol=1e-5, rtol=1e-5)
    assert policy.metadata["prior_async"] is True
    with pytest.raises(ValueError, match="prior_async"):
        Policy.from_checkpoint(run_dir, plan=PriorPlan(asynchronous=True, every=2))


def test_a_changed_image_triggers_a_fresh_prior_through_the_vla_features(run_dir):
    """The feature trigger watches the backbone's own pooled H: the same observation reuses the prior, another
    camera image (same state, same instruction) re-queries it."""
    policy = Policy.from_checkpoint(run_dir, plan=PriorPlan(every=100, feature_trigger=0.05))
    noise = np.zeros((10, 5), np.float32)
    same, other = obs(0), obs(0)
    other["agentview"] = obs(7)["agentview"]
    assert policy.infer(same, noise=noise, stream="r")["prior"]["queried"]
    assert not policy.infer(same, noise=noise, stream="r")["prior"]["queried"]
    assert policy.infer(other, noise=noise, stream="r")["prior"]["queried"]
    assert policy.metadata["prior_reuse"] == {"every": 100, "trigger": None, "feature_trigger": 0.05}
    # the chunk is the one the policy gives without the trigger for the same prior: the features are only reused
    held = policy.reuse._held["r"].prior
    o, _ = policy.to_observations([other])
    with torch.no_grad():
        want = policy.model.sample_actions(o, held, noise=torch.from_numpy(noise[None]))
    again = policy.infer(other, noise=noise, stream="r")
    assert not again["prior"]["queried"]
    np.testing.assert_allclose(again["actions"], policy.normalizer.unnormalize("action", want.float()).numpy()[0],
                               atol=1e-5)


def test_the_wam_stop_step_runs_fewer_denoising_steps_and_returns_that_steps_prediction(run_dir):
    """wam_stop_step=k: the WAM's DiT runs k times, not n (the checkpoint's schedule); the latent and trajectory are
    the clean predictions after step k of the n-step schedule (what on_step sees there); k = n is the whole one."""
    full = Policy.from_checkpoint(run_dir)
    n = full.wam_steps
    assert n >= 2 and full.latent_step == n
    cut = Policy.from_checkpoint(run_dir, plan=PriorPlan(stop_step=1))
    calls = []
    hook = cut.wam.dit.register_forward_hook(lambda *a: calls.append(1))
    _, w = cut.to_observations([obs(3)])
    got = cut.prior_for(w, [11])
    hook.remove()
    assert len(calls) == 1
    wam = full.wam
    noise = torch.randn(wam.noise_dim(), generator=torch.Generator().manual_seed(11))[None]
    seen = {}
    from worldpilot.wam.tiny_wam import tokenize

    z_now = wam.encode(w.images)
    text = tokenize(w.instruction, wam.cfg.text_vocab, wam.cfg.text_len)
    state = wam.normalize_state(w.state)

    def clean(x, tau):
        x_z, x_a = wam._split(x)
        return wam._pack(*wam.dit(z_now, text, state, x_z, tau, x_a))

    wam.flow.euler(clean, noise, n, on_step=lambda i, c: seen.setdefault(i, c))
    z2, a2 = wam._split(seen[1])
    torch.testing.assert_close(got.latent, z2, atol=1e-5, rtol=1e-5)
    from worldpilot.data.normalize import normalize_prior

    want = normalize_prior(type(got)(latent=z2, trajectory=wam.unnormalize_action(a2)), cut.normalizer,
                           cut.model.cfg.action_dim)
    torch.testing.assert_close(got.trajectory, want.trajectory, atol=1e-5, rtol=1e-5)
    whole = Policy.from_checkpoint(run_dir, plan=PriorPlan(stop_step=n)).prior_for(w, [11])
    torch.testing.assert_close(whole.latent, full.prior_for(w, [11]).latent)
    assert cut.metadata["wam_stop_step"] == 1
    with pytest.raises(ValueError, match=f"wam_stop_step: .*1..{n}"):
        Policy.from_checkpoint(run_dir, plan=PriorPlan(stop_step=n + 1))


def test_the_wam_overlapped_with_the_encoder_gives_the_same_actions(run_dir):
    """wam_overlap: the WAM on a second thread while the policy's encoder reads the frames; every decision gets a
    fresh prior and the very actions of the plan that runs them in turn, batched and with reuse alike."""
    noise = np.random.default_rng(3).normal(size=(3, 10, 5)).astype(np.float32)
    batch = [obs(i) for i in range(3)]
    for plan in (PriorPlan(), PriorPlan(every=2)):
        turn = Policy.from_checkpoint(run_dir, plan=plan)
        both = Policy.from_checkpoint(run_dir, plan=dataclasses.replace(plan, overlap=True))
        assert both._overlap_pool is not None and turn._overlap_pool is None
        for step in range(3):
            a = turn.infer_batch(batch, noise=noise, streams=["a", "b", "c"])
            b = both.infer_batch(batch, noise=noise, streams=["a", "b", "c"])
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x["actions"], y["actions"])
                assert x["prior"] == y["prior"] and y["timing"]["wam_ms"] > 0
        one = both.infer(obs(5), noise=noise[0], stream="d")  # batch 1, serving's case
        np.testing.assert_array_equal(one["actions"], turn.infer(obs(5), noise=noise[0], stream="d")["actions"])
    with pytest.raises(ValueError, match="wam_overlap"):
        PriorPlan(overlap=True, asynchronous=True)
