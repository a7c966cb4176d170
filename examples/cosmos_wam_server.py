"""Skeleton: Cosmos Policy (or any WAM that cannot live in World Pilot's process) behind `worldpilot serve-wam`'s
protocol, so `worldpilot eval/serve/precompute --wam ws://HOST:PORT` steer by it online.

NOT RUN HERE: Cosmos Policy needs its own Python, torch, transformers and a GPU. This file shows what an adapter
must return; fill in the three marked places with Cosmos Policy's own loading, preprocessing and sampling code.

Run it in Cosmos Policy's environment, with World Pilot importable there without its dependencies
(`pip install --no-deps -e /path/to/world-pilot` plus `pip install websockets msgpack`); the server side needs
only torch, numpy, websockets and msgpack from World Pilot's stack. Or implement the protocol yourself: it is
written down in worldpilot/wam/remote.py (a handshake map, then one request map -> one reply map).

    python examples/cosmos_wam_server.py --checkpoint /ckpt/cosmos-policy-libero --port 8100
    worldpilot eval --suite libero --checkpoint RUN --wam ws://GPU_HOST:8100?timeout=300 --out EVAL

What the policy expects back, per request of B observations (docs/wam.md, "External priors" and "A WAM in another
process"):
- latent: (B, Nz, Cz) float32. The scene-evolution latent as tokens; Cz must equal the policy's
  SteeringConfig.latent_dim (the width it was trained on; `import-priors` made its cache from the same WAM).
- trajectory: (B, Tw, Aw) float32 in RAW robot units (the dataset's action units: LIBERO's 7-D delta EEF + gripper),
  or absent for an action-free WAM. The policy normalizes it with its own action statistics.
- the trajectory's RATE: Cosmos Policy LIBERO predicts 16 steps at 20 Hz; openpi's LIBERO data is 10 Hz. The
  policy samples the trajectory at the rate its training cache recorded (`import-priors --trajectory-fps 20`),
  so import the cache with that flag; the server sends only the steps.
- images arrive as (B, V, H, W, 3) uint8 in the policy's camera order and orientation (LIBERO: turned by 180
  degrees as openpi's datasets are), at the policy's image size: resize for Cosmos yourself.
- the state arrives in raw robot units (the dataset's observation.state), `noise` is the policy's draw (ignore it
  for a deterministic sampler, as Cosmos Policy's own evaluation does).
"""

from __future__ import annotations

import argparse
import hashlib
from types import SimpleNamespace

import torch

from worldpilot.serve.wam_server import WamServer
from worldpilot.types import Observation, WamPrior


class CosmosWam:
    """The WAM interface WamServer serves: cfg, hash, kind, noise_dim, predict (and decode, unused here)."""

    kind = "cosmos-policy"

    def __init__(self, checkpoint: str, device: str = "cuda"):
        self.device = device
        # (1) LOAD: build Cosmos Policy from `checkpoint` here (its own loader), e.g. self.model = ...
        self.model = None
        self.cfg = SimpleNamespace(num_views=2, image_size=224, num_tokens=256, token_dim=64, traj_len=16,
                                   action_dim=7, action_free=False, num_steps=1)  # set from the loaded model
        self.hash = "cosmos:" + hashlib.sha256(checkpoint.encode()).hexdigest()  # better: the weights' sha256

    def noise_dim(self, with_actions=None) -> int:
        return self.cfg.traj_len * self.cfg.action_dim  # the policy sends noise of this width; it may be ignored

    @torch.no_grad()
    def predict(self, obs: Observation, steps: int = 1, latent_step: int = 1, noise=None, decode: bool = False,
                stop_step=None) -> WamPrior:
        if self.model is None:
            raise RuntimeError("CosmosWam: fill in (1) LOAD, (2) PREPROCESS and (3) SAMPLE with Cosmos Policy's code")
        images = obs.images.to(self.device)  # noqa: F841 - (B, V, H, W, 3) uint8, for (2)
        # (2) PREPROCESS: images / instructions / raw state into Cosmos Policy's inputs (resize, normalize)
        # (3) SAMPLE: run it; take its latent after the denoising step you steer by and its action chunk
        latent, actions = None, None  # (B, Nz, Cz) float, (B, 16, 7) float in raw robot units
        return WamPrior(latent=latent.float().cpu(), trajectory=actions.float().cpu())

    def decode(self, latent):
        raise ValueError("CosmosWam: no decoded-image prior from this adapter")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--host", default="0.0.0.0")
    p.add_argument("--port", type=int, default=8100)
    p.add_argument("--device", default="cuda")
    args = p.parse_args()
    WamServer(CosmosWam(args.checkpoint, args.device), args.host, args.port,
              settings={"checkpoint": args.checkpoint}).serve_forever()


if __name__ == "__main__":
    main()
