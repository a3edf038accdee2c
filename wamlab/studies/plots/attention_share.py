"""Figures of the FLOMO attention-share study (``notebooks/01_attention_share.ipynb``): the
action queries' attention share by layer (Fig. 5) with its band over seeds, the shares over
training steps, and the scene-flow tokens of one window."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wamlab.metrics import seed_interval
from wamlab.models.flomo.model import GROUPS
from wamlab.sim.sceneflow import flow_to_rgb
from wamlab.studies.attention_share import MODALITIES
from wamlab.viz.episode import flow_colour_key
from wamlab.viz.save import set_caption

__all__ = ["COLOURS", "LABELS", "plot_attention_share_by_layer", "plot_scene_flow_tokens",
           "plot_shares_over_training"]

DATA = "robot (Unitree G1) and human PutInBowl episodes, held-out robot windows"

COLOURS = {"image": "tab:gray", "flow": "tab:blue", "video": "tab:orange", "action": "tab:green"}
LABELS = {"image": "image", "flow": "motion (scene flow)", "video": "video", "action": "action (self)"}


def _band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and 95 % Student-t interval over axis 0 of ``values [seeds, ...]``
    (:func:`~wamlab.metrics.seed_interval`; NaN bounds with one seed)."""
    flat = values.reshape(values.shape[0], -1)
    mean, lo, hi = (np.full(flat.shape[1], np.nan) for _ in range(3))
    for j in range(flat.shape[1]):
        iv = seed_interval(flat[:, j])
        mean[j] = iv["mean"]
        if iv["lo"] is not None:
            lo[j], hi[j] = iv["lo"], iv["hi"]
    shape = values.shape[1:]
    return mean.reshape(shape), lo.reshape(shape), hi.reshape(shape)


def plot_attention_share_by_layer(shares: np.ndarray, modality_shares: np.ndarray, ratio: float):
    """Mean (line) and 95 % Student-t interval over seeds (band) of the action-query attention
    share per layer: over the paper's three modalities (left; ``modality_shares [seeds,
    layers, MODALITIES]``) and over every key group (right; ``shares [seeds, layers,
    GROUPS]``). ``ratio``: the layer-averaged motion / video share, quoted in the title. The
    title, the two panel titles and the legend (one, below the panels) each get their own row.
    One seed draws no band."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    shares, modality_shares = np.asarray(shares), np.asarray(modality_shares)
    layers = np.arange(shares.shape[1])
    n_seeds = shares.shape[0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    for ax, vals, groups in ((axes[0], modality_shares, MODALITIES), (axes[1], shares, GROUPS)):
        mean, lo, hi = _band(vals)
        for i, g in enumerate(groups):
            ax.plot(layers, mean[:, i], marker="o", c=COLOURS[g], label=LABELS[g])
            if n_seeds > 1:
                ax.fill_between(layers, lo[:, i], hi[:, i], color=COLOURS[g], alpha=0.2)
        ax.set_xlabel("layer")
        ax.set_xticks(layers)
    axes[0].set_ylabel("share of action-query attention")
    axes[0].set_title("over image / video / motion\n(the paper's Fig. 5 groups)", fontsize=10)
    axes[1].set_title("over all key groups\n(incl. the action tokens themselves)", fontsize=10)
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncol=len(GROUPS),
               fontsize=9, frameon=False)
    fig.suptitle(f"FLOMO w/ Video, band = 95 % interval over {n_seeds} seeds; layer-avg motion/video = "
                 f"{ratio:.2f}x (paper ~3x)", fontsize=11)
    return set_caption(fig, (
        f"FLOMO w/ Video (cpu preset) on {DATA}, at each seed's tested checkpoint (the lowest held-out loss of "
        "fine-tuning): the share of the action queries' attention by layer over the image / video / motion "
        "tokens (left; the paper's Fig. 5 groups) and over all key groups, the action tokens included (right); "
        f"lines: mean over {n_seeds} seeds, bands: 95 % Student-t interval over the seeds."))


def plot_shares_over_training(trajectory: Sequence[Mapping[str, Any]], training: Sequence[Mapping[str, Any]]):
    """The layer-averaged attention share of each modality against the training step, one panel
    per stage (mid-training, fine-tuning; x: the stage's own step), from the ``trajectory``
    rows of :func:`wamlab.studies.attention_share.run_on_windows` (a list of dicts or a
    DataFrame): per seed a thin line; at the steps every seed reached, their mean a thick one
    with its 95 % interval (two seeds or more). Dotted verticals: each seed's best held-out
    step (``training`` rows), where fine-tuning starts from (left) and the tested checkpoint
    (right)."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    rows = list(trajectory.to_dict("records") if hasattr(trajectory, "to_dict") else trajectory)
    stages = list(training.to_dict("records") if hasattr(training, "to_dict") else training)
    present = [st for st in ("mid", "ft") if any(r["stage"] == st for r in rows)]
    titles = {"mid": "mid-training (robot + human mixture)", "ft": "fine-tuning (robot)"}
    fig, axes = plt.subplots(1, len(present), figsize=(5.5 * len(present), 4.4), layout="constrained",
                             sharey=True, squeeze=False)
    seeds = sorted({r["seed"] for r in rows})
    for ax, stage in zip(axes[0], present):
        mine = [r for r in rows if r["stage"] == stage]
        steps = sorted({r["stage_step"] for r in mine})
        for g in MODALITIES:
            column = f"share_{g}"
            for seed in seeds:
                own = sorted((r["stage_step"], r[column]) for r in mine if r["seed"] == seed)
                ax.plot([x for x, _ in own], [y for _, y in own], c=COLOURS[g], alpha=0.3, lw=0.8)
            shared = [x for x in steps if sum(r["stage_step"] == x for r in mine) == len(seeds)]
            stats = [seed_interval([r[column] for r in mine if r["stage_step"] == x]) for x in shared]
            ax.plot(shared, [iv["mean"] for iv in stats], c=COLOURS[g], lw=2, marker=".", label=LABELS[g])
            banded = [(x, iv) for x, iv in zip(shared, stats) if iv["lo"] is not None]
            if banded:
                ax.fill_between([x for x, _ in banded], [iv["lo"] for _, iv in banded],
                                [iv["hi"] for _, iv in banded], color=COLOURS[g], alpha=0.15)
        for st in stages:
            if st["stage"] == stage and st.get("best_step") is not None:
                ax.axvline(st["best_step"], c="k", ls=":", lw=0.8, alpha=0.6)
        ax.set_xlabel(f"{'mid-training' if stage == 'mid' else 'fine-tuning'} step")
        ax.set_title(titles[stage], fontsize=10)
    axes[0][0].set_ylabel("layer-averaged share of action-query attention")
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside lower center", ncol=len(MODALITIES),
               fontsize=9, frameon=False)
    fig.suptitle(f"FLOMO w/ Video: attention shares over training ({len(seeds)} seeds; dotted: best held-out "
                 "step of each seed)", fontsize=11)
    return set_caption(fig, (
        f"FLOMO w/ Video (cpu preset) on {DATA}: the share of the action queries' attention over the image / "
        "video / motion tokens, averaged over layers, at the initial weights and every kept checkpoint of "
        "mid-training (left) and fine-tuning (right; it starts from mid-training's best checkpoint); thin lines: "
        "seeds, thick lines: their mean with the 95 % Student-t interval over the seeds (where every seed has a "
        "checkpoint); dotted: each seed's "
        "best held-out step. The paper shows the trained model only."))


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
