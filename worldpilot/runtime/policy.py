"""The policy wrapper: numpy observation dicts in, unnormalized action chunks out (openpi's `Policy` layer).

It owns the normalization statistics and the frozen WAM, which runs online at every decision step
(paper section 3.4), and times the two separately. Its `plan` (a `worldpilot.runtime.prior_plan.PriorPlan`) can
change that: `PriorPlan(every=m)` (or a `trigger`) reuses each stream's last prior for up to m decisions
(`worldpilot.runtime.prior_reuse`; `streams=` names each sample's robot, env or episode), re-querying early on a
change of the robot state (`trigger`) or of the VLA's own features (`feature_trigger`); `stop_step=k` runs only the
WAM's first k denoising steps. Chunk-to-step execution is not here: see `worldpilot.runtime.broker.ActionChunkBroker`.

    obs_dict = {"agentview": (H, W, 3) uint8, "wrist": (H, W, 3) uint8, "state": (S,) float32, "instruction": str}
    Policy.infer(obs_dict) -> {"actions": (K, A) float32, "timing": {"wam_ms", "vla_ms", "total_ms"},
                               "prior": {"queried": whether the WAM ran for it, "age": decisions since its prior}}
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

import worldpilot
from worldpilot.data.normalize import ACTION_KEY, STATE_KEY, Normalizer, normalize_prior
from worldpilot.errors import UserError
from worldpilot.model.checkpoint import EXTRA_DEFAULTS, CheckpointRecord, checkpoint_dir, load_policy
from worldpilot.model.layers import clear_inference_caches, enable_fast_inference
from worldpilot.runtime.prior_plan import PriorPlan
from worldpilot.runtime.prior_reuse import AsyncPriors, PriorReuse, select_observation, select_prior
from worldpilot.types import Observation, WamPrior
from worldpilot.wam.uncertainty import with_uncertainty


def pooled_features(h: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """The VLA's features of a decision for the feature trigger: H (B, L, d) averaged over its valid tokens."""
    if mask is None:
        return h.float().mean(1)
    m = mask.to(h.device, torch.float32).unsqueeze(-1)
    return (h.float() * m).sum(1) / m.sum(1).clamp_min(1.0)


class DeviceError(UserError, ValueError):
    """A --device this machine cannot run on."""


