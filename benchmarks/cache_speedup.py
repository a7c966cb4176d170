"""How much the prior cache saves: priors for training batches from the cache vs the frozen WAM run online.

    python benchmarks/cache_speedup.py --wam WAM --data DATA --priors PRIORS [--batch-size 32] [--batches 20]

Prints the milliseconds per batch of each source and their ratio, and checks that both give the same priors.
The WAM's share of a policy training step is what the cache removes (paper section 3.4).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from worldpilot.wam import CachedPriors, OnlineWam, PriorCache, load_wam


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--wam", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--priors", required=True)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from worldpilot.data.reader import LeRobotDataset

    ds = LeRobotDataset(args.data)
    wam = load_wam(args.wam)
    cache = PriorCache(args.priors, expect={"dataset_fingerprint": ds.fingerprint, "wam_hash": wam.hash})
    m = cache.manifest
    sources = {"cache": CachedPriors(cache), "online": OnlineWam(wam, m["steps"], m["latent_step"], m["seed"])}
    rng = np.random.default_rng(0)
    batches = [[ds[int(i)] for i in rng.integers(0, len(ds), args.batch_size)] for _ in range(args.batches)]
    times, outs = {}, {}
    for name, src in sources.items():
        src.priors(batches[0])  # warm-up (page cache, checksums, allocator)
        t0 = time.perf_counter()
        outs[name] = [src.priors(b) for b in batches]
        times[name] = 1e3 * (time.perf_counter() - t0) / len(batches)
    diff = max(float((a.latent - b.latent).abs().max()) for a, b in zip(outs["cache"], outs["online"]))
    print(f"batch {args.batch_size}, {args.threads} thread(s): cache {times['cache']:.2f} ms/batch, online WAM "
          f"{times['online']:.1f} ms/batch ({m['steps']} steps) -> {times['online'] / times['cache']:.0f}x; "
          f"max |latent difference| {diff:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
