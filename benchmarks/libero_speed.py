"""LIBERO env speed (docs/libero.md): build, reset, physics step, rendering, a full step; one process.

    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_speed.py [--size 128] [--steps 100]
    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_speed.py --robosuite   # LIBERO's own renderer
    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_speed.py --mesh-cell 0 # the full meshes
    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_speed.py --compare-meshes --size 64

`--compare-meshes` times the rendering of the simplified meshes (the env's default, `MESH_CELL_M`) against the
full ones in one run, alternating, and prints the ratio and the mean pixel difference.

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


def ours(size: int, steps: int, mesh_cell: float | None = None) -> None:
    from worldpilot.sim.libero import LiberoEnv, make_expert

    t0 = time.perf_counter()
    env = LiberoEnv(TASK, image_size=size, **({} if mesh_cell is None else {"mesh_cell": mesh_cell}))
    print(f"{'mesh faces (all, drawn-simplified)':<44} {env.mesh_faces[0]:8d} {env.mesh_faces[1]:8d}", flush=True)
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


def compare_meshes(size: int, rounds: int = 5) -> None:
    """Both cameras, simplified against full meshes, same scene, alternating rounds of 20 renders each."""
    from worldpilot.sim.libero import LiberoEnv

    envs = {"simplified": LiberoEnv(TASK, image_size=size), "full": LiberoEnv(TASK, image_size=size, mesh_cell=0.0)}
    obs = {k: e.reset(seed=0)[0] for k, e in envs.items()}
    times = {k: [] for k in envs}
    for _ in range(rounds):
        for k, e in envs.items():
            times[k].append(_time(lambda e=e: (e._renderer.render(e.data), e._renderer.render(e.data, e.wrist_cam)),
                                  20)[0])
    for k, e in envs.items():
        print(f"{k:<12} faces {e.mesh_faces[1]:7d}  both cameras {np.median(times[k]):6.1f} ms (median of {rounds})")
    print(f"full / simplified: {np.median(times['full']) / np.median(times['simplified']):.2f}x")
    for view in ("agentview", "wrist"):
        d = np.abs(obs["simplified"][view].astype(int) - obs["full"][view].astype(int)).mean()
        print(f"mean pixel difference, {view}: {d:.2f} of 255")
    for e in envs.values():
        e.close()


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
    ap.add_argument("--mesh-cell", type=float, default=None,
                    help="the env's mesh simplification grid in metres (0: full meshes; default: the env's)")
    ap.add_argument("--compare-meshes", action="store_true", help="simplified against full meshes, in one run")
    args = ap.parse_args()
    if args.robosuite:
        robosuite_baseline(args.steps)
    elif args.compare_meshes:
        compare_meshes(args.size)
    else:
        ours(args.size, args.steps, args.mesh_cell)


if __name__ == "__main__":
    main()
