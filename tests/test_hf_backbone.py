"""The `hf` backbone on a tiny random Qwen3-VL written offline: loading, image prep parity with the
directory's image processor, token accounting, batching, conditioning, gradients, freezing, and World Pilot
training steps and a checkpoint round trip with Qwen3-VL as the VLA backbone."""

from __future__ import annotations

import json
import socket

import pytest
import torch
from fixtures.hf_tiny import SPECIAL_TOKENS, build_tiny_qwen3vl, build_tiny_qwen_vl

from worldpilot.config import BackboneConfig, make_config
from worldpilot.model.hf_backbone import HFBackbone, QwenVLImagePrep
from worldpilot.types import Batch, Observation, WamPrior

TOKENS_PER_VIEW = 16  # 64x64 view, 8-pixel patches -> 8x8 grid, merged 2x2


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    """Built and used with the hub switched off and every socket connection refused (until the module ends)."""
    import huggingface_hub.constants

    def no_network(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args}")

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HF_HUB_OFFLINE", "1")
        mp.setenv("TRANSFORMERS_OFFLINE", "1")
        mp.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
        mp.setattr(socket.socket, "connect", no_network)
        path = build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny_qwen3vl"))
        HFBackbone(BackboneConfig(kind="hf", hf_path=path))  # every load path, under the same guard
        yield path


@pytest.fixture(scope="module")
def backbone(tiny_dir):
    torch.manual_seed(0)
    return HFBackbone(BackboneConfig(kind="hf", hf_path=tiny_dir))


def make_obs(b: int, v: int, instructions: list[str] | None = None, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (b, v, 64, 64, 3), dtype=torch.uint8, generator=g)
    instructions = instructions or ["pick up the red block and place it in the bowl", "open the drawer"][:b]
    return Observation(images, instructions)


def test_tiny_checkpoint_is_a_qwen3vl_directory(tiny_dir):
    from transformers import AutoConfig, AutoImageProcessor, AutoTokenizer, Qwen3VLForConditionalGeneration

    cfg = AutoConfig.from_pretrained(tiny_dir, local_files_only=True)
    assert cfg.model_type == "qwen3_vl" and cfg.text_config.num_hidden_layers == 2
    tok = AutoTokenizer.from_pretrained(tiny_dir, local_files_only=True)
    assert type(tok).__name__ == "Qwen2Tokenizer"
    for t in SPECIAL_TOKENS:  # each special token is one id, and the config points at the tokenizer's ids
        assert tok.convert_ids_to_tokens(tok(t)["input_ids"]) == [t]
    assert cfg.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>")
    assert cfg.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")
    text = "Put both the alphabet soup and the tomato sauce in the basket!"  # byte-level: any text round-trips
    assert tok.decode(tok(text)["input_ids"]) == text
    ip = AutoImageProcessor.from_pretrained(tiny_dir, local_files_only=True)
    assert (ip.patch_size, ip.merge_size) == (8, 2)
    model = Qwen3VLForConditionalGeneration.from_pretrained(tiny_dir, local_files_only=True)
    assert model.config.text_config.hidden_size == 64


@pytest.mark.parametrize("size,exact", [((64, 64), True), ((96, 80), True), ((60, 60), False)])
def test_image_prep_matches_the_directory_image_processor(tiny_dir, size, exact):
    from transformers import AutoImageProcessor

    ip = AutoImageProcessor.from_pretrained(tiny_dir, local_files_only=True)
    g = torch.Generator().manual_seed(1)
    noise = torch.randint(0, 256, (3, 3, *size), generator=g).float()
    # camera-like (locally smooth) frames: on pure noise two bicubic kernels disagree by tens of levels
    images = torch.nn.functional.avg_pool2d(noise, 5, 1, 2).round().byte().permute(0, 2, 3, 1).contiguous()
    ref = ip(images=[im.numpy() for im in images], return_tensors="pt")
    pixel_values, grid = QwenVLImagePrep.from_pretrained(tiny_dir)(images)
    assert torch.equal(grid, ref["image_grid_thw"])
    err = (pixel_values - ref["pixel_values"]).abs()
    if exact:  # no resize: the same arithmetic and the same patch order
        assert err.max() < 1e-5
    else:  # 60 -> 64 resize: torch bicubic vs the processor's, a few intensity levels apart
        assert err.mean() < 0.01 and err.max() < 0.05  # normalized units: 0.05 = 6 of 255 levels


