"""`worldpilot wam-control`: the steering controls, to tell a steering gain from extra capacity or a plausible signal.

    --control null  the null-information WAM of a WAM (feature or VAE): the same encoder and shapes, but Z is the
                  current frame's world tokens or latent (no prediction) and Ã the post-training data's mean action
                  chunk, whatever the scene. A policy trained and evaluated on it exactly like `full` is the `full@null-wam` control:
                  it has every extra parameter and the WAM's image path, and none of what the WAM predicts.

    --control oracle  the training half of the `full@oracle-prior` ceiling: a copy of a prior cache whose trajectory is
                  each frame's recorded future actions (the demonstration's own next K actions, the expert's clean
                  ones), its latent the WAM's. Evaluate the policy trained on it with `eval --oracle-prior`, which
                  hands it the expert's next actions from the simulator's state. If steering by the oracle does not
                  beat `baseline`, the steering itself is the bottleneck, not the WAM.

    --control shuffled  the training half of `full@shuffled-prior`: a copy of a prior cache in which every frame's prior
                  (latent and trajectory) is the one cached for the same frame index of another episode of the same
                  task (the last frame when that episode is shorter): the same instruction, or for an instruction
                  no other episode has, the one sharing the most words with it. The priors keep their statistics and their
                  task, and lose what they say about this scene. A policy trained on it and evaluated with the real
                  WAM online tells steering by information from steering by a plausible-looking signal.

The null control is an ordinary WAM directory (`load_wam` reads it, `precompute` caches it, `eval --wam` runs it);
the oracle one an ordinary prior cache (`train --priors`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worldpilot.errors import UserError
from worldpilot.settings import add_fields, from_args, setting


@dataclass(frozen=True)
class ControlRun:
    """One `worldpilot wam-control` run; its flags are derived from these fields (worldpilot/settings.py)."""

    control: str = setting("null", "which control (see above)", choices=("null", "oracle", "shuffled"),
                           was="--kind")
    from_wam: str | None = setting(None, "null: the WAM directory (feature or VAE) the control stands beside",
                                   kind=str, was="--wam")
    priors: str | None = setting(None, "oracle, shuffled: the prior cache it is made from", kind=str)
    data: str | None = setting(None, "oracle, shuffled: the dataset of that cache (its recorded actions, its episodes "
                                     "and tasks)", kind=str)
    seed: int = setting(0, "shuffled: the seed of the episode pairing")
    out: str = setting(None, "the control's WAM directory (null) or prior cache (oracle, shuffled)", kind=str,
                       required=True)


_D = ControlRun()  # the defaults the library functions take


def make_null_wam(wam_dir: str | Path, out: str | Path) -> str:
    """Write the null-information control of the feature WAM in `wam_dir` to `out`; -> its hash."""
    import json

    import torch

    from worldpilot.wam.feature_wam import FeatureWAM, save_feature_wam
    from worldpilot.wam.tiny_wam import WamCheckpointError, load_wam

    wam = load_wam(wam_dir)
    meta = json.loads((Path(wam_dir) / "wam.json").read_text())
    if not isinstance(wam, FeatureWAM):  # the VAE WAM: Z its encoding of the current frame, Ã its mean chunk
        import dataclasses

        from worldpilot.wam.tiny_wam import TinyWAM, save_wam

        if not isinstance(wam, TinyWAM):
            raise WamCheckpointError(f"{wam_dir}: expected a WAM directory (feature or vae), found {type(wam).__name__}")
        null = TinyWAM(dataclasses.replace(wam.cfg, null_information=True))
        null.load_state_dict(wam.state_dict())
        return save_wam(out, null, meta.get("step", 0), {**meta.get("extra", {}), "control": "null",
                                                         "from": str(wam_dir), "from_hash": wam.hash})
    ref = (meta.get("encoder_ref") or {}).get("dir")
    dtype = torch.float16 if meta.get("stored_dtype") == "float16" else torch.float32
    return save_feature_wam(out, wam.as_null(), meta.get("step", 0), {"control": "null", "from": str(wam_dir),
                                                                     "from_hash": wam.hash}, dtype, ref)


def make_oracle_cache(priors: str | Path, data: str | Path, out: str | Path, horizon: int = 10) -> dict:
    """A copy of the prior cache `priors` (of dataset `data`) with trajectory = each frame's recorded next `horizon`
    actions (raw units) and trajectory_mask = which of them lie inside the episode; -> its manifest."""
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.wam.cache import CacheWriter, PriorCache

    ds = LeRobotDataset(data, action_horizon=horizon)
    src = PriorCache(priors, expect={"dataset_fingerprint": ds.fingerprint})
    m = src.manifest
    keep = {k: v for k, v in m["fields"].items() if k in ("latent", "index", "episode_index", "frame_index")}
    header = {k: v for k, v in m.items() if k not in ("shards", "complete", "fields")}
    header.update(source="oracle", oracle_of=m.get("source"), trajectory_rate=1.0, trajectory_units="raw",
                  fields={**keep, "trajectory": {"shape": [horizon, ds.action_dim]},
                          "trajectory_mask": {"shape": [horizon]}})
    writer = CacheWriter(out, header)
    for shard in range(writer.num_shards):
        if writer.is_done(shard):
            continue
        rows = list(writer.rows(shard))
        samples = [ds[i] for i in rows]
        arrays = src.get_numpy([s["index"] for s in samples], tuple(f for f in ("latent",) if f in keep))
        writer.write_shard(shard, {
            "index": np.array([s["index"] for s in samples]), "episode_index": np.array([s["episode_index"] for s in samples]),
            "frame_index": np.array([s["frame_index"] for s in samples]),
            **({"latent": np.asarray(arrays["latent"])} if "latent" in keep else {}),
            "trajectory": np.stack([s["actions"] for s in samples]).astype(np.float32),
            "trajectory_mask": np.stack([s["action_mask"] for s in samples]).astype(bool)})
    writer.finalize()
    return PriorCache(out).manifest


def word_overlap(a: str, b: str) -> float:
    """Jaccard overlap of two instructions' word sets."""
    x, y = set(a.lower().split()), set(b.lower().split())
    return len(x & y) / max(1, len(x | y))