def resolve_device(text: str, flag: str = "--device") -> str:
    """`text` as a torch device string: "auto" is cuda when there is one, else cpu; a device this machine lacks
    (cuda without a GPU, cuda:3 on two) is refused, naming `flag`."""
    text = (text or "cpu").strip()
    if text == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise DeviceError(f"{flag}: expected cpu, cuda, cuda:N, mps or auto, found {text!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"{flag} {text}: this machine has no CUDA device (torch {torch.__version__} sees "
                              "none); use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DeviceError(f"{flag} {text}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                              f"numbered from 0")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise DeviceError(f"{flag} {text}: MPS is not available here; use --device cpu")
    return str(dev)


class ObservationError(UserError, ValueError):
    """A bad observation dict; `field` names the offending key."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class PolicyOptions:
    """How a loaded policy runs: what its checkpoint records (`recorded`: the cameras and image size it was trained
    on, the WAM's schedule its priors were made with, the uncertainty draws it reads, `run_with`: how it is meant to
    run, which fills the plan's unset reuse interval and whose replan interval goes out in `metadata` for a client's
    chunk broker), and the caller's choices: the prior `plan`, the sampler `seed`, the `device`."""

    plan: PriorPlan = field(default_factory=PriorPlan)
    camera_names: tuple[str, ...] = EXTRA_DEFAULTS["camera_names"]
    image_size: int = EXTRA_DEFAULTS["image_size"]
    wam_steps: int = EXTRA_DEFAULTS["wam_steps"]
    latent_step: int = EXTRA_DEFAULTS["latent_step"]
    seed: int = 0
    device: str = "cpu"
    checkpoint: str | None = None  # the directory it was loaded from (None: built in memory)
    uncertainty_draws: int = EXTRA_DEFAULTS["uncertainty_draws"]
    run_with: dict = field(default_factory=dict)
    # the inference fast path (model/layers.py): what a decision shares with the last ones computed once (the
    # instruction's encoding, the head's flow-time terms and, across Euler steps, its cross-attention's keys), the
    # fine map summed without up-sampling, and no autograd bookkeeping (torch.inference_mode): the same actions bit
    # for bit; False runs every op as training does (tests/test_eval_fast_path.py)
    fast_inference: bool = True

    @classmethod
    def recorded(cls, record: CheckpointRecord, checkpoint: str | None = None, **choices) -> PolicyOptions:
        """The options a checkpoint's record says, with the caller's `choices` (plan, seed, device)."""
        return cls(camera_names=record.camera_names, image_size=record.image_size, wam_steps=record.wam_steps,
                   latent_step=record.latent_step, checkpoint=checkpoint, uncertainty_draws=record.uncertainty_draws,
                   run_with=record.run_with, **choices)


class Policy:
    """A checkpoint loaded for inference: a `BatchPolicy` (runtime/interface.py) that runs the frozen WAM online
    (when its preset reads priors) as `options.plan` says, and the model on its prior; `options` (PolicyOptions)
    says how it runs."""

    def __init__(self, model, normalizer: Normalizer | None, wam=None, options: PolicyOptions | None = None):
        cfg = model.cfg
        options = PolicyOptions() if options is None else options
        self.options = options
        self.run_with = dict(options.run_with or {})
        plan = options.plan.resolved(self.run_with)
        if normalizer is None or ACTION_KEY not in normalizer:
            raise ValueError(f"Policy: the checkpoint has no normalization statistics for {ACTION_KEY!r}")
        if cfg.state_dim and STATE_KEY not in normalizer:
            raise ValueError(f"Policy: the model takes a state of width {cfg.state_dim} but the checkpoint has no "
                             f"statistics for {STATE_KEY!r}")
        needs_wam = cfg.needs_prior
        if needs_wam and wam is None:
            raise ValueError(f"Policy: preset {cfg.preset!r} needs a WAM (pass wam=, or --wam DIR)")
        device = options.device
        self.model = model.eval().to(device)
        # the WAM is W_phi, not part of the policy network: frozen here, its prior handed to the model
        self.wam = None if wam is None else wam.to(device).eval().requires_grad_(False)
        self.fast_inference = bool(options.fast_inference)
        for module in (self.model, self.wam):
            if isinstance(module, torch.nn.Module):
                enable_fast_inference(module, self.fast_inference)
        self.normalizer, self.device = normalizer, device
        self.camera_names, self.image_size = tuple(options.camera_names), int(options.image_size)
        self.wam_steps, self.latent_step, self.seed = options.wam_steps, options.latent_step, options.seed
        self.checkpoint = options.checkpoint
        self.plan = plan
        if plan.stop_step is not None and plan.stop_step > self.wam_steps:
            raise ValueError(f"wam_stop_step: the WAM runs {self.wam_steps} denoising steps; expected "
                             f"1..{self.wam_steps}, found {plan.stop_step}")
        self.reuse = PriorReuse(self.plan.every, self.plan.trigger, self.plan.feature_trigger)
        self.async_priors = AsyncPriors(self.prior_for) if self.plan.asynchronous and self.wam is not None else None
        self._overlap_pool = None
        if self.plan.overlap and self.wam is not None and not cfg.wam_only:
            from concurrent.futures import ThreadPoolExecutor

            self._overlap_pool = ThreadPoolExecutor(1, thread_name_prefix="worldpilot-wam-overlap")
        # an uncertainty-gated policy gets the WAM's spread over as many draws as it was trained with
        self.uncertainty_draws = int(options.uncertainty_draws) if cfg.steering.uncertainty_gate else 0
        if cfg.steering.uncertainty_gate and self.wam is not None and self.uncertainty_draws < 1:
            raise ValueError("Policy: the checkpoint is uncertainty-gated but names no uncertainty_draws (>= 1)")
        self.reset()

    @classmethod
    def from_checkpoint(cls, directory: str | Path, wam: str | Path | None = None, *,
                        plan: PriorPlan = PriorPlan(), device: str = "cpu", seed: int = 0,
                        wam_dir: str | Path | None = None) -> Policy:
        """The policy of a RUN (or RUN/checkpoint) directory; its WAM from `wam` (a WAM directory, ws://HOST:PORT or
        a cosmos-bridge:// address), else the one it was trained with (the checkpoint records it). `wam_dir`:
        `wam`'s former name, still taken for one release."""
        directory = checkpoint_dir(directory)
        model, record, normalizer = load_policy(directory)
        ref = wam or wam_dir or record.wam
        model_wam = None
        if ref and model.cfg.needs_prior:
            from worldpilot.wam.tiny_wam import load_wam

            model_wam = load_wam(ref)
        return cls(model, normalizer, model_wam,
                   PolicyOptions.recorded(record, str(directory), plan=plan, seed=seed, device=device))

    @property
    def metadata(self) -> dict:
        cfg = self.model.cfg
        return {"action_horizon": cfg.action_horizon, "action_dim": cfg.action_dim,
                "camera_names": list(self.camera_names), "image_size": [self.image_size, self.image_size],
                "state_dim": cfg.state_dim, "preset": cfg.preset, "version": worldpilot.__version__,
                **({"replan_every": self.run_with["replan_every"]} if "replan_every" in self.run_with else {}),
                **({"prior_reuse": self.reuse.settings} if self.reuse.active and self.wam is not None else {}),
                **({"prior_async": True} if self.async_priors is not None else {}),
                **({"wam_stop_step": self.plan.stop_step} if self.plan.stop_step is not None and self.wam is not None
                   else {})}

    def reset(self) -> None:
        """Start of an episode: re-seed the sampler noise so a rollout is reproducible from its seed, and forget
        every stream's held prior."""
        self._gen = torch.Generator().manual_seed(self.seed)
        self.reuse.reset()
        for module in (self.model, getattr(self, "wam", None)):
            if isinstance(module, torch.nn.Module):
                clear_inference_caches(module)
        if getattr(self, "async_priors", None) is not None:
            self.async_priors.reset()

    def forget_stream(self, stream: str) -> None:
        """A stream ended (a server connection closed): drop its held prior."""
        self.reuse.reset(stream)
        if self.async_priors is not None:
            self.async_priors.reset(stream)

    # ---- input checking ---------------------------------------------------------------------------
    def _check(self, obs: dict) -> None:
        if not isinstance(obs, dict):
            raise ObservationError("observation", f"expected a dict, found {type(obs).__name__}")
        side = self.image_size
        for cam in self.camera_names:
            if cam not in obs:
                raise ObservationError(cam, f"missing camera image (expected cameras {list(self.camera_names)})")
            img = obs[cam]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
                raise ObservationError(cam, f"expected a uint8 array, found {getattr(img, 'dtype', type(img))}")
            if img.shape != (side, side, 3):
                raise ObservationError(cam, f"expected shape {(side, side, 3)}, found {img.shape}")
        s = self.model.cfg.state_dim
        if s:
            st = obs.get("state")
            if st is None:
                raise ObservationError("state", f"missing (expected float32 of shape ({s},))")
            st = np.asarray(st)
            if st.shape != (s,) or not np.issubdtype(st.dtype, np.floating):
                raise ObservationError("state", f"expected float of shape ({s},), found {st.dtype} {st.shape}")
            if not np.isfinite(st).all():
                raise ObservationError("state", "contains NaN or Inf")
        text = obs.get("instruction", obs.get("prompt"))
        if not isinstance(text, str):
            raise ObservationError("instruction", f"expected a string, found {type(text).__name__}")

    def to_observations(self, obs_list: list[dict]) -> tuple[Observation, Observation]:
        """-> (the policy's observation, state normalized with its statistics; the WAM's, state in raw units:
        the WAM normalizes with its own statistics)."""
        for o in obs_list:
            self._check(o)
        images = torch.from_numpy(np.stack([np.stack([o[c] for c in self.camera_names]) for o in obs_list]))
        text = [o.get("instruction", o.get("prompt")) for o in obs_list]
        raw = state = None
        if self.model.cfg.state_dim:
            raw = np.stack([np.asarray(o["state"], dtype=np.float32) for o in obs_list])
            state = torch.from_numpy(self.normalizer.normalize(STATE_KEY, raw))
            raw = torch.from_numpy(raw)
        return (Observation(images, text, state, proprio=raw).to(self.device),
                Observation(images, text, raw).to(self.device))

    # ---- the decision step ------------------------------------------------------------------------
    def prior_for(self, obs: Observation, seeds: list[int] | None = None) -> WamPrior:
        """Run the frozen WAM online (obs: the raw-state observation) and bring its trajectory into the
        policy's normalized action units. `seeds` (one per sample) make each sample's WAM noise its own,
        whatever else shares the batch; without them the noise comes from the policy's generator."""
        if self.wam is None:
            return WamPrior()
        cfg = self.model.cfg
        n = self.wam.noise_dim()
        if seeds is not None:
            noise = torch.stack([torch.randn(n, generator=torch.Generator().manual_seed(int(s))) for s in seeds])
        else:  # the draw TinyWAM.predict makes from a generator, made here so the uncertainty can use the rows
            noise = torch.randn(len(obs.instruction), n, generator=self._gen)
        with torch.no_grad():
            prior = self.wam.predict(obs, steps=self.wam_steps, latent_step=self.latent_step, noise=noise,
                                     stop_step=self.plan.stop_step)
        prior = with_uncertainty(self.wam, obs, prior, noise, self.uncertainty_draws, self.wam_steps,
                                 self.latent_step, self.plan.stop_step)
        prior = normalize_prior(prior, self.normalizer, cfg.action_dim,
                                decode=self.wam.decode if cfg.needs_image else None)
        return prior.without(self.plan.drop)  # `--drop-prior`: the learned null in their place

    def _prior(self, wam_obs: Observation, state, seeds, streams,
               features: torch.Tensor | None = None) -> tuple[WamPrior, list[bool], list[int]]:
        """The batch's prior, which samples queried the WAM for it, and each one's age in decisions (`features`:
        the VLA's pooled features (B, d), for the feature trigger)."""
        b = len(wam_obs.instruction)
        if self.wam is None:
            return WamPrior(), [False] * b, [0] * b
        if self.async_priors is not None:  # seeds: infer_batch always derives them here (no shared generator)
            return self.async_priors.prior(list(streams or ["default"] * b), wam_obs, seeds)
        if not self.reuse.active:
            return self.prior_for(wam_obs, seeds), [True] * b, [0] * b
        if streams is None:
            if b != 1:
                raise ValueError(f"streams: reusing WAM priors (prior_every={self.reuse.every}) needs one stream id "
                                 f"per observation (its robot, env slot or episode); found none for a batch of {b}")
            streams = ["default"]
        if len(streams) != b:
            raise ValueError(f"streams: expected one id per observation ({b}), found {len(streams)}")
        need = self.reuse.need(list(streams), state, features)
        idx = [i for i, n in enumerate(need) if n]
        if idx:
            sub = select_observation(wam_obs, idx) if len(idx) < b else wam_obs
            fresh = self.prior_for(sub, None if seeds is None else [seeds[i] for i in idx])
            for j, i in enumerate(idx):
                self.reuse.store(streams[i], select_prior(fresh, [j]), None if state is None else state[i],
                                 None if features is None else features[i])
        prior, ages = self.reuse.take(list(streams))
        return prior, need, ages

    def infer_batch(self, obs_list: list[dict], noise: np.ndarray | None = None,
                    streams: list[str] | None = None) -> list[dict]:
        """One chunk per observation. `streams` (one id per observation: its robot, env slot or episode) lets a
        reusing policy (prior_every > 1) keep each stream's prior apart; a new id starts with a fresh prior."""
        # the fast path runs the decision under torch.inference_mode (no autograd bookkeeping: the same values as
        # under no_grad, ~10 % less time on the demo's CPU); its tensors stay inside (out: numpy). Not prior_for,
        # whose priors a caller may train on
        with torch.inference_mode() if self.fast_inference else torch.no_grad():
            return self._infer_batch(obs_list, noise, streams)

    def _infer_batch(self, obs_list: list[dict], noise: np.ndarray | None, streams: list[str] | None) -> list[dict]:
        t0 = time.perf_counter()
        obs, wam_obs = self.to_observations(obs_list)
        cfg = self.model.cfg
        shape = (len(obs_list), cfg.action_horizon, cfg.action_dim)
        seeds = None
        if noise is None:
            x0 = torch.randn(shape, generator=self._gen)
        else:
            noise = np.asarray(noise, dtype=np.float32).reshape(shape)
            x0 = torch.from_numpy(noise.copy())
            # caller-chosen noise fixes the WAM's noise too, per sample, so a sample's prior does not depend
            # on what shares its batch (parallel evaluation, a batching server)
            seeds = [zlib.crc32(x.tobytes()) for x in noise]
        if seeds is None and self.async_priors is not None:  # the WAM's thread must not share the generator
            seeds = [zlib.crc32(x.numpy().tobytes()) for x in x0]
        encoded = features = None
        if self.reuse.feature_trigger is not None and self.wam is not None and not cfg.wam_only:
            with torch.no_grad():  # the VLA's features decide whether the WAM runs; the head then reuses them
                encoded = self.model.backbone.encode(obs)
            features = pooled_features(*encoded)
        t_enc = time.perf_counter()
        if self._overlap_pool is not None and encoded is None:
            # the WAM on its own thread (under this thread's grad mode: modes are per thread) while the policy's
            # encoder reads the frames here; the same values as in turn, the wall time the longer of the two
            inference = torch.is_inference_mode_enabled()

            def wam_side():
                with torch.inference_mode() if inference else torch.no_grad():
                    t = time.perf_counter()
                    return self._prior(wam_obs, obs.state, seeds, streams, features), time.perf_counter() - t

            future = self._overlap_pool.submit(wam_side)
            encoded = self.model.backbone.encode(obs)
            (prior, queried, ages), wam_s = future.result()
            t_enc = time.perf_counter() - wam_s  # wam_ms: the WAM's own time on its thread
        else:
            prior, queried, ages = self._prior(wam_obs, obs.state, seeds, streams, features)
        if self.plan.oracle:
            prior = self._oracle_prior(prior, obs_list)
        t1 = time.perf_counter()
        actions = self.model.sample_actions(obs, prior, noise=x0.to(self.device), encoded=encoded)  # (B, K, A)
        actions = self.normalizer.unnormalize(ACTION_KEY, actions.float().cpu()).numpy()
        t2 = time.perf_counter()
        timing = {"wam_ms": 1e3 * (t1 - t_enc), "vla_ms": 1e3 * (t2 - t1 + t_enc - t0), "total_ms": 1e3 * (t2 - t0),
                  "batch_size": len(obs_list)}
        return [{"actions": a.astype(np.float32), "timing": dict(timing), "prior": {"queried": q, "age": age}}
                for a, q, age in zip(actions, queried, ages, strict=True)]

    def _oracle_prior(self, prior: WamPrior, obs_list: list[dict]) -> WamPrior:
        """`--oracle-prior`: Ã is each observation's "oracle_trajectory" (the expert's next actions, raw units)."""
        rows = [o.get("oracle_trajectory") for o in obs_list]
        if any(r is None for r in rows):
            raise ObservationError("oracle_trajectory", "missing: an oracle-prior policy needs the expert's next "
                                   "actions (T, A) in every observation (eval --oracle-prior adds them)")
        traj = self.normalizer.normalize(ACTION_KEY, np.stack([np.asarray(r, np.float32) for r in rows]))
        return replace(prior, trajectory=torch.from_numpy(traj).to(self.device), trajectory_mask=None)

    def infer(self, obs: dict, noise: np.ndarray | None = None, stream: str | None = None) -> dict:
        return self.infer_batch([obs], noise, None if stream is None else [stream])[0]
