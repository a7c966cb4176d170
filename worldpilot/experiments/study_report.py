"""The report of `worldpilot study`: the paper's tables 1-5 (and the controls) from the cells' evaluations.

A preset's episodes pair with `baseline`'s of the same seed on the same scenes; across seeds the pairs are pooled
(keys prefixed by the seed). In the second edition every seed meets its own scenes; in the first, every seed met
seed 0's, so a scene's pairs from two seeds are correlated: every interval is a bootstrap over scenes (a scene's
pairs drawn together), which is the bootstrap over episodes when no two pairs share a scene. Rates pool every
episode of every seed, with the 95 % Wilson interval over them; "per seed" lists each seed's own rate, so the
spread between trained policies can be read beside the interval. The paper's orderings are a family of tests: each
gets its raw interval and a verdict after Holm's correction over the family (the controls are a family of their
own), and the text reads the adjusted verdict.
"""

from __future__ import annotations

import json
from pathlib import Path

from worldpilot.eval import report

# the paper's LIBERO-Plus Total per row (None: not reported as a number there)
PAPER = {"baseline": 80.5, "latent": 83.7, "action": 83.1, "full": 84.7, "full@step1": 84.6, "full@step3": 84.5,
         "decoded-image": 83.5, "flow-init": 84.1, "per-step": 83.6, "raw-prior": 83.0,
         "latent-predict-only@pretrain-only": 82.6,  # table 3: Cosmos-Predict, pretrained only, Latent Steering
         "wam-only": 79.7}  # table 1: Cosmos Policy, the WAM's own actions
TABLES = (
    ("Table 1: against executing the WAM itself", ("baseline", "full", "wam-only")),
    ("Table 2: the two pathways", ("baseline", "latent", "action", "full")),
    ("Table 3: an action-free world model (Cosmos-Predict analogue)",
     ("baseline", "latent-predict-only", "latent-predict-only@pretrain-only", "full")),
    ("Table 4: which WAM representation (latent after denoising step 1 / 3 / 5, or the decoded image)",
     ("full@step1", "full@step3", "full", "decoded-image")),
    ("Table 5: how the trajectory enters (single token, flow init, per-step tokens, raw)",
     ("full", "flow-init", "per-step", "raw-prior")),
    ("Controls: what the WAM predicts, or extra parameters? (and the ceiling)",
     ("baseline", "full", "full@null-wam", "full@shuffled-prior", "full@joint-dropout",
      "full@no-view-swap", "latent", "latent@no-view-swap", "full@view-swap", "full@null-wam+view-swap",
      "full@oracle-prior")),
    ("Data breadth: the WAM's broader data or steering?",
     ("baseline", "baseline@breadth", "baseline@appearance", "baseline@appearance-encoder",
      "baseline@appearance+encoder", "latent", "latent@demos-only-wam", "full", "full@demos-only-wam")),
)


# the paper's orderings, each as (row a, row b): the paper finds a above b (its LIBERO-Plus Totals in PAPER, or
# "above" in words where a row has no number there)
ORDERINGS = (
    ("full", "baseline"), ("latent", "baseline"), ("action", "baseline"), ("full", "latent"), ("latent", "action"),
    ("latent-predict-only", "baseline"), ("latent-predict-only@pretrain-only", "baseline"),
    ("latent", "latent-predict-only@pretrain-only"),
    ("full", "decoded-image"), ("full@step1", "decoded-image"), ("full@step3", "decoded-image"),
    ("full", "flow-init"), ("flow-init", "per-step"), ("per-step", "raw-prior"), ("full", "wam-only"),
)
# the data-breadth controls: no ordering in the paper, a question it leaves open. A steered row against the same
# row steered by the WAM trained on the demonstrations alone (no randomized corpus) asks whether the gain needs
# the WAM's broader data; `baseline@breadth` (the clean demonstrations plus the same randomized frames, no WAM)
# against `baseline` asks whether those frames alone help a policy without a WAM; and the steered rows against it
# whether steering adds anything beyond seeing the same visual breadth. `baseline@appearance` adds the
# demonstrations under the same light and background draws with the camera kept: breadth that leaves the frozen
# encoder's geometry read-out valid, it was thought (it does not: docs/study.md). The `...-encoder` rows train on an
# encoder pretrained under that randomization instead of the shipped one, which never saw it.
CONTROLS = (("full", "full@demos-only-wam"), ("latent", "latent@demos-only-wam"), ("baseline@breadth", "baseline"),
            ("full", "baseline@breadth"), ("latent", "baseline@breadth"), ("baseline@appearance", "baseline"),
            ("full", "baseline@appearance"), ("latent", "baseline@appearance"),
            ("baseline@appearance-encoder", "baseline"), ("baseline@appearance+encoder", "baseline@appearance-encoder"),
            ("baseline@appearance+encoder", "baseline"),
            ("full", "full@null-wam"), ("full", "full@shuffled-prior"), ("full@shuffled-prior", "baseline"),
            ("full@oracle-prior", "full"), ("full@joint-dropout", "full"), ("full", "full@no-view-swap"),
            ("latent", "latent@no-view-swap"), ("full@view-swap", "full"), ("full@view-swap", "full@null-wam+view-swap"))
