"""The committed study grids rebuild from their committed cells, and docs/study.md quotes their verdicts.

`worldpilot study --report-only` reads only the exported cells, so a change to the report's code that would alter
a committed table (a row added, a verdict drawn differently) shows here, and the committed `study.md` must be
rebuilt with it.
"""

import json
import re
import shutil
from pathlib import Path

import pytest

from worldpilot.cli import main
from worldpilot.eval.report import format_diff

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("grid,folder", [("paper", "study"), ("paper-v1", "study-v1"),
                                         ("breadth-v1", "study-breadth-v1"),
                                         ("metaworld", "study-metaworld")])
def test_a_committed_grid_rebuilds_its_report_byte_for_byte(tmp_path, grid, folder):
    src = ROOT / "results" / folder
    out = tmp_path / folder
    shutil.copytree(src, out)
    (out / "study.md").unlink()
    assert main(["study", "--grid", grid, "--out", str(out), "--report-only"]) == 0
    assert (out / "study.md").read_text() == (src / "study.md").read_text(), (
        f"results/{folder}/study.md is not what its cells give: rebuild it with "
        f"`worldpilot study --grid {grid} --out results/{folder} --report-only`")


def _quoted(d: dict) -> str:
    """`format_diff` as the docs print it, with the typographic minus."""
    return format_diff(d).replace("-", "−")


def _orderings(folder: str) -> dict:
    """A committed grid's orderings and controls, by (a, b)."""
    data = json.loads((ROOT / "results" / folder / "study.json").read_text())
    return {(o["a"], o["b"]): o for o in data["orderings"]}


def _headline() -> tuple[str, str]:
    """docs/study.md's '**Before the zero-shot protocol: did steering pay?**' paragraph (the README's headline before
    the protocol, kept with the lesson of a WAM trained on the test generator), whitespace folded: (the tabletop
    part, the Metaworld part)."""
    m = re.search(r"\*\*Before the zero-shot protocol: did steering pay\?\*\*(.*?)\n\n",
                  (ROOT / "docs" / "study.md").read_text(), re.S)
    assert m, "docs/study.md: the paragraph '**Before the zero-shot protocol: did steering pay?**' is missing"
    text = " ".join(m.group(1).split())
    assert "On Metaworld" in text, "docs/study.md: the Metaworld sentence ('On Metaworld ...') is missing"
    tabletop, metaworld = text.split("On Metaworld", 1)
    return tabletop, metaworld


def test_the_study_doc_quotes_the_second_editions_adjusted_verdict():
    orderings = _orderings("study")
    head = orderings[("full", "baseline")]
    assert head["family"] >= 9  # the paper's orderings that ran, one Holm family
    text, _ = _headline()
    quoted = _quoted(head["diff"])
    assert quoted in text, f"docs/study.md should quote full − baseline {quoted} (results/study/study.json)"
    assert f"p {head['p_holm']:.3f}" in text
    word = {"reproduces": "reproduced", "refuted": "refuted", "within noise": "within noise"}[head["verdict"]]
    assert word in text
    wam = orderings[("full", "wam-only")]
    assert _quoted(wam["diff"]) in text
    assert wam["verdict"] in text or (wam["verdict"] == "reproduces" and "above" in text)
    assert "worldpilot study --grid paper --out runs/study2 --results results/study" in text


def test_the_study_doc_quotes_the_metaworld_grids_verdict():
    orderings = _orderings("study-metaworld")
    head, null = orderings[("full", "baseline")], orderings[("full", "full@null-wam")]
    _, mw = _headline()
    assert _quoted(head["diff"]) in mw and f"p {head['p_holm']:.3f}" in mw
    # the doc reads a within-noise verdict as "does not pay"; another verdict needs the sentence rewritten
    assert head["verdict"] == "within noise" and "does not pay" in mw
    assert _quoted(null["diff"]) in mw and null["verdict"] == "level within noise" and "level with" in mw
    assert "worldpilot study --grid metaworld --out runs/study-metaworld --results results/study-metaworld" in mw


ZERO_SHOT = ROOT / "results" / "zero-shot-demo"


def _zero_shot_arms() -> dict[str, Path]:
    """The committed zero-shot demo's evaluations (`make demo` and `benchmarks/fair_fight.py` on the WAM built from
    the training pool), by arm."""
    arms = {"baseline": ZERO_SHOT / "eval" / "baseline", "full": ZERO_SHOT / "eval" / "full"}
    arms.update({a: ZERO_SHOT / "fair-fight" / "eval" / a for a in ("wam-only", "baseline@matched", "full@matched")})
    missing = [str(d) for d in arms.values() if not (d / "episodes.jsonl").is_file()]
    assert not missing, f"results/zero-shot-demo is incomplete: {missing}"
    extension = {a: ZERO_SHOT / "fair-fight" / "eval" / a for a in ("full@view-swap", "baseline@view-swap")}
    return {**arms, **{a: d for a, d in extension.items() if (d / "episodes.jsonl").is_file()}}


