"""`worldpilot demo`: the whole chain on the embedded default, World Pilot against its baseline.

collect demonstrations and the WAM's visually randomized corpus -> train the WAM and precompute its prior
cache -> train `baseline` and `full` from the same pretrained image-language encoder -> evaluate both on the
unperturbed suite and the 7 perturbation axes, on the same episodes -> print the side-by-side table, the
paired difference, per-task success and `wam-only` (the WAM's own trajectory executed).

The encoder is the analogue of the paper's pretrained VLM: by default the demo starts from the one shipped in
`worldpilot/pretrained/tabletop_encoder` (built by `make pretrained-encoder`, docs/encoder.md), as a VLA
starts from downloaded VLM weights; `--encoder-source train` renders the grounding set and pretrains it inside the
demo instead (the smoke recipe does, on a tiny set). Two lanes share the two cores: the WAM's prior cache and
the policies that need priors on one, the prior-free policies (`baseline`) on the other, each trained and then
evaluated on one worker (a steered policy's first half of episodes there, the second half after the lanes on both
cores, the halves then merged).

Every stage runs as its own process (so memory is returned between stages), shows its progress, is
skipped when its output exists and was made with the same settings, and resumes after a crash.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from worldpilot.errors import UserError
from worldpilot.experiments.recipe import (
    PRETRAINED_ENCODER,
    PRETRAINED_ENCODERS,
    PRETRAINED_WAMS,
    SUITE_EVAL_MAX_STEPS,
    Recipe,
    command,
    eval_command,
    train_command,
)
from worldpilot.experiments.stages import Stages
from worldpilot.settings import add_fields, from_args, setting

__all__ = ["PRESETS", "PRETRAINED_ENCODER", "PRETRAINED_ENCODERS", "PRETRAINED_WAMS", "preset_for", "run"]


PRESETS = {
    # <= 3 minutes: every stage runs end to end on tiny amounts; the numbers mean nothing
    "smoke": Recipe(demos=8, corpus=4, wam_train_steps=20, policy_steps=30, batch_size=8, eval_episodes=1,
                        videos=1, eval_max_steps=15, scenes=600, encoder_steps=20, wam_only_episodes=1,
                        encoder_source="train", curve_points=2, curve_episodes=1),
    # <= 30 minutes on a 2-core CPU (from the shipped encoder). The paper's recipe: no view swaps (`train
    # --view-swap`, an extension the prior-free arms never got; docs/protocol.md)
    "default": Recipe(demos=490, corpus=80, wam_train_steps=1900, policy_steps=3500, batch_size=64,
                          eval_episodes=20),
    # the longer recipe (<= 2 h on a 2-core CPU): twice the demonstrations, ~3x the steps (with --encoder-source train
    # also the shipped encoder's grounding set and steps)
    "long": Recipe(demos=980, corpus=160, wam_train_steps=4000, policy_steps=12000, batch_size=64, eval_episodes=20,
                       scenes=100000, encoder_steps=6000, curve_points=6),
}


# --suite metaworld: the same recipe, sized for its costlier episodes (up to 250 steps of ~7 ms of rendering and
# physics, ~81 frames a demonstration to precompute): the default at 350 demonstrations (35 per MT10 task), 2,500
# policy steps and 6 episodes per (axis, level) (30 unperturbed) fits 30 minutes; with 490, 3,500 and 10 it took
# 37 (docs/metaworld.md). The other presets only evaluate fewer episodes
# (no view swaps: they were measured with the tabletop's shipped WAM only, not with the VAE WAM these suites train)
METAWORLD_PRESETS = {name: replace(pr, eval_episodes=min(pr.eval_episodes, 6),
                                   wam_only_episodes=min(pr.wam_only_episodes, 6), wam_source="train",
                                   view_swap=0.0)
                     for name, pr in PRESETS.items()}
METAWORLD_PRESETS["default"] = replace(METAWORLD_PRESETS["default"], demos=350, policy_steps=2500)
# Metaworld's smoke run checks the chain on its suite; the learning curve is the same code as the tabletop's (tested
# there), and a grounding scene costs ~4x a tabletop one, so it renders fewer and skips the curve
METAWORLD_PRESETS["smoke"] = replace(METAWORLD_PRESETS["smoke"], scenes=600, curve_points=0)


# --suite libero (LIBERO-Object's 10 tasks; the `libero` extra): a control step costs ~50 ms alone and ~115 ms with
# both cores busy (25 physics substeps in Python, two renders), so a demonstration (~145 steps) costs ~17 s of a
# core and a failed evaluation episode (220 steps) ~25 s; an env holds ~0.9 GB, so an eval worker steps 3 in
# lockstep. No encoder ships for LIBERO: the demo renders a grounding set of expert frames and pretrains one. The
# default (10 demonstrations a task, 1,200 policy steps, 1 episode per (axis, level): 40 per policy, episodes capped
# at 220 steps where LIBERO-Object's limit is 280) is sized to <= 2 h on 2 cores (docs/libero.md has the measured
# wall time, and the intervals so few episodes give); `long` (about 5 h) doubles the data, ~3x the policy steps, 4x
# the episodes
LIBERO_PRESETS = {
    "smoke": replace(PRESETS["smoke"], demos=4, corpus=2, scenes=200, eval_max_steps=10, curve_points=0, eval_envs=3,
                     wam_source="train", view_swap=0.0),
    "default": Recipe(demos=100, corpus=20, wam_train_steps=1500, policy_steps=1200, batch_size=64,
                      eval_episodes=1, eval_envs=3, wam_only_episodes=1, videos=2, scenes=2400, encoder_steps=1500,
                      encoder_source="train", wam_source="train"),
    "long": Recipe(demos=200, corpus=40, wam_train_steps=3000, policy_steps=4000, batch_size=64, eval_episodes=4,
                   eval_envs=3, wam_only_episodes=4, videos=2, scenes=4000, encoder_steps=3000, encoder_source="train",
                   wam_source="train"),
}


def preset_for(suite: str, name: str) -> Recipe:
    return {"metaworld": METAWORLD_PRESETS, "libero": LIBERO_PRESETS}.get(suite, PRESETS)[name]


@dataclass(frozen=True)
class DemoRun:
    """One `worldpilot demo` run; its flags are derived from these fields (worldpilot/settings.py)."""

    recipe: str = setting("default", "the demo's size: its data, training and evaluation budget (smoke: minutes, "
                                     "the numbers mean nothing)", choices=sorted(PRESETS), was="--preset")
    out: str = setting("runs/demo", "output directory (re-use it to resume or skip stages)")
    policies: str = setting("baseline,full", "presets to train and compare")
    seed: int = setting(0)
    suite: str = setting("tabletop", "benchmark: the embedded tabletop, Metaworld's MT10 (its own shipped encoder and "
                                     "sizes, docs/metaworld.md) or LIBERO-Object (the `libero` extra; its encoder "
                                     "pretrained in the demo, docs/libero.md)", choices=("tabletop", "metaworld", "libero"))
    encoder_source: str | None = setting(None, "start from the suite's shipped pretrained encoder, or render the "
                                               "suite's grounding set and pretrain one inside the demo (about 20 more "
                                               "minutes on 2 cores); default: the recipe's (smoke, and every LIBERO "
                                               "recipe: train)", kind=str, choices=("pretrained", "train"),
                                         was="--encoder")
    libero_axes: str | None = setting(None, "--suite libero: the seeded axes' mechanisms its evaluations use, as `eval "
                                            "--libero-axes` (official, LIBERO-Plus's own, by default; worldpilot: the "
                                            "earlier ones, which docs/libero.md's demo figures were measured with)",
                                      kind=str, metavar="official|worldpilot")
    wam_source: str | None = setting(None, "steer by the suite's shipped feature WAM (the tabletop's, `make "
                                           "pretrained-wam`), or train the VAE WAM inside the demo on its "
                                           "demonstrations and randomized corpus; default: shipped where one ships "
                                           "(the tabletop), else train", kind=str, choices=("shipped", "train"),
                                     was="--wam")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, DemoRun)


def _needs_prior(preset: str) -> bool:
    from worldpilot.config import make_config

    return make_config(preset).needs_prior


def _encoder(st: Stages, pr: Recipe, mode: str, out: Path, seed: int, wam_lane: list,
             suite: str = "tabletop") -> Path:
    """The pretrained encoder's directory. `train` renders the grounding set (both cores), then pretrains the
    encoder on one core while `wam_lane` (the WAM, its prior cache) runs on the other; `pretrained` is the
    shipped one, checked here so that a missing file fails before anything is trained."""
    if mode == "pretrained":
        from worldpilot.fileio import matches_sha256

        shipped = PRETRAINED_ENCODERS[suite]
        # the trainer checks the format and settings (train/ may not be imported here); here only the files
        try:
            ok = matches_sha256(shipped / "encoder.safetensors", json.loads(
                (shipped / "encoder.json").read_text())["files"]["encoder.safetensors"])
        except (OSError, ValueError, KeyError, TypeError):
            ok = False
        if not ok:
            make = "pretrained-encoder" + ("" if suite == "tabletop" else f"-{suite}")
            raise UserError(f"demo: the shipped encoder in {shipped} is missing or damaged (encoder.json "
                             f"unreadable, or encoder.safetensors' sha256 differs from it); rebuild it with "
                             f"`make {make}` or run the demo with --encoder-source train")
        return shipped
    enc = out / "encoder"
    enc_run = {"suite": suite, "out": enc, "scenes": pr.scenes, "steps": pr.encoder_steps, "seed": seed,
               "threads": 1}
    # steps 0: render the set only, on both cores
    st.run("grounding-set", {"scenes": pr.scenes, "seed": seed},
           [command("pretrain-encoder", **{**enc_run, "steps": 0, "workers": 2})])
    st.run("encoder+wam+priors", {"scenes": pr.scenes, "encoder_steps": pr.encoder_steps,
                                  "wam_steps": pr.wam_train_steps, "seed": seed},
           [command("pretrain-encoder", **enc_run, workers=1), wam_lane])
    return enc


def _shipped_wam(suite: str) -> Path:
    """The suite's shipped feature WAM, checked here so that a missing file fails before anything runs."""
    from worldpilot.fileio import matches_sha256

    shipped = PRETRAINED_WAMS.get(suite)
    if shipped is None:
        raise UserError(f"demo: --wam-source shipped: no WAM ships for suite {suite!r} (only for "
                         f"{sorted(PRETRAINED_WAMS)}); run it with --wam-source train")
    try:
        ok = matches_sha256(shipped / "model.safetensors", json.loads((shipped / "wam.json").read_text())["hash"])
    except (OSError, ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        raise UserError(f"demo: the shipped WAM in {shipped} is missing or damaged (wam.json unreadable, or "
                         "model.safetensors' sha256 differs from it); rebuild it with `make pretrained-wam` or run the "
                         "demo with --wam-source train")
    return shipped


# a steered policy's evaluation in two halves: shard 0 in its own lane once it is trained (one worker, beside
# `baseline`'s evaluation), shard 1 after the lanes on both cores; then merged into eval/<name> (`eval --merge`)
EVAL_SHARDS = 2


def _eval_cmd(out: Path, name: str, pr: Recipe, wam: Path | None, workers: int, extra: dict,
              suite: str = "tabletop", shard: int | None = None) -> list[str]:
    """`eval` of policy `name` with `extra` (eval's settings by field name: episodes, videos, ...), on its shard
    of the episodes if one is given."""
    cap = pr.eval_max_steps or SUITE_EVAL_MAX_STEPS.get(suite)
    dest, part = out / "eval" / name, {}
    if shard is not None:
        dest, part = _shard_dir(out, name, shard), {"shard": (shard, EVAL_SHARDS)}
    return eval_command(pr, out / "runs" / name, dest, wam=wam, workers=workers, suite=suite,
                        max_steps=cap, also={**dict(extra), **part})


def _eval_steered(st: Stages, out: Path, pr: Recipe, wam: Path, steered: list[str], evals: dict, base: dict,
                  suite: str) -> None:
    """Each steered policy's eval stage: the second half of its evaluation on both cores, then the halves merged
    (where its lane evaluated the whole, `_halves`, the same evaluation, which finds every episode done)."""
    for name in steered:
        rest = ([_eval_cmd(out, name, pr, wam, pr.eval_workers, evals, suite, shard=1), _merge_cmd(out, name)]
                if _halves(suite) else [_eval_cmd(out, name, pr, wam, pr.eval_workers, evals, suite)])
        st.run(f"eval-{name}", {**base, "policy": name}, [rest])


def _halves(suite: str) -> bool:
    """Whether a steered evaluation is split in halves: not where envs are heavy (LIBERO: ~0.9 GB each, so two
    workers after the lanes would double the memory; its lane evaluates the whole and the eval stage finds it done)."""
    from worldpilot.sim.suites import get_suite

    return not get_suite(suite).heavy_envs


def _shard_dir(out: Path, name: str, shard: int) -> Path:
    return out / "eval" / "shards" / name / str(shard)


def _merge_cmd(out: Path, name: str) -> list[str]:
    return command("eval", merge=tuple(_shard_dir(out, name, i) for i in range(EVAL_SHARDS)),
                   out=out / "eval" / name)


def _collect(st: Stages, pr: Recipe, args, demos: Path, corpus: Path, tag: dict, wam_mode: str) -> None:
    """The demonstrations and (for a WAM trained here) its visually randomized corpus (`tag`: the suite, when not the
    tabletop)."""
    kick = pr.kick if args.suite == "tabletop" else 0.0  # the kicks are the tabletop expert's
    # Metaworld's and LIBERO's episodes render every step (~1 s and ~8 s each): on both cores; the tabletop's too
    # from 100 episodes (490 in 114 s on one worker; the files are byte-identical at 1 and 2 workers, each episode
    # seeded alone), while a smoke run's few would wait longer for a second process than for its episodes
    many = args.suite in ("metaworld", "libero") or pr.demos >= 100
    workers = {"workers": 2} if many else {}
    st.run("collect-demos", {"episodes": pr.demos, "seed": args.seed, "kick": kick, **tag},
           [command("collect", suite=args.suite, episodes=pr.demos, out=demos, seed=args.seed, kick=kick, **workers)])
    if wam_mode == "shipped":  # the shipped WAM was pretrained elsewhere: no corpus to collect
        return
    st.run("collect-corpus", {"episodes": pr.corpus, "seed": args.seed, **tag},
           [command("collect", suite=args.suite, episodes=pr.corpus, out=corpus, randomize="visual",
                    seed=args.seed + 1000, **workers)])


def run(args) -> int:
    args = from_args(args, DemoRun)  # a parsed command line, or a DemoRun
    pr = preset_for(args.suite, args.recipe)
    out = Path(args.out)
    st = Stages(out)
    policies = [p for p in args.policies.split(",") if p]
    demos, corpus, wam, priors = out / "data/demos", out / "data/corpus", out / "wam", out / "priors"
    t_start = time.time()
    mode = args.encoder_source or pr.encoder_source
    if mode == "pretrained" and args.suite not in PRETRAINED_ENCODERS:  # before anything runs
        raise UserError(f"demo: --encoder-source pretrained: no encoder ships for suite {args.suite!r} (only for "
                         f"{sorted(PRETRAINED_ENCODERS)}); run it with --encoder-source train")
    tag = {} if args.suite == "tabletop" else {"suite": args.suite}
    wam_mode = args.wam_source or pr.wam_source
    if wam_mode == "shipped":
        wam = _shipped_wam(args.suite)
    axes = _libero_style(args.suite, args.libero_axes)  # before anything runs
    base = {"preset": args.recipe, "seed": args.seed, **pr.record(), "encoder": mode, "wam": wam_mode, **tag,
            **axes}
    _collect(st, pr, args, demos, corpus, tag, wam_mode)
    wam_lane = [] if wam_mode == "shipped" else [
        command("train-wam", kind="vae", data=str(demos), pretrain_data=str(corpus), out=str(wam),
                steps=pr.wam_train_steps, seed=args.seed, threads=1, resume=(wam / "train_state").exists())]
    wam_lane.append(command("precompute", wam=str(wam), data=str(demos), out=str(priors)))
    enc = _encoder(st, pr, mode, out, args.seed, wam_lane, args.suite)
    if mode == "train":
        wam_lane = []  # done beside the encoder

    def train_cmd(name: str) -> list[str]:
        run_dir = out / "runs" / name
        steering = {"priors": priors, "wam": wam} if _needs_prior(name) else {}
        snapshots = {"snapshot_every": max(1, pr.policy_steps // pr.curve_points)} if pr.curve_points else {}
        return train_command(pr, name, demos, run_dir, args.seed, encoder=enc, **steering,
                             also={"save_every": max(50, pr.policy_steps // 10), **snapshots,
                                   "resume": (run_dir / "state" / "state.json").exists()})

    steered = [n for n in policies if _needs_prior(n)]
    free = [n for n in policies if not _needs_prior(n)]
    evals = {"episodes": pr.eval_episodes, "videos": pr.videos, **axes}
    lanes = _lanes(out, pr, args.suite, wam, wam_lane, train_cmd, steered, free, evals)
    st.run("wam+train+eval", {**base, "policies": policies}, [ln for ln in lanes if ln])
    st.run("wam-only", {"wam": str(wam)},
           [command("train", data=str(demos), priors=str(priors), wam=str(wam), preset="wam-only",
                    out=str(out / "runs" / "wam-only"), no_progress=True)])
    _eval_steered(st, out, pr, wam, steered, evals, base, args.suite)
    st.run("eval-wam-only", {**base, "policy": "wam-only"},
           [_eval_cmd(out, "wam-only", pr, wam, pr.eval_workers,
                      {"axes": (), "episodes": pr.wam_only_episodes, "videos": 0, **axes}, args.suite)])

    if pr.curve_points:
        _curve(st, out, pr, policies, wam, base, args.suite)
    summary = _summary(out, policies, args.recipe, st.timings, time.time() - t_start, enc, wam)
    (out / "summary.md").write_text(summary)
    print("\n" + summary)
    print(f"files: {out}/summary.md, {out}/eval/<preset>/(results.json, table.md, *.png, videos/), "
          f"{out}/runs/<preset>/checkpoint, {out}/wam, {out}/priors")
    return 0


def _libero_style(suite: str, style: str | None) -> dict:
    """The `libero_axes` setting the demo's evaluations get (suite libero: the given style or the default)."""
    from worldpilot.sim.libero.axes import style_for

    style = style_for(suite, style, "demo: --libero-axes")
    return {} if style is None else {"libero_axes": style}


def _lanes(out: Path, pr: Recipe, suite: str, wam: Path, wam_lane: list, train_cmd, steered: list[str],
           free: list[str], evals: dict) -> list[list[list[str]]]:
    """One core: the WAM's priors and the steered policies, trained, then the first half of each one's evaluation
    (one worker); the other: the prior-free ones, trained and evaluated. A steered evaluation (the WAM online at
    every decision) costs more than the prior-free one, so half of it fills the steered lane while `baseline`
    evaluates, and the other half runs on both cores after the lanes (`run`'s eval stages)."""
    shard = 0 if _halves(suite) else None  # LIBERO's heavy envs: the whole evaluation in the lane, as before
    steered_evals = [_eval_cmd(out, n, pr, wam, 1, evals, suite, shard=shard) for n in steered]
    return [wam_lane + [train_cmd(n) for n in steered] + steered_evals,
            [train_cmd(n) for n in free] + [_eval_cmd(out, n, pr, None, 1, evals, suite) for n in free]]


def _curve(st: Stages, out: Path, pr: Recipe, policies: list[str], wam: Path, base: dict, suite: str) -> None:
    """The learning curve: every policy's snapshots evaluated unperturbed (one lane, one worker, per policy), then
    out/curve.json and out/curve.png (success against training minutes)."""
    snaps = {name: sorted((out / "runs" / name / "snapshots").glob("step_[0-9]*[0-9]")) for name in policies}
    lanes = []
    for name in policies:
        lanes.append([eval_command(pr, s, out / "eval" / "curve" / name / s.name, workers=1, suite=suite,
                                   wam=wam if _needs_prior(name) else None,
                                   also={"axes": (), "episodes": pr.curve_episodes, "videos": 0})
                      for s in snaps[name]])
    st.run("curve", {**base, "policies": policies}, [ln for ln in lanes if ln])
    from worldpilot.eval import report

    points = {name: [{**json.loads((s / "snapshot.json").read_text()),
                      **report.id_success(json.loads((out / "eval" / "curve" / name / s.name / "results.json")
                                                     .read_text()))}
                     for s in snaps[name]]
              for name in policies}
    (out / "curve.json").write_text(json.dumps(points, indent=2))
    report.plot_curve(points, out / "curve.png")


def _wam_line(wam: Path) -> str:
    """What the summary says of the WAM that steered: its kind, where it came from and its held-out figures."""
    try:
        meta = json.loads((wam / "wam.json").read_text())
    except (OSError, ValueError):
        return ""
    if meta.get("kind") != "feature":
        return f"WAM: the VAE WAM trained in this demo ({wam}, hash {str(meta.get('hash'))[:12]}).\n"
    rep = meta.get("extra", {}).get("report", {})
    world, held = rep.get("world_held_out", {}), rep.get("trajectory_held_out", {})
    where = "shipped" if wam in PRETRAINED_WAMS.values() else "trained elsewhere"
    return (f"WAM: the feature WAM ({where}: {wam}, hash {str(meta.get('hash'))[:12]}); held out, trajectory MSE "
            f"{held.get('traj_mse', '?')} (mean chunk {held.get('traj_mse_mean_chunk', '?')}), future world tokens MSE "
            f"{world.get('latent_mse', '?')} (copying the present {world.get('latent_mse_copy_current', '?')}).\n")


def _summary(out: Path, policies: list[str], preset: str, timings: dict, seconds: float, enc_dir: Path | None,
             wam: Path | None = None) -> str:
    from worldpilot.eval import report

    results = [json.loads((out / "eval" / n / "results.json").read_text()) for n in policies]
    parts = [f"# World Pilot demo ({preset})\n", report.comparison_table(results)]
    if len(policies) >= 2:
        recs = [[json.loads(ln) for ln in (out / "eval" / n / "episodes.jsonl").read_text().splitlines() if ln.strip()]
                for n in policies[:2]]
        diff = report.paired_difference(recs[1], recs[0])
        parts.append("Paired difference on the same episodes (points, 95 % bootstrap interval over episodes):\n\n"
                     + report.paired_markdown(diff, policies[1], policies[0]) + "\n")
    wo = out / "eval" / "wam-only" / "results.json"
    extra = [json.loads(wo.read_text())] if wo.exists() else []
    parts.append("Unperturbed success per task, % (episodes):\n\n"
                 + report.task_table(results + extra, policies + ["wam-only"] * len(extra)))
    enc = enc_dir / "encoder.json" if enc_dir is not None else None
    if enc is not None and enc.exists():
        m = json.loads(enc.read_text())["metrics"]
        where = "shipped" if enc_dir in PRETRAINED_ENCODERS.values() else "trained in this demo"
        parts.append(f"Pretrained encoder ({where}), held-out grounding accuracy: agentview target "
                     f"{m['agentview_target']}, goal {m['agentview_goal']}, wrist target {m['wrist_target']}; "
                     f"target offset {m.get('target_offset_cm_median', '?')} cm (median).\n")
    if wam is not None:
        parts.append(_wam_line(wam))
    curve = out / "curve.json"
    if curve.exists():
        parts.append("Learning curve, unperturbed success against training minutes (curve.png):\n\n"
                     + report.curve_markdown(json.loads(curve.read_text())))
    timing = "\n".join(f"| {k} | {v:.0f} s |" for k, v in timings.items())
    parts.append(f"| stage | time |\n| --- | ---: |\n{timing}\n| total (this invocation) | {seconds:.0f} s |\n")
    return "\n".join(parts)
