"""The study's two figures: per-axis success of the table-2 rows, and success against the WAM latent's denoising step.

Both read the summaries of `study_report.cell_summary` (pooled rates with 95 % Wilson intervals) and return the
written path, or None when the grid has none of the rows a figure needs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from worldpilot.eval.report import TABLE_COLUMNS

AXES_ROWS = ("baseline", "latent", "action", "full")
STEP_ROWS = ((1, "full@step1"), (3, "full@step3"), (5, "full"))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rate_err(c: dict | None) -> tuple[float, float, float]:
    """(rate, minus, plus) in % of a pooled cell; NaN where it has no episodes."""
    if not c or not c.get("episodes"):
        return float("nan"), 0.0, 0.0
    y = 100 * c["success_rate"]
    return y, y - 100 * c["ci95"][0], 100 * c["ci95"][1] - y


def plot_axes(summaries: dict, path: Path) -> Path | None:
    """Grouped bars: ID, the seven axes and Total for baseline / latent / action / full, 95 % intervals."""
    rows = [r for r in AXES_ROWS if r in summaries]
    if len(rows) < 2:
        return None
    plt = _pyplot()
    cols = [(k, name) for k, name in TABLE_COLUMNS]
    x, width = np.arange(len(cols)), 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(8.0, 3.4), dpi=100)
    for i, row in enumerate(rows):
        sm = summaries[row]
        vals = [_rate_err(sm["total"] if k == "total" else sm["groups"].get(k)) for k, _ in cols]
        y = np.array([v[0] for v in vals])
        err = np.array([[v[1] for v in vals], [v[2] for v in vals]])
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, y, width, yerr=err, capsize=2, label=row)
    ax.set_xticks(x, [name for _, name in cols], fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.legend(fontsize=8, ncol=len(rows), loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def plot_latent_step(summaries: dict, path: Path, paper: dict[str, float]) -> Path | None:
    """Total against the denoising step the WAM latent is taken after (1, 3, 5), the decoded image and baseline as
    lines, our rows beside the paper's (`paper`: its LIBERO-Plus Total per row)."""
    pts = [(step, row) for step, row in STEP_ROWS if row in summaries]
    if len(pts) < 2:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 3.2), dpi=100)
    vals = [_rate_err(summaries[row]["total"]) for _, row in pts]
    steps = [s for s, _ in pts]
    ax.errorbar(steps, [v[0] for v in vals], yerr=np.array([[v[1] for v in vals], [v[2] for v in vals]]),
                marker="o", capsize=3, label="ours: full, latent after step k")
    ax.plot(steps, [paper[row] for _, row in pts], "s--", color="gray", label="paper (LIBERO-Plus)")
    for row, style in (("decoded-image", "-."), ("baseline", ":")):
        if row in summaries:
            ax.axhline(100 * summaries[row]["total"]["success_rate"], ls=style, color="k", lw=1, label=f"ours: {row}")
    ax.set_xticks([1, 3, 5])
    ax.set_xlabel("WAM denoising step of the latent")
    ax.set_ylabel("Total success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
