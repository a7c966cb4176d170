"""`worldpilot train-wam`: train the embedded world-action model, the feature WAM (default) or the VAE WAM.

`--kind feature` (train/feature_wam.py) post-trains a feature-space WAM on a frozen pretrained encoder: an action
model trained with the policy's own recipe and a world predictor of the encoder's tokens ahead. `--kind vae`
(train/vae_wam.py) trains the conv VAE + latent DiT on a randomized corpus and the demonstrations. docs/wam.md.
This module only dispatches: the flags are train/vae_wam.py's.
"""

from __future__ import annotations

from worldpilot.errors import UserError
from worldpilot.train.vae_wam import add_arguments  # noqa: F401 - the command's flags (cli.py reads them from here)


def run(args) -> int:
    if args.kind == "feature":
        from worldpilot.train.feature_wam import run_feature

        if args.pretrain_data or args.action_free:
            raise UserError("train-wam --kind feature: its pretraining is the encoder's (pretrain-encoder --randomize "
                             "visual), and it has no action-free variant; found --pretrain-data or --action-free, "
                             "which are for --kind vae")
        args.batch_size, args.lr, args.traj_len = args.batch_size or 64, args.lr or 5e-4, args.traj_len or 10
        return run_feature(args)
    from worldpilot.train.vae_wam import run as run_vae

    return run_vae(args)
