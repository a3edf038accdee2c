"""Figures of the FLOMO in-distribution / OOD study (``notebooks/07_flomo_ood.ipynb``):
closed-loop success by condition and model."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wamlab.studies.flomo_ood import CONDITIONS

__all__ = ["plot_ood_success"]

LABEL_WIDTH = 16  # characters per line of a condition's tick label


def plot_ood_success(rows: Sequence[Mapping[str, Any]]):
    """Bars of SR (left) and TP (right) per condition (in :data:`CONDITIONS` order), one bar per
    model, from the rows of :func:`wamlab.studies.flomo_ood.run` (a list of dicts or a
    DataFrame; a missing value draws no bar). The condition labels are wrapped, never rotated
    into each other; one legend sits below both panels."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    rows = list(rows.to_dict("records") if hasattr(rows, "to_dict") else rows)
    present = {r["condition"] for r in rows}
    conds = [c for c, _, _ in CONDITIONS if c in present]
    models = list(dict.fromkeys(r["model"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharey=True, layout="constrained")
    w = 0.8 / len(models)
    for ax, metric in zip(axes, ("SR", "TP")):
        for j, m in enumerate(models):
            cells = [next((r for r in rows if r["model"] == m and r["condition"] == c), {}) for c in conds]
            vals = [np.nan if cell.get(metric) is None else float(cell[metric]) for cell in cells]
            ax.bar(np.arange(len(conds)) + j * w, np.nan_to_num(vals), w, label=m)
        ax.set_xticks(np.arange(len(conds)) + w * (len(models) - 1) / 2,
                      [textwrap.fill(c, LABEL_WIDTH, break_on_hyphens=False) for c in conds])
        ax.set_title(metric)
        ax.set_ylim(0, 1.05)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=len(models), fontsize=8,
               frameon=False)
    fig.suptitle("Closed-loop success by condition (ours)")
    return fig