# what each control asks, printed under the report's table of orderings
CONTROL_QUESTIONS = {
    ("full", "full@demos-only-wam"): "does `full`'s steering need the WAM's broader data (a WAM that saw only the "
                                     "demonstrations steers the control row)?",
    ("latent", "latent@demos-only-wam"): "does `latent`'s steering need the WAM's broader data?",
    ("baseline@breadth", "baseline"): "do the randomized frames alone, added to the clean demonstrations, help a "
                                      "policy without a WAM?",
    ("full", "baseline@breadth"): "does `full` beat a policy without a WAM that saw the same visual breadth?",
    ("latent", "baseline@breadth"): "does `latent` beat a policy without a WAM that saw the same visual breadth?",
    ("baseline@appearance", "baseline"): "do the demonstrations under randomized light and background (the camera "
                                         "kept), added to the clean ones, help a policy without a WAM?",
    ("full", "baseline@appearance"): "does `full` beat a policy without a WAM that saw the corpus's light and "
                                     "background breadth?",
    ("latent", "baseline@appearance"): "does `latent` beat a policy without a WAM that saw the corpus's light and "
                                       "background breadth?",
    ("baseline@appearance-encoder", "baseline"): "does the encoder pretrained under randomized light and background, "
                                                 "on the clean demonstrations alone, do as well as the shipped one?",
    ("baseline@appearance+encoder", "baseline@appearance-encoder"): "with an encoder that reads randomized frames, "
                                                                    "do the randomized demonstrations help?",
    ("baseline@appearance+encoder", "baseline"): "do the randomized demonstrations and that encoder together beat "
                                                 "the shipped recipe?",
    ("full", "full@null-wam"): "does `full` gain from what the WAM predicts (the null-information WAM steers with "
                               "every parameter and no information: Z the present, Ã the mean chunk)?",
    ("full", "full@shuffled-prior"): "does `full` use its own episode's prior (the control row is steered by another "
                                     "episode's of the same task)?",
    ("full@shuffled-prior", "baseline"): "does a wrong episode's prior cost the policy anything?",
    ("full@oracle-prior", "full"): "how far below the ceiling is the WAM (the expert's own next actions as Ã)?",
    ("full@joint-dropout", "full"): "does one dropout draw for both priors (the test regime trained more often) help?",
    ("full", "full@no-view-swap"): "do the recipe's view swaps (a quarter of the training samples see another "
                                   "sample's images, the prior kept) help `full`?",
    ("latent", "latent@no-view-swap"): "do the view swaps help or cost `latent`, which has no trajectory prior to act "
                                       "from when its view is another sample's?",
    ("full@view-swap", "full"): "do view swaps, left out of this recipe, help `full` (a quarter of the training "
                                "samples see another sample's images, the prior kept)?",
    ("full@view-swap", "full@null-wam+view-swap"): "with view swaps, does `full` gain from what the WAM predicts?",
}
# Table 1's per-axis columns: the comparisons read axis by axis, and the paper's own per-axis differences where it
# has both rows (World Pilot and Cosmos Policy against ABot-M0, the baseline it builds on; its "LIBERO" column, the
# unperturbed suite, as ID)
AXIS_DIFFS = (("full", "baseline"), ("latent", "baseline"), ("action", "baseline"), ("wam-only", "baseline"),
              ("full", "full@null-wam"), ("full@oracle-prior", "baseline"), ("full@oracle-prior", "full"))
