"""Model cost of World Pilot vs its baseline, measured in one run so the ratio survives a noisy machine.

For each preset: parameter count, the training step time at batch 32 (forward + backward + AdamW) and
the batch-1 `sample_actions` latency (4 Euler steps, the encoder run online), median over repeats,
interleaved across presets. The train step is the trainer's default with `--encoder`: the encoder frozen and
its outputs taken from the feature cache (`--no-cache`: the encoder trained inline, as without `--encoder`).

    python benchmarks/model_step.py [--presets baseline,full] [--repeats 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import synthetic_batch  # noqa: E402

from worldpilot.config import make_config  # noqa: E402
from worldpilot.model.world_pilot import WorldPilot  # noqa: E402
from worldpilot.types import Observation, WamPrior  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", default="baseline,full")
    p.add_argument("--size", default="tiny")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--patch", type=int, default=8, help="tiny backbone downsampling (`worldpilot train` default)")
    p.add_argument("--no-cache", action="store_true", help="train the encoder inline instead of the frozen cache")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    presets = args.presets.split(",")
    batch = synthetic_batch(b=args.batch_size)
    one = synthetic_batch(b=1, seed=1)
    models, opts = {}, {}
    for name in presets:
        torch.manual_seed(0)
        models[name] = WorldPilot(make_config(name, args.size, backbone=dict(patch=args.patch,
                                                                             freeze_encoder=not args.no_cache)))
        opts[name] = torch.optim.AdamW([q for q in models[name].parameters() if q.requires_grad], lr=1e-4)
    if not args.no_cache:  # the feature cache: the frozen encoder's outputs, float16, as `encode_frames` keeps them
        with torch.no_grad():
            enc = models[presets[0]].backbone.encoder
            batch.obs.encoded = enc(batch.obs.images, batch.obs.instruction).to(dtype=torch.float16)
    train_t = {n: [] for n in presets}
    infer_t = {n: [] for n in presets}
    for r in range(args.repeats + 2):  # 2 warm-up rounds, interleaved so load spikes hit every preset alike
        for n in presets:
            m = models[n].train()
            t0 = time.perf_counter()
            loss, _ = m.compute_loss(batch)
            opts[n].zero_grad()
            loss.backward()
            opts[n].step()
            dt = time.perf_counter() - t0
            m.eval()
            obs = Observation(one.obs.images, one.obs.instruction, one.obs.state)
            t0 = time.perf_counter()
            m.sample_actions(obs, WamPrior(one.prior.latent, one.prior.trajectory))
            di = time.perf_counter() - t0
            if r >= 2:
                train_t[n].append(dt)
                infer_t[n].append(di)
    base = presets[0]
    print(f"# model_step: size={args.size}, patch {args.patch}, {'inline encoder' if args.no_cache else 'feature cache'}, "
          f"batch {args.batch_size}, {args.threads} thread(s), "
          f"{platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print(f"| preset | params | train step @{args.batch_size} (ms) | x {base} | sample_actions @1 (ms) | x {base} |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    tb, ib = statistics.median(train_t[base]), statistics.median(infer_t[base])
    for n in presets:
        params = sum(p.numel() for p in models[n].parameters())
        t, i = statistics.median(train_t[n]), statistics.median(infer_t[n])
        print(f"| {n} | {params / 1e6:.2f} M | {1e3 * t:.0f} | {t / tb:.2f} | {1e3 * i:.1f} | {i / ib:.2f} |")


if __name__ == "__main__":
    main()
