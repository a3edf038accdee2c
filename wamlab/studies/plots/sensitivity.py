"""Figures of the MIMO alpha x k sweep (``notebooks/04_alpha_k_sensitivity.ipynb``):
success rate, task progress and held-out L1 over the grid, the paper's stated optimum
marked."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wamlab.studies.sensitivity import PAPER_FIG7, heatmap_grid
from wamlab.viz.save import set_caption

__all__ = ["heatmap_figures"]

PLOTLY_WIDTH = 1200  # px
PLOTLY_SPACING = 0.11  # between the plotly panels, as a share of the width: room for a colour bar
COLORBAR_PX = 12


def heatmap_figures(results: Sequence[Mapping[str, Any]], task: str = "BoxStowing"):
    """``(matplotlib figure, plotly figure)``: success rate (with trials per cell) and held-out L1
    over alpha x k, the paper's stated optimum marked."""
    # lazy: matplotlib and plotly only when the figures are drawn
    import matplotlib.pyplot as plt
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    alphas, ks, sr, trials = heatmap_grid(results, "success_rate")
    _, _, l1, _ = heatmap_grid(results, "heldout_l1")
    _, _, tp, _ = heatmap_grid(results, "task_progress")
    panels = [(sr, "success rate", "inferno", (0, 1)), (tp, "task progress", "inferno", (0, 1)),
              (l1, "held-out L1 (normalised)", "viridis_r", None)]
    panels = [p for p in panels if not np.isnan(p[0]).all()]  # offline cells (no trials): the L1 alone
    rolled_out = len(panels) == 3
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels) + (0 if rolled_out else 1.5),
                                                      0.55 * len(alphas) + 2.2), squeeze=False)
    for ax, (vals, title, cmap, lim) in zip(axes[0], panels):
        im = ax.imshow(vals, cmap=cmap, aspect="auto", origin="lower",
                       vmin=None if lim is None else lim[0], vmax=None if lim is None else lim[1])
        ax.set_xticks(range(len(ks)), [str(k) for k in ks])
        ax.set_yticks(range(len(alphas)), [f"{a:.1f}" for a in alphas])
        ax.set_xlabel("local window size k")
        ax.set_ylabel("receptive-field fusion ratio alpha")
        for i in range(len(alphas)):
            for j in range(len(ks)):
                txt = "-" if np.isnan(vals[i, j]) else (f"{vals[i, j]:.2f}" if lim is None
                                                       else f"{vals[i, j]:.2f}\nn={trials[i, j]}")
                ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                        color="white" if (lim is not None and not np.isnan(vals[i, j]) and vals[i, j] < 0.5) else "k")
        if PAPER_FIG7["best_alpha"] in alphas and PAPER_FIG7["best_k"] in ks:
            ax.add_patch(plt.Rectangle((ks.index(PAPER_FIG7["best_k"]) - 0.5, alphas.index(PAPER_FIG7["best_alpha"]) - 0.5),
                                       1, 1, fill=False, ec="cyan", lw=2))
        ax.set_title(title)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle(f"MIMO alpha x k on {task} (ours; {'n = trials per cell' if rolled_out else 'offline: no rollouts'}). "
                 f"Paper Fig. 7: best SR "
                 f"{PAPER_FIG7['best_success_rate']} at alpha={PAPER_FIG7['best_alpha']}, k={PAPER_FIG7['best_k']} "
                 f"(cyan box), {PAPER_FIG7['trials_per_cell']} trials per cell", fontsize=9)
    fig.tight_layout()

    pf = make_subplots(rows=1, cols=len(panels), subplot_titles=[p[1] for p in panels],
                       horizontal_spacing=PLOTLY_SPACING)
    hover = [[f"alpha={a}, k={k}<br>trials={trials[i, j]}" for j, k in enumerate(ks)] for i, a in enumerate(alphas)]
    for col, (vals, _, _cmap, lim) in enumerate(panels, start=1):
        # each panel's colour bar just right of it, inside the gap before the next panel
        # (one bar at x = 0.3 sat on top of the second panel)
        domain = pf.layout[f"xaxis{col if col > 1 else ''}"].domain
        pf.add_trace(go.Heatmap(z=vals, x=[str(k) for k in ks], y=[f"{a:.1f}" for a in alphas], text=hover,
                                hovertemplate="%{text}<br>value=%{z:.3f}<extra></extra>",
                                colorscale="Inferno" if lim else "Viridis", reversescale=lim is None,
                                zmin=None if lim is None else lim[0], zmax=None if lim is None else lim[1],
                                colorbar={"x": domain[1] + 0.005, "xanchor": "left", "thickness": COLORBAR_PX,
                                          "len": 0.9, "tickfont": {"size": 10}}),
                     row=1, col=col)
        pf.update_xaxes(title_text="k", row=1, col=col)
        if col == 1:  # the panels share alpha: one title, and the gaps keep room for the colour bars
            pf.update_yaxes(title_text="alpha", row=1, col=col)
    pf.update_layout(title=f"MIMO alpha x k on {task} (ours). Paper: best {PAPER_FIG7['best_success_rate']} "
                           f"at alpha=0.4, k=6 (50 trials/cell)", height=420, width=PLOTLY_WIDTH)
    measured = ("closed-loop success rate, task progress and held-out L1 (normalised)" if rolled_out
                else "held-out action L1 (normalised; offline, no rollouts)")
    caption = (f"MIMO (ECM-Net encoder, MRF-Net decoder; CVAE) on the {task} task of the Unitree G1 robot: "
               f"{measured} over the receptive-field "
               "fusion ratio alpha and the local window size k (n = trials per cell); cyan box: the paper's "
               f"Fig. 7 optimum (alpha = {PAPER_FIG7['best_alpha']}, k = {PAPER_FIG7['best_k']}, SR "
               f"{PAPER_FIG7['best_success_rate']} over {PAPER_FIG7['trials_per_cell']} trials per cell).")
    set_caption(fig, caption)
    set_caption(pf, caption)  # saved under the same name: the gallery shows one caption for both
    return fig, pf