PAPER_AXES = {
    ("full", "baseline"): {"id": -0.1, "camera": 22.4, "robot": -7.3, "language": 0.8, "light": 2.4,
                           "background": 4.8, "noise": 7.2, "layout": -2.1, "total": 4.2},
    ("wam-only", "baseline"): {"id": -0.1, "camera": 9.2, "robot": -16.9, "language": 3.2, "light": 1.5,
                               "background": -5.9, "noise": 0.9, "layout": 1.1, "total": -0.8},
}
SLIM_KEYS = ("key", "group", "level", "episode", "task", "success", "steps")  # what results/study keeps per episode


def _records(out: Path, name: str, seed: int) -> list[dict] | None:
    """A cell's episodes: DIR/cells/<cell>_s<seed>/eval/episodes.jsonl of a study directory once its evaluation
    is finished (eval/results.json written; a cell still evaluating is left out, not reported on part of its
    plan), or the slim .../episodes.jsonl of an exported one (`--results`)."""
    d = out / "cells" / f"{name}_s{seed}"
    if (d / "eval").is_dir():
        path = d / "eval" / "episodes.jsonl" if (d / "eval" / "results.json").is_file() else None
    else:
        path = d / "episodes.jsonl" if (d / "episodes.jsonl").is_file() else None
    if path is None:
        return None
    recs = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    # the eval's own key names the scene (group, level, episode and the plan's base seed): seeds evaluated on the
    # same draw share it, seeds with their own scenes do not
    return report.as_run(recs, f"s{seed}")


def _rate(recs: list[dict]) -> dict:
    return report.cell(sum(bool(r["success"]) for r in recs), len(recs))


def _pooled(recs: list[dict], perturbed: bool) -> dict:
    return _rate([r for r in recs if (r["group"] != "id") == perturbed])


def cell_summary(per: dict[int, list[dict] | None]) -> dict | None:
    """{"id", "total": pooled cells, "per_seed": {seed: {"id", "total"}}, "groups": pooled per group} of one cell's
    records per seed (None for a seed not evaluated)."""
    have = {s: r for s, r in per.items() if r}
    if not have:
        return None
    allr = [r for rs in have.values() for r in rs]
    groups = sorted({r["group"] for r in allr})
    return {"id": _pooled(allr, False), "total": _pooled(allr, True), "seeds": sorted(have),
            "per_seed": {str(s): {"id": _pooled(r, False)["success_rate"], "total": _pooled(r, True)["success_rate"]}
                         for s, r in have.items()},
            "groups": {g: _rate([r for r in allr if r["group"] == g]) for g in groups}}


def _pct(c: dict | None) -> str:
    return "—" if not c or not c.get("episodes") or c.get("success_rate") is None else report.format_cell(c)


def _differences(pooled: dict[str, list[dict]]):
    """diff(a, b): Total of row a minus row b on the same episodes (None without pairs), each pair bootstrapped
    once however many tables ask for it."""
    memo: dict[tuple[str, str], dict | None] = {}

    def diff(a: str, b: str) -> dict | None:
        if (a, b) not in memo:
            ra, rb = pooled.get(a), pooled.get(b)
            memo[(a, b)] = report.paired_difference(ra, rb, cluster="scene").get("total") if ra and rb else None
        return memo[(a, b)]

    return diff


PAPER_WORDS = ("reproduces", "refuted", "within noise")  # a > b holds, a < b holds, neither
CONTROL_WORDS = ("a above b", "a below b", "level within noise")


def verdict(d: dict | None, p: float | None = None, alpha: float = 0.05, words: tuple = PAPER_WORDS) -> str:
    """A paired difference a − b read against the claim a > b: by its 95 % interval, or, given `p` (its
    Holm-adjusted p-value), by whether that is below `alpha`, with the sign of the difference. `words`: how the
    three outcomes read (the paper's orderings, or the controls' CONTROL_WORDS)."""
    if not d:
        return "not run"
    above, below, level = words
    if p is not None:
        return level if p >= alpha else above if d["diff"] > 0 else below
    lo, hi = d["ci95"]
    return above if lo > 0 else below if hi < 0 else level


