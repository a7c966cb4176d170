"""LIBERO-Plus's released instances on this machine: what runs, what the robot variants do, and an end-to-end smoke.

    python benchmarks/libero_plus.py --root /data/LIBERO-plus counts        # instances per category, run here / all
    MUJOCO_GL=egl python benchmarks/libero_plus.py --root /data/LIBERO-plus robot [--per-block 3]
    MUJOCO_GL=egl python benchmarks/libero_plus.py --root /data/LIBERO-plus smoke --out runs/plus-smoke
    MUJOCO_GL=egl python benchmarks/libero_plus.py --root /data/LIBERO-plus builds   # one instance per kind and suite

`robot`: for robot instances of LIBERO-Object's first task, how far the arm's joints (rad) and end effector (cm)
are from the unperturbed start after the reset's settling steps and after 50 more no-op steps, per block of 100
variants (offset 0.1 .. 0.5 rad). `smoke`: collect one expert episode, train a 3-step baseline on it and evaluate it
on `--limit 2` instances of every category (the plumbing on the real files; every success is 0). docs/libero.md,
"LIBERO-Plus's official instances", has the figures.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HOLD = np.array([0, 0, 0, 0, 0, 0, -1.0])


def counts(root: str) -> None:
    from worldpilot.sim.libero import plus

    for suite in plus.SUITES:
        s = plus.summary(plus.catalog(root, suites=(suite,)))
        cells = " | ".join(f"{s[a]['runnable']} / {s[a]['selected']}" for a in plus.COLUMNS)
        total = sum(v["runnable"] for v in s.values()), sum(v["selected"] for v in s.values())
        print(f"| {suite} | {cells} | {total[0]} / {total[1]} |")


def robot(root: str, per_block: int) -> None:
    from worldpilot.sim.libero import LiberoEnv, plus

    insts = plus.catalog(root, categories=("robot",))
    task = insts[0].task
    insts = [i for i in insts if i.task == task]
    env = LiberoEnv(task, image_size=64)
    env.set_perturbation(None)
    env.reset(seed=0)
    q0, e0 = env.joint_pos.copy(), env.eef_pos.copy()
    for _ in range(50):
        env.step(HOLD)
    q50 = env.joint_pos.copy()
    blocks: dict[int, list] = {}
    for inst in insts:
        b = (inst.robot - 1) // 100
        if len(blocks.setdefault(b, [])) >= per_block:
            continue
        env.set_perturbation(inst)
        env.reset(seed=0)
        q, e = env.joint_pos.copy(), env.eef_pos.copy()
        for _ in range(50):
            env.step(HOLD)
        blocks[b].append((np.linalg.norm(q - q0), np.linalg.norm(env.joint_pos - q50), 100 * np.linalg.norm(e - e0)))
    print(f"{task}, {per_block} variants per block")
    print("| variants | offset (rad) | joints after settling (rad) | after 50 more steps (rad) | end effector (cm) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for b, rows in sorted(blocks.items()):
        r = np.mean(rows, axis=0)
        print(f"| {100 * b + 1}-{100 * b + 100} | {0.1 * (b + 1):.1f} | {r[0]:.3f} | {r[1]:.3f} | {r[2]:.1f} |")


def builds(root: str) -> None:
    """Build, reset and step one camera, noise and layout instance of every suite (the scenes beyond LIBERO-Object)."""
    from worldpilot.sim.libero import LiberoEnv, plus

    for suite in plus.SUITES:
        for inst in [i for i in plus.catalog(root, suites=(suite,), categories=("camera", "noise", "layout"), limit=1)
                     if i.runnable]:
            t = time.perf_counter()
            env = LiberoEnv(inst.task, image_size=128, perturbation=inst)
            obs = env.reset(seed=0)[0]
            for _ in range(3):
                obs = env.step(np.zeros(7))[0]
            print(f"{suite} {inst.axis} {inst.id} {inst.name}: built, reset and stepped in {time.perf_counter() - t:.1f} s;"
                  f" agentview at {np.round(env.model.cam_pos[env.agent_cam], 3).tolist()}, frame std "
                  f"{obs['agentview'].std():.1f}")
            env.close()


def smoke(root: str, out: Path) -> None:
    task = "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    wp = [sys.executable, "-m", "worldpilot.cli"]
    if not (out / "demos").is_dir():
        subprocess.run(wp + ["collect", "--suite", "libero", "--episodes", "1", "--out", str(out / "demos"),
                             "--tasks", task, "--workers", "1"], check=True)
    if not (out / "run" / "checkpoint").is_dir():
        subprocess.run(wp + ["train", "--data", str(out / "demos"), "--preset", "baseline", "--out", str(out / "run"),
                             "--batch-size", "4", "--steps", "3", "--threads", "1", "--no-progress"], check=True)
    subprocess.run(wp + ["eval", "--checkpoint", str(out / "run"), "--suite", "libero-plus", "--libero-plus-root",
                         root, "--limit", "2", "--max-steps", "20", "--out", str(out / "eval"), "--workers", "1",
                         "--envs-per-worker", "2", "--videos", "3"], check=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="a clone of https://github.com/sylvestf/LIBERO-plus")
    p.add_argument("what", choices=["counts", "robot", "smoke", "builds"])
    p.add_argument("--per-block", type=int, default=3, help="robot: variants measured per block of 100")
    p.add_argument("--out", type=Path, default=Path("runs/plus-smoke"), help="smoke: its working directory")
    a = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    {"counts": lambda: counts(a.root), "robot": lambda: robot(a.root, a.per_block),
     "smoke": lambda: smoke(a.root, a.out), "builds": lambda: builds(a.root)}[a.what]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
