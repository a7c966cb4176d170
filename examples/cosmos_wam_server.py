"""Steer a World Pilot policy by the release's Cosmos world-model server: `--wam cosmos-bridge://HOST:PORT`.

The paper's authors serve Cosmos Policy (LIBERO) behind their `cosmos_bridge` websocket server; World Pilot talks
to it directly (worldpilot/wam/cosmos_bridge.py; docs/wam.md, "The release's Cosmos server: cosmos-bridge://").
Nothing of Cosmos runs in World Pilot's process, and no adapter is to be written.

On the GPU machine (Cosmos's own Python, torch and transformers; see the authors' repository ZefuLin/WorldPilot,
its `cosmos_bridge/` directory and README): install Cosmos Policy as they describe, fetch the Cosmos Policy LIBERO
checkpoint and the dataset statistics JSON it was trained with (`libero_dataset_statistics.json`: per-dimension
`actions_min`/`actions_max`), and start their server with that checkpoint and that statistics file; it listens on
port 8002 by default and answers in about 1.4 s a chunk. Copy the same statistics JSON to the World Pilot machine:
the server answers actions in Cosmos's normalized [-1, 1] units and the client needs it to bring them back to raw
robot units. Then, from the World Pilot machine:

    python examples/cosmos_wam_server.py check "cosmos-bridge://GPU_HOST:8002?stats=libero_dataset_statistics.json"
    worldpilot precompute --wam "cosmos-bridge://GPU_HOST:8002?stats=libero_dataset_statistics.json&timeout=300" \\
        --data DATA --out PRIORS            # a cache from the server (a policy trained on it steers by the same)
    worldpilot eval --suite libero --checkpoint RUN --out EVAL \\
        --wam "cosmos-bridge://GPU_HOST:8002?stats=libero_dataset_statistics.json&timeout=300"

(`check` connects, prints the server's metadata and the shapes and ranges of one prior for a grey frame.) The
policy must have been trained on priors of the same layout: by default two latent tokens of width 12,544 (one per
camera, [wrist, primary], as `import-priors --format worldpilot-release` lays out the release's cache), or with
`?pool=P` tokens of width 16; a 16 x 7 trajectory in raw units, one step per control step.

Without a GPU, one of our WAMs stands in for Cosmos, speaking the same protocol (what the tests run against):

    python examples/cosmos_wam_server.py standin --wam DIR --stats STATS.json --port 8002
    # = worldpilot serve-wam --protocol cosmos-bridge --wam DIR --stats STATS.json --port 8002
"""

from __future__ import annotations

import argparse
import sys


def check(address: str) -> int:
    """Connect to a cosmos-bridge server, print its metadata and one prior's shapes and ranges."""
    import torch

    from worldpilot.errors import UserError
    from worldpilot.types import Observation
    from worldpilot.wam.tiny_wam import load_wam

    torch.set_num_threads(1)
    try:
        wam = load_wam(address)
        obs = Observation(torch.full((1, 2, 224, 224, 3), 128, dtype=torch.uint8), ["pick up the black bowl"])
        prior = wam.predict(obs)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"metadata: {wam.metadata}")
    print(f"hash: {wam.hash}")
    print(f"latent {tuple(prior.latent.shape)} in [{prior.latent.min():.3f}, {prior.latent.max():.3f}]")
    if prior.trajectory is not None:
        t = prior.trajectory[0]
        print(f"trajectory {tuple(prior.trajectory.shape)} (raw units), first step {t[0].numpy().round(4).tolist()}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="connect to a cosmos-bridge server and print one prior")
    c.add_argument("address", help="cosmos-bridge://HOST:PORT?stats=PATH[&...]")
    s = sub.add_parser("standin", help="serve one of our WAMs as a cosmos-bridge server")
    s.add_argument("--wam", required=True)
    s.add_argument("--stats", default=None)
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8002)
    s.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.command == "check":
        return check(args.address)
    from worldpilot.cli import main as worldpilot

    argv = ["serve-wam", "--protocol", "cosmos-bridge", "--wam", args.wam, "--host", args.host, "--port",
            str(args.port), "--threads", str(args.threads)] + (["--stats", args.stats] if args.stats else [])
    return worldpilot(argv)


if __name__ == "__main__":
    sys.exit(main())
