"""Figures of MIMO's alpha x k grid on a task where it acts (:mod:`wamlab.studies.alpha_k`):
success per cell with its Wilson interval, the rates pooled per alpha and per k with error
bars, and every cell's held-out learning curve with its stop step."""

from __future__ import annotations

import numpy as np

from wamlab.studies.alpha_k import PAPER, AlphaKResults, grid, pooled
from wamlab.viz.save import set_caption

__all__ = ["learning_curves", "pooled_rates", "success_grid"]


def _budget(results: AlphaKResults) -> str:
    cfg = results.config
    return f"training cap {cfg.get('steps')} steps, {cfg.get('n_trials')} test trials per cell"


def success_grid(results: AlphaKResults):
    """Success rate over alpha (rows) x k (columns): successes/trials and the Wilson 95 %
    interval in each cell, the paper's optimum boxed, † on a cell that hit its step cap while
    still improving."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    alphas, ks, cells = grid(results.rows)
    if not cells:
        return None
    vals = np.full((len(alphas), len(ks)), np.nan)
    for (a, k), r in cells.items():
        vals[alphas.index(a), ks.index(k)] = r["success_rate"]
    fig, ax = plt.subplots(figsize=(1.5 * len(ks) + 2.6, 0.6 * len(alphas) + 1.9))
    cmap = plt.get_cmap("viridis").with_extremes(bad="#dddddd")
    im = ax.imshow(np.ma.masked_invalid(vals), cmap=cmap, vmin=0, vmax=1, aspect="auto", origin="lower")
    for (a, k), r in cells.items():
        mark = " †" if r.get("converged") is False else ""
        ax.text(ks.index(k), alphas.index(a), f"{r['k']}/{r['n']}{mark}\n[{r['ci_lo']:.2f}, {r['ci_hi']:.2f}]",
                ha="center", va="center", fontsize=7, color="white" if r["success_rate"] < 0.55 else "black")
    if PAPER["best_alpha"] in alphas and PAPER["best_k"] in ks:
        ax.add_patch(plt.Rectangle((ks.index(PAPER["best_k"]) - 0.5, alphas.index(PAPER["best_alpha"]) - 0.5), 1, 1,
                                   fill=False, ec="red", lw=2))
    ax.set_xticks(range(len(ks)), [str(k) for k in ks])
    ax.set_yticks(range(len(alphas)), [f"{a:.1f}" for a in alphas])
    ax.set_xlabel("local window size k")
    ax.set_ylabel("fusion ratio alpha (share of GRF heads)")
    task = results.config.get("task")
    ax.set_title(f"MIMO on {task}: successes/trials, Wilson 95 %\n{_budget(results)}; red box: the paper's "
                 f"optimum", fontsize=8)
    fig.colorbar(im, ax=ax, shrink=0.8, label="success rate")
    fig.tight_layout()
    set_caption(fig, f"MIMO (ECM-Net encoder, MRF-Net decoder) on {task}: closed-loop success over the fusion ratio "
                     f"alpha and the window k, each cell successes/trials with its Wilson 95 % interval ({_budget(results)}); "
                     f"red box: the paper's Fig. 7 optimum (alpha {PAPER['best_alpha']}, k {PAPER['best_k']}, "
                     f"{PAPER['best_success_rate']} on {PAPER['task']} over {PAPER['trials_per_cell']} trials).")
    return fig


def pooled_rates(results: AlphaKResults):
    """Two panels: success pooled over k per alpha, and pooled over alpha < 1 per k, each with
    its Wilson 95 % interval as an error bar."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    by_alpha, by_k = pooled(results.rows, by="alpha"), pooled(results.rows, by="k")
    if not by_alpha:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.2))
    for ax, entries, label, paper in ((axes[0], by_alpha, "fusion ratio alpha (pooled over k)", PAPER["best_alpha"]),
                                      (axes[1], by_k, "window k (pooled over alpha < 1)", PAPER["best_k"])):
        xs = list(entries)
        rates = np.array([entries[x]["rate"] for x in xs])
        err = np.array([[entries[x]["rate"] - entries[x]["ci_lo"] for x in xs],
                        [entries[x]["ci_hi"] - entries[x]["rate"] for x in xs]])
        pos = np.arange(len(xs))
        ax.errorbar(pos, rates, yerr=err, fmt="o", capsize=3, color="C0")
        for p, x in zip(pos, xs):
            ax.annotate(f"{entries[x]['k']}/{entries[x]['n']}", (p, entries[x]["ci_hi"]), textcoords="offset points",
                        xytext=(0, 3), ha="center", fontsize=6)
            if x == paper:
                ax.axvspan(p - 0.4, p + 0.4, color="red", alpha=0.1, lw=0)
        ax.set_xticks(pos, [f"{x:g}" for x in xs])
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("success rate", fontsize=8)
        ax.set_ylim(0, 1.08)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"MIMO on {results.config.get('task')}, pooled rates with Wilson 95 % intervals (red band: the "
                 f"paper's choice)", fontsize=9)
    fig.tight_layout()
    set_caption(fig, "MIMO's closed-loop success pooled over the window k per fusion ratio alpha (left) and over "
                     "alpha < 1 per k (right; alpha 1 has no local head, so k changes nothing there), with Wilson "
                     "95 % intervals; red band: the paper's choice (alpha 0.4, k 6).")
    return fig


def learning_curves(results: AlphaKResults):
    """Every cell's held-out loss against step (one panel per alpha, one line per k), its
    stop step marked; None if no cell recorded a curve."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    alphas, ks, cells = grid(results.rows)
    if not any(r.get("curve") for r in cells.values()):
        return None
    ncol = min(3, len(alphas))
    nrow = -(-len(alphas) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.3 * ncol, 2.5 * nrow), squeeze=False, sharey=True)
    for ax in axes.flat[len(alphas):]:
        ax.set_visible(False)
    for ax, a in zip(axes.flat, alphas):
        for j, k in enumerate(ks):
            r = cells.get((a, k))
            pts = [c for c in (r.get("curve") or []) if c.get("val_loss") is not None] if r else []
            if not pts:
                continue
            steps, losses = [c["step"] for c in pts], [float(c["val_loss"]) for c in pts]
            ax.plot(steps, losses, lw=1, color=f"C{j}", ls="--" if r.get("converged") is False else "-",
                    label=f"k {k}")
            if r.get("best_step") in steps:
                ax.plot(r["best_step"], losses[steps.index(r["best_step"])], "o", ms=3, color=f"C{j}")
        ax.set_title(f"alpha {a:g}", fontsize=8)
        ax.set_xlabel("optimizer step", fontsize=7)
        ax.set_ylabel("held-out loss", fontsize=7)
        ax.set_yscale("log")
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6, frameon=False)
    fig.suptitle("held-out learning curves per cell (dot: best-loss step, the tested checkpoint; dashed: hit the "
                 "cap while improving)", fontsize=8)
    fig.tight_layout()
    set_caption(fig, "Held-out loss of every cell of MIMO's alpha x k grid against the optimizer step (one panel per "
                     "alpha, one line per window k); the dot marks the best-loss step, whose checkpoint is tested; a "
                     "dashed line hit the step cap while still improving.")
    return fig