@pytest.mark.parametrize("views", [1, 2])
def test_encode_shapes_and_mask_count_real_tokens(backbone, views):
    obs = make_obs(2, views)
    h, mask = backbone.encode(obs)
    assert backbone.width == 64 and h.shape[-1] == 64 and h.dtype == torch.float32
    assert h.shape[:2] == mask.shape and mask.dtype == torch.bool
    tok = backbone.tokenizer
    template = len(tok("<|im_start|>user\n<|im_end|>\n<|im_start|>assistant\n")["input_ids"])
    for i, text in enumerate(obs.instruction):  # template + V x (start, 16 image tokens, end) + instruction
        expected = template + views * (TOKENS_PER_VIEW + 2) + len(tok(text)["input_ids"])
        assert mask[i].sum().item() == expected
        assert mask[i, :expected].all()  # right padding
    assert mask.shape[1] == mask.sum(1).max()
    ids = backbone.inputs(obs)["input_ids"]
    assert (ids == backbone.image_token_id).sum().item() == 2 * views * TOKENS_PER_VIEW
    assert torch.isfinite(h).all()


def test_batching_does_not_change_a_sample(backbone):
    obs = make_obs(2, 2)  # instructions of different lengths -> the short one is padded
    h, _ = backbone.encode(obs)
    for i in range(2):
        hi, mi = backbone.encode(Observation(obs.images[i : i + 1], obs.instruction[i : i + 1]))
        n = mi.sum().item()
        assert torch.allclose(h[i, :n], hi[0, :n], atol=1e-5)


def test_instruction_and_images_condition_h(backbone):
    obs = make_obs(1, 2, ["push the blue cube to the left"])
    other = make_obs(1, 2, ["push the green cube to the left"])
    h1, m1 = backbone.encode(obs)
    h2, m2 = backbone.encode(other)
    assert m1.sum() == m2.sum()
    last = m1.sum().item() - 1
    assert (h1[0, last] - h2[0, last]).abs().max() > 1e-3  # the instruction reaches the final token
    views = 1 + 2 * (TOKENS_PER_VIEW + 2)  # causal LM, views before the text: their states ignore the instruction
    assert torch.allclose(h1[0, 3:views], h2[0, 3:views], atol=1e-6)
    h3, _ = backbone.encode(make_obs(1, 2, obs.instruction, seed=5))
    assert (h1[0, last] - h3[0, last]).abs().max() > 1e-3  # and so do the images


def test_gradients_reach_every_vlm_parameter(tiny_dir):
    bb = HFBackbone(BackboneConfig(kind="hf", hf_path=tiny_dir))
    h, mask = bb.encode(make_obs(2, 2))
    (h * mask.unsqueeze(-1)).pow(2).mean().backward()
    params = dict(bb.named_parameters())
    assert params and all(p.requires_grad for p in params.values())
    missing = [k for k, p in params.items() if p.grad is None]
    assert not missing, f"no gradient (DDP would fail): {missing[:5]}"
    for key in ("vlm.visual.patch_embed.proj.weight", "vlm.visual.deepstack_merger_list.0.linear_fc1.weight",
                "vlm.language_model.layers.1.mlp.down_proj.weight", "vlm.language_model.embed_tokens.weight"):
        assert params[key].grad.abs().sum() > 0, key


def test_activation_checkpointing_gives_the_same_gradients(tiny_dir):
    obs, grads = make_obs(2, 2), []
    for ckpt in (False, True):
        bb = HFBackbone(BackboneConfig(kind="hf", hf_path=tiny_dir), gradient_checkpointing=ckpt).train()
        bb.encode(obs)[0].pow(2).mean().backward()
        grads.append({k: p.grad for k, p in bb.named_parameters()})
    assert all(torch.allclose(grads[0][k], grads[1][k], atol=1e-6) for k in grads[0])


def test_bfloat16_weights_give_float32_h_close_to_float32(tiny_dir, backbone):
    bb = HFBackbone(BackboneConfig(kind="hf", hf_path=tiny_dir), dtype="bfloat16")
    assert bb.vlm.dtype == torch.bfloat16
    obs = make_obs(2, 2)
    with torch.no_grad():
        h16, m16 = bb.encode(obs)
        h32, m32 = backbone.encode(obs)
    assert h16.dtype == torch.float32 and torch.equal(m16, m32)
    assert (h16 - h32)[m32].abs().mean() < 0.05  # RMS-normed outputs of O(1): bf16 rounding only


def test_freeze(tiny_dir):
    bb = HFBackbone(BackboneConfig(kind="hf", hf_path=tiny_dir, freeze=True)).train()
    assert not any(p.requires_grad for p in bb.parameters())
    assert not bb.vlm.training
    h, mask = bb.encode(make_obs(2, 1))
    assert not h.requires_grad and h.shape[:2] == mask.shape


