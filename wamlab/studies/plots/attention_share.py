"""Figures of the FLOMO attention-share study (``notebooks/01_attention_share.ipynb``): the
action queries' attention share by layer (Fig. 5) and the scene-flow tokens of one window."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from wamlab.models.flomo.model import GROUPS
from wamlab.sim.sceneflow import flow_to_rgb
from wamlab.studies.attention_share import MODALITIES
from wamlab.viz.episode import flow_colour_key

__all__ = ["COLOURS", "LABELS", "plot_attention_share_by_layer", "plot_scene_flow_tokens"]

COLOURS = {"image": "tab:gray", "flow": "tab:blue", "video": "tab:orange", "action": "tab:green"}
LABELS = {"image": "image", "flow": "motion (scene flow)", "video": "video", "action": "action (self)"}


def plot_attention_share_by_layer(shares: np.ndarray, modality_shares: np.ndarray, ratio: float):
    """Mean (line) and min..max over seeds (band) of the action-query attention share per layer:
    over the paper's three modalities (left; ``modality_shares [seeds, layers, MODALITIES]``)
    and over every key group (right; ``shares [seeds, layers, GROUPS]``). ``ratio``: the
    layer-averaged motion / video share, quoted in the title. The title, the two panel titles
    and the legend (one, below the panels) each get their own row."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    shares, modality_shares = np.asarray(shares), np.asarray(modality_shares)
    layers = np.arange(shares.shape[1])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    for ax, vals, groups in ((axes[0], modality_shares, MODALITIES), (axes[1], shares, GROUPS)):
        for i, g in enumerate(groups):
            ax.plot(layers, vals[..., i].mean(0), marker="o", c=COLOURS[g], label=LABELS[g])
            ax.fill_between(layers, vals[..., i].min(0), vals[..., i].max(0), color=COLOURS[g], alpha=0.2)
        ax.set_xlabel("layer")
        ax.set_xticks(layers)
    axes[0].set_ylabel("share of action-query attention")
    axes[0].set_title("over image / video / motion\n(the paper's Fig. 5 groups)", fontsize=10)
    axes[1].set_title("over all key groups\n(incl. the action tokens themselves)", fontsize=10)
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncol=len(GROUPS),
               fontsize=9, frameon=False)
    fig.suptitle(f"FLOMO w/ Video, band = min..max over {shares.shape[0]} seeds; layer-avg motion/video = "
                 f"{ratio:.2f}x (paper ~3x)", fontsize=11)
    return fig


def plot_scene_flow_tokens(head: np.ndarray, truth: np.ndarray, roundtrip: np.ndarray, predicted: np.ndarray,
                           flow_frames: Sequence[int], lo, hi):
    """The head view at t = 0 and the cumulative scene flow ``[F, H, W, 3]`` (metres) as RGB at
    the ``flow_frames`` offsets: ground truth (top), the tokenizer's encode -> decode (middle)
    and predicted (bottom), each mapped by :func:`wamlab.sim.sceneflow.flow_to_rgb` with the
    tokenizer's clip range ``(lo, hi)``; the colour key
    (:func:`wamlab.viz.episode.flow_colour_key`) under the head view."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    F = len(flow_frames)
    fig = plt.figure(figsize=(2.2 * (F + 1), 6.6))
    grid = fig.add_gridspec(3, F + 1)
    head_ax = fig.add_subplot(grid[0, 0])
    head_ax.imshow(head)
    head_ax.set_title("head view (t=0)")
    rows = ((truth, "GT flow t={}"), (roundtrip, "encode -> decode"), (predicted, "predicted"))
    image_axes = [head_ax]
    for r, (flows, title) in enumerate(rows):
        for f in range(F):
            ax = fig.add_subplot(grid[r, f + 1])
            ax.imshow(flow_to_rgb(np.asarray(flows[f]), lo, hi))
            ax.set_title(title.format(flow_frames[f]))
            image_axes.append(ax)
    for ax in image_axes:
        ax.set_xticks([])
        ax.set_yticks([])
    key = grid[1:, 0].subgridspec(5, 1, height_ratios=[1.6, 1, 1, 1, 0.4], hspace=1.4)
    note = fig.add_subplot(key[0])
    note.set_axis_off()
    note.text(0.0, 0.5, "colour key: flow along one\nhead-camera axis, clipped to\nthe tokenizer's range",
              fontsize=7, va="center", ha="left")
    flow_colour_key([fig.add_subplot(key[c + 1]) for c in range(3)], lo, hi)
    fig.tight_layout()
    return fig
