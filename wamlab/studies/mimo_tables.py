"""MIMO Table I (subtask success of BeT, DP, ACT, ECM-Net only, MRF-Net only, MIMO) and
Table III (inference latency min / avg / max and parameter counts, ACT vs MIMO), with the
paper's numbers beside ours.

The rows are cells of :mod:`wamlab.studies.sensitivity` (train on scripted demos, roll
out in closed loop); :func:`table1_cells` builds them, :func:`table1_rows` /
:func:`table3_rows` assemble the results. The paper's numbers (labelled ``paper``) are
from its Tables I and III (real robot, 50 demos and 50 evaluations per task; RTX 5090).

Subtask columns. wamlab's tasks have the paper's subtasks: Box Stowing ``pick, place,
transfer`` (paper: Grasp, Place, Transfer), Box Transport ``bimanual_grasp, move, place``
(Grasp, Move, Place); Object Sorting has five (``bimanual_grasp, move, place, move,
place``: both boxes grasped, then each carried to its bin), mapped to the paper's
Identify (S1: the right box in each hand), Move (S2) and Place (S5: both placed, the
final success).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, PARTLY, Claim, holds
from wamlab.studies.sensitivity import cell

__all__ = ["LINEAR_EXPONENT", "METHODS", "MIMO_CPU", "PAPER_FINAL", "PAPER_TABLE1", "PAPER_TABLE3", "TASKS", "claims",
           "table1_cells", "table1_rows", "table3_rows"]

TASKS = ("BoxStowing", "BoxTransport", "ObjectSorting")
# MIMO's alpha and k (the cpu preset's values, Table II), spelled out so that the MIMO row of
# Table I is the same cell as the (0.4, 6) cell of the Fig. 7 sweep (one training, one rollout set)
MIMO_CPU = {"alpha": 0.4, "window": 6}
# method label -> (policy name, overrides of its cpu preset)
METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "BeT": ("bet", {}),
    "DP": ("diffusion", {}),
    "ACT": ("act", {}),
    "ECM-Net Only": ("mimo", {"decoder": "act"}),  # ECM-Net encoder + ACT's plain self-attention decoder
    "MRF-Net Only": ("mimo", {**MIMO_CPU, "encoder": "softmax"}),  # ACT's softmax encoder + MRF-Net
    "MIMO": ("mimo", dict(MIMO_CPU)),
}
# the paper's subtask columns and which of our subtask indices (0-based) each one reads
PAPER_COLUMNS = {
    "BoxStowing": (("Grasp", 0), ("Place", 1), ("Transfer", 2)),
    "BoxTransport": (("Grasp", 0), ("Move", 1), ("Place", 2)),
    "ObjectSorting": (("Identify", 0), ("Move", 1), ("Place", 4)),
}
PAPER_TABLE1 = {  # MIMO Table I, success rate in %
    "BeT": {"BoxStowing": (40, 28, 0), "BoxTransport": (38, 0, 0), "ObjectSorting": (32, 0, 0)},
    "DP": {"BoxStowing": (70, 60, 56), "BoxTransport": (76, 64, 60), "ObjectSorting": (86, 76, 72)},
    "ACT": {"BoxStowing": (76, 64, 56), "BoxTransport": (82, 70, 66), "ObjectSorting": (84, 80, 76)},
    "ECM-Net Only": {"BoxStowing": (74, 66, 58), "BoxTransport": (80, 68, 64), "ObjectSorting": (82, 78, 74)},
    "MRF-Net Only": {"BoxStowing": (72, 62, 52), "BoxTransport": (78, 66, 62), "ObjectSorting": (84, 80, 76)},
    "MIMO": {"BoxStowing": (78, 72, 64), "BoxTransport": (82, 76, 72), "ObjectSorting": (88, 86, 80)},
}
PAPER_TABLE3 = {  # MIMO Table III (RTX 5090), ms and M parameters
    "BoxTransport": {"ACT": (0.48, 1.94, 2.68), "MIMO": (0.47, 1.89, 2.57)},
    "ObjectSorting": {"ACT": (0.47, 1.82, 2.77), "MIMO": (0.45, 1.79, 2.64)},
    "params_M": {"ACT": 106.26, "MIMO": 103.77},
}


def table1_cells(tasks: Sequence[str] = TASKS, methods: Sequence[str] = tuple(METHODS), *,
                 episodes: Mapping[str, int] | int, steps: int, trials: int,
                 max_steps: Mapping[str, int | None] | int | None = None, **kw: Any) -> list[dict[str, Any]]:
    """One cell per (method, task); ``episodes`` / ``max_steps`` may be given per task."""
    out = []
    for task in tasks:
        ep = episodes[task] if isinstance(episodes, Mapping) else episodes
        ms = max_steps.get(task) if isinstance(max_steps, Mapping) else max_steps
        for m in methods:
            name, ov = METHODS[m]
            out.append(cell(task, name, ov, episodes=ep, steps=steps, trials=trials, max_steps=ms, **kw))
    return out


def _method_of(c: Mapping[str, Any]) -> str:
    for label, (name, ov) in METHODS.items():
        if c["policy"] == name and dict(c["overrides"]) == ov:
            return label
    return f"{c['policy']}{dict(c['overrides'])}"


def table1_rows(results: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per method: ours (``<task> <column>`` in %, the trials, SR, TP, held-out L1;
    None but the L1 for a cell that was not rolled out) and the paper's (``paper <task> <column>``)."""
    rows: dict[str, dict[str, Any]] = {}
    for r in results:
        m = _method_of(r["cell"])
        task = r["cell"]["task"]
        row = rows.setdefault(m, {"method": m})
        sub = r["subtask_success"]
        for j, (col, idx) in enumerate(PAPER_COLUMNS.get(task, ())):
            row[f"{task} {col}"] = round(100.0 * sub[idx], 1) if idx < len(sub) else None
            paper = PAPER_TABLE1.get(m, {}).get(task)
            row[f"paper {task} {col}"] = paper[j] if paper else None
        row[f"{task} trials"] = r["trials"]
        row[f"{task} SR"] = r["success_rate"]
        row[f"{task} TP"] = None if r["task_progress"] is None else round(r["task_progress"], 3)
        row[f"{task} heldout L1"] = round(r["heldout_l1"], 4)
    order = list(METHODS)
    return sorted(rows.values(), key=lambda x: order.index(x["method"]) if x["method"] in order else len(order))


