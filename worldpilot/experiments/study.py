"""`worldpilot study`: the paper's tables as a grid of (preset, seed) cells, each trained and evaluated in its own
process, two at a time, resumable per cell.

    worldpilot study --grid paper --out runs/study          # the second edition: the shipped feature WAM, the
                                                            # demo's recipe, 3 seeds, the controls (docs/study.md)
    worldpilot study --grid paper-v1 --out runs/study-v1    # the first edition: VAE WAMs, 1,500-step policies
    worldpilot study --grid breadth-v1 --out runs/study-breadth  # its data-breadth controls without a WAM
    worldpilot study --grid smoke --out runs/study-smoke    # 2 presets x 1 seed, tiny (the test suite runs it)

Shared first (stages of `worldpilot demo`, skipped when done): the demonstrations, the WAM's randomized corpus,
and only the WAMs, prior caches, datasets and encoders the grid's cells need (the shipped feature WAM and the
controls made from it; the first edition's VAE WAMs: the main one, the action-free one, the action-free one
pretrained on the corpus alone, the one trained on the demonstrations alone, latents from denoising step 1 / 3;
demonstrations collected under the corpus's visual randomization, added to the clean ones for `baseline@breadth`;
the same with the camera kept, for `baseline@appearance`; an encoder pretrained on grounding scenes under that
randomization, for the `...-encoder` cells). Then every cell trains its policy (`train`, its seed) and evaluates it
(`eval`): in the second edition on the scenes of its own seed (`eval --seeds SEED`), in the first edition on seed
0's scenes whatever its seed. A cell whose eval/results.json exists is skipped, a killed one resumes. The rows
run at every seed go first, seed by seed (a grid cut short has whole seeds of them), then the others. At the end
DIR/study.md holds the tables (mean over seeds, pooled 95 % Wilson interval, paired differences against `baseline`
of the same seed with a bootstrap over scenes, Holm-adjusted verdicts over the paper's orderings) and
DIR/study.json every cell's summary.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from worldpilot.errors import UserError
from worldpilot.experiments.recipe import (
    PRETRAINED_ENCODERS,
    PRETRAINED_WAMS,
    SUITE_EVAL_MAX_STEPS,
    Recipe,
    command,
    eval_command,
    train_command,
)
from worldpilot.experiments.stages import Stages, cli
from worldpilot.settings import add_fields, from_args, setting


@dataclass(frozen=True)
class Cell:
    """One trained-and-evaluated policy: `preset` on the prior cache `prior` (None: no WAM), trained on the dataset
    `data` plus the frames of the datasets `extra` (`train --extra-data`; a preset without a WAM only)."""

    name: str  # its row in the tables, e.g. "full", "full@step1"
    preset: str
    prior: str | None = "main"
    data: str = "demos"  # a dataset under DIR/data
    extra: tuple[str, ...] = ()  # e.g. ("demos-randomized",)
    encoder: str | None = None  # an encoder pretrained by the study (ENCODERS, DIR/encoders/<name>); None: the shipped
    # more of `train`'s and `eval`'s settings, by field name (worldpilot/settings.py), e.g. {"dropout_mode": "joint"},
    # {"oracle": True} (`eval --oracle-prior`); held as (name, value) pairs, so that a Cell stays hashable
    train: dict | tuple = ()
    eval: dict | tuple = ()
    seeds: int | None = None  # run on the grid's first this-many seeds only (None: all of them)

    def __post_init__(self):
        for name in ("train", "eval"):
            object.__setattr__(self, name, tuple(dict(getattr(self, name)).items()))

    @property
    def datasets(self) -> tuple[str, ...]:
        return (self.data, *self.extra)


# prior caches: name -> (WAM, latent step, decode images)
PRIORS = {"main": ("main", 5, False), "step1": ("main", 1, False), "step3": ("main", 3, False),
          "action-free": ("action-free", 5, False), "action-free-pretrain": ("action-free-pretrain", 5, False),
          "demos-only": ("demos-only", 5, False),
          # the shipped feature WAM (`make demo`'s) and its null-information control (`wam-control --control null`)
          "feature": ("feature", 1, False), "null-feature": ("null-feature", 1, False),
          "oracle": ("feature", 1, False), "shuffled": ("feature", 1, False),  # derived (DERIVED_PRIORS)
          # Metaworld's grid: the VAE WAM its demo trains, and that WAM's null-information control
          "mw": ("mw", 5, False), "mw-null": ("mw-null", 5, False)}
# caches made from another one: name -> the cache it copies (`wam-control --control oracle`: the recorded future actions
# as the trajectory, the latents kept; `--control shuffled`: every frame's prior from another episode of its task)
DERIVED_PRIORS = {"oracle": "feature", "shuffled": "feature"}
# WAMs: name -> train-wam settings beyond data, steps and seed, by field name ("CORPUS": the randomized corpus)
# (the first edition's VAE WAMs; the feature WAM that `make demo` ships is the second edition's, issue 29)
CORPUS = "CORPUS"
WAMS = {"main": {"kind": "vae", "pretrain_data": CORPUS},
        "action-free": {"kind": "vae", "pretrain_data": CORPUS, "action_free": True},
        "action-free-pretrain": {"kind": "vae", "pretrain_data": CORPUS, "action_free": True, "posttrain_steps": 0},
        "demos-only": {"kind": "vae"},
        "mw": {"kind": "vae", "pretrain_data": CORPUS}}
# WAMs that are not trained here: the shipped one, and controls made from it (name -> its `wam-control` settings;
# from_wam "SHIPPED": the shipped WAM, "WAM:<name>": one trained here first)
MADE_WAMS = {"feature": None, "null-feature": {"control": "null", "from_wam": "SHIPPED"},
             "mw-null": {"control": "null", "from_wam": "WAM:mw"}}
# encoders the study pretrains: name -> pretrain-encoder settings beyond sizes and seed (the shipped one is the
# default)
ENCODERS = {"appearance": {"randomize": "appearance"}}

PAPER_CELLS = (
    Cell("baseline", "baseline", None), Cell("latent", "latent"), Cell("action", "action"), Cell("full", "full"),
    Cell("latent-predict-only", "latent-predict-only", "action-free"),
    Cell("latent-predict-only@pretrain-only", "latent-predict-only", "action-free-pretrain"),
    Cell("decoded-image", "decoded-image"), Cell("per-step", "per-step"), Cell("flow-init", "flow-init"),
    Cell("raw-prior", "raw-prior"), Cell("wam-only", "wam-only"),
    Cell("full@step1", "full", "step1"), Cell("full@step3", "full", "step3"),
    Cell("full@demos-only-wam", "full", "demos-only"), Cell("latent@demos-only-wam", "latent", "demos-only"),
)
# the data-breadth controls without a WAM: does the WAM corpus's visual breadth, given to the policy, help it?
BREADTH_CELLS = (
    Cell("baseline", "baseline", None),
    Cell("baseline@breadth", "baseline", None, extra=("demos-randomized",)),
    Cell("baseline@appearance", "baseline", None, extra=("demos-appearance",)),
    Cell("baseline@appearance-encoder", "baseline", None, encoder="appearance"),
    Cell("baseline@appearance+encoder", "baseline", None, extra=("demos-appearance",), encoder="appearance"),
)
# the second edition (issue 29): the shipped feature WAM at the demo's recipe. The rows that decide the paper's
# claim and the gain's controls at every seed (the gain counts only above `full@null-wam`, every extra parameter and
# no information, and `full@shuffled-prior`, another episode's prior); the other paper rows the feature WAM can
# express, the ceiling (`full@oracle-prior`), the dropout and view-swap levers and the data-breadth control at two.
# Table 3's action-free rows and table 4's latent steps have no feature-WAM analogue (its Z comes from a world model
# that reads no action and takes one step; the decoded image needs the VAE WAM): the first edition's stand.
FEATURE = "feature"
PAPER2_CELLS = (
    Cell("baseline", "baseline", None), Cell("latent", "latent", FEATURE), Cell("action", "action", FEATURE),
    Cell("full", "full", FEATURE), Cell("full@null-wam", "full", "null-feature"),
    Cell("full@shuffled-prior", "full", "shuffled"),
    Cell("wam-only", "wam-only", FEATURE, seeds=2),
    Cell("flow-init", "flow-init", FEATURE, seeds=2), Cell("per-step", "per-step", FEATURE, seeds=2),
    Cell("raw-prior", "raw-prior", FEATURE, seeds=2),
    Cell("full@oracle-prior", "full", "oracle", eval={"oracle": True}, seeds=2),
    Cell("full@joint-dropout", "full", FEATURE, train={"dropout_mode": "joint"}, seeds=2),
    # the recipe's view swaps (every steered cell trains with `--view-swap 0.25`, PAPER2_SIZES) taken out again
    Cell("full@no-view-swap", "full", FEATURE, train={"view_swap": 0.0}, seeds=2),
    # `latent` has no trajectory prior to act from when its view is swapped: do the swaps cost it?
    Cell("latent@no-view-swap", "latent", FEATURE, train={"view_swap": 0.0}, seeds=2),
    Cell("baseline@breadth", "baseline", None, extra=("demos-randomized",), seeds=2),
)
# Metaworld (issue 29): the claim's rows and the null control, steered by the VAE WAM Metaworld's demo trains (no
# feature WAM ships for it), at the Metaworld demo's recipe (docs/metaworld.md), three seeds
METAWORLD_CELLS = (
    Cell("baseline", "baseline", None), Cell("latent", "latent", "mw"), Cell("action", "action", "mw"),
    Cell("full", "full", "mw"), Cell("full@null-wam", "full", "mw-null"),
    # the tabletop recipe's view swaps, which Metaworld's recipe leaves out: do they make `full` read its WAM here?
    # (one seed: the three-seed rows found `full` ignoring its prior, docs/study.md)
    Cell("full@view-swap", "full", "mw", train={"view_swap": 0.25}, seeds=1),
    Cell("full@null-wam+view-swap", "full", "mw-null", train={"view_swap": 0.25}, seeds=1),
)
# a cell's relative wall time (decoded-image runs the encoder on the future image every step; wam-only only evaluates)
CELL_COST = {"decoded-image": 1.5, "baseline": 0.75, "wam-only": 0.4}
PAPER_SIZES = Recipe(demos=490, corpus=80, wam_train_steps=1900, policy_steps=1500, batch_size=64, eval_episodes=5)
# the demo's recipe (`demo --recipe default`) at half its evaluation: 10 episodes per (axis, level), 50
# unperturbed, 400 a cell, so three seeds pool 1,200 a row; 20 would double the evaluation, the larger part of a
# cell's ~50 core-minutes (docs/study.md)
PAPER2_SIZES = Recipe(demos=490, corpus=80, wam_train_steps=1900, policy_steps=3500, batch_size=64, eval_episodes=10,
                      view_swap=0.25)
# `demo --suite metaworld`'s default: 350 demonstrations (35 per MT10 task), 2,500 policy steps, 6 episodes per
# (axis, level), no kicks (the tabletop expert's)
METAWORLD_SIZES = Recipe(demos=350, corpus=80, wam_train_steps=1900, policy_steps=2500, batch_size=64, eval_episodes=6,
                         kick=0.0)


@dataclass(frozen=True)
class Grid:
    """The cells of a grid, its policy seeds, its sizes, and whether each seed meets its own scenes."""

    cells: tuple[Cell, ...]
    seeds: tuple[int, ...]
    sizes: Recipe
    scenes_per_seed: bool = True  # eval --seeds <the cell's seed>; the first edition's grids shared seed 0's scenes
    suite: str = "tabletop"  # the benchmark its data, encoder and evaluation are on

    def seeds_of(self, c: Cell, seeds: tuple[int, ...] | None = None) -> tuple[int, ...]:
        """The seeds cell `c` runs at, of `seeds` (default: the grid's)."""
        seeds = self.seeds if seeds is None else seeds
        return seeds if c.seeds is None else seeds[: c.seeds]


GRIDS: dict[str, Grid] = {
    # the paper grid's chain at toy sizes (the shipped feature WAM steers, as there); episodes stop after 3 decisions
    "smoke": Grid((Cell("baseline", "baseline", None), Cell("full", "full", FEATURE)), (0,),
                  Recipe(demos=8, corpus=4, wam_train_steps=20, policy_steps=20, batch_size=8, eval_episodes=1,
                         eval_max_steps=6)),
    "paper": Grid(PAPER2_CELLS, (0, 1, 2), PAPER2_SIZES),
    "paper-v1": Grid(PAPER_CELLS, (0, 1), PAPER_SIZES, scenes_per_seed=False),
    # the same sizes: its `baseline` cells are the first edition's paper grid's
    "breadth-v1": Grid(BREADTH_CELLS, (0, 1), PAPER_SIZES, scenes_per_seed=False),
    "metaworld": Grid(METAWORLD_CELLS, (0, 1, 2), METAWORLD_SIZES, suite="metaworld"),
}


def wam_dir(out: Path, name: str) -> Path:
    """Where a WAM of the study lives: the shipped one in the package, the others under DIR/wam."""
    return PRETRAINED_WAMS["tabletop"] if name == FEATURE else out / "wam" / name


@dataclass(frozen=True)
class StudyRun:
    """One `worldpilot study` run; its flags are derived from these fields (worldpilot/settings.py)."""

    grid: str = setting("paper", "which cells: paper (the second edition), paper-v1 and breadth-v1 (the first), "
                                 "metaworld (the claim's rows and the null control on Metaworld), smoke "
                                 "(docs/study.md)", choices=sorted(GRIDS))
    out: str = setting("runs/study", "study directory (re-use it to resume)")
    seeds: str | None = setting(None, "comma-separated policy seeds (default: the grid's)", kind=str)
    cells: str | None = setting(None, "comma-separated cell names to run (default: all of the grid)", kind=str)
    jobs: int = setting(2, "cells trained and evaluated at the same time (one core each)")
    results: str | None = setting(None, "also export the report, every cell's summary and episodes (slim), its "
                                        "commands and timings, the git revision, machine and date to DIR (small "
                                        "enough to commit, e.g. results/study)", kind=str, metavar="DIR")
    report_only: bool = setting(False, "run nothing: rewrite the report (study.md, study.json, figures) of --out from "
                                       "the cells it holds, a study directory or an exported --results one")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, StudyRun)


