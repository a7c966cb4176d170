"""Training batches: dataset samples joined with WAM priors, so the WAM never runs in the training loop.

The prior comes from a `CachedPriors` source (the on-disk prior cache, the default) or an `OnlineWam`
source (`--online-wam`, for comparison); both return the same WamPrior for the same sample. Batches are
drawn per step from a generator seeded by (seed, step, rank), so a resumed run sees the batches the
killed one would have, and each rank reads its own shard of the frames.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from worldpilot.data.normalize import ACTION_KEY, STATE_KEY, Normalizer, normalize_prior, trajectory_units
from worldpilot.fileio import atomic_write
from worldpilot.types import Batch, Observation, WamPrior


def batch_indices(num_frames: int, batch_size: int, step: int, seed: int, rank: int = 0, world: int = 1) -> np.ndarray:
    """The frame positions of one step's batch on one rank: rank r draws from frames r, r + world, ..."""
    shard = np.arange(rank, num_frames, world)
    if len(shard) == 0:
        raise ValueError(f"rank {rank}: the dataset has {num_frames} frames, fewer than the {world} ranks")
    rng = np.random.default_rng([seed, step, rank])
    return shard[rng.integers(0, len(shard), size=batch_size)]


def collate(samples: list[dict], normalizer: Normalizer, prior: WamPrior | None, action_dim: int,
            state_dim: int, units: dict | None = None) -> Batch:
    """Dataset sample dicts (see LeRobotDataset.__getitem__) -> a normalized Batch; `units`: the prior's trajectory
    units (`trajectory_units` of its cache's manifest; None: raw, as a WAM run online sends)."""
    images = torch.from_numpy(np.stack([s["images"] for s in samples]))  # (B, V, H, W, 3) uint8
    state = proprio = None
    if state_dim:
        raw = np.stack([s["state"] for s in samples]).astype(np.float32)
        state, proprio = torch.from_numpy(normalizer.normalize(STATE_KEY, raw)), torch.from_numpy(raw)
    actions = torch.from_numpy(normalizer.normalize(ACTION_KEY, np.stack([s["actions"] for s in samples])))
    mask = torch.from_numpy(np.stack([s["action_mask"] for s in samples]).astype(bool))
    obs = Observation(images, [s["instruction"] for s in samples], state, proprio=proprio)
    prior = normalize_prior(prior, normalizer, action_dim, units=units) if prior is not None else WamPrior()
    return Batch(obs, actions, mask, prior)


