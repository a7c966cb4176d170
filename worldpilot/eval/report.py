"""What an evaluation writes: results.json (docs/design.md §5), the Table-1-shaped Markdown, plots.

Success rates are fractions in [0, 1] in JSON and percentages in the tables; every rate carries its 95% Wilson
score interval. Total pools every perturbed episode (not "id"), as LIBERO-Plus does. Everything here is computed
from the per-episode records of episodes.jsonl, so a report can be rebuilt from that file alone. The episode videos
are written during the rollouts (`worldpilot.eval.video`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from worldpilot.eval.rollout import AXES, GROUPS

Z95 = 1.959963984540054  # two-sided 95% normal quantile
TABLE_COLUMNS = (("id", "ID"), ("camera", "Camera"), ("robot", "Robot"), ("language", "Language"),
                 ("light", "Light"), ("background", "Background"), ("noise", "Noise"), ("layout", "Layout"),
                 ("total", "Total"))
TIMING_KEYS = ("wam_ms", "vla_ms", "total_ms")


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion; (0, 1) when there are no trials."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"wilson: successes ({successes}) must be within [0, n={n}]")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def cell(successes: int, n: int) -> dict:
    lo, hi = wilson(successes, n)
    return {"success_rate": successes / n if n else None, "episodes": n, "successes": successes,
            "ci95": [round(lo, 6), round(hi, 6)]}


def _count(records) -> tuple[int, int]:
    return sum(bool(r["success"]) for r in records), len(records)


def summarize(records: Sequence[dict], *, groups: Sequence[str], levels: Sequence[int], tasks: Sequence[str],
              suite: str = "tabletop", preset: str | None = None, seed=0, checkpoint: str | None = None,
              extra: dict | None = None) -> dict:
    """results.json from the episode records of one evaluation."""
    by_group = {g: [r for r in records if r["group"] == g] for g in groups}
    out_groups = {}
    for g in groups:
        out_groups[g] = cell(*_count(by_group[g]))
        if g != "id":
            out_groups[g]["levels"] = {str(lv): cell(*_count([r for r in by_group[g] if r["level"] == lv]))
                                       for lv in levels}
    perturbed = [r for r in records if r["group"] != "id"]
    total = cell(*_count(perturbed))
    per_task = {}
    for t in tasks:
        mine = [r for r in records if r["task"] == t]
        per_task[t] = {"id": cell(*_count([r for r in mine if r["group"] == "id"])),
                       "perturbed": cell(*_count([r for r in mine if r["group"] != "id"]))}
    return {"suite": suite, "preset": preset, "seed": seed, "checkpoint": checkpoint, "episodes": len(records),
            "groups": out_groups, "total": total, "tasks": per_task, "timing": timing_summary(records),
            **(extra or {})}


def paired_difference(records_a: Sequence[dict], records_b: Sequence[dict], n_boot: int = 5000,
                      seed: int = 0, cluster: str | None = None) -> dict:
    """Success of A minus success of B on the episodes both evaluated (same key: group, level, episode, seed).

    Both policies meet the same scenes, so the per-episode differences are paired; the 95 % interval is the
    percentile bootstrap over episodes (resampled within each group, so every group keeps its weight). `cluster`:
    a record field naming each episode's scene; pairs that share a scene (two training seeds evaluated on the same
    draw) are resampled together, so the interval counts scenes, not episodes. Returns {group: {"diff", "ci95",
    "episodes", "p"}} for every group, plus "total" (the perturbed episodes, as Total) and "all". Fractions in
    [-1, 1]; "p" is the two-sided bootstrap p-value of "no difference" (twice the share of draws on the far side of
    0, at least 1 / n_boot).
    """
    b_by_key = {r["key"]: r for r in records_b}
    pairs = [(r["group"], float(r["success"]) - float(b_by_key[r["key"]]["success"]),
              r["key"] if cluster is None else r[cluster]) for r in records_a if r["key"] in b_by_key]
    if not pairs:
        raise ValueError("paired_difference: the two evaluations share no episode (different plans or seeds?)")
    rng = np.random.default_rng(seed)
    groups = sorted({g for g, _, _ in pairs}, key=lambda g: [c for c, _ in TABLE_COLUMNS].index(g)
                    if g in dict(TABLE_COLUMNS) else 99)
    if cluster is None:
        diffs = {g: np.array([d for gg, d, _ in pairs if gg == g]) for g in groups}
        counts = {g: None for g in groups}
    else:  # per group: each scene's summed difference and its number of pairs
        diffs, counts = {}, {}
        for g in groups:
            by_scene: dict = {}
            for gg, d, c in pairs:
                if gg == g:
                    tot, n = by_scene.get(c, (0.0, 0))
                    by_scene[c] = (tot + d, n + 1)
            diffs[g] = np.array([v[0] for v in by_scene.values()])
            counts[g] = np.array([v[1] for v in by_scene.values()], dtype=np.float64)

    def summary(gs: list[str]) -> dict:
        if cluster is None:
            n = sum(len(diffs[g]) for g in gs)
            boot = sum(rng.choice(diffs[g], size=(n_boot, len(diffs[g]))).sum(1) for g in gs) / n  # (n_boot,)
            point = sum(diffs[g].sum() for g in gs) / n
        else:  # a ratio: the drawn scenes' differences over their pairs
            n = int(sum(counts[g].sum() for g in gs))
            num, den = np.zeros(n_boot), np.zeros(n_boot)
            for g in gs:
                idx = rng.integers(0, len(diffs[g]), size=(n_boot, len(diffs[g])))
                num += diffs[g][idx].sum(1)
                den += counts[g][idx].sum(1)
            boot = num / den
            point = sum(diffs[g].sum() for g in gs) / n
        lo, hi = np.percentile(boot, [2.5, 97.5])
        p = min(1.0, max(2 * min(float(np.mean(boot <= 0)), float(np.mean(boot >= 0))), 1.0 / n_boot))
        return {"diff": round(float(point), 6), "ci95": [round(float(lo), 6), round(float(hi), 6)],
                "episodes": int(n), "p": round(p, 6)}

    out = {g: summary([g]) for g in groups}
    perturbed = [g for g in groups if g != "id"]
    if perturbed:
        out["total"] = summary(perturbed)
    out["all"] = summary(groups)
    return out


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input's order: the family-wise error stays at alpha when each
    claim is read as significant for an adjusted p below alpha."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * float(pvalues[i])))
        adjusted[i] = running
    return adjusted


def as_run(records: Sequence[dict], tag: str) -> list[dict]:
    """One run's episodes made ready to pool with other runs on the same scenes: each keyed `tag/<its key>` (unique
    across runs) and naming its scene under "scene" (the eval's own key: group, level, episode, base seed), which
    `paired_difference(cluster="scene")` resamples with all its runs together. Records already tagged keep their
    scene, so a run can be re-tagged to pair with another."""
    return [{**r, "key": f"{tag}/{r.get('scene', r['key'])}", "scene": r.get("scene", r["key"])} for r in records]


def holm_table(comparisons: dict[str, dict], cols: Sequence[str]) -> list[str]:
    """Markdown rows of a family of paired comparisons (name -> `paired_difference`'s result): each column's
    difference, Total, its p and Holm's adjusted p over the family."""
    lines = ["| difference | " + " | ".join(cols) + " | Total | p | p Holm |",
             "| --- | " + " | ".join("---:" for _ in cols) + " | ---: | ---: | ---: |"]
    adjusted = holm([c["total"]["p"] for c in comparisons.values()])
    for (name, c), ph in zip(comparisons.items(), adjusted, strict=True):
        lines.append(f"| {name} | " + " | ".join(format_diff(c[g]) for g in cols) +
                     f" | {format_diff(c['total'])} | {c['total']['p']:.4f} | {ph:.4f} |")
    return lines


def format_diff(d: dict | None) -> str:
    """One paired difference (`paired_difference`'s group entry) in points with its 95 % interval; — without one."""
    return "—" if not d else f"{100 * d['diff']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]"


def paired_markdown(diff: dict, name_a: str, name_b: str) -> str:
    """One row of `name_a − name_b` in points with the paired 95 % interval, in the table's column order."""
    cols = [(k, t) for k, t in TABLE_COLUMNS if k in diff]
    head = "| difference | " + " | ".join(t for _, t in cols) + " |"
    sep = "| --- | " + " | ".join("---:" for _ in cols) + " |"
    cells = [format_diff(diff[k]) for k, _ in cols]
    return "\n".join([head, sep, f"| {name_a} − {name_b} | " + " | ".join(cells) + " |"])


def timing_summary(records: Sequence[dict]) -> dict:
    """Median and p95 over every decision step of every episode (a batched call's latency counts once per env in
    it: it is the latency each of those envs waited)."""
    out = {}
    keys = TIMING_KEYS + (("roundtrip_ms",) if any("roundtrip_ms" in r.get("timing", {}) for r in records) else ())
    for k in keys:
        v = np.asarray([x for r in records for x in r.get("timing", {}).get(k, [])], dtype=np.float64)
        v = v[np.isfinite(v)]
        out[k] = {"median": float(np.median(v)) if v.size else None,
                  "p95": float(np.percentile(v, 95)) if v.size else None,
                  "mean": float(np.mean(v)) if v.size else None}  # the mean: the amortized cost of reused priors
    sizes = [x for r in records for x in r.get("timing", {}).get("batch_size", [])]
    out["decisions"] = len(sizes) or sum(len(r.get("timing", {}).get("total_ms", [])) for r in records)
    out["mean_batch_size"] = float(np.mean(sizes)) if sizes else None
    calls = [r["wam_calls"] for r in records if "wam_calls" in r]
    if calls:  # decisions for which the WAM ran, per episode (fewer than decisions when priors are reused)
        out["wam_calls_per_episode"] = float(np.mean(calls))
        out["decisions_per_episode"] = float(np.mean([r.get("decisions", 0) for r in records if "wam_calls" in r]))
    return out


# ---- tables ----------------------------------------------------------------------------------------------------


def format_cell(c: dict | None, style: str = "pm") -> str:
    """`83.3 ±7.1` (Wilson half-width, percent) or, with style="interval", `83.3 [75.1, 89.2]`."""
    if not c or not c.get("episodes"):
        return "—"
    rate = 100 * c["success_rate"]
    lo, hi = (100 * x for x in c.get("ci95") or wilson(c.get("successes", round(c["success_rate"] * c["episodes"])),
                                                       c["episodes"]))
    if style == "interval":
        return f"{rate:.1f} [{lo:.1f}, {hi:.1f}]"
    if style == "plain":
        return f"{rate:.1f}"
    return f"{rate:.1f} ±{(hi - lo) / 2:.1f}"


def _label(res: dict) -> str:
    return str(res.get("label") or res.get("preset") or Path(str(res.get("checkpoint") or "?")).name)


def comparison_table(results: Sequence[dict], labels: Sequence[str] | None = None, style: str = "pm",
                     first_column: str = "Model", columns=TABLE_COLUMNS) -> str:
    """Markdown shaped like the paper's Table 1: one row per results dict (labelled by its preset unless
    `labels` are given), columns ID, the seven axes, Total (or `columns`); cells `rate ±half-width` in percent."""
    if labels is not None and len(labels) != len(results):
        raise ValueError(f"comparison_table: {len(labels)} labels for {len(results)} results")
    head = [first_column] + [name for _, name in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([" --- "] + [" ---: "] * len(columns)) + "|"]
    for i, res in enumerate(results):
        row = [labels[i] if labels is not None else _label(res)]
        for key, _ in columns:
            row.append(format_cell(res.get("total") if key == "total" else res.get("groups", {}).get(key), style))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def task_table(results: Sequence[dict], labels: Sequence[str] | None = None, group: str = "id") -> str:
    """Markdown: one row per results dict, one column per task, unperturbed ("id") success in % (n)."""
    tasks = list(results[0].get("tasks", {}))
    lines = ["| Model | " + " | ".join(tasks) + " |", "| --- | " + " | ".join("---:" for _ in tasks) + " |"]
    for i, res in enumerate(results):
        cells = []
        for t in tasks:
            c = res.get("tasks", {}).get(t, {}).get(group if group == "id" else "perturbed")
            cells.append("–" if not c or not c["episodes"] else f"{100 * c['success_rate']:.0f} ({c['episodes']})")
        lines.append(f"| {labels[i] if labels else _label(res)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def id_success(res: dict) -> dict:
    """The unperturbed cell of a results dict, flattened for a learning-curve point."""
    c = res["groups"]["id"]
    return {"success_rate": c["success_rate"], "episodes": c["episodes"], "ci95": c["ci95"]}


def curve_markdown(points: dict[str, list[dict]]) -> str:
    """Markdown: one row per snapshot (policy, step, training minutes, unperturbed success ± half the interval).
    `points`: {policy: [{"step", "train_seconds", "success_rate", "episodes", "ci95"}, ...]} (demo's curve.json)."""
    lines = ["| Model | step | training min | unperturbed success | episodes |", "| --- | ---: | ---: | ---: | ---: |"]
    for name, pts in points.items():
        for p in pts:
            lines.append(f"| {name} | {p['step']} | {p['train_seconds'] / 60:.1f} | {format_cell(p)} | "
                         f"{p['episodes']} |")
    return "\n".join(lines) + "\n"


def results_markdown(res: dict, style: str = "pm") -> str:
    """table.md: the Table-1 row, then per-level and per-task success and the decision-step latency."""
    parts = [f"# Evaluation: {_label(res)} on {res.get('suite')}\n",
             (f"Checkpoint `{res.get('checkpoint')}`, {res.get('episodes')} episodes, seed {res.get('seed')}. "
              "Success rate in percent ± half the 95% Wilson interval; Total pools every perturbed episode.\n"),
             comparison_table([res], style=style)]
    axes = [a for a in AXES if a in res.get("groups", {})]
    if axes:
        levels = list(res["groups"][axes[0]].get("levels", {}))
        parts.append("\n## Success by level\n")
        parts.append("| Axis | " + " | ".join(f"L{lv}" for lv in levels) + " |")
        parts.append("| --- |" + " ---: |" * len(levels))
        for a in axes:
            lv = res["groups"][a]["levels"]
            parts.append(f"| {a} | " + " | ".join(format_cell(lv[k], style) for k in levels) + " |")
    if res.get("tasks"):
        parts.append("\n## Success by task\n")
        parts.append("| Task | ID | Perturbed |")
        parts.append("| --- | ---: | ---: |")
        for t, c in res["tasks"].items():
            parts.append(f"| {t} | {format_cell(c['id'], style)} | {format_cell(c['perturbed'], style)} |")
    tm = res.get("timing", {})
    if tm:
        parts.append("\n## Decision-step latency (ms)\n")
        parts.append("| | median | p95 |")
        parts.append("| --- | ---: | ---: |")
        for k in [k for k in ("wam_ms", "vla_ms", "total_ms", "roundtrip_ms") if k in tm]:
            med, p95 = tm[k]["median"], tm[k]["p95"]
            parts.append(f"| {k[:-3].upper() if k != 'roundtrip_ms' else 'round trip'} | "
                         f"{'—' if med is None else f'{med:.1f}'} | {'—' if p95 is None else f'{p95:.1f}'} |")
        if tm.get("mean_batch_size"):
            parts.append(f"\n{tm['decisions']} decision steps, mean batch {tm['mean_batch_size']:.2f} envs.")
    return "\n".join(parts) + "\n"


# ---- LIBERO-Plus's released instances ------------------------------------------------------------------------

PLUS_COLUMNS = [(k, n) for k, n in TABLE_COLUMNS if k != "id"]  # the benchmark's leaderboard: no ID column


def plus_counts(records: Sequence[dict], cfg: dict) -> dict:
    """Per category: the instances selected, run (a record), skipped (the simulator lacks what they need) and still
    to run; `complete` only when every selected instance has a record (so a partial Total is never read as one)."""
    planned = {d["axis"]: 0 for d in cfg["instances"]}
    for d in cfg["instances"]:
        planned[d["axis"]] += 1
    out = {}
    for key, _ in PLUS_COLUMNS[:-1]:
        run = sum(1 for r in records if r["group"] == key)
        skipped = sum(1 for d in cfg["skipped"] if d["axis"] == key)
        out[key] = {"selected": planned.get(key, 0) + skipped, "run": run, "skipped": skipped}
    needs: dict[str, int] = {}
    from worldpilot.sim.libero.plus import need_kind

    for d in cfg["skipped"]:
        why = f"{d['axis']}: {need_kind(d['needs'])}"
        needs[why] = needs.get(why, 0) + 1
    selected = sum(c["selected"] for c in out.values())
    from worldpilot.eval.release_protocol import totals

    return {"totals": totals(records, [k for k, _ in PLUS_COLUMNS[:-1]]),
            "categories": out, "selected": selected, "run": len(records), "skipped": len(cfg["skipped"]),
            "complete": len(records) == selected, "suites": cfg.get("suites"), "limit": cfg.get("limit"),
            "instruction": cfg.get("instruction"), "root": cfg.get("root"), "skipped_needs": needs}


def plus_table(results: Sequence[dict], labels: Sequence[str] | None = None, style: str = "pm") -> str:
    """The benchmark's leaderboard: one row per results dict, Camera .. Layout and Total (every instance run, one
    trial each), then a row of instances run / selected per category."""
    lines = comparison_table(results, labels, style, columns=PLUS_COLUMNS).rstrip("\n").split("\n")
    counts = results[0].get("libero_plus", {})
    if counts:
        cats = counts["categories"]
        row = ["instances run / selected"] + [f"{cats[k]['run']} / {cats[k]['selected']}" for k, _ in PLUS_COLUMNS[:-1]]
        row.append(f"{counts['run']} / {counts['selected']}" + ("" if counts["complete"] else " (partial)"))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def plus_totals_line(res: dict) -> str:
    """The task-weighted Total and the unweighted mean of the categories, each named (release_protocol.totals)."""
    from worldpilot.eval.release_protocol import totals, totals_line

    c = res.get("libero_plus") or {}
    return totals_line(c.get("totals") or totals([], []))


def plus_markdown(res: dict, style: str = "pm") -> str:
    """table.md of a `--suite libero-plus` evaluation: the leaderboard row, success by difficulty level, what was
    skipped and why."""
    c = res.get("libero_plus", {})
    parts = [f"# LIBERO-Plus instances: {_label(res)}\n",
             (f"Checkpoint `{res.get('checkpoint')}`; suites {', '.join(c.get('suites') or [])}; "
              f"{c.get('run')} of {c.get('selected')} selected instances run, one trial each"
              + (f" (at most {c['limit']} of each category's runnable instances, evenly spaced over its ids)" if c.get("limit") else "")
              + f"; instruction: {c.get('instruction')}. Success in percent ± half the 95% Wilson interval; Total "
              "pools every instance run, as the benchmark's Total does.\n"),
             plus_table([res], style=style), "\n" + plus_totals_line(res) + "\n"]
    if res.get("protocol"):
        parts.append(f"Protocol: {res['protocol']}; renderer: {res.get('renderer')}; seed {res.get('seed')}; replan "
                     f"every {res.get('replan_every')}.\n")
    if not c.get("complete", True):
        parts.append(f"\n**Partial:** {c['selected'] - c['run']} selected instances have no result "
                     f"({c['skipped']} skipped because this simulator lacks what they need); the Total covers the "
                     "instances run only.\n")
    axes = [k for k, _ in PLUS_COLUMNS[:-1] if res.get("groups", {}).get(k, {}).get("episodes")]
    if axes:
        parts.append("\n## Success by difficulty level (the benchmark's labels)\n")
        parts.append("| Category | " + " | ".join(f"L{lv}" for lv in range(1, 6)) + " |")
        parts.append("| --- |" + " ---: |" * 5)
        for a in axes:
            lv = res["groups"][a].get("levels", {})
            parts.append(f"| {a} | " + " | ".join(format_cell(lv.get(str(k)), style) for k in range(1, 6)) + " |")
    if c.get("skipped_needs"):
        parts.append("\n## Skipped\n")
        for why, n in c["skipped_needs"].items():
            parts.append(f"- {n} instance(s): need {why}")
    return "\n".join(parts) + "\n"


# ---- plots --------------------------------------------------------------------------------------------------


def plot_axes(res: dict, out_dir: str | Path) -> list[Path]:
    """One bar chart per evaluated axis: success vs level with Wilson error bars; ID as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    idc = res["groups"].get("id")
    for axis in [g for g in GROUPS[1:] if g in res["groups"]]:
        lv = res["groups"][axis]["levels"]
        keys = [k for k in lv if lv[k]["episodes"]]
        rates = np.array([100 * lv[k]["success_rate"] for k in keys])
        lo = np.array([100 * lv[k]["ci95"][0] for k in keys])
        hi = np.array([100 * lv[k]["ci95"][1] for k in keys])
        fig, ax = plt.subplots(figsize=(4.0, 3.0), dpi=100)
        ax.bar(keys, rates, yerr=np.stack([rates - lo, hi - rates]), capsize=3, color="#4c72b0")
        if idc and idc["episodes"]:
            ax.axhline(100 * idc["success_rate"], ls="--", color="#555555", lw=1, label="ID")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_ylim(0, 105)
        ax.set_xlabel("level")
        ax.set_ylabel("success (%)")
        ax.set_title(f"{_label(res)}: {axis}", fontsize=10)
        fig.tight_layout()
        path = out_dir / f"{axis}.png"
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def plot_curve(points: dict[str, list[dict]], path: str | Path) -> Path:
    """Unperturbed success (with 95 % Wilson intervals) against training minutes, one line per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.2), dpi=100)
    for name, pts in points.items():
        x = np.array([p["train_seconds"] / 60 for p in pts])
        y = np.array([100 * p["success_rate"] for p in pts])
        lo, hi = np.array([100 * p["ci95"][0] for p in pts]), np.array([100 * p["ci95"][1] for p in pts])
        ax.errorbar(x, y, yerr=np.stack([y - lo, hi - y]), marker="o", capsize=3, label=name)
    ax.set_ylim(0, 105)
    ax.set_xlabel("training minutes (one core)")
    ax.set_ylabel("unperturbed success (%)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