def _data(st: Stages, out: Path, sz: Recipe, grid_cells: list[Cell], suite: str = "tabletop") -> None:
    """The demonstrations and the corpus, and the datasets any cell of the grid adds to them. The randomized
    demonstrations are collected beside the corpus in a fresh study directory; in one whose `data` stage was made
    without them, in a stage of their own. A `data` stage made with them stays valid for a grid that does not read
    them (the `paper` grid since the breadth cells left it), so a study directory resumes whatever grid made it."""
    # another suite's demonstrations: its own stage names, two collect workers
    other = {"suite": suite} if suite != "tabletop" else {}
    coll = {**other, **({"workers": 2} if other else {}), "episodes": sz.demos, "seed": 0, "kick": sz.kick}
    wanted = any("demos-randomized" in c.datasets for c in grid_cells)
    made = st.made_with("data")
    randomized = wanted if made is None else bool(made.get("randomized"))
    rand_cmd = command("collect", **coll, out=out / "data/demos-randomized", randomize="visual")
    second = [command("collect", **other, episodes=sz.corpus, out=out / "data/corpus", randomize="visual", seed=1000)]
    if randomized:
        second.append(rand_cmd)
    st.run("data", {"demos": sz.demos, "corpus": sz.corpus, "kick": sz.kick, "randomized": randomized,
                    **({"suite": suite} if suite != "tabletop" else {})},
           [[command("collect", **coll, out=out / "data/demos")], second])
    if wanted and not randomized:
        st.run("data-randomized", {"demos": sz.demos, "kick": sz.kick}, [rand_cmd])
    if any("demos-appearance" in c.datasets for c in grid_cells):  # its own stage: older study dirs stay valid
        st.run("data-appearance", {"demos": sz.demos, "kick": sz.kick},
               [command("collect", **coll, out=out / "data/demos-appearance", randomize="appearance")])