def random_shift(images: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """DrQ-style augmentation: edge-pad each view by `pad` px and crop back at a random offset. (B, V, H, W, 3)."""
    b, v, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    out = np.empty_like(images)
    offs = rng.integers(0, 2 * pad + 1, size=(b, v, 2))
    for i in range(b):
        for j in range(v):
            y, x = offs[i, j]
            out[i, j] = padded[i, j, y:y + h, x:x + w]
    return out


def view_swap_sources(batch_size: int, rate: float, rng: np.random.Generator) -> np.ndarray:
    """For `train --view-swap`: per sample, the batch position whose view it is given, another sample's with
    probability `rate` (a random other position), else its own."""
    src = np.arange(batch_size)
    if batch_size < 2 or rate <= 0:
        return src
    swap = rng.random(batch_size) < rate
    other = (src + rng.integers(1, batch_size, size=batch_size)) % batch_size  # never the sample itself
    return np.where(swap, other, src)


VIEW_FIELDS = ("features", "ground", "geometry", "keypoints")  # what the encoder read from the images


def swap_views(obs: Observation, src: torch.Tensor, views: str = "all") -> Observation:
    """`obs` with each sample's view taken from sample `src[i]`: every view ("all"), or only the first
    ("agentview": the view a moved camera changes; the wrist camera rides on the arm), with the geometry the
    encoder read from it. The images and, with a feature cache, the encoder's outputs both follow."""
    def take(x: torch.Tensor, whole: bool = False) -> torch.Tensor:
        if whole or views == "all":
            return x[src]
        out = x.clone()
        out[:, 0] = x[src, 0]
        return out

    enc = obs.encoded
    if enc is not None:  # geometry (B, 14) is read from the agentview: it moves with it
        enc = replace(enc, **{k: take(getattr(enc, k), whole=k == "geometry") for k in VIEW_FIELDS})
    images = take(obs.images)
    return replace(obs, images=images, encoded=enc)


@torch.no_grad()
def encode_frames(encoder, dataset, batch_size: int = 256, progress: bool = True):
    """The frozen encoder's outputs for every frame of `dataset` (float16 features): the feature cache.

    Computed once per training run (~20 s for 22k frames on one core); a training step then costs the fusion
    layer and the head only, several times fewer FLOPs than running the CNN.
    """
    from tqdm import tqdm

    from worldpilot.model.backbone import EncoderOutput

    was_training = encoder.training
    encoder.eval()
    device, parts = next(encoder.parameters()).device, []
    for j in tqdm(range(0, len(dataset), batch_size), desc="feature cache", unit="batch", disable=not progress,
                  mininterval=2.0):
        samples = [dataset[i] for i in range(j, min(len(dataset), j + batch_size))]
        images = torch.from_numpy(np.stack([s["images"] for s in samples]))
        proprio = (torch.from_numpy(np.stack([s["state"] for s in samples]).astype(np.float32)).to(device)
                   if getattr(encoder, "hand_dim", 0) else None)
        out = encoder(images.to(device), [s["instruction"] for s in samples], proprio)
        parts.append(out.to("cpu", torch.float16))
    encoder.train(was_training)
    return EncoderOutput.cat(parts)


def feature_key(encoder, dataset) -> str:
    """What a feature cache depends on: the encoder's weights and the dataset's frames (its fingerprint)."""
    h = hashlib.sha256(f"{dataset.fingerprint}:{len(dataset)}".encode())
    for name, t in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def shared_encode_frames(encoder, dataset, cache_dir, progress: bool = True):
    """`encode_frames`, kept in `cache_dir/features-<key>.pt` for the next run on the same encoder and dataset
    (`train --feature-cache DIR`: a study's cells share one). Written whole or not at all (temp file + rename), so
    two runs computing it at once leave one good file."""
    from worldpilot.model.backbone import FIELDS_ENC, EncoderOutput

    path = Path(cache_dir) / f"features-{feature_key(encoder, dataset)}.pt"
    if path.exists():
        try:
            blob = torch.load(path, weights_only=True)
            out = EncoderOutput(*(blob[k] for k in FIELDS_ENC))
        except Exception as e:  # noqa: BLE001 - any unreadable file gets the same advice
            raise ValueError(f"--feature-cache {path}: unreadable ({type(e).__name__}: {e}); delete the file to "
                             "recompute it") from e
        if len(out.features) != len(dataset):
            raise ValueError(f"--feature-cache {path}: holds {len(out.features)} frames, the dataset has "
                             f"{len(dataset)}; delete the file to recompute it")
        return out
    out = encode_frames(encoder, dataset, progress=progress)
    atomic_write(path, lambda tmp: torch.save({k: getattr(out, k) for k in FIELDS_ENC}, tmp))
    return out


def stale_sources(idx: np.ndarray, starts: np.ndarray, max_age: int, stride: int, rng: np.random.Generator):
    """For stale-prior training: per sample at frame position idx[j], an earlier frame of the same episode whose
    prior it gets, k * stride frames back with k uniform in 0 .. max_age - 1 but never before the episode's first
    frame starts[j]. -> (source positions, ages k in decisions of `stride` frames)."""
    k = rng.integers(0, max_age, size=len(idx))
    k = np.minimum(k, (np.asarray(idx) - np.asarray(starts)) // stride)
    return np.asarray(idx) - k * stride, k


class BatchLoader:
    """Step -> Batch for one rank. `priors` is None for presets that use no WAM (baseline); `features` is the
    frozen encoder's feature cache (`encode_frames`) or None."""

    def __init__(self, dataset, normalizer: Normalizer, priors, batch_size: int, seed: int, action_dim: int,
                 state_dim: int, rank: int = 0, world: int = 1, shift: int = 0, features=None,
                 stale: tuple[int, int] | None = None, view_swap: float = 0.0, swap_views: str = "all"):
        self.ds, self.normalizer, self.priors = dataset, normalizer, priors
        # the units the cache's trajectory is in (its manifest's trajectory_units); an online WAM's are raw
        self.units = trajectory_units(getattr(getattr(priors, "cache", None), "manifest", None))
        self.batch_size, self.seed, self.rank, self.world = batch_size, seed, rank, world
        self.action_dim, self.state_dim, self.shift = action_dim, state_dim, shift
        if features is not None and shift:
            raise ValueError("--shift-aug changes the images, so it cannot use the frozen encoder's feature cache; "
                             "use --tune-encoder or drop --shift-aug")
        self.features = features
        self.stale = stale  # (max_age, stride): priors from up to max_age - 1 decisions of stride frames back
        self.view_swap = view_swap  # share of samples whose images (their encoding) are another sample's
        self.swap_views = swap_views  # "all", or "agentview": only the first view (and the geometry it gives)

    def __call__(self, step: int, micro: int = 0) -> Batch:
        idx = batch_indices(len(self.ds), self.batch_size, step * 1000 + micro, self.seed, self.rank, self.world)
        samples = [self.ds[int(i)] for i in idx]
        ages = None
        if self.priors is not None and self.stale:
            rng = np.random.default_rng([self.seed, step, micro, self.rank, 11])
            src, ages = stale_sources(idx, self.ds.episode_start(idx), *self.stale, rng)
            prior = self.priors.priors([s if j == i else self.ds[int(j)] for s, i, j in zip(samples, idx, src)])
        else:
            prior = self.priors.priors(samples) if self.priors is not None else None  # from the unshifted frames
        batch = collate(samples, self.normalizer, prior, self.action_dim, self.state_dim, self.units)
        if ages is not None:
            batch.prior = replace(batch.prior, age=torch.from_numpy(ages.astype(np.int64)))
        if self.features is not None:
            batch.obs.encoded = self.features.index(torch.from_numpy(idx))
        if self.shift:
            rng = np.random.default_rng([self.seed, step, micro, self.rank, 7])
            batch.obs.images = torch.from_numpy(random_shift(batch.obs.images.numpy(), self.shift, rng))
        if self.view_swap:
            # the sample keeps its instruction, state, actions and priors; only what it sees is another scene's
            src = torch.from_numpy(view_swap_sources(len(idx), self.view_swap,
                                                     np.random.default_rng([self.seed, step, micro, self.rank, 13])))
            batch.obs = swap_views(batch.obs, src, self.swap_views)
        return batch


class _StepKeys(torch.utils.data.Dataset):
    """Item k: the batch of the k-th (step, micro-batch) of the run, made by the BatchLoader in a worker."""

    def __init__(self, loader: BatchLoader, keys: list[tuple[int, int]]):
        self.loader, self.keys = loader, keys

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, k: int) -> Batch:
        return self.loader(*self.keys[k])


def _as_is(batch):  # the DataLoader's collate_fn: a Batch is made whole by the BatchLoader
    return batch


def _worker_init(_worker_id: int) -> None:
    torch.set_num_threads(1)


class PrefetchedBatches:
    """`BatchLoader`'s batches made ahead by `workers` DataLoader processes (`train --loader-workers N`), in step
    order: the same batches as calling the BatchLoader in the training process, so results do not depend on N.
    A worker that dies or stalls past `timeout_s` ends training with the DataLoader's error naming it."""

    def __init__(self, loader: BatchLoader, start: int, steps: int, grad_accum: int, workers: int,
                 timeout_s: float = 600.0):
        keys = [(s, m) for s in range(start, steps) for m in range(grad_accum)]
        self._keys = iter(keys)
        ds = getattr(loader, "ds", None)
        streaming = any(getattr(d, "streaming", False) for d in getattr(ds, "datasets", [ds]))
        # a streaming reader decodes in the workers: they are spawned, since FFmpeg's decoder and scaler threads
        # do not survive a fork (a forked worker hangs in its first frame); an in-RAM dataset is forked (shared,
        # not copied), its workers never decode
        dl = torch.utils.data.DataLoader(_StepKeys(loader, keys), batch_size=None, shuffle=False, num_workers=workers,
                                         collate_fn=_as_is, timeout=timeout_s if workers else 0,
                                         worker_init_fn=_worker_init, prefetch_factor=2 if workers else None,
                                         multiprocessing_context=("spawn" if streaming else None) if workers else None,
                                         # its own generator: the workers' base seed must not be drawn from the
                                         # global RNG, which the model's flow noise and dropout go on drawing from
                                         generator=torch.Generator().manual_seed(0))
        self._batches = iter(dl)

    def __call__(self, step: int, micro: int = 0) -> Batch:
        want = next(self._keys, None)
        if want != (step, micro):
            raise RuntimeError(f"PrefetchedBatches: asked for step {step} micro-batch {micro}, the next made is "
                               f"{want}; batches are made in step order")
        return next(self._batches)
