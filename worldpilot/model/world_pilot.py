"""World Pilot (paper Figure 2), in data-flow order: encode, steer latents, build the prior token, integrate the flow.

    H, mask = backbone(O, l)                       # semantic pathway         (B, L, d)
    H̄ = H + CrossAttn(H, f_dyn(Z) + rho_fut)       # Latent Steering          (B, L, d)
    s = f_act(Align_K(Ã))                          # Action Steering          (B, 1, d)
    Â = g_theta(X_tau, tau, [u ; s ; Q] | H̄)        # flow-matching DiT head   (B, K, A)

Every ablation preset (config.PRESETS) is a switch in this one class. The WAM is not part of it: the model takes
a WamPrior, from the prior cache in training and from the frozen WAM that `Policy` holds at inference, so its
parameters and state dict are theta alone.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn as nn

from worldpilot.config import ModelConfig
from worldpilot.model.action_head import ActionHead
from worldpilot.model.action_steering import ActionSteering, align_k
from worldpilot.model.backbone import FiLMConvBlock, build_backbone
from worldpilot.model.flow_matching import FlowMatching
from worldpilot.model.latent_steering import LatentSteering
from worldpilot.types import Batch, Observation, WamPrior


class WorldPilot(nn.Module):
    def __init__(self, cfg: ModelConfig, backbone: nn.Module | None = None):
        """`backbone`: an already built backbone (with `.width`) in place of `build_backbone(cfg.backbone)`, e.g. a
        VLM built from its config alone on the meta device (`worldpilot plan`)."""
        super().__init__()
        self.cfg = cfg
        self.flow = FlowMatching(cfg.flow)
        if cfg.wam_only:  # Cosmos Policy analogue: executes Align_K(Ã); nothing to learn
            return
        st = cfg.steering
        self.backbone = build_backbone(cfg.backbone, cfg.state_dim) if backbone is None else backbone
        d = self.backbone.width
        self.latent_steering = None
        if st.latent != "off":
            in_dim = st.latent_dim if st.latent == "latent" else d  # decoded images arrive as backbone tokens
            self.latent_steering = LatentSteering(in_dim, d, st.heads, st.latent_proj, st.latent_positions,
                                                  st.latent_residual)
        self.action_steering = None
        if st.action in ("token", "per-step", "raw"):
            self.action_steering = ActionSteering(st.action, cfg.action_horizon, cfg.action_dim, cfg.head.width,
                                                  st.trajectory_rate, st.trajectory_steps)
        self.head = ActionHead(cfg.head, cfg.action_dim, cfg.action_horizon, cfg.state_dim, d)
        # a reused prior's age (decisions since the WAM ran), added to the prior's tokens; zero-init: a fresh
        # prior is read as the paper reads it
        self.gate = None  # uncertainty -> (g_latent, g_action) in (0, 1)
        if st.uncertainty_gate:
            self.gate = nn.Sequential(nn.Linear(2, 32), nn.SiLU(), nn.Linear(32, 2))
        self.age_dyn = self.age_act = None
        if st.max_prior_age and self.latent_steering is not None:
            self.age_dyn = nn.Embedding(st.max_prior_age, d)
        if st.max_prior_age and self.action_steering is not None:
            self.age_act = nn.Embedding(st.max_prior_age, cfg.head.width)
        self.initialize_weights()

    def initialize_weights(self):
        # 1. every linear layer: Xavier-uniform weights, zero bias (DiT) -- but never a pretrained VLM's
        pretrained = "backbone." if self.cfg.backbone.kind == "hf" else None
        for name, m in self.named_modules():
            if pretrained and name.startswith(pretrained):
                continue
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        # 2. FiLM starts as the identity (gamma = beta = 0): a random FiLM drowns the image in text-driven
        #    biases, and the policy then learns to ignore the image (measured: H independent of the frames)
        for m in self.modules():
            if isinstance(m, FiLMConvBlock):
                nn.init.zeros_(m.film.weight)
                nn.init.zeros_(m.film.bias)
        # 3. learned tokens: small normal
        for p in (self.head.queries, self.head.state_null):
            if p is not None:
                nn.init.normal_(p, std=0.02)
        # 4. adaLN-Zero: every block starts as the identity; the output layer predicts 0
        for block in self.head.blocks:
            nn.init.zeros_(block.ada[-1].weight)
            nn.init.zeros_(block.ada[-1].bias)
        nn.init.zeros_(self.head.final_ada[-1].weight)
        nn.init.zeros_(self.head.final_ada[-1].bias)
        nn.init.zeros_(self.head.out.weight)
        nn.init.zeros_(self.head.out.bias)
        # 5. Latent Steering starts as the identity (H̄ = H) and learns how much of the prior to let in
        if self.latent_steering is not None:
            nn.init.zeros_(self.latent_steering.cross_attn.out_proj.weight)
            nn.init.zeros_(self.latent_steering.cross_attn.out_proj.bias)
            nn.init.normal_(self.latent_steering.rho_fut, std=0.02)
            nn.init.normal_(self.latent_steering.null, std=0.02)
        if self.action_steering is not None:
            nn.init.normal_(self.action_steering.null, std=0.02)
        for emb in (self.age_dyn, self.age_act):
            if emb is not None:
                nn.init.zeros_(emb.weight)
        if self.gate is not None:  # starts open (sigmoid(4) = 0.98) and independent of the uncertainty
            nn.init.zeros_(self.gate[-1].weight)
            nn.init.constant_(self.gate[-1].bias, 4.0)

    def load_encoder(self, state_dict: dict[str, torch.Tensor]) -> WorldPilot:
        """Start the tiny backbone from a grounded encoder (`worldpilot pretrain-encoder`)."""
        if self.cfg.backbone.kind != "tiny":
            raise ValueError("load_encoder: only the tiny backbone has a pretrainable grounded encoder")
        self.backbone.encoder.load_state_dict(state_dict)
        return self

    # ---- the forward pass, in data-flow order -----------------------------------------------------
    def _drop_mask(self, batch: int, device) -> torch.Tensor | None:
        """Per-sample condition dropout, training only: True = replace the prior by the null embedding."""
        p = self.cfg.steering.dropout
        if not self.training or p == 0.0:
            return None
        return torch.rand(batch, device=device) < p

    @property
    def _removes(self) -> bool:
        """dropout_mode "per-batch" (the release's): a dropped or missing prior is removed, not replaced by nulls."""
        return self.cfg.steering.dropout_mode == "per-batch"

    def _batch_drop(self, batch: int, device) -> torch.Tensor | None:
        """dropout_mode "per-batch": one draw for the whole batch, (B,) all True or all False; under torch.distributed
        rank 0's draw is broadcast, so every rank drops together (one draw per global batch, as the release)."""
        p = self.cfg.steering.dropout
        if not self.training or p == 0.0:
            return None
        flag = (torch.rand(1, device=device) < p).to(torch.int32)
        if dist.is_available() and dist.is_initialized():
            dist.broadcast(flag, src=0)
        return flag.bool().expand(batch)

    def _drop_masks(self, batch: int, device) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(latent mask, action mask): drawn apart, or with dropout_mode "joint" one draw for both, or with
        "per-batch" one draw for both and the whole batch."""
        if self._removes:
            drop = self._batch_drop(batch, device)
            takes_traj = self.action_steering is not None or self.cfg.steering.action == "flow-init"
            return (drop if self.latent_steering is not None else None), (drop if takes_traj else None)
        lat = act = None  # drawn only for the pathways that exist, in data-flow order (latent first)
        if self.latent_steering is not None:
            lat = self._drop_mask(batch, device)
        joint = self.cfg.steering.dropout_mode == "joint" and lat is not None
        if self.action_steering is not None:
            act = lat if joint else self._drop_mask(batch, device)
        elif joint and self.cfg.steering.action == "flow-init":  # its trajectory enters through the flow's start
            act = lat
        return lat, act

    def steer_latents(self, h: torch.Tensor, obs: Observation, prior: WamPrior,
                      drop: torch.Tensor | None = None) -> torch.Tensor:
        """Latent Steering: H (B, L, d) -> H̄ (B, L, d); identity when the pathway is off. `drop`: the dropout mask
        (B,) bool from `_drop_masks`; None draws one here (none at test time, so nothing is drawn twice)."""
        if self.latent_steering is None:
            return h
        b = h.shape[0]
        ls, kv_mask = self.latent_steering, None
        if self._removes:  # the release: a dropped or missing prior leaves H as it is
            drop = self._batch_drop(b, h.device) if drop is None else drop
            source = prior.latent if self.cfg.steering.latent == "latent" else prior.image
            if source is None or (drop is not None and bool(drop[0])):
                return h
        if self.cfg.steering.latent == "latent" and prior.latent is not None:
            d = ls.dynamics_tokens(prior.latent.to(h.dtype))  # (B, Nz, d)
        elif self.cfg.steering.latent == "decoded-image" and prior.image is not None:
            # the decoded future image goes through the same VLA encoder as the live view; an encoder that reads
            # the hand's pose gets the current one (the future image's own pose is not observed)
            future = Observation(prior.image, obs.instruction, None, proprio=obs.proprio)
            tokens, kv_mask = self.backbone.encode(future)  # (B, L', d)
            d = ls.dynamics_tokens(tokens)
        else:
            d = ls.null_tokens(b)  # no prior at all: the learned null, as a dropped prior
        if self.age_dyn is not None and (prior.latent is not None or prior.image is not None):
            d = d + self._age(self.age_dyn, prior, b, h.device)[:, None]
        out = ls(h, d, self._drop_mask(b, h.device) if drop is None else drop, kv_mask)  # (B, L, d)
        g = self.gates(prior)
        return out if g is None else h + g[:, :1, None] * (out - h)

    def gates(self, prior: WamPrior) -> torch.Tensor | None:
        """(B, 2) = (g_latent, g_action) in (0, 1) from the WAM's uncertainty; None without a gate or an uncertainty
        (a prior without one passes ungated)."""
        if self.gate is None or prior.uncertainty is None:
            return None
        return torch.sigmoid(self.gate(torch.log(prior.uncertainty.float() + 1e-3)))

    def _age(self, emb: nn.Embedding, prior: WamPrior, batch: int, device) -> torch.Tensor:
        """(B, width) embedding of each prior's age in decisions (None: fresh), clamped to the trained range."""
        age = torch.zeros(batch, dtype=torch.long, device=device) if prior.age is None else prior.age.to(device)
        return emb(age.long().clamp(0, emb.num_embeddings - 1))

    def prior_tokens(self, prior: WamPrior, batch: int, drop: torch.Tensor | None = None) -> torch.Tensor | None:
        """Action Steering: Ã (B, Tw, Aw) -> s (B, 1, d) (or K tokens for per-step / raw); None when off. `drop`: the
        dropout mask from `_drop_masks`; None draws one here."""
        if self.action_steering is None:
            return None
        if drop is None:
            draw = self._batch_drop if self._removes else self._drop_mask
            drop = draw(batch, self.head.queries.device)
        if self._removes and (prior.trajectory is None or (drop is not None and bool(drop[0]))):
            return None  # the release: no token s at all
        s = self.action_steering(prior.trajectory, prior.trajectory_mask, batch, drop)
        if self.age_act is not None and prior.trajectory is not None:
            s = s + self._age(self.age_act, prior, batch, s.device)[:, None]
        g = self.gates(prior)
        if g is not None:  # an unsure WAM's trajectory counts less: s blends toward the learned null
            s = g[:, 1:, None] * s + (1 - g[:, 1:, None]) * self.action_steering.null
        return s

    def context(self, obs: Observation, prior: WamPrior, encoded: tuple[torch.Tensor, torch.Tensor] | None = None,
                drops: tuple[torch.Tensor | None, torch.Tensor | None] | None = None):
        """Everything that does not change across flow steps: H̄, its mask and the head's prefix [u ; s ; Q].
        `encoded`: the backbone's (H, mask) of `obs` when the caller has them already (`Policy`'s feature trigger);
        `drops`: the (latent, action) dropout masks of `_drop_masks`, drawn here when None."""
        h, mask = self.backbone.encode(obs) if encoded is None else encoded  # (B, L, d)
        drop_lat, drop_act = self._drop_masks(obs.batch_size, h.device) if drops is None else drops
        h = self.steer_latents(h, obs, prior, drop_lat)  # (B, L, d)
        s = self.prior_tokens(prior, obs.batch_size, drop_act)  # (B, 1, d) or None
        drop_state = None
        if self.training and self.cfg.head.state_dropout > 0 and obs.state is not None:
            drop_state = torch.rand(obs.batch_size, device=h.device) < self.cfg.head.state_dropout
        prefix = self.head.prefix(obs.state, s, obs.batch_size, drop_state)  # (B, P, d)
        return h, mask, prefix

    def compute_loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        if self.cfg.wam_only:
            raise RuntimeError("compute_loss: the wam-only preset has no trainable policy (it executes Align_K(Ã))")
        encoded = self.backbone.encode(batch.obs)  # (B, L, d), then the masks: the draws keep their order
        drops = self._drop_masks(batch.obs.batch_size, encoded[0].device)
        h, mask, prefix = self.context(batch.obs, batch.prior, encoded, drops)
        a_star, a_mask, prior, drop_act = batch.actions, batch.action_mask, batch.prior, drops[1]  # A* (B, K, A)
        if self.cfg.flow.tau_draws > 1:  # R flow times per sample over one backbone pass: the head sees B * R rows
            h, mask, prefix, a_star, a_mask, prior, drop_act = self._repeat_draws(
                self.cfg.flow.tau_draws, h, mask, prefix, a_star, a_mask, prior, drop_act)
        tau = self.flow.sample_tau(a_star.shape[0], a_star.device)  # (B,)
        eps = torch.randn_like(a_star)
        x_tau = self.flow.interpolate(a_star, self.flow_source(eps, prior, drop_act), tau)  # (B, K, A)
        a_hat = self.head(x_tau, tau, prefix, h, mask)  # (B, K, A) clean-action prediction
        loss = self.flow.loss(a_hat, a_star, tau, a_mask, self._lead_weights(a_star))
        with torch.no_grad():
            m = a_mask.unsqueeze(-1).to(a_hat.dtype)
            mse = ((a_hat - a_star).pow(2) * m).sum() / (m.sum() * a_hat.shape[-1]).clamp_min(1)
        return loss, {"loss": loss.item(), "action_mse": mse.item(), "tau_mean": tau.mean().item()}

    @staticmethod
    def _repeat_draws(r: int, h, mask, prefix, a_star, a_mask, prior: WamPrior, drop_act):
        """FlowConfig.tau_draws = r: everything the head and the flow's source read, repeated r times along the batch
        (row i * B + j is sample j), so each sample gets r independent (tau, eps) draws."""
        rep = lambda t: None if t is None else t.repeat(r, *([1] * (t.ndim - 1)))  # noqa: E731
        src = WamPrior(trajectory=rep(prior.trajectory), trajectory_mask=rep(prior.trajectory_mask))  # flow-init's
        return rep(h), rep(mask), rep(prefix), rep(a_star), rep(a_mask), src, rep(drop_act)

    def _lead_weights(self, a_star: torch.Tensor) -> torch.Tensor | None:
        """HeadConfig.lead_weight on the chunk's first lead_steps positions, mean 1 over the chunk; None if 1."""
        hc, k = self.cfg.head, a_star.shape[1]
        if hc.lead_weight == 1.0 or hc.lead_steps >= k:
            return None
        w = torch.ones(k, device=a_star.device)
        w[: hc.lead_steps] = hc.lead_weight
        return w / w.mean()

    @torch.no_grad()
    def sample_actions(self, obs: Observation, prior: WamPrior | None = None, noise: torch.Tensor | None = None,
                       num_steps: int | None = None,
                       encoded: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Integrate the flow from noise (tau = 0) to a clean chunk (tau = 1): (B, K, A), normalized units.
        `encoded`: the backbone's (H, mask) of `obs`, if already computed (`context`)."""
        prior = prior or WamPrior()
        cfg, b = self.cfg, obs.batch_size
        if cfg.wam_only:
            if prior.trajectory is None:
                raise ValueError("sample_actions: the wam-only preset needs WamPrior.trajectory")
            return align_k(prior.trajectory, cfg.action_horizon, cfg.action_dim, prior.trajectory_mask,
                           cfg.steering.trajectory_rate, cfg.steering.trajectory_steps)[0]
        h, mask, prefix = self.context(obs, prior, encoded)
        shape = (b, cfg.action_horizon, cfg.action_dim)
        x0 = noise if noise is not None else torch.randn(shape, device=h.device, dtype=h.dtype)
        if tuple(x0.shape) != shape:
            raise ValueError(f"sample_actions: noise must have shape {shape}, found {tuple(x0.shape)}")
        steps = num_steps or cfg.flow.num_steps
        # on the inference fast path (`Policy`), what every Euler step shares is computed once: the same values
        shared = self.head.step_context(h, mask, x0, prefix) if self.head.inference_cache is not None else None
        return self.flow.euler(lambda x, tau: self.head(x, tau, prefix, h, mask, shared), self.flow_source(x0, prior),
                               steps)

    def flow_source(self, eps: torch.Tensor, prior: WamPrior, drop: torch.Tensor | None = None) -> torch.Tensor:
        """Where the flow starts (tau = 0), in training and in sampling alike: the noise `eps` (B, K, A), or for
        `flow-init` the WAM's trajectory blended with it, b * Align_K(Ã) + (1 - b) * eps with b =
        SteeringConfig.flow_init_tau, so the head learns to carry the WAM's chunk to the expert's (the paper's
        "flow-matching initialization from Ã"). A sample whose trajectory is dropped (condition dropout, training
        only; `drop`: the action mask of `_drop_masks`, which with dropout_mode "joint" is the latent's, else drawn
        here) or absent starts from the noise alone, so the policy also acts without a WAM."""
        cfg = self.cfg
        if cfg.steering.action != "flow-init" or prior.trajectory is None:
            return eps
        aligned, _ = align_k(prior.trajectory, cfg.action_horizon, cfg.action_dim, prior.trajectory_mask,
                             cfg.steering.trajectory_rate, cfg.steering.trajectory_steps)
        b = cfg.steering.flow_init_tau
        src = b * aligned.to(eps.dtype) + (1 - b) * eps
        if drop is None:
            drop = (self._batch_drop if self._removes else self._drop_mask)(eps.shape[0], eps.device)
        return src if drop is None else torch.where(drop[:, None, None], eps, src)