def _shared(st: Stages, out: Path, cells: list[Cell], sz: Recipe, grid_cells: list[Cell],
            suite: str = "tabletop") -> None:
    """The data (`_data`), the encoders, then the WAMs, then their prior caches that `cells` need, two processes at
    a time."""
    demos, corpus = out / "data/demos", out / "data/corpus"
    _data(st, out, sz, grid_cells, suite)
    for name in sorted({c.encoder for c in cells if c.encoder}):  # both cores: it runs alone
        st.run(f"encoder-{name}", {"scenes": sz.scenes, "steps": sz.encoder_steps, "seed": 0},
               [command("pretrain-encoder", out=out / "encoders" / name, scenes=sz.scenes, steps=sz.encoder_steps,
                        seed=0, workers=2, threads=2, no_progress=True, **ENCODERS[name])])
    priors = sorted({c.prior for c in cells if c.prior} | {DERIVED_PRIORS[c.prior] for c in cells
                                                           if c.prior in DERIVED_PRIORS})
    wams = sorted({PRIORS[p][0] for p in priors})
    images = any(c.preset == "decoded-image" for c in cells)
    train, made = [], []  # a finished WAM (report.json) or prior cache (manifest complete) is skipped
    for w in wams:
        wdir = wam_dir(out, w)
        if w in MADE_WAMS:
            if MADE_WAMS[w] and not (wdir / "wam.json").exists():
                # made from the shipped WAM (beside the training), or from one trained here (after it)
                src = MADE_WAMS[w]["from_wam"]
                frm = str(PRETRAINED_WAMS["tabletop"]) if src == "SHIPPED" else str(wam_dir(out, src[4:]))
                cmd = command("wam-control", **{**MADE_WAMS[w], "from_wam": frm}, out=str(wdir))
                (made if src.startswith("WAM:") else train).append((0.1, cmd))
            continue
        if not (wdir / "report.json").exists():
            own = {k: str(corpus) if v == CORPUS else v for k, v in WAMS[w].items()}
            train.append((1.0, command("train-wam", data=str(demos), out=str(wdir), steps=sz.wam_train_steps, seed=0,
                                       threads=1, no_progress=True, **own, resume=(wdir / "train_state").exists())))
    caches = []
    for p in [p for p in priors if not _complete(out / "priors" / p) and p not in DERIVED_PRIORS]:
        w, step, decode = PRIORS[p]
        decode = decode or (images and p == "main")
        caches.append((step / 5 + decode, command("precompute", wam=str(wam_dir(out, w)), data=str(demos),
                                                  out=str(out / "priors" / p), latent_step=step, threads=1,
                                                  no_progress=True, decode_images=decode)))
    if not train and not made and not caches:
        print(f"[study] WAMs {wams} and prior caches {priors}: done earlier, skipped", flush=True)
    for name, jobs in (("wams", train), ("made-wams", made), ("priors", caches)):
        if jobs:
            _balanced(st, name, sz, jobs)
    for p in [p for p in priors if p in DERIVED_PRIORS and not _complete(out / "priors" / p)]:
        st.run(f"priors-{p}", {"from": DERIVED_PRIORS[p]},
               [command("wam-control", control=p, priors=str(out / "priors" / DERIVED_PRIORS[p]), data=str(demos),
                        out=str(out / "priors" / p))])