def test_the_fair_fights_report_rebuilds_from_its_committed_episodes():
    """results/zero-shot-demo/fair-fight/fair_fight.md is what benchmarks/fair_fight.py's report gives from the
    committed episodes."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fair_fight", ROOT / "benchmarks" / "fair_fight.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = mod.report(_zero_shot_arms())
    assert text in (ZERO_SHOT / "fair-fight" / "fair_fight.md").read_text()


CROSS_FIT = ROOT / "results" / "cross-fit-demo"
# the current demo: v4 rebuilt with --inverse-noise 0.3, the layout axis's evaluation-only distractors (`make demo`
# since 2026-12-25, benchmarks/policy_seeds.sh, benchmarks/wam_seeds.sh); CROSS_FIT is the same on v4 before both
V4B = ROOT / "results" / "demo-v4b"


def _demo_arms(demo: Path) -> dict[str, Path]:
    """A committed demo on the WAM v4 with cross-fitted priors (`make demo`, `benchmarks/fair_fight.py
    --no-full-matched`; on CROSS_FIT also `benchmarks/cross_fit_control.sh`'s in-sample arm), by arm."""
    arms = {"baseline": demo / "eval" / "baseline", "full": demo / "eval" / "full",
            "wam-only": demo / "fair-fight" / "eval" / "wam-only",
            "baseline@matched": demo / "fair-fight" / "eval" / "baseline@matched"}
    if demo == CROSS_FIT:
        arms["full-in-sample"] = demo / "control" / "eval" / "full-in-sample"
    missing = [str(d) for d in arms.values() if not (d / "episodes.jsonl").is_file()]
    assert not missing, f"results/{demo.name} is incomplete: {missing}"
    return arms


@pytest.mark.parametrize("demo", [CROSS_FIT, V4B], ids=lambda p: p.name)
def test_the_v4_fair_fights_report_rebuilds_from_its_committed_episodes(demo):
    import importlib.util

    spec = importlib.util.spec_from_file_location("fair_fight", ROOT / "benchmarks" / "fair_fight.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    arms = {a: d for a, d in _demo_arms(demo).items() if a != "full-in-sample"}
    text = (demo / "fair-fight" / "fair_fight.md").read_text()
    assert mod.report(arms) in text
    extension = {a: demo / "fair-fight" / "eval" / a for a in ("full@view-swap", "baseline@view-swap")}
    if demo == V4B:  # its extension rows, in the same file
        assert mod.report({**arms, **extension}) in text


def test_the_readme_leads_with_the_committed_zero_shot_result():
    """The README's first screen (40 lines) quotes the demo's paired differences as their committed episodes give
    them, and the success rates of its table."""
    from worldpilot.eval.compare import load_eval
    from worldpilot.eval.report import paired_difference

    recs = {a: load_eval(d)[1] for a, d in _demo_arms(V4B).items()}
    lines = (ROOT / "README.md").read_text().splitlines()
    first = " ".join("\n".join(lines[:40]).split())
    for a, b in [("full", "baseline"), ("full", "wam-only"), ("full", "baseline@matched")]:
        quoted = _quoted(paired_difference(recs[a], recs[b])["total"])
        assert quoted in first, f"README's first 40 lines: `{a} − {b}` should read {quoted}"
    for arm, rec in recs.items():
        total = [r for r in rec if r["group"] != "id"]
        ident = [r for r in rec if r["group"] == "id"]
        row = f"| {100 * sum(r['success'] for r in ident) / len(ident):.0f} | " \
              f"{100 * sum(r['success'] for r in total) / len(total):.1f} |"
        assert any(row in ln for ln in lines[:40]), f"README's table: {arm} should end {row}"


@pytest.mark.parametrize("demo", [CROSS_FIT, V4B], ids=lambda p: p.name)
def test_the_policy_seeds_report_rebuilds_and_the_readme_quotes_it(demo):
    """results/<demo>/policy-seeds/policy_seeds.md is what benchmarks/policy_seeds.py gives from the committed
    evaluations (the demo's seed 0, seeds 1 and 2), and the README's first screen quotes the current demo's (v4b)
    pooled `full − baseline`."""
    import contextlib
    import importlib.util
    import io

    spec = importlib.util.spec_from_file_location("policy_seeds", ROOT / "benchmarks" / "policy_seeds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    seeds = demo / "policy-seeds"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        mod.main(["--demo", str(demo), "--seeds-dir", str(seeds / "eval"),
                  "--wam-only", str(demo / "fair-fight" / "eval" / "wam-only"),
                  "--matched", str(demo / "fair-fight" / "eval" / "baseline@matched")])
    body = lambda text: text.split("\n", 1)[1]  # noqa: E731 (the first line names the demo's path as given)
    assert body(buf.getvalue()) == body((seeds / "policy_seeds.md").read_text())
    if demo != V4B:
        return
    row = next(ln for ln in buf.getvalue().splitlines() if ln.startswith("| full − baseline |"))
    pooled = row.split(" | ")[-3].replace("-", "−")
    first = " ".join("\n".join((ROOT / "README.md").read_text().splitlines()[:40]).split())
    assert f"**{pooled}**" in first, f"README's first 40 lines should quote the pooled full − baseline {pooled}"


@pytest.mark.parametrize("demo", [CROSS_FIT, V4B], ids=lambda p: p.name)
def test_the_wam_seeds_report_rebuilds_and_the_readme_quotes_it(demo):
    """results/<demo>/wam-seeds/wam_seeds.md is what benchmarks/wam_seeds.py gives from the committed evaluations
    (WAM seed 0: the demo's and the policy seeds'; WAM seed 1: benchmarks/wam_seeds.sh's), and the README's first
    screen quotes the current demo's (v4b) pooled `full − baseline`."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("wam_seeds", ROOT / "benchmarks" / "wam_seeds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    seeds, w1 = demo / "policy-seeds" / "eval", demo / "wam-seeds" / "eval" / "w1"
    baseline = {0: demo / "eval" / "baseline", **{s: seeds / f"s{s}" / "baseline" for s in (1, 2)}}
    full = {(0, 0): demo / "eval" / "full", **{(0, s): seeds / f"s{s}" / "full" for s in (1, 2)},
            **{(1, s): w1 / f"full-s{s}" for s in (0, 1, 2)}}
    wam_only = {0: demo / "fair-fight" / "eval" / "wam-only", 1: w1 / "wam-only"}
    text = mod.report(baseline, full, wam_only, demo / "fair-fight" / "eval" / "baseline@matched")
    assert text == (demo / "wam-seeds" / "wam_seeds.md").read_text(), \
        f"results/{demo.name}/wam-seeds/wam_seeds.md is not what benchmarks/wam_seeds.py gives (docs/protocol.md)"
    if demo != V4B:
        return
    row = next(ln for ln in text.splitlines() if ln.startswith("| full − baseline |"))
    pooled = row.split(" | ")[-3].replace("-", "−")
    first = " ".join("\n".join((ROOT / "README.md").read_text().splitlines()[:40]).split())
    assert f"**{pooled}**" in first, f"README's first 40 lines should quote the 2 x 3 pooled full − baseline {pooled}"


def test_the_v4_fair_fights_full_report_rebuilds_from_its_committed_episodes():
    """results/cross-fit-demo/fair-fight-full/fair_fight.md (`benchmarks/fair_fight.py --view-swap 0.25` on a rerun of
    the demo whose episodes equal the committed ones: full@matched and the view-swap rows) is what the report gives
    from the committed episodes."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fair_fight", ROOT / "benchmarks" / "fair_fight.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ff = CROSS_FIT / "fair-fight-full" / "eval"
    arms = {"baseline": CROSS_FIT / "eval" / "baseline", "full": CROSS_FIT / "eval" / "full",
            **{a: ff / a for a in ("wam-only", "baseline@matched", "full@matched", "full@view-swap",
                                   "baseline@view-swap")}}
    assert mod.report(arms) in (CROSS_FIT / "fair-fight-full" / "fair_fight.md").read_text()


def test_the_val_view_swap_report_rebuilds_from_its_committed_episodes():
    """results/demo-v4b/val-view-swap/report.md (the view-swap rows on the validation split) and val-rand/report.md
    (the randomized renders' rows) are what benchmarks/fair_fight.py's report gives from their committed episodes,
    and they are val scenes only."""
    import importlib.util

    from worldpilot.eval.compare import load_eval

    spec = importlib.util.spec_from_file_location("fair_fight", ROOT / "benchmarks" / "fair_fight.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    folder = V4B / "val-view-swap"
    arms = {a: folder / "eval" / a for a in ("baseline", "full", "full@view-swap", "baseline@view-swap")}
    assert mod.report(arms) in (folder / "report.md").read_text()
    val = {r["seed"] for r in load_eval(arms["full"])[1]}
    test = {r["seed"] for r in load_eval(V4B / "eval" / "full")[1]}
    assert val and not val & test
    rand = V4B / "val-rand"  # the randomized renders' rows, beside the same baseline and full
    arms_rand = {"baseline": arms["baseline"], "full": arms["full"],
                 **{a: rand / "eval" / a for a in ("wam-only", "full@rand", "baseline@rand")}}
    assert mod.report(arms_rand) in (rand / "report.md").read_text()
    assert all({r["seed"] for r in load_eval(d)[1]} <= val for d in arms_rand.values())


def test_the_eval_scaling_table_rebuilds_from_its_committed_rows():
    """results/eval-throughput/s9's size-by-workers table is what benchmarks/eval_throughput.py prints from the rows
    its JSON keeps (the figures the docs quote: 1.83x at 1,280 episodes)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("eval_throughput", ROOT / "benchmarks" / "eval_throughput.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["eval_throughput"] = mod
    spec.loader.exec_module(mod)
    folder = ROOT / "results" / "eval-throughput" / "s9"
    rows = json.loads((folder / "eval_throughput.json").read_text())["scale"]
    table = mod.scale_report(rows)
    assert table in (folder / "eval_throughput.md").read_text() and "| 1280 (x16) |" in table and "1.83x" in table
