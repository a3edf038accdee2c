"""Figures of the flow-matching toy (``notebooks/00_tour.ipynb``): sliced W2 to held-out
data against the number of Euler steps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["plot_sampling_sweep"]

SCHEDULE_TITLES = {"uniform": "uniform training time", "beta": "Beta(1.5, 1) training time"}
SHIFT_STYLES = ("-", "--", ":", "-.")
LEGEND_IN = 2.0  # inches kept right of the panels for the legend


def plot_sampling_sweep(rows: Sequence[Mapping[str, Any]]):
    """Sliced W2 against Euler steps N (log2 axis), one panel per training-time schedule:
    one colour per distribution, one line style per timestep shift (solid: the smallest),
    grey lines at each distribution's finite-sample floor; the legend beside the panels.

    ``rows``: the records of :func:`wamlab.studies.flow_toy.sampling_sweep` (``distribution``,
    ``schedule``, ``shift``, ``num_steps``, ``sliced_w2``, ``floor_sliced_w2``)."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn
    from matplotlib.lines import Line2D

    rows = list(rows.to_dict("records") if hasattr(rows, "to_dict") else rows)
    dists = list(dict.fromkeys(r["distribution"] for r in rows))
    schedules = list(dict.fromkeys(r["schedule"] for r in rows))
    shifts = sorted({float(r["shift"]) for r in rows})
    colours = {d: f"C{i % 10}" for i, d in enumerate(dists)}
    styles = {s: SHIFT_STYLES[i % len(SHIFT_STYLES)] for i, s in enumerate(shifts)}
    fig, axes = plt.subplots(1, len(schedules), figsize=(4.3 * len(schedules) + LEGEND_IN, 4), sharey=True, squeeze=False)
    for ax, schedule in zip(axes[0], schedules):
        for d in dists:
            mine = [r for r in rows if r["distribution"] == d and r["schedule"] == schedule]
            if mine:
                ax.axhline(float(mine[0]["floor_sliced_w2"]), color="gray", lw=0.6)
            for s in shifts:
                line = sorted((r for r in mine if float(r["shift"]) == s), key=lambda r: r["num_steps"])
                if line:
                    ax.plot([r["num_steps"] for r in line], [r["sliced_w2"] for r in line], marker="o", ms=4,
                            color=colours[d], ls=styles[s])
        ax.set_xscale("log", base=2)
        ax.set_xlabel("Euler steps N")
        ax.set_title(SCHEDULE_TITLES.get(schedule, str(schedule)), fontsize=10)
    axes[0][0].set_ylabel("sliced W2 to held-out data")
    handles = ([Line2D([], [], color=colours[d], marker="o", ms=4, label=d) for d in dists]
               + [Line2D([], [], color="k", ls=styles[s], label=f"shift {s:g}") for s in shifts]
               + [Line2D([], [], color="gray", lw=0.6, label="floor: two data samples")])
    right = 1.0 - LEGEND_IN / fig.get_figwidth()  # the legend beside the panels, clear of the lines
    fig.suptitle("Flow-matching toys: sliced W2 to held-out data vs Euler steps", fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, right, 1.0))
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(right, 0.5), fontsize=8, frameon=False)
    return fig
