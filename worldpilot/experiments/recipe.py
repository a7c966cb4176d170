"""The recipe an experiment trains and evaluates with, and the one builder of its `train` and `eval` commands.

The demo (`worldpilot demo`) and the study (`worldpilot study`) size their runs with the same `Recipe` (the demo's
presets, the study's grids) and build every policy's command lines here, so a setting of the recipe (the lead
weight, the replan interval, ...) is written once and reaches both the same way.
"""

from __future__ import annotations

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


def train_command(r: Recipe, preset: str, data: Path | str, out: Path | str, seed: int, *,
                  priors: Path | str | None = None, wam: Path | str | None = None, encoder: Path | str | None = None,
                  extra_data: tuple = (), more: tuple | list = ()) -> list[str]:
    """`worldpilot train` for one policy of the recipe (one thread: runs share the cores), `more` appended."""
    return ["train", "--data", str(data), *[a for d in extra_data for a in ("--extra-data", str(d))],
            *(["--priors", str(priors), "--wam", str(wam)] if priors else []), "--preset", preset, "--out", str(out),
            "--steps", str(r.policy_steps), "--batch-size", str(r.batch_size), "--lr", str(r.lr), "--seed", str(seed),
            "--threads", "1", "--lead-weight", str(r.lead_weight), "--lead-steps", str(r.replan_every),
            *(["--view-swap", str(r.view_swap)] if priors and r.view_swap else []),
            *(["--encoder", str(encoder)] if encoder else []), *more]


def eval_command(r: Recipe, checkpoint: Path | str, out: Path | str, *, wam: Path | str | None = None,
                 workers: int = 1, suite: str | None = None, max_steps: int | None = None,
                 more: tuple | list = ()) -> list[str]:
    """`worldpilot eval` of one checkpoint at the recipe's execution settings, `more` appended (episodes, axes...);
    `max_steps` defaults to the recipe's cap."""
    cap = max_steps or r.eval_max_steps
    return ["eval", "--checkpoint", str(checkpoint), *(["--suite", suite] if suite else []),
            *(["--wam", str(wam)] if wam else []), "--out", str(out), "--workers", str(workers),
            "--envs-per-worker", str(r.eval_envs), "--replan-every", str(r.replan_every), *more,
            *(["--max-steps", str(cap)] if cap else [])]