def _orderings(pooled: dict[str, list[dict]], diff) -> tuple[str, list[dict]]:
    """The paper's orderings (and the controls) as paired differences between the two rows: the raw interval, the
    raw reading, and the reading after Holm's correction within each family (the paper's orderings; the controls)."""
    rows = []
    for pairs, kind in ((ORDERINGS, "paper"), (CONTROLS, "control")):
        ran = [(a, b) for a, b in pairs if pooled.get(a) and pooled.get(b)]
        ds = [diff(a, b) for a, b in ran]
        adj = report.holm([d.get("p", 1.0) if d else 1.0 for d in ds]) if ran else []
        words = PAPER_WORDS if kind == "paper" else CONTROL_WORDS
        for (a, b), d, pa in zip(ran, ds, adj):
            paper = PAPER[a] - PAPER[b] if a in PAPER and b in PAPER else None
            rows.append({"a": a, "b": b, "kind": kind, "diff": d, "paper_diff": paper,
                         "raw_verdict": verdict(d, words=words), "p": d.get("p") if d else None,
                         "p_holm": round(pa, 6), "family": len(ran), "verdict": verdict(d, pa, words=words)})
    lines = ["| claim | ours: a − b, Total (paired 95 % interval) | paper: a − b | raw | p (Holm) | verdict |",
             "| --- | ---: | ---: | --- | ---: | --- |"]
    for r in rows:
        claim = f"{r['a']} > {r['b']}" if r["kind"] == "paper" else f"{r['a']} vs {r['b']} (control)"
        paper = "—" if r["paper_diff"] is None else f"{r['paper_diff']:+.1f}"
        lines.append(f"| {claim} | {report.format_diff(r['diff'])} | {paper} | {r['raw_verdict']} | {r['p_holm']:.3f} | "
                     f"{r['verdict']} |")
    return "\n".join(lines) + "\n", rows


def _control_notes(rows: list[dict]) -> str:
    """What each data-breadth control in `rows` (the orderings' records) asks, and what this grid says."""
    lines = [f"- `{r['a']}` vs `{r['b']}`: {CONTROL_QUESTIONS[(r['a'], r['b'])]} {report.format_diff(r['diff'])}: {r['verdict']}."
             for r in rows if r["kind"] == "control"]
    if not lines:
        return ""
    return ("### The controls, read\n\nEach control asks one question of the grid: whether what the WAM predicts "
            "matters (against a WAM that predicts nothing), whether the WAM's broader data does (against a WAM that "
            "saw only the demonstrations, or a policy without a WAM that saw the same breadth). Each a − b of Total "
            "with its paired 95 % interval:\n\n" + "\n".join(lines) + "\n")


def per_axis(pooled: dict[str, list[dict]]) -> tuple[str, list[dict]]:
    """AXIS_DIFFS that ran, axis by axis: each a − b per group (paired, a bootstrap over scenes), the paper's beside
    where it has one. -> (markdown, records)."""
    rows = []
    for a, b in AXIS_DIFFS:
        if pooled.get(a) and pooled.get(b):
            d = report.paired_difference(pooled[a], pooled[b], cluster="scene")
            rows.append({"a": a, "b": b, "groups": {g: d[g] for g, _ in report.TABLE_COLUMNS if g in d},
                         "paper": PAPER_AXES.get((a, b))})
    if not rows:
        return "", rows
    cols = [(g, t) for g, t in report.TABLE_COLUMNS if any(g in r["groups"] for r in rows)]
    lines = ["| a − b | " + " | ".join(t for _, t in cols) + " |", "| --- | " + " | ".join("---:" for _ in cols) + " |"]
    for r in rows:
        lines.append(f"| {r['a']} − {r['b']} | " + " | ".join(report.format_diff(r["groups"].get(g)) for g, _ in cols)
                     + " |")
        if r["paper"]:
            lines.append("| *paper* | " + " | ".join(f"*{r['paper'][g]:+.1f}*" if g in r["paper"] else "—"
                                                       for g, _ in cols) + " |")
    return "\n".join(lines) + "\n", rows


