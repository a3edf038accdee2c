"""Figures of the Being-M0.7 latent-WAM study (``notebooks/06_being_latent_wam.ipynb``): the
prior's predicted future head paths against the ground truth."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wamlab.studies.being import METHOD_LABELS

__all__ = ["plot_motion_prediction_paths"]

TITLE_WIDTH = 44  # characters per line of a panel's (instruction) title


def plot_motion_prediction_paths(examples: Sequence[Mapping[str, Any]], context: int, methods: Sequence[str]):
    """One panel per example window of :func:`wamlab.studies.being.motion_prediction`: the
    ground-truth head path g(m) seen from above (black; grey: the ``context`` frames) and
    each method's predicted future path, titled by the window's instruction (wrapped, never
    cut); one legend below the panels, clear of the paths."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    K = context
    fig, axes = plt.subplots(1, len(examples), figsize=(4.2 * len(examples), 4.6), squeeze=False,
                             layout="constrained")
    for ax, ex in zip(axes[0], examples):
        g = np.array(ex["true_g"])
        ax.plot(g[:, 0], g[:, 1], "k-o", ms=3, label="ground truth")
        ax.plot(g[:K, 0], g[:K, 1], "o", color="gray", ms=6, label="context")
        for m in methods:
            p = np.array(ex[f"{m}_g"])
            ax.plot(p[K - 1:, 0], p[K - 1:, 1], "-x", ms=4, label=METHOD_LABELS.get(m, m))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(textwrap.fill(str(ex["task"]), TITLE_WIDTH), fontsize=8)
        ax.set_xlabel("x (m, window frame)")
    axes[0][0].set_ylabel("y (m)")
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside lower center", ncol=len(methods) + 2,
               fontsize=8, frameon=False)
    fig.suptitle("Predicted future head path g(m) (top view) vs ground truth")
    return fig
