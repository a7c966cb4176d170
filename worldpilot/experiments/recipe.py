"""The recipe an experiment trains and evaluates with, and the one builder of its `train` and `eval` commands.

The demo (`worldpilot demo`) and the study (`worldpilot study`) size their runs with the same `Recipe` (the demo's
presets, the study's grids) and build every policy's command lines here, so a setting of the recipe (the lead
weight, the replan interval, ...) is written once and reaches both the same way. Every command line they run is
`command(NAME, **settings)`: the command's own settings dataclass, built from field names and written out by
`worldpilot.settings.to_argv`, so that no flag is spelled by hand and each one parses back to what was meant.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from pathlib import Path

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
# the shipped encoder (encoder.json + encoder.safetensors), made by `make pretrained-encoder`
PRETRAINED_ENCODER = PRETRAINED / "tabletop_encoder"
# the shipped feature WAM the demo and the study steer by (wam.json + model.safetensors; its encoder in
# tabletop_wam_encoder), `make pretrained-wam`: the world-action WAM v4, whose trajectory is inverse dynamics on its
# own predicted future, trained on the demo's 490 demonstrations (seed 0) plus a 980-episode action-free corpus from
# the training pool, with two cross-fit fold WAMs in cross_fit/ that give each of those demonstrations priors from a
# model that never saw it (`precompute` finds them; docs/wam.md, "Cross-fitting")
PRETRAINED_WAMS = {"tabletop": PRETRAINED / "tabletop_wam_v4"}
# v3, the WAM the demo steered by until 2026-12-25 (its trajectory from a separate baseline-preset policy, trained
# on demonstrations of its own, seed 100): the README's and docs' earlier figures were measured with it
PRETRAINED_WAM_V3 = PRETRAINED / "tabletop_wam"
# per suite (Metaworld's: `make pretrained-encoder-metaworld`, docs/metaworld.md)
PRETRAINED_ENCODERS = {"tabletop": PRETRAINED_ENCODER, "metaworld": PRETRAINED / "metaworld_encoder"}
# the evaluation's episode cap per suite, where the demo and the study stop episodes (the tabletop: each task's own).
# Metaworld's episodes run at 80 Hz for up to 500 steps (the scripted experts need 53-153 on average,
# docs/metaworld.md); LIBERO-Object's expert needs ~145 of the suite's 280 (docs/libero.md)
METAWORLD_EVAL_MAX_STEPS = 250
LIBERO_EVAL_MAX_STEPS = 220
SUITE_EVAL_MAX_STEPS = {"metaworld": METAWORLD_EVAL_MAX_STEPS, "libero": LIBERO_EVAL_MAX_STEPS}


@dataclass(frozen=True)
class Recipe:
    """How much data, training and evaluation a run gets, and the recipe's settings (README, "the recipe")."""

    demos: int  # expert demonstrations (the VLA's and the WAM's action post-training data)
    corpus: int  # visually randomized action-free episodes (the VAE WAM's "video pretraining")
    # a WAM trained in the run: its training steps, in all over its three phases (VAE, pretraining, action post-training)
    wam_train_steps: int
    policy_steps: int
    batch_size: int
    eval_episodes: int  # per (axis, level); the unperturbed group gets 5x
    eval_workers: int = 2
    eval_envs: int = 16  # envs a worker steps in lockstep (the policy's batch)
    # DART-style shoves near each approach's end in the demonstrations (`collect --kick`), and closed-loop
    # execution (replan every 2 actions): together 107/140 fresh scenes against 87/140 without either (recipe
    # probe, README); either alone moved little
    kick: float = 0.5
    replan_every: int = 2
    # the chunk loss weighs the replan_every actions that get executed this many times the others (`train
    # --lead-weight`): 129/140 fresh scenes against 107/140 with the uniform loss (4: 121, 16: 120; recipe probe)
    lead_weight: float = 8.0
    # the steered policies' share of training samples that see another sample's images, the prior kept (`train
    # --view-swap`): where the policy's own view is wrong, only the WAM's prior tells the scene. With the shipped
    # WAM v2, `full` + 0.25 gained +8.0 [+3.1, +12.9] Total over `baseline` where `full` without gained +4.0
    # (docs/measurements.md, "The view-swap lever"); the prior-free policies never get it
    view_swap: float = 0.0
    videos: int = 4
    lr: float = 5e-4
    eval_max_steps: int | None = None  # cap on episode length (smoke only: untrained policies run to the limit)
    # grounding set for an encoder pretrained in the run (demo --encoder-source train, a study cell's)
    scenes: int = 40000
    encoder_steps: int = 2500  # ... and its steps
    wam_only_episodes: int = 14  # demo: per level of the unperturbed group (x 5 levels)
    # demo (--encoder-source): "pretrained" starts from PRETRAINED_ENCODER; "train" pretrains it in the demo
    encoder_source: str = "pretrained"
    # demo (--wam-source): "shipped" steers by the suite's shipped feature WAM (PRETRAINED_WAMS); "train" trains the
    # VAE WAM in the demo on its demonstrations and randomized corpus (the suites without a shipped WAM)
    wam_source: str = "shipped"
    # demo: the learning curve, snapshots of each policy at this many evenly spaced steps (`train --snapshot-every`),
    # each evaluated unperturbed on curve_episodes per level (x 5 levels); 0 = none
    curve_points: int = 0
    curve_episodes: int = 14

    def record(self) -> dict:
        """The recipe as the demo's and the study's stage records (and study.json's "sizes") hold it: under the
        names those were first written with (RECORD_KEYS), so that a finished stage still resumes as done."""
        return {RECORD_KEYS.get(k, k): v for k, v in asdict(self).items()}


