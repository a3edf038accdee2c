"""Figures of the RISE gating study (``notebooks/05_gating_transitions.ipynb``): the gate
trace with its frames (Fig. 7), success by horizon beside Table I, the training curve
(Fig. 5) and the held-out learning curves with each training's stop."""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wamlab.studies.gating.paper import METHODS
from wamlab.viz.save import set_caption

EMBODIMENT = "Unitree G1 robot"
"""The RISE study trains and evaluates on the robot only (segmented robot demonstrations)."""

__all__ = ["plot_gate_trace", "plot_gate_trace_plotly", "plot_learning_curves", "plot_success_table",
           "plot_training_curve"]

#: one colour per method, in the order of :data:`METHODS` (the success table's bars too)
METHOD_COLOURS = dict(zip(METHODS, ("tab:gray", "tab:blue", "tab:purple", "tab:red")))


def plot_gate_trace(trace: Mapping[str, Any], delta: float, n_frames: int = 6):
    """Fig. 7 analogue (matplotlib): the manipulation gate and its moving average over a
    rollout, the delta bands, true boundaries, detected transitions, and aligned frames
    titled with their instruction (wrapped, never cut); the legend sits above the trace."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    gate = np.asarray(trace["gate"], np.float64)
    g1 = 1.0 - gate[:, 0]
    gbar = np.asarray(trace["gbar"], np.float64)
    frames = trace.get("frames")
    T = len(g1)
    fig = plt.figure(figsize=(11, 5.8))
    ax = fig.add_axes([0.07, 0.45, 0.9, 0.44])
    t = np.arange(T)
    ax.axhspan(0, 1 - delta, color="tab:blue", alpha=0.08, label="locomotion-confident")
    ax.axhspan(delta, 1, color="tab:orange", alpha=0.08, label="manipulation-confident")
    ax.plot(t, g1, color="0.6", lw=1, label="$g^{(1)}_t$")
    ax.plot(t, gbar, color="k", lw=1.8, label=r"$\bar g^{(1)}_t$ (moving average)")
    for i, b in enumerate(trace["boundaries"]):
        ax.axvline(b, color="tab:green", ls="--", lw=1.2, label="true boundary" if i == 0 else None)
    for i, d in enumerate(trace["detections"]):
        ax.axvline(d, color="tab:red", lw=1.2, alpha=0.8, label="detected transition" if i == 0 else None)
    inst = np.asarray(trace["instruction_index"])
    for k in range(len(trace["instructions"])):
        sel = np.flatnonzero(inst == k)
        if sel.size:
            ax.text(sel.mean(), 0.97, f"S{k + 1}", ha="center", va="top", fontsize=9, weight="bold",
                    transform=ax.get_xaxis_transform())
    ax.set_xlim(0, max(T - 1, 1))
    ax.set_ylim(0, 1)
    ax.set_xlabel("control step (20 Hz)")
    ax.set_ylabel("manipulation gate")
    ok = "success" if trace["success"] else f"failed (progress {trace['progress']:.2f})"
    ax.set_title(f"{trace['method']} on {trace['task']} (seed {trace['seed']}): {ok}", fontsize=10, pad=22)
    # above the axes, clear of the trace (inside it, it covered the gate's low stretches)
    ax.legend(fontsize=7, ncol=6, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False,
              handlelength=1.6, columnspacing=1.2)
    if frames is not None and len(frames):
        idx = np.linspace(0, len(frames) - 1, n_frames).round().astype(int)
        for j, i in enumerate(idx):
            fa = fig.add_axes([0.07 + j * 0.9 / n_frames, 0.01, 0.9 / n_frames - 0.01, 0.25])
            fa.imshow(frames[i])
            fa.set_xticks([])
            fa.set_yticks([])
            k = inst[min(i, len(inst) - 1)]
            title = textwrap.fill(f"t={i}: {trace['instructions'][k]}", width=28, max_lines=2, placeholder=" ...")
            fa.set_title(title, fontsize=7, pad=2)
    outcome = "succeeded" if trace["success"] else f"failed, task progress {trace['progress']:.2f}"
    shown = (", with head-camera frames titled by the instruction being followed"
             if frames is not None and len(frames) else "")
    return set_caption(fig, f"{trace['method']}'s manipulation gate over one closed-loop {trace['task']} rollout "
                            f"of the {EMBODIMENT} (seed {trace['seed']}, {outcome}): the raw gate g(1) and its "
                            f"moving average against control steps, the delta = {delta:g} confidence bands, the true "
                            f"subtask boundaries (green, dashed) and the detected transitions (red){shown} "
                            "(RISE Fig. 7 analogue).")


def plot_gate_trace_plotly(trace: Mapping[str, Any], delta: float):
    """Interactive version of :func:`plot_gate_trace` (plotly)."""
    import plotly.graph_objects as go  # lazy: plotly only for the interactive figure

    gate = np.asarray(trace["gate"], np.float64)
    t = np.arange(len(gate))
    fig = go.Figure()
    fig.add_hrect(y0=0, y1=1 - delta, fillcolor="blue", opacity=0.07, line_width=0)
    fig.add_hrect(y0=delta, y1=1, fillcolor="orange", opacity=0.07, line_width=0)
    fig.add_trace(go.Scatter(x=t, y=1.0 - gate[:, 0], name="g1", line={"color": "gray", "width": 1}))
    fig.add_trace(go.Scatter(x=t, y=trace["gbar"], name="moving average", line={"color": "black"}))
    text = [trace["instructions"][k] for k in trace["instruction_index"]]
    fig.add_trace(go.Scatter(x=t, y=[1.02] * len(t), mode="markers", marker={"size": 2, "color": "white"},
                             text=text, hoverinfo="text", name="instruction"))
    for b in trace["boundaries"]:
        fig.add_vline(x=b, line_dash="dash", line_color="green")
    for d in trace["detections"]:
        fig.add_vline(x=d, line_color="red")
    fig.update_layout(title=f"{trace['method']} gate on {trace['task']} (green: true boundaries, red: detected)",
                      xaxis_title="control step", yaxis_title="manipulation gate", yaxis_range=[0, 1.05])
    return set_caption(fig, f"Interactive: {trace['method']}'s manipulation gate over the same {trace['task']} "
                            f"rollout of the {EMBODIMENT} (seed {trace['seed']}); hover for the instruction "
                            "being followed; green: true subtask boundaries, red: detected transitions.")


def plot_success_table(table: Sequence[Mapping[str, Any]]):
    """Bars of SR per horizon and method, ours (solid) beside the paper's Table I (hatched)."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    rows = list(table)
    methods = list(METHODS)
    x = np.arange(len(rows))
    w = 0.8 / (len(methods) + 3)
    fig, ax = plt.subplots(figsize=(10, 4))
    colors = ["tab:gray", "tab:blue", "tab:purple", "tab:red"]
    for i, m in enumerate(methods):
        ax.bar(x + i * w, [r[m] if r[m] is not None else 0 for r in rows], w, color=colors[i], label=f"{m} (ours)")
    for j, m in enumerate(["GR00T", "RISE w/o warm-up", "RISE"]):
        ax.bar(x + (len(methods) + j) * w, [r.get(f"paper {m}", 0) for r in rows], w, color=colors[[0, 1, 3][j]],
               alpha=0.35, hatch="//", label=f"{m} (paper Table I)")
    ax.set_xticks(x + 0.4 - w / 2)
    ax.set_xticklabels([r["horizon"] + (f"\n{r['task']}" if r.get("task") else "") for r in rows])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    # beside the axes: inside, it covered the paper's tallest bars
    ax.legend(fontsize=7, ncol=1, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.set_title("Success by subtask horizon (trained on segmented demonstrations only)")
    fig.tight_layout()
    tasks = [r["task"] for r in rows if r.get("task")]
    on = f" ({', '.join(tasks)})" if tasks else ""
    return set_caption(fig, f"Closed-loop success rate by subtask horizon{on} of the {EMBODIMENT}, per method "
                            f"({', '.join(methods)}), all trained on segmented single-subtask demonstrations only: "
                            "ours (solid) beside the paper's Table I (hatched).")


def plot_training_curve(curve: Sequence[Mapping[str, Any]], histories: Mapping[str, Sequence[Mapping[str, Any]]]):
    """Fig. 5 analogue: SR vs training step (left) and the training losses (right)."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    for m, c in (("GR00T", "tab:gray"), ("RISE", "tab:red")):
        rows = [r for r in curve if r["method"] == m]
        a.plot([r["step"] for r in rows], [r["SR"] for r in rows], "o-", color=c, label=f"{m} SR")
        a.plot([r["step"] for r in rows], [r["TP"] for r in rows], "s--", color=c, alpha=0.6, label=f"{m} TP")
    a.set_xlabel("training step")
    a.set_ylabel("%")
    a.set_ylim(-3, 103)
    task = curve[0]["task"] if curve else ""
    a.set_title(f"Success vs training steps ({task})", fontsize=10)
    a.legend(fontsize=8)
    for m, h in histories.items():
        b.plot([r["step"] for r in h], [r.get("flow", math.nan) for r in h], label=m)
    b.set_yscale("log")
    b.set_xlabel("training step")
    b.set_ylabel("flow loss of the gated mixture")
    b.set_title("Training loss (every method)", fontsize=10)
    b.legend(fontsize=8)
    fig.tight_layout()  # the right panel's y label clear of the left panel
    on = f" on {task}" if task else ""
    return set_caption(fig, f"Left: closed-loop success rate (SR) and task progress (TP){on} of the {EMBODIMENT} "
                            "against training steps, the single-expert GR00T baseline vs RISE (RISE Fig. 5 analogue); right: "
                            f"the flow-matching loss of each method's gated mixture ({', '.join(histories)}) during "
                            "training.")


def plot_learning_curves(training: Mapping[str, Mapping[str, Any]]):
    """Held-out loss against optimizer step per method (``training``: ``{method: record}`` of
    :func:`wamlab.studies.gating.training_records`), each training's stop step marked by a
    vertical line of its colour and its best step (the tested checkpoint) by a ring; dashed:
    a training that hit its step cap while still improving (not converged); grey band: RISE's
    energy-guided warm-up. The objectives differ between methods (and for RISE before and
    after the warm-up), so each curve is compared with itself only."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    fig, ax = plt.subplots(figsize=(8, 4))
    drawn = []
    warmup = max((int(r.get("warmup_steps") or 0) for r in training.values()), default=0)
    if warmup and "RISE" in training:
        ax.axvspan(0, warmup, color="0.85", alpha=0.5, lw=0, label=f"RISE warm-up ({warmup} steps)")
    for method, record in training.items():
        points = [c for c in record.get("curve") or [] if c.get("val_loss") is not None]
        colour = METHOD_COLOURS.get(method, "k")
        if not points:
            continue
        drawn.append(method)
        style = "--" if record.get("converged") is False else "-"
        ax.plot([c["step"] for c in points], [float(c["val_loss"]) for c in points], style, marker=".", ms=4,
                lw=1.2, color=colour, label=f"{method}: {record.get('stop_reason')} at {record.get('stop_step')}")
        if record.get("stop_step") is not None:
            ax.axvline(record["stop_step"], color=colour, ls=":", lw=1)
        best = [c for c in points if c["step"] == record.get("best_step")]
        if best:
            ax.plot([best[0]["step"]], [float(best[0]["val_loss"])], "o", mfc="none", ms=9, color=colour)
    if not drawn:
        ax.text(0.5, 0.5, "no held-out evaluation (no held-out split)", ha="center", va="center",
                transform=ax.transAxes)
    else:
        ax.set_yscale("log")
    caps = sorted({int(r["step_cap"]) for r in training.values() if r.get("step_cap")})
    for cap in caps:
        ax.axvline(cap, color="k", lw=0.8, alpha=0.5)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("held-out loss (each method's own objective)")
    ax.set_title("Held-out learning curves (dotted: stop step; ring: best step, the tested checkpoint)",
                 fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    cap_text = f", step cap {'/'.join(map(str, caps))}" if caps else ""
    return set_caption(fig, f"Held-out loss of each method ({', '.join(drawn) or 'none evaluated'}) against "
                            f"optimizer steps, trained on segmented demonstrations of the {EMBODIMENT}{cap_text}: "
                            "the stop step of each training (dotted), its best held-out-loss step (ring: the "
                            "checkpoint rolled out for Table I), dashed when the training hit its cap while still "
                            "improving; RISE's energy-guided warm-up shaded.")