def _table(rows: tuple[str, ...], summaries: dict, diffs: dict[str, str]) -> str:
    lines = ["| row | ID | Total | per seed (ID / Total) | Total − baseline, paired | paper (LIBERO-Plus Total) |",
             "| --- | ---: | ---: | --- | ---: | ---: |"]
    for name in [r for r in rows if r in summaries]:
        sm = summaries[name]
        pc = lambda x: "—" if x is None else f"{100 * x:.0f}"  # noqa: E731  (a seed without that group)
        per = ", ".join(f"{pc(v['id'])} / {pc(v['total'])}" for v in sm["per_seed"].values())
        paper = PAPER.get(name)
        lines.append(f"| {name} | {_pct(sm['id'])} | {_pct(sm['total'])} | {per} | {diffs[name]} | "
                     f"{'—' if paper is None else f'{paper:.1f}'} |")
    return "\n".join(lines) + "\n"


def write_report(out: Path, cells: list, seeds: list[int], meta: dict) -> dict:
    """DIR/study.json (every cell's summary) and DIR/study.md (the tables)."""
    records = {c.name: {s: _records(out, c.name, s) for s in seeds} for c in cells}  # each file read once
    summaries = {n: sm for n, per in records.items() if (sm := cell_summary(per)) is not None}
    pooled = {n: [r for rs in per.values() for r in rs or []] for n, per in records.items()}
    diff = _differences(pooled)
    diffs = {n: "—" if n == "baseline" else report.format_diff(diff(n, "baseline")) for n in summaries}
    data = {**meta, "seeds": seeds, "cells": summaries}
    parts = [f"# World Pilot study (grid `{meta.get('grid')}`, seeds {seeds})\n",
             "Success in % ± half the 95 % Wilson interval over every episode of every seed; the paired difference "
             "pairs each episode with `baseline`'s on the same scene and seed (95 % bootstrap interval over scenes).\n"]
    shown: set[str] = {"baseline"}  # a table appears for a row of its own that ran, not for rows shown above
    for title, rows in TABLES:
        if any(r in summaries and r not in shown for r in rows):
            parts.append(f"## {title}\n\n" + _table(rows, summaries, diffs))
            shown.update(r for r in rows if r in summaries)
    extra = [c.name for c in cells if c.name in summaries and not any(c.name in rows for _, rows in TABLES)]
    if extra:
        parts.append("## Other cells\n\n" + _table(tuple(extra), summaries, diffs))
    text, data["orderings"] = _orderings(pooled, diff)
    parts.append("## The paper's orderings, tested\n\nEach claim \"a > b\" as the paired difference of Total "
                 "(each of a's episodes against b's on the same scene and seed; the interval a bootstrap over "
                 "scenes). *raw*: reproduces when the 95 % interval lies above 0, refuted when below, else within "
                 "noise. *verdict*: the same reading after Holm's correction over the family (the paper's "
                 "orderings that ran; the controls apart), by the adjusted bootstrap p-value against 0.05; the "
                 "verdict is the one to quote.\n\n" + text)
    if notes := _control_notes(data["orderings"]):
        parts.append(notes)
    text, data["per_axis"] = per_axis(pooled)
    if text:
        parts.append("## Axis by axis (Table 1's columns)\n\nEach a − b in points per axis, paired on the same scenes "
                     "and seeds (95 % bootstrap interval over scenes; a single axis holds a seventh of the episodes, so "
                     "its intervals are wide and are read without a correction). In italics, the paper's own "
                     "difference on LIBERO-Plus where it reports both rows (World Pilot, and Cosmos Policy executed "
                     "alone, against ABot-M0; its unperturbed LIBERO column as ID).\n\n" + text)
    from worldpilot.experiments.study_plots import plot_axes, plot_latent_step

    figs = [f for f in (plot_axes(summaries, out / "axes.png"), plot_latent_step(summaries, out / "latent_step.png", PAPER))
            if f is not None]
    parts += [f"![{f.stem}]({f.name})\n" for f in figs]
    (out / "study.json").write_text(json.dumps(data, indent=2))
    (out / "study.md").write_text("\n".join(parts))
    return data