@pytest.mark.parametrize("family", ["qwen2_5_vl", "qwen2_vl"])
def test_older_qwen_vl_families(tmp_path, family):
    bb = HFBackbone(BackboneConfig(kind="hf", hf_path=build_tiny_qwen_vl(tmp_path, family)))
    assert bb.vlm.config.model_type == family
    obs = make_obs(2, 2)
    h, mask = bb.encode(obs)
    assert h.shape == (*mask.shape, bb.width)
    assert (bb.inputs(obs)["input_ids"] == bb.image_token_id).sum().item() == 2 * 2 * TOKENS_PER_VIEW
    (h * mask.unsqueeze(-1)).pow(2).mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in bb.parameters())


def test_bad_directories_fail_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="hf_path"):
        HFBackbone(BackboneConfig(kind="hf", hf_path=str(tmp_path / "missing")))
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(ValueError, match="not supported"):
        HFBackbone(BackboneConfig(kind="hf", hf_path=str(tmp_path)))


# ---- the whole model with Qwen3-VL as the VLA backbone --------------------------------------------------


def full_model_batch(cfg, b: int = 2) -> Batch:
    g = torch.Generator().manual_seed(0)
    obs = make_obs(b, 2)
    obs = Observation(obs.images, obs.instruction, torch.randn(b, cfg.state_dim, generator=g))
    prior = WamPrior(latent=torch.randn(b, 32, cfg.steering.latent_dim, generator=g),
                     trajectory=torch.randn(b, 12, cfg.action_dim, generator=g))
    return Batch(obs, torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g), prior=prior)


def test_world_pilot_full_trains_on_qwen3vl(tiny_dir):
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("full", backbone={"kind": "hf", "hf_path": tiny_dir, "num_views": 2})
    torch.manual_seed(0)
    model = WorldPilot(cfg).train()
    assert model.backbone.width == 64  # d comes from the checkpoint, not BackboneConfig.width
    batch = full_model_batch(cfg)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    vlm_w = model.backbone.vlm.language_model.layers[0].mlp.up_proj.weight
    start = {k: p.detach().clone() for k, p in model.named_parameters()}
    # adaLN-Zero: the head's output layer opens at step 1, its gates at step 2, so H gets a gradient at step 3
    for step in range(3):
        loss, logs = model.compute_loss(batch)
        assert torch.isfinite(loss) and logs["loss"] == pytest.approx(loss.item())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    assert vlm_w.grad is not None and vlm_w.grad.abs().sum() > 0
    changed = {k for k, p in model.named_parameters() if not torch.equal(p, start[k])}
    assert "head.out.weight" in changed
    assert any(k.startswith("backbone.vlm.visual.") for k in changed)
    assert any(k.startswith("backbone.vlm.language_model.") for k in changed)
    actions = model.eval().sample_actions(batch.obs, batch.prior)
    assert actions.shape == (2, cfg.action_horizon, cfg.action_dim) and torch.isfinite(actions).all()


def test_policy_checkpoint_round_trip_keeps_the_fine_tuned_vlm(tiny_dir, tmp_path):
    from worldpilot.model.checkpoint import load_policy, save_policy
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("full", backbone={"kind": "hf", "hf_path": tiny_dir, "num_views": 2})
    model = WorldPilot(cfg)
    with torch.no_grad():  # stands in for fine-tuning: the checkpoint must carry the VLM's new weights
        model.backbone.vlm.language_model.norm.weight.mul_(1.5)
    save_policy(tmp_path / "ckpt", model, step=1, normalizer=None)
    loaded, meta, _ = load_policy(tmp_path / "ckpt")
    assert meta.model.backbone.hf_path == tiny_dir
    batch = full_model_batch(cfg)
    obs, prior = batch.obs, batch.prior
    with torch.no_grad():
        assert torch.equal(model.eval().backbone.encode(obs)[0], loaded.backbone.encode(obs)[0])
        noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
        assert torch.allclose(model.sample_actions(obs, prior, noise), loaded.sample_actions(obs, prior, noise))


def test_world_pilot_keeps_the_pretrained_vlm_weights(tiny_dir):
    from safetensors.torch import load_file

    from worldpilot.model.world_pilot import WorldPilot

    model = WorldPilot(make_config("full", backbone={"kind": "hf", "hf_path": tiny_dir, "num_views": 2}))
    saved = load_file(f"{tiny_dir}/model.safetensors")
    mine = model.backbone.vlm.state_dict()
    changed = [k for k in mine if not torch.equal(mine[k], saved[f"model.{k}"])]
    assert not changed, f"{len(changed)} pretrained tensors overwritten, e.g. {changed[:3]}"
