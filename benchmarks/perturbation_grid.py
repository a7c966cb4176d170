"""Render one scene under every perturbation axis (rows) and level 0..5 (columns) to docs/perturbation_grid.png.

    python benchmarks/perturbation_grid.py [--task pick_place] [--seed 0] [--size 64] [--out docs/perturbation_grid.png]
    python benchmarks/perturbation_grid.py --suite metaworld --task pick-place-v3 --out docs/metaworld_perturbation_grid.png
    python benchmarks/perturbation_grid.py --suite libero --size 128 --scale 1 --out docs/libero_perturbation_grid.png \
        [--libero-axes official|worldpilot]

Agentview only; the language row prints the instruction under each frame instead of changing pixels. One env
renders every cell (`set_perturbation` before each reset, as evaluation's env pool does).
"""

import argparse
import os
import textwrap

from PIL import Image, ImageDraw, ImageFont

import worldpilot.sim  # noqa: F401  (headless GL defaults)
from worldpilot.sim.perturbations import AXES, LEVELS, Perturbation
from worldpilot.sim.suites import SUITE_NAMES, get_suite


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="tabletop", choices=list(SUITE_NAMES))
    ap.add_argument("--task", default=None, help="default: pick_place (tabletop), pick-place-v3 (metaworld), the first "
                    "LIBERO-Object task (libero)")
    ap.add_argument("--seed", type=int, default=0, help="episode seed (scene)")
    ap.add_argument("--perturbation-seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=64, help="render size")
    ap.add_argument("--scale", type=int, default=2, help="nearest-neighbour upscale in the figure")
    ap.add_argument("--out", default="docs/perturbation_grid.png")
    ap.add_argument("--libero-axes", default="official", choices=["official", "worldpilot"],
                    help="--suite libero: the seeded axes' mechanisms (LIBERO-Plus's own, or the earlier ones)")
    args = ap.parse_args()
    suite = get_suite(args.suite)
    task = args.task or {"tabletop": "pick_place", "metaworld": "pick-place-v3"}.get(args.suite, suite.default_tasks[0])
    suite.check_tasks([task])
    cell = args.size * args.scale
    label_w, text_h, pad = 78, 38, 4
    cols = (0, *LEVELS)
    fig = Image.new("RGB", (label_w + len(cols) * (cell + pad), 18 + len(AXES) * (cell + text_h + pad)), "white")
    draw = ImageDraw.Draw(fig)
    env = suite.make_env(task, image_size=args.size, **({"axes": args.libero_axes} if args.suite == "libero" else {}))
    font = ImageFont.load_default()
    for j, level in enumerate(cols):
        draw.text((label_w + j * (cell + pad) + cell // 2 - 14, 3), f"level {level}", fill="black", font=font)
    for i, axis in enumerate(AXES):
        y = 18 + i * (cell + text_h + pad)
        draw.text((4, y + cell // 2 - 6), axis, fill="black", font=font)
        for j, level in enumerate(cols):
            env.set_perturbation(Perturbation(axis, level, args.perturbation_seed) if level else None)
            obs, _ = env.reset(seed=args.seed)
            x = label_w + j * (cell + pad)
            frame = Image.fromarray(obs["agentview"]).resize((cell, cell), Image.NEAREST)
            fig.paste(frame, (x, y))
            if axis == "language" or (axis == AXES[0] and level == 0):
                lines = textwrap.wrap(obs["instruction"], width=cell // 6)[:3]
                draw.text((x, y + cell + 1), "\n".join(lines), fill="black", font=font, spacing=0)
    env.close()
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    fig = fig.quantize(colors=255, method=Image.Quantize.MEDIANCUT).convert("P")
    fig.save(args.out, optimize=True)
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1024:.0f} KB, {fig.size[0]}x{fig.size[1]})")


if __name__ == "__main__":
    main()
