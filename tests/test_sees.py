"""A test that fails when a trained policy ignores its images.

16 push scenes that differ only in where the target object lies along y (same seed, same instruction, same hand,
same state): the expert chunk's dy is the target's offset from the hand, which only the images show. A baseline
World Pilot trained from scratch (random, trainable encoder) on 8 of them must move toward the target on those
and on the 8 held-out positions in between; the same model fed one image for every sample must give one chunk
for every sample, so the margin can only come through the images. The frozen-encoder path (a precomputed
`Observation.encoded`, as `encode_frames` caches it) must give what computing the encoder inline gives.
"""

import copy
import time

import mujoco
import numpy as np
import pytest
import torch

from worldpilot.config import make_config
from worldpilot.model.backbone import EncoderOutput
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.sim.tabletop import TabletopEnv
from worldpilot.train.loader import encode_frames
from worldpilot.types import Batch, Observation

K, A = 10, 5
DY = 1  # action = [dx, dy, dz, dyaw, grip]
LAYOUT_SEED = 2  # this push layout leaves the target's lane (constant x, all y) clear of the other objects
STEPS, LR = 300, 1e-4


@pytest.fixture(scope="module")
def lane():
    env = TabletopEnv("push", image_size=64)
    try:
        env.reset(seed=LAYOUT_SEED)
        ep = env.episode
        qa = env.ids.object_qpos[ep.target]
        base = env.data.qpos.copy()
        others = {n: env.object_pos(n).copy() for n in ep.objects if n != ep.target}
        x_lane = env.object_pos(ep.target)[0]
        assert min(abs(p[0] - x_lane) for p in others.values()) > 0.06  # the lane is clear
        ys = np.linspace(-0.22, 0.2, 16)
        ys = np.concatenate([ys[0::2], ys[1::2]])  # 8 training positions, then the 8 between them
        images, states, instr, hand_y = [], [], [], []
        for y in ys:
            env.data.qpos[:] = base
            env.data.qpos[qa + 1] = y
            env.data.qvel[:] = 0
            mujoco.mj_forward(env.model, env.data)
            o = env._obs()
            images.append(np.stack([o["agentview"], o["wrist"]]))
            states.append(o["state"])
            instr.append(o["instruction"])
            hand_y.append(env.tcp[1])
            assert env.object_pos(ep.target)[1] == pytest.approx(y)
            moved = np.flatnonzero(env.data.qpos != base)
            assert set(moved) <= {qa + 1}, moved  # only the target's y differs from the settled scene
    finally:
        env.close()
    states = np.stack(states)
    assert (states == states[:1]).all() and len(set(instr)) == 1 and len(set(hand_y)) == 1
    images = torch.from_numpy(np.stack(images))  # (16, 2, 64, 64, 3)
    assert len({im.tobytes() for im in images.numpy()}) == 16
    offset = np.clip((ys - hand_y[0]) / 0.1, -1.0, 1.0).astype(np.float32)  # + : the target is left (+y) of the hand
    actions = torch.zeros(16, K, A)
    actions[:, :, DY] = torch.from_numpy(offset)[:, None]
    state = torch.zeros(16, states.shape[1])  # identical rows normalize (mean_std, as the trainer does) to zeros
    return dict(images=images, instruction=instr, state=state, actions=actions, offset=offset, n_train=8,
                proprio=torch.from_numpy(states))


def _obs(lane, idx=slice(None), images=None, encoded=None):
    imgs = lane["images"][idx] if images is None else images
    return Observation(imgs, lane["instruction"][: len(imgs)], lane["state"][idx], encoded, lane["proprio"][idx])


def _mean_dy(model, obs, noise):
    model.eval()
    return model.sample_actions(obs, noise=noise[: obs.batch_size])[:, :, DY].mean(1)


def test_a_trained_policy_moves_toward_what_only_its_images_show(lane):
    n = lane["n_train"]
    torch.manual_seed(0)
    model = WorldPilot(make_config("baseline", action_dim=A, action_horizon=K))
    assert all(p.requires_grad for p in model.backbone.encoder.parameters())  # from scratch, trainable
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=LR, weight_decay=0.01)
    batch = Batch(_obs(lane, slice(0, n)), lane["actions"][:n])
    t0 = time.time()
    model.train()
    for step in range(STEPS):
        for g in opt.param_groups:
            g["lr"] = LR * min(1.0, (step + 1) / 50)  # warm-up, as the trainer does
        loss, logs = model.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
    took = time.time() - t0  # measured ~25 s here (2 busy cores, one thread)
    assert np.isfinite(logs["loss"])

    g = torch.Generator().manual_seed(1)
    noise = torch.randn(1, K, A, generator=g).expand(16, K, A).contiguous()  # one noise draw for every sample
    dy = _mean_dy(model, _obs(lane), noise).numpy()
    off = lane["offset"]
    left, right = off > 0.3, off < -0.3
    train = np.arange(16) < n
    tl, tr, hl, hr = left & train, right & train, left & ~train, right & ~train
    assert tl.sum() >= 3 and tr.sum() >= 3 and hl.sum() >= 3 and hr.sum() >= 3
    msg = f"dy {np.round(dy, 2)} for offsets {np.round(off, 2)} after {STEPS} steps ({took:.0f} s)"
    # measured with torch seeds 0..5 in place of 0 (all pass; this test uses 0): training scenes left - right
    # 1.67 .. 1.91 (0 ignoring the images, 2.0 perfect), left mean >= 0.79, right mean <= -0.87; held-out scenes
    # left - right 0.84 .. 1.51 (seed 0: 1.51), right mean <= -0.61, left mean 0.06 .. 0.52 (too close to 0 for a
    # sign check). A policy that ignores the images gives exactly 0. Image use from scratch starts late and at a
    # seed-dependent step (~100 to ~250 here), hence 300 steps at lr 1e-4; at lr 3e-4, or on 16 training scenes,
    # most seeds still ignored the images after 250 steps.
    assert dy[tl].mean() - dy[tr].mean() > 1.0, msg
    assert dy[tl].mean() > 0.4 and dy[tr].mean() < -0.4, msg
    assert dy[hl].mean() - dy[hr].mean() > 0.5, msg  # positions it never saw: it reads where the target is
    assert dy[hr].mean() < -0.3, msg

    # the images are the only way to that margin: one image for all samples -> one chunk for all samples
    blind = copy.deepcopy(model)
    for i in (0, 15):
        same = lane["images"][i: i + 1].expand(16, -1, -1, -1, -1).contiguous()
        chunks = blind.eval().sample_actions(_obs(lane, images=same), noise=noise)
        torch.testing.assert_close(chunks, chunks[:1].expand_as(chunks), atol=1e-6, rtol=0)
    torch.testing.assert_close(blind.sample_actions(_obs(lane), noise=noise)[:, :, DY].mean(1), torch.from_numpy(dy))


