"""The AUROC heat map: failure source x monitor, each cell the AUROC with its 95% bootstrap CI.

Written by ``safecontract demo`` (``fig_auroc_heatmap.png`` in its run folder) and by
``safecontract experiment`` (beside its bar chart), so the paper's finding, that different failure
sources light up different monitors, is visible at a glance. Colours: a diverging map centred on
0.5 (no information), red = higher in failed episodes. Each row's best monitor (or the signature the
caller names, e.g. the demo's length-normalised pick) is outlined; a row
whose source had too few successes or failures to rank is drawn grey with the reason.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def default_metrics() -> list[str]:
    """Every registered metric in the order of the experiment's Table I: paper, corrected, the other
    registered families', then the baseline."""
    from safecontract.proxy.monitors.action_stream import (
        ALL_METRICS,
        BASELINE_METRICS,
        CORRECTED_METRICS,
        PAPER_METRICS,
    )
    from safecontract.proxy.monitors.base import metric_names

    return [*PAPER_METRICS, *CORRECTED_METRICS, *(m for m in metric_names() if m not in ALL_METRICS),
            *BASELINE_METRICS]


def cell(selection: Mapping[str, Any], metric: str) -> dict[str, Any] | None:
    """The {auroc, ci95, ...} entry of ``metric`` in a select_monitors response (monitor or baseline)."""
    if "error" in selection:
        return None
    return (selection.get("monitors") or {}).get(metric) or (selection.get("baselines") or {}).get(metric)


def write_auroc_heatmap(rows: Sequence[tuple[str, Mapping[str, Any]]], path: str | Path, *,
                        metrics: Sequence[str] | None = None, title: str = "Monitor AUROC for predicting failure",
                        best: Mapping[str, str] | None = None) -> Path:
    """Draw the heat map of ``rows`` = [(source label, select_monitors response or {"error": why})].

    ``best``: label -> the monitor to outline in that row (default: the response's ``ranking[0]``).
    Returns the path written (PNG).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Rectangle

    from safecontract.lab.report import ROW_NAMES

    names = list(metrics or default_metrics())
    n_rows, n_cols = max(1, len(rows)), len(names)
    values = np.full((n_rows, n_cols), np.nan)
    for i, (_, sel) in enumerate(rows):
        for j, m in enumerate(names):
            e = cell(sel, m)
            if e is not None and e.get("auroc") is not None:
                values[i, j] = float(e["auroc"])
    fig, ax = plt.subplots(figsize=(max(8.0, 1.05 * n_cols + 3.0), max(2.6, 0.95 * n_rows + 2.2)))
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="#dddddd")
    ax.imshow(np.ma.masked_invalid(values), cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
    for i, (label, sel) in enumerate(rows):
        target = (best or {}).get(label) or ((sel.get("ranking") or [None])[0] if "error" not in sel else None)
        for j, m in enumerate(names):
            e = cell(sel, m)
            if e is None or e.get("auroc") is None:
                ax.text(j, i, "n/a", ha="center", va="center", fontsize=7, color="#666666")
                continue
            lo, hi = e.get("ci95") or (None, None)
            dark = abs(float(e["auroc"]) - 0.5) > 0.32
            text = f"{e['auroc']:.2f}" + ("" if lo is None else f"\n[{lo:.2f}, {hi:.2f}]")
            ax.text(j, i, text, ha="center", va="center", fontsize=6.5, color="white" if dark else "black")
            if m == target:
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2.2, ec="black"))
    ylabels = []
    for label, sel in rows:
        if "error" in sel:
            ylabels.append(f"{label}\n(not ranked: {str(sel['error'])[:60]})")
        else:
            ylabels.append(f"{label}\n({sel.get('n_success', '?')} ok / {sel.get('n_failure', '?')} failed)")
    ax.set_yticks(range(len(rows)), ylabels, fontsize=7)
    ax.set_xticks(range(n_cols), [ROW_NAMES.get(m, m) for m in names], rotation=40, ha="right", fontsize=7)
    if "episode_length" in names:
        k = names.index("episode_length")
        ax.axvline(k - 0.5, color="black", lw=1.0)  # the baseline is not a monitor
    ax.set_title(f"{title}\nAUROC [95% bootstrap CI], failure = positive; 0.5 = no information; "
                 f"outlined: each source's {'signature' if best else 'best monitor'}", fontsize=9)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0.0, 1.0))
    fig.colorbar(sm, ax=ax, fraction=0.025, pad=0.01, label="AUROC")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


__all__ = ["cell", "default_metrics", "write_auroc_heatmap"]