def table3_rows(results: Sequence[Mapping[str, Any]], params_paper: Mapping[str, int] | None = None,
                tasks: Sequence[str] = ("BoxTransport", "ObjectSorting")) -> list[dict[str, Any]]:
    """Latency (closed-loop ``select_action``, ms) min / avg / max per task and parameter
    counts, ACT vs MIMO, each with the relative change and the paper's numbers."""
    by = {(r["cell"]["task"], _method_of(r["cell"])): r for r in results}
    rows = []

    def add(metric: str, detail: str, task: str, act: float | None, mimo: float | None, p_act, p_mimo) -> None:
        rel = None if not act or mimo is None else 100.0 * (mimo / act - 1.0)
        rows.append({"metric": metric, "detail": detail, "task": task, "ACT": act, "MIMO": mimo,
                     "MIMO vs ACT %": None if rel is None else round(rel, 1), "paper ACT": p_act,
                     "paper MIMO": p_mimo})

    for j, detail in enumerate(("min", "avg", "max")):
        for task in tasks:
            a, m = by.get((task, "ACT")), by.get((task, "MIMO"))
            if a is None or m is None:
                continue
            p = PAPER_TABLE3.get(task, {})
            add("latency_ms", detail, task, a[f"latency_{detail}_ms"], m[f"latency_{detail}_ms"],
                p.get("ACT", (None,) * 3)[j], p.get("MIMO", (None,) * 3)[j])
    any_act = next((r for (t, mm), r in by.items() if mm == "ACT"), None)
    any_mimo = next((r for (t, mm), r in by.items() if mm == "MIMO"), None)
    if any_act is not None and any_mimo is not None:
        add("params_M", "cpu preset (trained here)", "-", any_act["num_parameters"] / 1e6,
            any_mimo["num_parameters"] / 1e6, None, None)
    if params_paper:
        add("params_M", "paper preset", "-", params_paper["act"] / 1e6, params_paper["mimo"] / 1e6,
            PAPER_TABLE3["params_M"]["ACT"], PAPER_TABLE3["params_M"]["MIMO"])
    return rows


