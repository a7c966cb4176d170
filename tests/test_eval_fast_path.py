"""The inference fast path (model/layers.py, `PolicyOptions.fast_inference`) gives the actions the straightforward
path gives, bit for bit: the instruction's encoding and FiLM terms remembered by the batch's instructions, the head's
flow-time terms by flow time, its cross-attention's keys and values computed once per decision, the fine map summed
without up-sampling, torch.inference_mode. Its memos miss when the instruction, the episode or the weights change."""

import copy
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from worldpilot.config import make_config
from worldpilot.data.normalize import Normalizer
from worldpilot.model.layers import add_nearest, cross_attend, cross_kv, enable_fast_inference, memo_of
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.runtime.policy import Policy, PolicyOptions
from worldpilot.types import Batch, Observation, WamPrior
from worldpilot.wam.feature_wam import FeatureWAM, FeatureWamConfig

BACKBONE = dict(hand_state_dim=8)  # as the demo's encoder: its geometry heads read the raw proprio state
TEXTS = ["put the red block on the blue plate", "open the drawer", "push the green cube to the left"]


def randomize(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter random (the zero-initialized adaLN, FiLM and output layers too), so every path matters."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return module


def stats(action_dim=5, state_dim=8) -> Normalizer:
    return Normalizer({"action": {"mean": np.full(action_dim, 0.1), "std": np.full(action_dim, 0.5)},
                       "observation.state": {"mean": np.zeros(state_dim), "std": np.full(state_dim, 2.0)}})


def feature_wam(trajectory: str, seed: int) -> FeatureWAM:
    cfg = FeatureWamConfig(trajectory=trajectory, width=32, depth=1, heads=2, inverse_width=64)
    return randomize(FeatureWAM(cfg, make_config("baseline", backbone=BACKBONE), stats()), seed).eval()


def policies(preset="full", trajectory="policy", **overrides):
    """(straightforward, fast): the same random model and WAM, built apart so that one's memos cannot reach the
    other."""
    model = randomize(WorldPilot(make_config(preset, backbone=BACKBONE, steering=dict(latent_dim=64), **overrides)), 1)
    wam = feature_wam(trajectory, 2) if model.cfg.needs_prior else None
    out = []
    for fast in (False, True):
        out.append(Policy(copy.deepcopy(model), stats(), copy.deepcopy(wam), PolicyOptions(fast_inference=fast)))
    return out


def observation(seed: int, text: str) -> dict:
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "instruction": text}


def decide(policy: Policy, obs: list[dict], seed: int) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(size=(len(obs), 10, 5)).astype(np.float32)
    outs = policy.infer_batch(obs, noise=noise, streams=[f"s{i}" for i in range(len(obs))])
    return np.stack([o["actions"] for o in outs])


def assert_same_decisions(slow: Policy, fast: Policy, rounds: list[list[dict]]) -> None:
    for i, obs in enumerate(rounds):
        a, b = decide(slow, obs, i), decide(fast, obs, i)
        assert np.array_equal(a, b), f"decision {i}: max |Δ| {np.abs(a - b).max()}"


@pytest.mark.parametrize("trajectory", ["policy", "inverse"])  # the v3 and the v4 WAM's kind of prior
def test_the_fast_path_gives_the_same_actions_bit_for_bit(trajectory):
    slow, fast = policies(trajectory=trajectory)
    assert slow.wam is not None and fast.model.head.inference_cache is not None and slow.model.head.inference_cache is None
    obs = [observation(i, TEXTS[i]) for i in range(3)]
    moved = [observation(10 + i, TEXTS[i]) for i in range(3)]  # the same episodes a step on: the memos hit
    assert_same_decisions(slow, fast, [obs, moved, moved])
    memo = fast.model.backbone.encoder.inference_cache
    assert len(memo.entries) == 1  # one batch of instructions so far, encoded once
    assert len(fast.model.head.inference_cache.entries) == fast.model.cfg.flow.num_steps  # one per Euler time
    with torch.no_grad():  # the head's cross-attention keys are computed once per decision here (the replica holds)
        h, mask = torch.randn(3, 29, 96), torch.ones(3, 29, dtype=torch.bool)
        assert fast.model.head.step_context(h, mask, torch.zeros(3, 10, 5), torch.zeros(3, 6, 96)) is not None
    # a new instruction in one slot (an episode ended and the next began there) misses, and so does a smaller batch
    changed = [moved[0], observation(20, "stack the yellow block on the red block"), moved[2]]
    assert_same_decisions(slow, fast, [changed, changed[:2], [changed[1]]])
    assert len(memo.entries) == 4
    fast.reset()  # a new episode forgets everything held
    assert not memo.entries and not fast.model.head.inference_cache.entries
    assert_same_decisions(slow, fast, [obs])