def shuffled_sources(ds, seed: int = _D.seed) -> np.ndarray:
    """Per frame position of `ds`, the position whose prior it gets under `--control shuffled`: the same frame index
    (clamped to the other episode's last frame) of another episode of the same task. Episodes with the same
    instruction are paired by a seeded derangement; an episode whose instruction no other episode has takes the
    episode whose instruction shares the most words with its own (the same task family: "slide the red cylinder
    to the left" for "slide the yellow block to the left"), ties drawn by the seed."""
    rng = np.random.default_rng([seed, 23])
    by_task: dict[str, list[int]] = {}
    for e, ep in enumerate(ds.episodes):
        by_task.setdefault(ep["task"], []).append(e)
    partner = np.arange(len(ds.episodes))
    for task, eps in by_task.items():
        if len(eps) > 1:  # a random cyclic shift of a shuffled order: nobody keeps their own episode
            order = rng.permutation(eps)
            partner[order] = np.roll(order, -int(rng.integers(1, len(eps))))
        elif len(ds.episodes) > 1:
            score = np.array([word_overlap(task, ep["task"]) if e != eps[0] else -1.0
                              for e, ep in enumerate(ds.episodes)])
            partner[eps[0]] = rng.choice(np.flatnonzero(score == score.max()))
    src = np.empty(len(ds), np.int64)
    for e, ep in enumerate(ds.episodes):
        other = ds.episodes[partner[e]]
        src[ep["from"]:ep["to"]] = other["from"] + np.minimum(np.arange(ep["length"]), other["length"] - 1)
    return src


def make_shuffled_cache(priors: str | Path, data: str | Path, out: str | Path, seed: int = _D.seed) -> dict:
    """A copy of the prior cache `priors` (of dataset `data`) in which each frame carries the prior of
    `shuffled_sources`' frame; -> its manifest."""
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.wam.cache import INDEX_FIELDS, CacheWriter, PriorCache

    ds = LeRobotDataset(data)
    src = PriorCache(priors, expect={"dataset_fingerprint": ds.fingerprint})
    m = src.manifest
    header = {k: v for k, v in m.items() if k not in ("shards", "complete")}
    header.update(source="shuffled", shuffled_of=m.get("source"), shuffle_seed=seed)
    prior_fields = tuple(f for f in m["fields"] if f not in INDEX_FIELDS)
    # per position: global index, episode index, frame index, from the episode table (no frame is decoded)
    eps = ds.episodes
    table = {"index": np.concatenate([e["dataset_from_index"] + np.arange(e["length"]) for e in eps]),
             "episode_index": np.concatenate([np.full(e["length"], e["episode_index"]) for e in eps]),
             "frame_index": np.concatenate([np.arange(e["length"]) for e in eps])}
    sources = shuffled_sources(ds, seed)
    writer = CacheWriter(out, header)
    for shard in range(writer.num_shards):
        if writer.is_done(shard):
            continue
        rows = np.asarray(writer.rows(shard))
        arrays = src.get_numpy(table["index"][sources[rows]], prior_fields)
        writer.write_shard(shard, {**{k: v[rows] for k, v in table.items()},
                                   **{f: np.asarray(arrays[f]) for f in prior_fields}})
    writer.finalize()
    return PriorCache(out).manifest


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, ControlRun)


def run(args) -> int:
    job = from_args(args, ControlRun)  # a parsed command line, or a ControlRun
    if job.control in ("oracle", "shuffled"):
        if not (job.priors and job.data):
            raise UserError(f"wam-control --control {job.control}: expected --priors CACHE and --data DATASET, found "
                             f"--priors {job.priors!r} --data {job.data!r}")
        m = (make_oracle_cache(job.priors, job.data, job.out) if job.control == "oracle"
             else make_shuffled_cache(job.priors, job.data, job.out, job.seed))
        print(f"{job.control} prior cache written to {job.out} ({m['num_frames']} frames)")
        return 0
    if not job.from_wam:
        raise UserError("wam-control --control null: expected --from-wam WAM (a feature WAM directory), found none")
    digest = make_null_wam(job.from_wam, job.out)
    print(f"null-information WAM written to {job.out} (hash {digest[:12]})")
    return 0