@pytest.mark.parametrize("hand", [0, 8], ids=["images-only", "hand-state"])
def test_frozen_encoder_cache_gives_the_inline_result(lane, hand):
    torch.manual_seed(0)
    model = WorldPilot(make_config("baseline", action_dim=A, action_horizon=K,
                                   backbone=dict(freeze_encoder=True, hand_state_dim=hand)))
    with torch.no_grad():  # leave the zero (identity) init, so that outputs depend on the inputs at all
        for p in model.parameters():
            if (p == 0).all():
                p.normal_(0, 0.05)
    enc = model.backbone.encoder
    assert not any(p.requires_grad for p in enc.parameters())
    model.train()
    assert model.training and not enc.training  # a frozen encoder stays in eval mode

    images, instr = lane["images"], lane["instruction"]
    proprio = lane["proprio"] if hand else None  # the cache reads each sample's raw "state", the inline path obs.proprio
    with torch.no_grad():
        cache32 = enc(images, instr, proprio)  # float32, the whole batch at once
    samples = [{"images": images[i].numpy(), "instruction": instr[i], "state": lane["proprio"][i].numpy()}
               for i in range(16)]
    cache16 = encode_frames(enc, samples, batch_size=5, progress=False)  # float16, in batches of 5, 5, 5, 1
    assert isinstance(cache16, EncoderOutput) and not enc.training
    assert cache16.features.dtype == torch.float16 and cache16.text_mask.dtype == torch.bool
    assert cache16.features.shape == cache32.features.shape == (16, 2, 64, 8, 8)
    assert cache16.ground.shape == (16, 2, 2, 65)
    torch.testing.assert_close(cache16.features.float(), cache32.features, atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(cache16.text_mask, cache32.text_mask)

    def loss_and_grads(obs):
        model.zero_grad(set_to_none=True)
        torch.manual_seed(7)  # the same tau and eps draws
        loss, _ = model.compute_loss(Batch(obs, lane["actions"]))
        loss.backward()
        assert all(p.grad is None for p in enc.parameters())
        return loss.detach(), {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}

    inline_loss, inline_grads = loss_and_grads(_obs(lane))
    # the cache must really be read: blank images with the real features give the real result
    blank = torch.zeros_like(images)
    # float32 cache: measured bit-identical loss, tolerance 1e-5; float16 storage (encode_frames): measured
    # 1.2e-5 off a loss of 1.45 and 1.8e-5 off the sampled chunk, tolerance 1e-3
    for cache, tol in ((cache32, 1e-5), (cache16, 1e-3)):
        loss, grads = loss_and_grads(_obs(lane, images=blank, encoded=cache))
        torch.testing.assert_close(loss, inline_loss, rtol=tol, atol=tol)
        assert grads.keys() == inline_grads.keys() and len(grads) > 10
        if cache is cache32:
            for k in grads:
                torch.testing.assert_close(grads[k], inline_grads[k], rtol=1e-4, atol=1e-6, msg=k)

    g = torch.Generator().manual_seed(3)
    noise = torch.randn(16, K, A, generator=g)
    model.eval()
    inline = model.sample_actions(_obs(lane), noise=noise)
    assert inline.abs().mean() > 0.05 and (inline - inline[:1]).abs().max() > 1e-3  # not trivially 0 == 0
    torch.testing.assert_close(model.sample_actions(_obs(lane, images=blank, encoded=cache32), noise=noise), inline,
                               rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(model.sample_actions(_obs(lane, images=blank, encoded=cache16), noise=noise), inline,
                               rtol=1e-3, atol=1e-3)
    # and another sample's features give another result (measured 0.015 off: the comparison can fail)
    shuffled = cache32.index(torch.arange(15, -1, -1))
    assert not torch.allclose(model.sample_actions(_obs(lane, encoded=shuffled), noise=noise), inline, atol=1e-3)
