"""LIBERO env speed (docs/libero.md): build, reset, physics step, rendering, a full step; one process.

    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_speed.py [--size 128] [--steps 100]
    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_speed.py --robosuite   # LIBERO's own renderer

Actions come from the scripted expert (contacts and a grasp). Wall-clock and process-CPU milliseconds are both
printed (CPU time is the fairer figure on a shared machine). `--robosuite` times LIBERO's `OffScreenRenderEnv`
instead: robosuite's renderer at its defaults, two 128 px cameras, `hard_reset=False`.
"""

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

TASK = "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def _time(fn, n: int) -> tuple[float, float]:
    """(wall ms, CPU ms) per call of fn over n calls."""
    w, c = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return 1e3 * (time.perf_counter() - w) / n, 1e3 * (time.process_time() - c) / n


def _report(name: str, t: tuple[float, float]) -> None:
    print(f"{name:<44} {t[0]:8.1f} ms wall {t[1]:8.1f} ms CPU", flush=True)


def ours(size: int, steps: int) -> None:
    from worldpilot.sim.libero import LiberoEnv, make_expert

    t0 = time.perf_counter()
    env = LiberoEnv(TASK, image_size=size)
    print(f"{'build LiberoEnv':<44} {time.perf_counter() - t0:8.2f} s", flush=True)
    _report("reset (initial state + 10 settle steps)", _time(lambda: env.reset(seed=0), 5))
    expert = make_expert(env)
    _report("physics step (OSC + 25 substeps + goal check)", _time(lambda: env._advance(expert.act()), steps))
    env.reset(seed=0)
    expert.reset()
    for _ in range(60):
        env._advance(expert.act())
    for s in sorted({64, 128, 224, size}):
        env._renderer.close()
        env.image_size = s
        env._setup_renderer()
        _report(f"render agentview {s} px", _time(lambda: env._renderer.render(env.data), 20))
        _report(f"render wrist {s} px", _time(lambda: env._renderer.render(env.data, env.wrist_cam), 20))
    env._renderer.close()
    env.image_size = size
    env._setup_renderer()
    env.reset(seed=0)
    expert.reset()
    _report(f"env.step at {size} px (physics + both cameras)", _time(lambda: env.step(expert.act()), steps))
    env.close()


def robosuite_baseline(steps: int) -> None:
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    bddl = os.path.join(get_libero_path("bddl_files"), *TASK.split("/")) + ".bddl"
    t0 = time.perf_counter()
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=128, camera_widths=128, hard_reset=False)
    env.reset()
    print(f"{'build OffScreenRenderEnv + first reset':<44} {time.perf_counter() - t0:8.2f} s", flush=True)
    _report("OffScreenRenderEnv step, 2 cameras at 128 px", _time(lambda: env.step(np.zeros(7)), steps))
    env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--robosuite", action="store_true", help="time LIBERO's own OffScreenRenderEnv instead")
    args = ap.parse_args()
    robosuite_baseline(args.steps) if args.robosuite else ours(args.size, args.steps)


if __name__ == "__main__":
    main()