def test_changed_weights_miss_the_memos():
    """A memo is keyed by the weights' storage and version counters: weights changed in place (an optimizer step,
    load_state_dict) are read afresh."""
    slow, fast = policies()
    obs = [observation(i, TEXTS[i]) for i in range(2)]
    assert_same_decisions(slow, fast, [obs])
    for p in (slow, fast):
        with torch.no_grad():
            p.model.backbone.encoder.word_emb.weight.mul_(1.5)
            p.model.head.time.mlp[0].weight.add_(0.1)
            p.wam.policy.backbone.encoder.text_layer.linear1.weight.mul_(0.5)
    assert_same_decisions(slow, fast, [obs])
    fresh = Policy(copy.deepcopy(slow.model), stats(), copy.deepcopy(slow.wam), PolicyOptions(fast_inference=False))
    assert np.array_equal(decide(fresh, obs, 0), decide(fast, obs, 0))


@pytest.mark.parametrize("preset,overrides", [
    ("baseline", {}),  # no WAM
    ("full", dict(head=dict(block_layout="alternating", depth=4))),  # the release's layout: cross-attention in 2 of 4
    ("full", dict(head=dict(cond_token=True))),  # flow time joined by H̄'s first token: no flow-time memo
    ("flow-init", {}),
])
def test_every_head_layout_gives_the_same_actions(preset, overrides):
    slow, fast = policies(preset, **overrides)
    obs = [observation(i, TEXTS[i]) for i in range(3)]
    assert_same_decisions(slow, fast, [obs, obs])


def test_the_memos_are_not_state_and_not_used_with_gradients():
    """Training never takes the fast path (gradients on), and the memos are no part of a checkpoint."""
    m = randomize(WorldPilot(make_config("full", backbone=BACKBONE, steering=dict(latent_dim=64))), 3)
    keys = set(m.state_dict())
    enable_fast_inference(m)
    assert set(m.state_dict()) == keys
    m.head.inference_cache.entries["x"] = torch.zeros(1)
    for twin in (copy.deepcopy(m), pickle.loads(pickle.dumps(m))):  # an EMA copy, a spawned worker's: memos empty
        assert twin.head.inference_cache is not None and not twin.head.inference_cache.entries
    m.head.inference_cache.clear()
    assert memo_of(m.head) is None  # gradients are on here
    with torch.no_grad():
        assert memo_of(m.head) is m.head.inference_cache
    b = 2
    obs = Observation(torch.randint(0, 256, (b, 2, 64, 64, 3), dtype=torch.uint8), TEXTS[:b], torch.randn(b, 8),
                      proprio=torch.randn(b, 8))
    prior = WamPrior(latent=torch.randn(b, 33, 64), trajectory=torch.randn(b, 10, 5))
    m.train()
    loss, _ = m.compute_loss(Batch(obs, torch.randn(b, 10, 5), torch.ones(b, 10, dtype=torch.bool), prior))
    loss.backward()
    assert not m.head.inference_cache.entries and not m.backbone.encoder.inference_cache.entries


@pytest.mark.parametrize("n", [32, 16, 8, 4, 12])
def test_add_nearest_is_interpolate_then_add(n):
    g = torch.Generator().manual_seed(n)
    acc = torch.randn(3, 4, 32, 32, generator=g)
    t = torch.randn(3, 4, n, n, generator=g)
    want = acc + F.interpolate(t, size=(32, 32), mode="nearest") if n != 32 else acc + t
    assert torch.equal(add_nearest(acc, t, 32), want)
    start = 0 + (F.interpolate(t, size=(32, 32), mode="nearest") if n != 32 else t)  # a sum's first term
    assert torch.equal(add_nearest(0, t, 32), start)


@pytest.mark.parametrize("pad", [True, False])
def test_the_cross_attention_replica_is_the_module(pad):
    torch.manual_seed(0)
    attn = torch.nn.MultiheadAttention(24, 4, batch_first=True).eval()
    q, ctx = torch.randn(5, 7, 24), torch.randn(5, 11, 24)
    mask = (torch.rand(5, 11) < 0.3) if pad else None
    if mask is not None:
        mask[:, 0] = False
    with torch.no_grad():
        want = attn(q, ctx, ctx, key_padding_mask=mask, need_weights=False)[0]
        got = cross_attend(attn, q, cross_kv(attn, ctx, mask))
    assert torch.equal(got, want)