def _balanced(st: Stages, name: str, sz: Recipe, jobs: list[tuple[float, list[str]]]) -> None:
    """`jobs` (relative cost, command) in two lanes of about equal cost (longest first), as one stage whose marker
    names its commands (another set of cells needs another set of runs)."""
    lanes: list[list[list[str]]] = [[], []]
    load = [0.0, 0.0]
    for cost, cmd in sorted(jobs, key=lambda j: -j[0]):
        i = load.index(min(load))
        lanes[i].append(cmd)
        load[i] += cost
    lanes = [ln for ln in lanes if ln]
    todo = [c for ln in lanes for c in ln]
    tag = hashlib.sha1(json.dumps(todo).encode()).hexdigest()[:8]
    st.run(f"{name}-{tag}", {"wam_steps": sz.wam_train_steps, "run": todo}, lanes)


def _complete(cache: Path) -> bool:
    try:
        return bool(json.loads((cache / "manifest.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def _cell_commands(out: Path, c: Cell, seed: int, sz: Recipe, record: bool = False,
                   scenes_per_seed: bool = True, suite: str = "tabletop") -> list[list[str]]:
    """The commands still to run for a cell (resuming what a killed study left); `record`: the commands of a fresh
    cell, as the report states them; `scenes_per_seed`: evaluate on the scenes of `seed` (else seed 0's); `suite`:
    the grid's (its shipped encoder, `eval --suite` and the demo's episode cap)."""
    d = out / "cells" / f"{c.name}_s{seed}"
    wam = wam_dir(out, PRIORS[c.prior][0]) if c.prior else None
    priors = out / "priors" / c.prior if c.prior else None
    resume = (d / "run" / "state" / "state.json").exists() and not record
    trained = None if record else _trained_steps(d / "run")
    if c.preset == "wam-only":  # nothing to optimize: its checkpoint (step 0) is the whole training
        trained = sz.policy_steps if trained is not None else None
        train = command("train", data=str(out / "data" / c.data), priors=str(priors), wam=str(wam), preset=c.preset,
                        out=str(d / "run"), no_progress=True)
    else:  # one dataset: encoded once (feature_cache)
        train = train_command(sz, c.preset, out / "data" / c.data, d / "run", seed, priors=priors, wam=wam,
                              extra_data=tuple(out / "data" / x for x in c.extra),  # baseline@breadth, ...
                              encoder=out / "encoders" / c.encoder if c.encoder else PRETRAINED_ENCODERS[suite],
                              also={"no_progress": True, "feature_cache": str(out / "features"), **dict(c.train),
                                    "resume": resume})
    ev = eval_command(sz, d / "run", d / "eval", wam=wam, suite=None if suite == "tabletop" else suite,
                      max_steps=SUITE_EVAL_MAX_STEPS.get(suite),
                      also={"episodes": sz.eval_episodes, "videos": 0, "no_progress": True,
                            "seeds": (seed if scenes_per_seed else 0,), **dict(c.eval)})
    return [ev] if trained is not None and trained >= sz.policy_steps else [train, ev]


def _trained_steps(run: Path) -> int | None:
    """The step of RUN/checkpoint, None when there is none (or it cannot be read)."""
    try:
        return int(json.loads((run / "checkpoint" / "config.json").read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _cell_files(out: Path, c: Cell, suite: str) -> list[Path]:
    """The weight directories cell `c` reads: its WAM's (the prior's) and its policy encoder's."""
    enc = out / "encoders" / c.encoder if c.encoder else PRETRAINED_ENCODERS[suite]
    return ([wam_dir(out, PRIORS[c.prior][0])] if c.prior else []) + [enc]


def _same_commands(d: Path, commands: list[list[str]], log) -> bool:
    """Whether cell directory `d` was started with `commands` (recorded in d/commands.json on its first start): a
    cell begun under another recipe must not be resumed, or its finished checkpoint evaluated, as this one's."""
    from worldpilot.fileio import write_json

    rec = d / "commands.json"
    if rec.is_file() and json.loads(rec.read_text()) != commands:
        log.write(f"[study] {d.name}: started with other commands than this grid's ({rec}); delete {d} to run it "
                  "afresh, or use another --out\n")
        log.flush()
        return False
    write_json(rec, commands)
    return True


def _run_cells(out: Path, todo: list[tuple[Cell, int]], sz: Recipe, jobs: int, scenes_per_seed: bool,
               suite: str = "tabletop", finished=None, recorded: dict | None = None) -> None:
    """Every unfinished cell, `jobs` at a time; each one's output goes to its cell.log; `finished(cell, seed)` is
    called as each one ends well (the export of --results); `recorded`: each cell's commands as a fresh cell's
    (`_cell_commands(record=True)`, by cell name), when the caller has them already."""
    from tqdm import tqdm

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    bar = tqdm(total=len(todo), desc="study cells", unit="cell", dynamic_ncols=True)

    def one(item: tuple[Cell, int]) -> tuple[str, int]:
        c, seed = item
        d = out / "cells" / f"{c.name}_s{seed}"
        d.mkdir(parents=True, exist_ok=True)
        with open(d / "cell.log", "a") as log:
            fresh = (recorded or {}).get(d.name) or _cell_commands(out, c, seed, sz, record=True,
                                                                   scenes_per_seed=scenes_per_seed, suite=suite)
            if not _same_commands(d, fresh, log):
                return f"{c.name}_s{seed}", 2
            for cmd in _cell_commands(out, c, seed, sz, scenes_per_seed=scenes_per_seed, suite=suite):
                code = subprocess.Popen(cli(cmd), env=env, stdout=log, stderr=subprocess.STDOUT).wait()
                if code:
                    return f"{c.name}_s{seed}", code
        if finished:
            finished(c, seed)
        bar.update()
        return f"{c.name}_s{seed}", 0

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        failed = [(n, code) for n, code in pool.map(one, todo) if code]
    bar.close()
    if failed:
        raise UserError(f"study: {len(failed)} cell(s) failed: " + ", ".join(f"{n} (exit {c}, see "
                         f"{out / 'cells' / n / 'cell.log'})" for n, c in failed) + "; re-run the same command to "
                         "retry them (finished cells are skipped)")


def _selection(args) -> tuple[Grid, tuple[int, ...]]:
    """The grid with only the chosen cells (--cells), and the seeds asked for (--seeds, else the grid's)."""
    from dataclasses import replace

    grid = GRIDS[args.grid]
    seeds = grid.seeds
    if args.seeds:
        try:
            seeds = tuple(int(s) for s in args.seeds.split(",") if s.strip())
        except ValueError:
            raise UserError(f"study: --seeds expects comma-separated integers, found {args.seeds!r}") from None
    if args.cells:
        want = [n for n in args.cells.split(",") if n]
        bad = [n for n in want if n not in {c.name for c in grid.cells}]
        if bad:
            raise UserError(f"study: --cells {bad} not in grid {args.grid!r} ({[c.name for c in grid.cells]})")
        grid = replace(grid, cells=tuple(c for c in grid.cells if c.name in want))
    return grid, seeds


def _stray_cells(out: Path, cells: tuple[Cell, ...]) -> tuple[Cell, ...]:
    """The cells a study directory holds that its grid no longer has (a renamed or retired row, e.g. the former
    `baseline@randomized`): --report-only keeps them, under "Other cells", instead of dropping their results."""
    known = {c.name for c in cells}
    names = sorted({p.name.rsplit("_s", 1)[0] for p in (out / "cells").glob("*_s*") if p.is_dir()} - known)
    if names:
        print(f"[study] {out / 'cells'} holds cells not in the grid, reported under \"Other cells\": "
              f"{', '.join(names)}", flush=True)
    return tuple(Cell(n, "unknown", None) for n in names)


def _results_hooks(out: Path, results: str | None, commands: dict, inputs: dict, t0: float):
    """With --results DIR: bring back the cells an earlier session exported there with the same inputs, and -> the
    hook that exports each cell as it ends (and this invocation's wall time so far), so a session's end loses no
    finished cell; None without --results."""
    from worldpilot.experiments.study_export import export_cell, heartbeat, history, restore_cells

    if not results:
        return None
    restored = restore_cells(out, Path(results), inputs)
    if restored:
        print(f"[study] restored {len(restored)} finished cells from {results} (the same commands and weights): "
              f"{', '.join(restored)}", flush=True)
    done_now = []
    heartbeat(out, Path(results), t0, lambda: len(done_now), len(commands))  # a daemon: it ends with the study

    def finished(c: Cell, s: int) -> None:
        name = f"{c.name}_s{s}"
        done_now.append(name)
        history(out, t0, len(done_now), len(commands))
        export_cell(out, Path(results), name, commands[name], inputs[name])
    return finished


def run(args) -> int:
    from worldpilot.experiments.study_export import cell_inputs, export, history, report_only

    args = from_args(args, StudyRun)  # a parsed command line, or a StudyRun
    grid, seeds = _selection(args)
    cells, sz = grid.cells, grid.sizes
    out = Path(args.out)
    if args.report_only:
        strays = () if args.cells else _stray_cells(out, cells)
        return report_only(out, args.grid, [*cells, *strays], list(seeds), sz)
    st = Stages(out, tag="study")
    t0 = time.time()
    _shared(st, out, list(cells), sz, list(GRIDS[args.grid].cells), grid.suite)
    plan = [(c, s) for s in seeds for c in cells if s in grid.seeds_of(c, seeds)]
    commands = {f"{c.name}_s{s}": _cell_commands(out, c, s, sz, record=True, scenes_per_seed=grid.scenes_per_seed,
                                                 suite=grid.suite) for c, s in plan}
    known = {}  # the grid's few weight files, hashed once
    inputs = {f"{c.name}_s{s}": cell_inputs(out, commands[f"{c.name}_s{s}"], _cell_files(out, c, grid.suite), known)
              for c, s in plan}
    finished = _results_hooks(out, args.results, commands, inputs, t0)
    todo = [(c, s) for c, s in plan if not (out / "cells" / f"{c.name}_s{s}" / "eval" / "results.json").exists()]
    # the rows run at every seed first, seed by seed (a grid cut short has whole seeds of them), then the others;
    # the longest first within a seed: the two lanes end together
    todo.sort(key=lambda cs: (cs[0].seeds is not None, seeds.index(cs[1]), -CELL_COST.get(cs[0].preset, 1.0)))
    print(f"[study] {len(plan) - len(todo)} of {len(plan)} cells done earlier; running {len(todo)}, "
          f"{args.jobs} at a time", flush=True)
    _run_cells(out, todo, sz, args.jobs, grid.scenes_per_seed, grid.suite, finished, commands)
    from worldpilot.experiments.study_report import write_report

    runs = history(out, t0, len(todo), len(plan))
    # the wall time of the invocations that ran anything (a killed study and its resumption add up)
    spent = round(sum(h["seconds"] for h in runs if h.get("cells_run", 1)), 1)
    meta = {"grid": args.grid, "sizes": sz.record(), "seconds": spent, "history": runs}
    write_report(out, list(cells), list(seeds), meta)
    print(f"[study] wrote {out / 'study.md'} and {out / 'study.json'}")
    if args.results:
        dest = export(out, Path(args.results), list(cells), list(seeds), meta, commands, inputs)
        print(f"[study] exported the report, cell summaries and commands to {dest}")
    return 0
