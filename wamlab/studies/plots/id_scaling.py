"""Figures of the FLOMO inverse-dynamics scaling study (``notebooks/03_inverse_dynamics_scaling.ipynb``):
the minimum held-out action error against the training windows with its log-log fit (Fig. 4),
the flow-vs-video gap per fraction, and the held-out learning curves with their stop steps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wamlab.metrics import seed_interval
from wamlab.studies.id_scaling import (
    CONDITIONS,
    PAPER,
    PAPER_FRACTIONS,
    loglog_fit,
    paired_by_seed,
    seed_slopes,
)
from wamlab.viz.save import set_caption

__all__ = ["COLOURS", "LABELS", "plot_id_curves", "plot_id_scaling"]

COLOURS = {"flow": "tab:blue", "video": "tab:orange"}
LABELS = {"flow": "GT future scene flow (motion)", "video": "GT future RGB (video)"}
DATA = "robot (Unitree G1) PutInBowl and PushToMark episodes with randomised appearance"


def _records(rows: Any) -> list[dict[str, Any]]:
    return list(rows.to_dict("records") if hasattr(rows, "to_dict") else rows)


def _bounds_text(iv: Mapping[str, Any]) -> str:
    return f"{iv['mean']:.2f}" if iv["lo"] is None else f"{iv['mean']:.2f} [{iv['lo']:.2f}, {iv['hi']:.2f}]"


def plot_id_scaling(rows: Sequence[Mapping[str, Any]]):
    """Left (log-log): the minimum held-out action error of every run (dots) against its training
    windows, the mean over seeds per fraction with its 95 % Student-t interval (error bars) and
    the log-log fit per signal (line through the mean of the per-seed fits; the legend gives the
    slope with its interval over seeds). Right: the flow-vs-video gap ``1 - flow / video`` per
    fraction, paired by seed (mean and interval), beside the paper's (§4.4: 22 % at 1 %, 1-2 %
    above 10 %). ``rows``: those of :func:`wamlab.studies.id_scaling.run_on_windows` (dicts or
    a DataFrame)."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn
    from matplotlib.ticker import NullLocator

    runs = _records(rows)
    conditions = [c for c in CONDITIONS if any(r["condition"] == c for r in runs)]
    fractions = sorted({float(r["fraction"]) for r in runs})
    windows = {f: next(r["n_train_windows"] for r in runs if float(r["fraction"]) == f) for f in fractions}
    seeds = sorted({r["seed"] for r in runs})
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.6), layout="constrained")
    x_all = np.array([windows[f] for f in fractions], dtype=np.float64)
    for cond in conditions:
        mine = [r for r in runs if r["condition"] == cond]
        left.scatter([r["n_train_windows"] for r in mine], [r["min_error"] for r in mine], s=10,
                     c=COLOURS[cond], alpha=0.35)
        stats = [seed_interval([r["min_error"] for r in mine if float(r["fraction"]) == f]) for f in fractions]
        mean = np.array([iv["mean"] for iv in stats])
        err = np.array([[0.0, 0.0] if iv["lo"] is None else [iv["mean"] - iv["lo"], iv["hi"] - iv["mean"]]
                        for iv in stats]).T
        slopes = seed_slopes(mine, cond)
        label = LABELS[cond]
        if slopes:
            fits = [loglog_fit(*zip(*sorted((r["n_train_windows"], r["min_error"]) for r in mine if r["seed"] == s)))
                    for s in slopes]
            slope, intercept = np.mean([f[0] for f in fits]), np.mean([f[1] for f in fits])
            grid = np.geomspace(x_all.min(), x_all.max(), 50)
            left.plot(grid, np.exp(intercept) * grid ** slope, c=COLOURS[cond], lw=1, ls="--")
            label += f"; slope {_bounds_text(seed_interval(list(slopes.values())))}"
        left.errorbar(x_all, mean, yerr=err, marker="o", capsize=3, c=COLOURS[cond], ls="none", label=label)
    left.set_xscale("log")
    left.set_yscale("log")
    left.set_xticks(x_all, [f"{windows[f]}\n({100 * f:g} %)" for f in fractions])
    left.xaxis.set_minor_locator(NullLocator())
    left.set_xlabel("robot training windows (share of the training split)")
    left.set_ylabel("min held-out action error (flow-matching loss)")
    left.set_title("error vs data (log-log), mean and 95 % interval over seeds;\ndashed: log-log fit",
                   fontsize=10)
    left.legend(fontsize=8, loc="upper right")
    if set(conditions) == {"flow", "video"}:
        gaps = []
        for f in fractions:
            pairs = paired_by_seed(runs, {"condition": "flow", "fraction": f}, {"condition": "video", "fraction": f})
            gaps.append(seed_interval([100 * (1 - a / b) for a, b in pairs.values()]))
        mean = np.array([iv["mean"] for iv in gaps])
        err = np.array([[0.0, 0.0] if iv["lo"] is None else [iv["mean"] - iv["lo"], iv["hi"] - iv["mean"]]
                        for iv in gaps]).T
        right.errorbar(x_all, mean, yerr=err, marker="o", capsize=3, c="k", label="ours (paired by seed)")
        right.axhline(0, c="grey", lw=0.8)
        low, high = PAPER["gap_above_10pct"]
        if PAPER_FRACTIONS[0] in fractions:
            right.scatter([windows[PAPER_FRACTIONS[0]]], [100 * PAPER["gap_1pct"]], marker="*", s=90, c="tab:red",
                          label="paper at 1 % (§4.4)", zorder=3)
        large = [windows[f] for f in fractions if f >= 0.1]
        if large:
            right.fill_between([min(large), max(large)], 100 * low, 100 * high, color="tab:red", alpha=0.2,
                               label="paper above 10 % (~1-2 %)")
        right.set_xscale("log")
        right.set_xticks(x_all, [f"{100 * f:g} %" for f in fractions])
        right.xaxis.set_minor_locator(NullLocator())
        right.set_xlabel("share of the training windows")
        right.set_ylabel("flow lower than video by (%)")
        right.set_title("flow-vs-video gap, 1 - flow / video:\nmean and 95 % interval over seeds", fontsize=10)
        right.legend(fontsize=8)
    else:
        right.set_axis_off()
    fig.suptitle(f"Inverse-dynamics scaling (FLOMO probe), {len(seeds)} seed{'s' if len(seeds) != 1 else ''} "
                 "per point", fontsize=11)
    return set_caption(fig, (
        f"The FLOMO network as an inverse-dynamics probe (cpu preset) on {DATA}: the minimum held-out action "
        "error (flow-matching loss, each run trained to its held-out plateau) from the ground-truth future scene "
        "flow (motion) or future RGB (video) against the robot training windows, log-log, with every run "
        f"(dots), the mean and 95 % Student-t interval over {len(seeds)} seed{'s' if len(seeds) != 1 else ''} per "
        "fraction and the log-log fit "
        "(left; slopes with their interval over seeds in the legend), and the flow-vs-video gap per fraction "
        "paired by seed beside the paper's (right)."))


