"""The fair fight's extra arms beside a finished `worldpilot demo` (docs/protocol.md, "Matched arms").

    python benchmarks/fair_fight.py --demo runs/demo --wam-data runs/pretrained-wam [--out runs/fair-fight]
    python benchmarks/fair_fight.py --report baseline=DIR --report full=DIR [--report wam-only=DIR ...]
      (the report alone, over finished evaluations, e.g. committed ones or another split's)

Two arms the demo does not train, on the demo's own evaluation plan (the same scenes, the same execution settings):

- `baseline@matched`: the `baseline` preset given what the WAM saw: the demo's demonstrations plus the WAM's own
  post-training sets (`--wam-data`/demos, clean, and /demos-rand, under the training pool's visual randomization),
  read through the WAM's encoder (`worldpilot/pretrained/tabletop_wam_encoder`: the policy's encoder fine-tuned on the
  training pool's randomized grounding scenes). It has every frame and every action the WAM learned from; it only
  lacks the steering.
- `full@matched`: `full` given the same: the demo's demonstrations plus the WAM's post-training sets, each with
  its prior cache from the shipped WAM (`train --extra-priors`), through the WAM's encoder. Against
  `baseline@matched` it asks whether steering pays once both arms have every frame the WAM learned from (the
  policy's priors on the WAM's own training frames, as Cosmos Policy's on its LIBERO demonstrations).
  With a world-action WAM (`train-wam --trajectory inverse`, whose actions came from the demo's own demonstrations
  and whose corpus was action-free) the WAM's action data are the demo's: both matched arms then train on the demo's
  demonstrations alone, through the WAM's encoder (what the WAM saw beyond the policy is its encoder and the
  action-free corpus, which no prior-free policy can learn actions from).
- `wam-only` on every axis (the demo evaluates it unperturbed only): the WAM's own trajectory executed.
- with `--view-swap P`, the extension rows: `full@view-swap` (the demo's `full` trained with `train --view-swap P`:
  a share P of its samples see another sample's images, the prior kept) and `baseline@view-swap`, the same
  augmentation given to `baseline`, both on the demo's data through the policy's encoder.

Then the paired differences the fair fight's targets name (full − baseline, full − wam-only, full −
baseline@matched, and full@matched − baseline@matched; Total and per axis, 95 % bootstrap over episodes) and the per-axis check `full` >= max(`baseline`,
`wam-only`) − 3, into OUT/fair_fight.md. Every stage is skipped when done with the same settings and resumes after
a crash (`experiments/stages.py`). Two lanes share the two cores: the matched baseline trains on one while
`wam-only` evaluates and the extra sets' priors are computed on the other, then `full@matched` trains beside the
matched baseline's evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from worldpilot.eval.compare import load_eval
from worldpilot.eval.report import format_diff, paired_difference
from worldpilot.experiments.demo import preset_for
from worldpilot.experiments.recipe import PRETRAINED, PRETRAINED_WAMS, eval_command, train_command
from worldpilot.experiments.stages import Stages

AXES = ("camera", "robot", "language", "light", "background", "noise", "layout")
WAM_ENCODER = PRETRAINED / "tabletop_wam_encoder"


def _eval(pr, checkpoint: Path, out: Path, workers: int, wam: Path | None) -> list[str]:
    return eval_command(pr, checkpoint, out, wam=wam, workers=workers, suite="tabletop",
                        more=["--episodes", str(pr.eval_episodes), "--videos", "0"])


def _rate(recs: list[dict], group: str | None) -> float:
    sel = [r["success"] for r in recs if (r["group"] == group if group else r["group"] != "id")]
    return 100.0 * sum(sel) / max(1, len(sel))


def report(evals: dict[str, Path]) -> str:
    recs = {name: load_eval(d)[1] for name, d in evals.items()}
    keys = set.intersection(*({r["key"] for r in rs} for rs in recs.values()))
    recs = {n: [r for r in rs if r["key"] in keys] for n, rs in recs.items()}
    groups = ("id", *AXES)
    lines = [f"Success, % (the {len(keys)} episodes every arm evaluated):", "",
             "| arm | " + " | ".join(groups) + " | Total |", "| --- |" + " ---: |" * (len(groups) + 1)]
    for n, rs in recs.items():
        lines.append(f"| {n} | " + " | ".join(f"{_rate(rs, g):.0f}" for g in groups) + f" | {_rate(rs, None):.1f} |")
    lines += ["", "Paired differences (points, 95 % bootstrap interval over episodes; p two-sided):", "",
              "| difference | " + " | ".join(groups) + " | Total | p (Total) |", "| --- |" + " ---: |" * (len(groups) + 2)]
    # an extension row full@X (any X but the matched arm, a target of its own) is paired with baseline@X (the same
    # extra data or augmentation), wam-only and full, and both its arms stay out of the full − ... rows
    ext = [n.removeprefix("full@") for n in recs if n.startswith("full@") and n != "full@matched"]
    own = {f"{side}@{x}" for x in ext for side in ("full", "baseline")}
    pairs = [("full", n) for n in recs if n not in ("full", "full@matched") and n not in own]
    pairs += [("full@matched", n) for n in ("baseline@matched", "full") if "full@matched" in recs and n in recs]
    pairs += [(f"full@{x}", n) for x in ext for n in (f"baseline@{x}", "wam-only", "full") if n in recs]
    for a, b in pairs:
        d = paired_difference(recs[a], recs[b])
        lines.append(f"| {a} − {b} | " + " | ".join(format_diff(d.get(g)) for g in groups)
                     + f" | {format_diff(d['total'])} | {d['total']['p']:.4f} |")
    if {"baseline", "wam-only"} <= set(recs):
        lines += ["", "Per axis, `full` against the better parent (target: full >= max(baseline, wam-only) − 3):", "",
                  "| axis | full | max(baseline, wam-only) | margin | holds |", "| --- | ---: | ---: | ---: | :---: |"]
        for g in AXES:
            f, best = _rate(recs["full"], g), max(_rate(recs["baseline"], g), _rate(recs["wam-only"], g))
            lines.append(f"| {g} | {f:.0f} | {best:.0f} | {f - best:+.0f} | {'yes' if f >= best - 3 else 'no'} |")
    return "\n".join(lines) + "\n"


def _view_swap_arms(st: Stages, pr, args, demo: Path, wam: Path, out: Path, evals: dict) -> None:
    """full@view-swap and baseline@view-swap: the demo's two arms with `train --view-swap P`, on the demo's data and
    its encoder; trained side by side, evaluated side by side."""
    from worldpilot.experiments.demo import PRETRAINED_ENCODER

    settings = {"demo": str(demo), "preset": args.preset, "seed": args.seed, "wam": str(wam), "view_swap": args.view_swap}
    runs = {n: out / "runs" / n for n in ("full@view-swap", "baseline@view-swap")}

    def train(preset: str, run: Path, steering: dict) -> list[str]:
        resume = ["--resume"] if (run / "state" / "state.json").exists() else []
        return train_command(pr, preset, demo / "data/demos", run, args.seed, encoder=PRETRAINED_ENCODER, **steering,
                             more=["--view-swap", str(args.view_swap), "--save-every",
                                   str(max(50, pr.policy_steps // 10)), "--no-progress", *resume])

    st.run("train-view-swap", settings, [[train("full", runs["full@view-swap"], {"priors": demo / "priors", "wam": wam})],
                                         [train("baseline", runs["baseline@view-swap"], {})]])
    st.run("eval-view-swap", settings, [[_eval(pr, runs["full@view-swap"], out / "eval/full@view-swap", 1, wam)],
                                        [_eval(pr, runs["baseline@view-swap"], out / "eval/baseline@view-swap", 1,
                                               None)]])
    evals.update({n: out / "eval" / n for n in runs})


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demo", type=Path, default=Path("runs/demo"), help="a finished `worldpilot demo --out` directory")
    p.add_argument("--wam-data", type=Path, default=Path("runs/pretrained-wam"),
                   help="the WAM's build directory (`make pretrained-wam`): its demos/ and demos-rand/ datasets")
    p.add_argument("--out", type=Path, default=None, help="where the arms go (default: DEMO/fair-fight)")
    p.add_argument("--preset", default="default", help="the demo's preset (its recipe sizes the arms)")
    p.add_argument("--seed", type=int, default=0, help="the demo's seed")
    p.add_argument("--view-swap", type=float, default=0.0, metavar="P",
                   help="also train and evaluate full@view-swap and baseline@view-swap at this share (0: not)")
    p.add_argument("--no-full-matched", dest="full_matched", action="store_false",
                   help="skip the `full@matched` arm (about a third of the time)")
    p.add_argument("--report", action="append", default=[], metavar="ARM=DIR",
                   help="print only the report over these finished evaluations (repeat; arms: baseline, full, "
                        "wam-only, baseline@matched, full@matched, full@view-swap, baseline@view-swap); trains nothing")
    args = p.parse_args()
    if args.report:
        arms = dict(a.split("=", 1) for a in args.report if "=" in a)
        bad = [a for a in args.report if "=" not in a] + [f"{n}={d}" for n, d in arms.items()
                                                          if not (Path(d) / "episodes.jsonl").is_file()]
        if bad or not {"baseline", "full"} <= set(arms):
            sys.exit(f"fair_fight --report: expected ARM=DIR with a finished evaluation (episodes.jsonl) in DIR, "
                     f"`baseline` and `full` among them; found {bad or sorted(arms)}")
        print(report({n: Path(d) for n, d in arms.items()}), end="")
        return 0
    out = args.out or args.demo / "fair-fight"
    demo, pr = args.demo, preset_for("tabletop", args.preset)
    # the WAM the demo steered by: its stage marker holds the mode (shipped, or trained in the demo), its prior
    # cache's manifest the WAM itself (a demo made before the shipped default changed names the one it used)
    stamp_file = demo / ".stages" / "wam+train+eval.json"
    stamp = json.loads(stamp_file.read_text())["settings"] if stamp_file.exists() else {}
    wam = PRETRAINED_WAMS["tabletop"] if stamp.get("wam", "shipped") == "shipped" else demo / "wam"
    manifest = demo / "priors" / "manifest.json"
    named = Path(json.loads(manifest.read_text()).get("wam") or "") if manifest.exists() else None
    if named is not None and named.is_dir():
        wam = named
    world_action = (wam / "wam.json").exists() and \
        json.loads((wam / "wam.json").read_text())["config"].get("trajectory", "policy") == "inverse"
    # the WAM's own action data beyond the demo's: none for a world-action WAM (its actions were the demo's)
    extra = () if world_action else (args.wam_data / "demos", args.wam_data / "demos-rand")
    needed = [demo / "data/demos", demo / "runs/full/checkpoint", demo / "runs/wam-only/checkpoint",
              demo / "eval/baseline/episodes.jsonl", demo / "eval/full/episodes.jsonl", stamp_file,
              *extra, WAM_ENCODER / "encoder.json"]
    missing = [str(x) for x in needed if not x.exists()]
    if missing:
        sys.exit(f"fair_fight: expected a finished demo and the WAM's build data; missing {missing} (run `make demo` "
                 "and `make pretrained-wam`, or pass --demo / --wam-data)")
    st = Stages(out, tag="fair-fight")
    base = {"demo": str(demo), "preset": args.preset, "seed": args.seed, "wam": str(wam),
            **({"world_action": True} if world_action else {})}
    extra_priors = [out / "priors" / d.name for d in extra]
    matched, full_matched = out / "runs" / "baseline@matched", out / "runs" / "full@matched"

    def train(preset: str, run: Path, steering: dict, more: list) -> list[str]:
        resume = ["--resume"] if (run / "state" / "state.json").exists() else []
        return train_command(pr, preset, demo / "data/demos", run, args.seed, encoder=WAM_ENCODER, extra_data=extra,
                             **steering, more=[*more, "--save-every", str(max(50, pr.policy_steps // 10)),
                                               "--no-progress", *resume])

    t0 = time.time()
    st.run("train-matched+eval-wam-only", base,
           [[train("baseline", matched, {}, [])],
            [_eval(pr, demo / "runs/wam-only", out / "eval/wam-only", 1, wam),
             *[["precompute", "--wam", str(wam), "--data", str(d), "--out", str(p), "--no-progress"]
               for d, p in zip(extra, extra_priors)]]])
    evals = {"baseline": demo / "eval/baseline", "full": demo / "eval/full", "wam-only": out / "eval/wam-only",
             "baseline@matched": out / "eval/baseline@matched"}
    if args.full_matched:
        full_train = train("full", full_matched, {"priors": demo / "priors", "wam": wam},
                           [a for p in extra_priors for a in ("--extra-priors", str(p))])
        st.run("train-full-matched+eval-matched", base,
               [[full_train], [_eval(pr, matched, out / "eval/baseline@matched", 1, None)]])
        st.run("eval-full-matched", base, [_eval(pr, full_matched, out / "eval/full@matched", pr.eval_workers, wam)])
        evals["full@matched"] = out / "eval/full@matched"
    else:
        st.run("eval-matched", base, [_eval(pr, matched, out / "eval/baseline@matched", pr.eval_workers, None)])
    if args.view_swap:
        _view_swap_arms(st, pr, args, demo, wam, out, evals)
    text = report(evals)
    text = f"# The fair fight's arms ({demo}, preset {args.preset})\n\n{text}\nthis invocation: {time.time() - t0:.0f} s\n"
    (out / "fair_fight.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
