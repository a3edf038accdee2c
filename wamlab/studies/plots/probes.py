"""Figures of the LaST 1.0 ridge-probe study (``notebooks/02_ridge_probes.ipynb``): probe error
per latent target beside the paper's Table III, and success rate against probe error."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["plot_probe_error_and_success"]

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "*")


def _finite(x: Any) -> bool:
    return x is not None and np.isfinite(float(x))


def plot_probe_error_and_success(core: Sequence[Mapping[str, Any]], eval_episodes: int):
    """Three panels from the rows of :func:`wamlab.studies.probes.core_rows` (a list of dicts or
    a DataFrame): our probe error of the predicted and the true target latents per latent
    target (the mean predictor dashed; the legend above the bars), the paper's Table III, and
    success rate against probe error (the action tokens' probe for ``none``), one marker per
    variant named in a legend beside the panel, so that points at the same place stay
    readable."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    rows = list(core.to_dict("records") if hasattr(core, "to_dict") else core)
    lat = [r for r in rows if r["variant"] != "none"]
    names = [r["variant"] for r in lat]
    x = np.arange(len(lat))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4), width_ratios=[1, 1, 1.1])
    axes[0].bar(x - 0.2, [r["probe_latent_cm"] for r in lat], 0.4, label="predicted latents")
    axes[0].bar(x + 0.2, [r["probe_target_cm"] for r in lat], 0.4, label="true target latents")
    axes[0].axhline(float(rows[0]["probe_mean_baseline_cm"]), color="gray", ls="--", label="predict the mean")
    axes[0].set_ylabel("probe error (cm)")
    axes[0].set_title("ours: ridge probe on held-out episodes", pad=20)
    # above the bars: inside, it covered the dashed line of the mean predictor
    axes[0].legend(fontsize=8, ncol=3, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False,
                   handlelength=1.6, columnspacing=1.0)
    axes[1].bar(x, [r["paper_probe_cm"] for r in lat], color="tab:gray")
    axes[1].set_title("paper Table III (RLBench, cm)", pad=20)
    for ax in axes[:2]:
        ax.set_xticks(x, names, rotation=20, ha="right", rotation_mode="anchor")
    for j, r in enumerate(rows):
        xv = r["probe_latent_cm"] if _finite(r["probe_latent_cm"]) else r["probe_action_cm"]
        axes[2].scatter(xv, 100 * r["sr"], s=50, marker=MARKERS[j % len(MARKERS)], facecolors="none",
                        edgecolors=f"C{j % 10}", linewidths=1.5, label=r["variant"])
    axes[2].set_ylim(-5, 105)
    axes[2].set_xlabel("probe error (cm; 'none': action tokens)")
    axes[2].set_ylabel("success rate (%)")
    axes[2].set_title(f"ours: SR ({eval_episodes} rollouts) vs probe error", pad=20)
    # a legend, not text beside each point: the variants' probe errors lie within a few mm
    axes[2].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, title="variant",
                   title_fontsize=8)
    fig.tight_layout()
    return fig
