"""Does a policy look at its cameras? Swap the images (or the instructions) between dataset samples and
measure how much the predicted chunk moves, with the same flow and WAM noise in every run.

    python benchmarks/image_probe.py --checkpoint runs/demo/runs/baseline --data runs/demo/data/demos
    python benchmarks/image_probe.py --checkpoint runs/demo/runs/full --data runs/demo/data/demos [--wam DIR]

Samples: one frame per episode (--frame frames in) of the episodes whose instruction has one of --words;
sample i is swapped with sample i-1. Every figure is the mean |Δ| of the first 5 actions' xyz, in raw action
units (the tabletop's lie in [-1, 1]), against the unswapped prediction; the error against the expert chunk
(and that of predicting zeros) is printed for scale. A policy that ignores its images shows ~0 for the swap.

Presets with a WAM prior (e.g. `full`) run the frozen WAM online as evaluation does (`Policy.prior_for`);
--wam defaults to the WAM the checkpoint names in its metadata. They get two image-swap rows:
  policy + WAM   the WAM prior is recomputed from the swapped images: what the whole system does;
  policy only    each sample keeps its own prior, only the VLA's images are swapped: does the VLA itself look.
The instruction swap goes to both (the WAM reads the instruction too). Three more rows read what the policy takes
from its prior: the prior swap (the VLA's own images, instruction and state, the prior computed from the other
sample's frame), and each prior dropped in turn (the learned null in its place, as `eval --drop-prior`).

Noise: one seeded (--seed) standard-normal flow-noise tensor (B, K, A) shared by every run; each sample's
WAM noise is seeded from its own row of it (as `Policy.infer_batch` does), so a sample's noise is the same
whatever is swapped, and the differences come only from the swapped input.
"""

from __future__ import annotations

import argparse
import sys
import zlib

import numpy as np
import torch

from worldpilot.data.normalize import ACTION_KEY
from worldpilot.data.reader import LeRobotDataset
from worldpilot.runtime.policy import Policy