# a Recipe field -> its key in the records written before it was renamed (a WAM's training steps were `wam_steps`,
# the name the checkpoint gives the WAM's denoising steps)
RECORD_KEYS = {"wam_train_steps": "wam_steps", "encoder_source": "encoder", "wam_source": "wam"}


@functools.cache
def settings_of(name: str):
    """The settings dataclass of `worldpilot NAME` (`TrainRun` for train, `EvalRun` for eval, ...), found through the
    command line's table as `worldpilot NAME` finds it (experiments/ imports no train/ module, docs/design.md §7)."""
    from worldpilot.cli import COMMANDS
    from worldpilot.settings import command_settings

    return command_settings(COMMANDS[name][0])


def command(name: str, **values) -> list[str]:
    """`worldpilot NAME` with these settings (field names, a nested dataclass's too, as `build` takes them): the
    command's settings object, written by `to_argv` with the given fields first, in their order and even at their
    default (the study's cells resume only under the commands they were started with), None and a switch left off
    not at all. The one way the demo and the study spell a command line: no flag is written by hand."""
    from worldpilot.settings import build, to_argv

    return [name, *to_argv(build(settings_of(name), **values), first=values)]


def train_command(r: Recipe, preset: str, data: Path | str, out: Path | str, seed: int, *,
                  priors: Path | str | None = None, wam: Path | str | None = None, encoder: Path | str | None = None,
                  extra_data: tuple = (), more: tuple | list = (), also: dict | None = None) -> list[str]:
    """`worldpilot train` for one policy of the recipe (one thread: runs share the cores); `also`: more of train's
    settings by field name (e.g. {"no_progress": True}), over the recipe's; `more`: flags appended as written."""
    values = {"data": str(data), "extra_data": tuple(str(d) for d in extra_data),
              **({"priors": str(priors), "wam": str(wam) if wam else None} if priors else {}),
              "preset": preset, "out": str(out), "steps": r.policy_steps, "batch_size": r.batch_size, "lr": r.lr,
              "seed": seed, "threads": 1, "lead_weight": r.lead_weight, "lead_steps": r.replan_every,
              **({"view_swap": r.view_swap} if priors and r.view_swap else {}),
              **({"encoder": str(encoder)} if encoder else {})}
    return [*command("train", **{**values, **(also or {})}), *more]


def eval_command(r: Recipe, checkpoint: Path | str, out: Path | str, *, wam: Path | str | None = None,
                 workers: int = 1, suite: str | None = None, max_steps: int | None = None,
                 more: tuple | list = (), also: dict | None = None) -> list[str]:
    """`worldpilot eval` of one checkpoint at the recipe's execution settings; `also`: more of eval's settings by
    field name (episodes, axes...), `more`: flags appended as written; `max_steps` defaults to the recipe's cap."""
    cap = max_steps or r.eval_max_steps
    values = {"checkpoint": str(checkpoint), **({"suite": suite} if suite else {}),
              **({"wam": str(wam)} if wam else {}), "out": Path(out), "workers": workers,
              "envs_per_worker": r.eval_envs, "replan_every": r.replan_every}
    argv = command("eval", **{**values, **(also or {}), **({"max_steps": cap} if cap else {})})
    end = len(argv) - (2 if cap else 0)  # the cap's two words stay last, after `more` (`first` keeps the order)
    return [*argv[:end], *more, *argv[end:]]