# ----------------------------------------------------------------------------------
# verdicts

#: Table I's final-success column per task (%), the paper's MIMO row
PAPER_FINAL = {task: PAPER_TABLE1["MIMO"][task][-1] for task in TASKS}
#: ECM-Net's time exponent over N that still counts as linear (the paper: "linear complexity")
LINEAR_EXPONENT = 1.15


def _mean(xs: Sequence[Any]) -> float | None:
    vals = [float(x) for x in xs if x is not None]
    return sum(vals) / len(vals) if vals else None


def claims(scaling: Mapping[str, Any], l1_grid: Sequence[Mapping[str, Any]], table1: Sequence[Mapping[str, Any]],
           table3: Sequence[Mapping[str, Any]], *, quick: bool = False) -> list[Claim]:
    """The notebook's offline and cost claims: the encoder's time exponent (§III-B.2), alpha and
    k ranked by the held-out L1 of the Box Stowing grid (``l1_grid``: rows with ``alpha``,
    ``k``, ``heldout_l1``), Table I's orderings by held-out L1 (``table1``: :func:`table1_rows`)
    and Table III's parameter and latency changes (``table3``: :func:`table3_rows` plus the
    same-process latency rows). ``quick`` leaves out the claims about wall time."""
    timing: list[Claim] = []
    out: list[Claim] = []
    b_ecm, b_sm = scaling["ecm_exponent"], scaling["softmax_exponent"]
    n_max, ratio = scaling["lengths"][-1], scaling["softmax_ms"][-1] / scaling["ecm_ms"][-1]
    timing.append(Claim(f"ECM-Net encoder time ~ N^b (softmax encoder: b = {b_sm:.2f}; at N = {n_max} it takes "
                        f"{ratio:.1f}x ECM-Net's time)", round(b_ecm, 2), "linear (b = 1)",
                        holds(b_ecm <= LINEAR_EXPONENT, partly=LINEAR_EXPONENT < b_ecm < b_sm - 0.3), "§III-B.2",
                        fmt=".2f", timing=True))

    alphas = sorted({float(r["alpha"]) for r in l1_grid})
    ks = sorted({int(r["k"]) for r in l1_grid})
    l1_alpha = {a: _mean([r["heldout_l1"] for r in l1_grid if float(r["alpha"]) == a]) for a in alphas}
    l1_k = {k: _mean([r["heldout_l1"] for r in l1_grid if int(r["k"]) == k]) for k in ks}
    if 0.4 in alphas and len(alphas) >= 3:
        a_best = min(alphas, key=lambda a: (l1_alpha[a], a))
        verdict = AGREES if a_best == 0.4 else (PARTLY if 0.0 < a_best < 1.0 else DISAGREES)
        out.append(Claim("Box Stowing: best alpha by held-out L1, mean over k (offline proxy: the paper ranks by "
                         "success)", f"{a_best:.1f} (L1 {l1_alpha[a_best]:.3f}; alpha 0: {l1_alpha[alphas[0]]:.3f}, "
                         f"1: {l1_alpha[alphas[-1]]:.3f})", "0.4 (0 and 1 worse)", verdict, "Fig. 7, §IV-D"))
    else:
        out.append(Claim("Box Stowing: best alpha by held-out L1 (offline proxy)", f"alphas run: {alphas}", "0.4",
                         NOT_COMPARABLE, "Fig. 7, §IV-D"))
    if 6 in ks and len(ks) >= 2:
        k_best = min(ks, key=lambda k: (l1_k[k], k))
        out.append(Claim("Box Stowing: best k by held-out L1, mean over alpha (offline proxy)",
                         f"{k_best} (" + ", ".join(f"k {k}: {l1_k[k]:.3f}" for k in ks) + ")", "6",
                         holds(k_best == 6), "Fig. 7, §IV-D"))
    else:
        out.append(Claim("Box Stowing: best k by held-out L1 (offline proxy)", f"ks run: {ks}", "6", NOT_COMPARABLE,
                         "Fig. 7, §IV-D"))

    t1 = {r["method"]: r for r in table1}
    mimo = t1["MIMO"]
    tasks = [t for t in PAPER_FINAL if f"{t} heldout L1" in mimo]
    closed = [t for t in tasks if mimo.get(f"{t} trials")]
    if closed:
        ours_final = [100.0 * float(mimo[f"{t} SR"]) for t in closed]
        out.append(Claim(f"MIMO final success, {' / '.join(closed)} "
                         f"({'/'.join(str(mimo[f'{t} trials']) for t in closed)} trial(s); paper 50)",
                         " / ".join(f"{v:.0f}" for v in ours_final) + " %",
                         " / ".join(str(PAPER_FINAL[t]) for t in closed) + " %", NOT_COMPARABLE, "Table I"))
    else:
        out.append(Claim(f"MIMO final success, {' / '.join(tasks)}", "not rolled out (offline columns only)",
                         " / ".join(str(PAPER_FINAL[t]) for t in tasks) + " %", NOT_COMPARABLE, "Table I"))
    abl = [m for m in ("ECM-Net Only", "MRF-Net Only") if m in t1]
    n_abl = sum(all(float(mimo[f"{t} heldout L1"]) < float(t1[m][f"{t} heldout L1"]) for m in abl) for t in tasks)
    out.append(Claim("tasks on which MIMO's held-out L1 is below both ablations' (offline proxy for success)",
                     f"{n_abl}/{len(tasks)}", f"{len(tasks)}/{len(tasks)} (by success)",
                     AGREES if n_abl == len(tasks) else (PARTLY if n_abl else DISAGREES), "Table I, §IV-C"))
    n_act = sum(float(mimo[f"{t} heldout L1"]) < float(t1["ACT"][f"{t} heldout L1"]) for t in tasks)
    out.append(Claim("tasks on which MIMO's held-out L1 is below ACT's (offline proxy for success)",
                     f"{n_act}/{len(tasks)}", f"{len(tasks)}/{len(tasks)} (by success)",
                     AGREES if n_act == len(tasks) else (PARTLY if n_act else DISAGREES), "Table I"))

    par = next(r for r in table3 if r["metric"] == "params_M" and r["detail"] == "paper preset")
    out.append(Claim(f"parameters MIMO vs ACT, paper presets ({par['MIMO']:.1f}M vs {par['ACT']:.1f}M)",
                     float(par["MIMO vs ACT %"]), round(100.0 * (PAPER_TABLE3["params_M"]["MIMO"] /
                                                                 PAPER_TABLE3["params_M"]["ACT"] - 1.0), 1),
                     holds(par["MIMO vs ACT %"] < 0), "Table III", unit="%", fmt="+.1f"))
    lat = next(r for r in table3 if r["metric"] == "latency_ms" and r["detail"] == "avg"
               and r["task"].startswith("same process"))
    paper_avg = " / ".join(f"{100.0 * (PAPER_TABLE3[t]['MIMO'][1] / PAPER_TABLE3[t]['ACT'][1] - 1.0):+.1f}"
                           for t in ("BoxTransport", "ObjectSorting"))
    timing.append(Claim(f"avg latency per control step MIMO vs ACT, same process ({lat['MIMO']:.1f} vs "
                        f"{lat['ACT']:.1f} ms)", float(lat["MIMO vs ACT %"]), f"{paper_avg} % (BT / OS)",
                        holds(lat["MIMO vs ACT %"] < 0), "Table III", unit="%", fmt="+.1f", timing=True))
    return out if quick else [timing[0], *out, timing[1]]