def load(checkpoint: str, wam: str | None) -> tuple[Policy, str | None]:
    """The policy, with its WAM when the preset uses one (--wam, else the checkpoint's); exits with a one-line
    error when it cannot be loaded. Returns (policy, the WAM directory in use or None)."""
    from worldpilot.model.checkpoint import CheckpointError, checkpoint_dir, read_checkpoint
    from worldpilot.wam.tiny_wam import WamCheckpointError

    d = checkpoint_dir(checkpoint)
    try:
        record = read_checkpoint(d)
        cfg = record.model
        if not (cfg.needs_latent or cfg.needs_trajectory or cfg.needs_image):
            return Policy.from_checkpoint(d), None
        named = record.wam
        if not (wam or named):
            sys.exit(f"image_probe: preset {cfg.preset!r} uses a WAM prior and {d} names no WAM: pass --wam DIR")
        try:
            return Policy.from_checkpoint(d, wam=wam or named), str(wam or named)
        except WamCheckpointError as e:
            how = "--wam" if wam else "the WAM the checkpoint names (pass --wam DIR for another)"
            sys.exit(f"image_probe: {how}: {e}")
    except (CheckpointError, ValueError) as e:
        sys.exit(f"image_probe: {e}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[2:]))
    p.add_argument("--checkpoint", required=True, metavar="RUN",
                   help="RUN or RUN/checkpoint directory (from `worldpilot train`)")
    p.add_argument("--data", required=True, metavar="DIR", help="LeRobot dataset to draw the samples from")
    p.add_argument("--wam", default=None, metavar="DIR", help="WAM directory for presets with a WAM prior "
                   "(default: the one the checkpoint names); ignored by presets without")
    p.add_argument("--episodes", type=int, default=16, help="samples (one per episode)")
    p.add_argument("--frame", type=int, default=3, help="which frame of each episode (clamped to its last)")
    p.add_argument("--words", default="push,slide", help="keep episodes whose instruction has one of these words "
                   "(comma-separated; empty: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the shared flow (and WAM) noise")
    args = p.parse_args()
    torch.set_num_threads(1)
    policy, wam = load(args.checkpoint, args.wam)
    ds = LeRobotDataset(args.data, action_horizon=policy.model.cfg.action_horizon)
    words = [w for w in args.words.split(",") if w]
    eps = [e for e in ds.episodes if not words or any(w in e["task"] for w in words)][: args.episodes]
    if len(eps) < 2:
        sys.exit(f"image_probe: {len(eps)} episode(s) of {args.data} match --words {args.words!r}; need 2 to swap")
    samples = [ds[e["from"] + min(args.frame, e["length"] - 1)] for e in eps]
    cams = [k.removeprefix("observation.images.") for k in ds.camera_keys]
    missing = [c for c in policy.camera_names if c not in cams]
    if missing:
        sys.exit(f"image_probe: the policy wants cameras {missing}, which {args.data} lacks (it has {cams})")
    obs = [{**{c: s["images"][cams.index(c)] for c in policy.camera_names}, "state": s["state"],
            "instruction": s["instruction"]} for s in samples]
    expert = np.stack([s["actions"] for s in samples])  # (B, K, A) raw units
    noise = np.random.default_rng(args.seed).standard_normal(expert.shape, dtype=np.float32)
    seeds = [zlib.crc32(x.tobytes()) for x in noise]  # each sample's WAM noise, as Policy.infer_batch seeds it
    perm = np.roll(np.arange(len(obs)), 1)

    def predict(batch, prior_batch=None, drop=()):
        """(B, K, A) raw chunks: the VLA sees `batch`, the WAM sees `prior_batch` (default: the same); `drop`: the
        priors removed (the learned null in their place, as `eval --drop-prior`)."""
        vla_obs, wam_obs = policy.to_observations(batch)
        if prior_batch is not None:
            wam_obs = policy.to_observations(prior_batch)[1]
        prior = policy.prior_for(wam_obs, seeds).without(drop)  # WamPrior() when the preset uses no WAM
        actions = policy.model.sample_actions(vla_obs, prior, noise=torch.from_numpy(noise).to(policy.device))
        return policy.normalizer.unnormalize(ACTION_KEY, actions.float().cpu()).numpy()

    def swap(*keys):
        return [{**o, **{k: obs[j][k] for k in keys}} for o, j in zip(obs, perm)]

    d = lambda a, b: float(np.abs(a - b)[:, :5, :3].mean())  # noqa: E731
    base = predict(obs)
    img = swap(*policy.camera_names)
    rows = [("error vs expert", d(base, expert)), ("  (predicting zeros)", d(0 * expert, expert))]
    if wam is None:
        rows += [("swap images", d(base, predict(img))), ("swap instructions", d(base, predict(swap("instruction"))))]
    else:
        rows += [("swap images, policy + WAM (prior recomputed)", d(base, predict(img))),
                 ("swap images, policy only (own prior kept)", d(base, predict(img, prior_batch=obs))),
                 ("swap instructions, policy + WAM", d(base, predict(swap("instruction")))),
                 # the prior-swap probe: the VLA's own inputs, the prior of the other sample's frame
                 ("swap prior only (the other frame's prior)", d(base, predict(obs, prior_batch=[obs[j] for j in perm]))),
                 ("drop the latent prior (null in its place)", d(base, predict(obs, drop=("latent",)))),
                 ("drop the trajectory prior (null in its place)", d(base, predict(obs, drop=("trajectory",))))]
    print(f"# image_probe: {args.checkpoint} (preset {policy.model.cfg.preset}, WAM {wam or 'none'}) on "
          f"{len(obs)} samples of {args.data}, frame {args.frame}, noise seed {args.seed}")
    print(f"{'':46s} mean |Δ xyz|, first 5 actions")
    for name, v in rows:
        print(f"{name:46s} {v:.2e}")
    enc = getattr(getattr(policy.model, "backbone", None), "encoder", None)
    if enc is not None and hasattr(enc, "film_scales"):  # the tiny backbone: can FiLM switch a channel off?
        with torch.no_grad():
            scales = enc.film_scales([o["instruction"] for o in obs])
        print("FiLM factor 1 + 0.9 tanh(gamma) per stage of view 0 (min / mean / max over channels and samples): "
              + "; ".join(f"{f.min():.2f} / {f.mean():.2f} / {f.max():.2f}" for f in scales))


if __name__ == "__main__":
    main()