def plot_id_curves(rows: Sequence[Mapping[str, Any]]):
    """The held-out curves of every run, one panel per signal, one colour per fraction (one thin
    line per seed): the held-out action error at each evaluation, a dot at each run's best step
    and a cross at the stop step of a run that reached its cap still improving (not
    converged). ``rows``: those of :func:`wamlab.studies.id_scaling.run_on_windows` with their
    ``curve``."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    runs = _records(rows)
    conditions = [c for c in CONDITIONS if any(r["condition"] == c for r in runs)]
    fractions = sorted({float(r["fraction"]) for r in runs})
    cmap = plt.get_cmap("viridis")
    colour = {f: cmap(i / max(1, len(fractions) - 1)) for i, f in enumerate(fractions)}
    fig, axes = plt.subplots(1, len(conditions), figsize=(5.6 * len(conditions), 4.4), sharey=True,
                             layout="constrained", squeeze=False)
    for ax, cond in zip(axes[0], conditions):
        for r in (r for r in runs if r["condition"] == cond):
            f = float(r["fraction"])
            steps = [c["step"] for c in r["curve"]]
            values = [c["val_loss"] for c in r["curve"]]
            ax.plot(steps, values, c=colour[f], lw=0.8, alpha=0.7)
            ax.scatter([r["best_step"]], [r["min_error"]], s=10, color=colour[f], zorder=3)
            if r.get("converged") is False:
                ax.scatter([r["stop_step"]], [values[-1]], marker="x", s=30, color="tab:red", zorder=4)
        ax.set_yscale("log")
        ax.set_xlabel("training step")
        ax.set_title(LABELS[cond], fontsize=10)
    axes[0][0].set_ylabel("held-out action error (flow-matching loss)")
    handles = [plt.Line2D([], [], c=colour[f], label=f"{100 * f:g} %") for f in fractions]
    handles.append(plt.Line2D([], [], ls="none", marker="x", c="tab:red", label="cap reached, not converged"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle("Held-out curves of every probe (dots: best step)", fontsize=11)
    return set_caption(fig, (
        f"The FLOMO inverse-dynamics probe (cpu preset) on {DATA}: the held-out action error at every evaluation "
        "of every run, per conditioning signal (panels), fraction of the training windows (colours) and seed "
        "(lines); dots mark each run's best step (its reported minimum), crosses the runs that reached their "
        "step cap still improving."))
