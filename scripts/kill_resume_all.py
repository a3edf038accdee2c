"""Kill -9 check of every resumable command: collect, train, a cached sweep and figures.

Usage::

    python scripts/kill_resume_all.py [--only collect train sweep figures] [--kills N]
        [--rng 0] [--out /tmp/wamlab_kill_all] [--json report.json] [--small]

For each scenario it runs the command once uninterrupted (the *reference*), then
``--kills`` times starts the same command on a second output, sends ``SIGKILL`` to it at
a random moment (uniform over the reference's wall time, after its start-up), checks what
the kill left, and finally reruns the command to completion and compares with the
reference. After every kill it also checks that no child process (collect workers,
DataLoader workers, Jupyter kernels) outlives the killed command by more than 10 s.

* ``collect``: ``scripts/kill_resume_check.py`` (``wamlab collect`` of ``kills + 1``
  episodes, each kill after one more staged episode; staged episodes complete, dataset
  absent or complete; every file of the resumed dataset byte-identical).
* ``train``: ``wamlab train bc`` on ``data_samples/PutInBowl-robot`` with a checkpoint
  every few steps. After a kill every ``checkpoints/step_*`` with ``model.safetensors``
  loads (weights, config, ``training_state.pt`` with ``weights_only=True``) and
  ``metrics.jsonl`` parses (but a partial last line). The resumed run's checkpoints are
  the reference's, and its final weights (and EMA-free optimizer state) are bit-for-bit
  equal (``torch.equal``) to the uninterrupted run's; the metric rows equal too
  (``samples_per_s`` aside, it is a wall-clock rate).
* ``sweep``: a small alpha x k grid (MIMO temporal-ensembling style) whose cells are
  ``wamlab.cache.cached_json`` artifacts in a private ``WAMLAB_CACHE``; the sweep's
  ``sweep.json`` is written at the end. After a kill every finished cell
  (``_artifact.json`` present) has a valid ``result.json``; the resumed sweep's
  ``sweep.json`` is byte-identical to the reference and the cells finished before the
  kill are reused, not recomputed.
* ``figures``: ``wamlab figures`` on a folder of two tiny notebooks that save PNG
  figures, numbers (JSON/CSV) and an HTML figure through ``wamlab.viz.save``. After a
  kill every visible file (PNG decodes completely, JSON parses, CSV has its header) is
  complete -- half-written data only ever lives in hidden temp files -- and the rerun
  yields the reference's set of files with identical figures and numbers.

Prints a report and exits 0 when everything held, 1 otherwise.
``tests/test_hardening_kill.py`` runs a small version (``--small``: one kill each of
train, sweep and figures).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("MUJOCO_GL", "egl")
DATASET = ROOT / "data_samples" / "PutInBowl-robot"


# ----------------------------------------------------------------------------------
# processes


def _ppid_map() -> dict[int, int]:
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z":
            out[int(d.name)] = int(fields[1])
    return out


def descendants(pid: int) -> set[int]:
    """Live (non-zombie) processes below ``pid``."""
    parents = _ppid_map()
    found, frontier = set(), {pid}
    while frontier:
        kids = {p for p, pp in parents.items() if pp in frontier and p not in found}
        found |= kids
        frontier = kids
    return found


def _alive(pids: set[int]) -> set[int]:
    live = set(_ppid_map())
    return {p for p in pids if p in live}


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONHASHSEED": "0"})
    env.update(extra or {})
    return env


def run_ref(cmd: list[str], env: dict[str, str], timeout_s: float = 900, marker=None) -> float | tuple[float, float]:
    """Run ``cmd`` to completion; its wall time (and when ``marker()`` first held, if given)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t_mark = None
    while proc.poll() is None:
        if marker is not None and t_mark is None and marker():
            t_mark = time.perf_counter() - t0
        if time.perf_counter() - t0 > timeout_s:
            proc.kill()
            break
        time.sleep(0.02)
    err = proc.stderr.read()
    proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err[-2000:]}")
    wall = time.perf_counter() - t0
    if marker is None:
        return wall
    return wall, (t_mark if t_mark is not None else 0.5 * wall)


def kill_once(cmd: list[str], env: dict[str, str], delay_s: float, ready=None,
              timeout_s: float = 600) -> dict[str, Any]:
    """Start ``cmd``; once ``ready()`` holds (at once if None) wait ``delay_s`` more and
    SIGKILL it; report the children that outlive it."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    t0 = time.perf_counter()
    kids: set[int] = set()
    t_ready = None if ready is not None else t0
    while proc.poll() is None and time.perf_counter() - t0 < timeout_s:
        now = time.perf_counter()
        if t_ready is None and ready():
            t_ready = now
        if t_ready is not None and now - t_ready >= delay_s:
            break
        kids |= descendants(proc.pid)
        time.sleep(0.01)
    entry: dict[str, Any] = {"after_s": round(time.perf_counter() - t0, 3)}
    if proc.poll() is not None:
        entry["finished_before_kill"] = True
        entry["returncode"] = proc.returncode
        return entry
    kids |= descendants(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.perf_counter() + 10.0
    alive = _alive(kids)
    while alive and time.perf_counter() < deadline:
        time.sleep(0.1)
        alive = _alive(kids)
    entry["children"] = len(kids)
    entry["surviving_children"] = sorted(alive)
    for pid in alive:  # never leave them running, whatever the check says
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return entry


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------
# train


def train_cmd(out: Path, steps: int, save_every: int) -> list[str]:
    return [sys.executable, "-m", "wamlab.cli", "train", "bc", "--data", str(DATASET), "--steps", str(steps),
            "--out", str(out), "--set", f"save_every={save_every}", f"log_every={save_every}",
            "batch_size=8", "progress=false", "seed=0"]


def inspect_train(out: Path) -> list[str]:
    import torch

    from wamlab.checkpoint import load_checkpoint

    problems = []
    ckdir = out / "checkpoints"
    for p in sorted(ckdir.glob("step_*")) if ckdir.is_dir() else []:
        if not (p / "model.safetensors").is_file():
            problems.append(f"{p.name}: a visible checkpoint folder without model.safetensors")
            continue
        try:
            load_checkpoint(p)
            state = torch.load(p / "training_state.pt", map_location="cpu", weights_only=True)
            assert int(state["step"]) == int(p.name[5:])
        except Exception as exc:  # noqa: BLE001 - reported
            problems.append(f"{p.name}: does not load: {type(exc).__name__}: {exc}")
    jl = out / "metrics.jsonl"
    if jl.is_file():
        lines = jl.read_text().splitlines()
        for i, line in enumerate(lines):
            try:
                json.loads(line)
            except json.JSONDecodeError:
                if i != len(lines) - 1:
                    problems.append(f"metrics.jsonl line {i + 1} is corrupt (not the last line)")
    return problems


def compare_train(ref: Path, got: Path) -> dict[str, Any]:
    import torch

    from wamlab.checkpoint import load_checkpoint

    names = lambda r: sorted(p.name for p in (r / "checkpoints").glob("step_*"))  # noqa: E731
    out: dict[str, Any] = {"checkpoints_ref": names(ref), "checkpoints_resumed": names(got)}
    last = names(ref)[-1]
    wa, _, ea = load_checkpoint(ref / "checkpoints" / last)
    wb, _, eb = load_checkpoint(got / "checkpoints" / last)
    out["weights_bit_exact"] = wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    sa = torch.load(ref / "checkpoints" / last / "training_state.pt", weights_only=True)
    sb = torch.load(got / "checkpoints" / last / "training_state.pt", weights_only=True)

    def same(a, b) -> bool:
        if isinstance(a, torch.Tensor):
            return isinstance(b, torch.Tensor) and torch.equal(a, b)
        if isinstance(a, dict):
            return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, list | tuple):
            return isinstance(b, list | tuple) and len(a) == len(b) and all(map(same, a, b))
        return a == b

    out["optimizer_state_bit_exact"] = same(sa["optimizer"], sb["optimizer"])

    def rows(r: Path) -> list[dict]:
        return [{k: v for k, v in json.loads(line).items() if k != "samples_per_s"}
                for line in (r / "metrics.jsonl").read_text().splitlines()]

    out["metrics_equal"] = rows(ref) == rows(got)
    out["ok"] = (out["checkpoints_ref"] == out["checkpoints_resumed"] and out["weights_bit_exact"]
                 and out["optimizer_state_bit_exact"] and out["metrics_equal"])
    return out


def check_train(out: Path, kills: int, rng: np.random.Generator, *, steps: int = 60, save_every: int = 4,
                log=print) -> dict[str, Any]:
    ref, got = out / "reference", out / "killed"
    for p in (ref, got):
        shutil.rmtree(p, ignore_errors=True)
    env = _env()
    wall, t_first = run_ref(train_cmd(ref, steps, save_every), env,
                            marker=lambda: any((ref / "checkpoints").glob("step_*/model.safetensors")))
    log(f"train: reference {wall:.1f} s (first checkpoint after {t_first:.1f} s)")
    report: dict[str, Any] = {"reference_wall_s": wall, "first_checkpoint_s": t_first, "kills": []}
    n_ckpt = steps // save_every
    step_s = max(0.05, (wall - t_first) / max(1, n_ckpt))  # seconds per checkpoint interval
    for k in range(kills):
        before = sorted(p.name for p in (got / "checkpoints").glob("step_*")) if got.exists() else []
        # wait for a random number of new checkpoints, then up to one interval more: the kill
        # lands anywhere in a step, a checkpoint write, or the final save
        goal = len(before) + int(rng.integers(0, max(1, (n_ckpt - len(before)) // 2) + 1))

        def ready(goal=goal) -> bool:
            return len(list((got / "checkpoints").glob("step_*/model.safetensors"))) >= goal and (
                goal > 0 or (got / "metrics.jsonl").exists())

        delay = float(rng.uniform(0.0, step_s))
        entry = kill_once(train_cmd(got, steps, save_every), env, delay, ready=ready)
        entry["problems"] = inspect_train(got)
        after = sorted(p.name for p in (got / "checkpoints").glob("step_*")) if got.exists() else []
        entry["checkpoints"] = len(after)
        entry["new_checkpoints"] = len(set(after) - set(before))
        if entry.get("surviving_children"):
            entry["problems"].append(f"children {entry['surviving_children']} survived the kill")
        log(f"train kill {k} after {entry['after_s']:.2f} s: {len(after)} checkpoints"
            + (f", PROBLEMS {entry['problems']}" if entry["problems"] else ""))
        report["kills"].append(entry)
    report["resume_wall_s"] = run_ref(train_cmd(got, steps, save_every), env)
    report["comparison"] = compare_train(ref, got)
    report["ok"] = report["comparison"]["ok"] and not any(e["problems"] for e in report["kills"])
    log(f"train: resumed; bit-exact weights {report['comparison']['weights_bit_exact']}, "
        f"optimizer {report['comparison']['optimizer_state_bit_exact']}, metrics "
        f"{report['comparison']['metrics_equal']}")
    return report


# ----------------------------------------------------------------------------------
# sweep


ALPHAS = (0.0, 0.01, 0.05, 0.1, 0.5)
KS = (4, 8, 16)


def sweep_cell(alpha: float, k: int, seed: int = 0, work_s: float = 0.25) -> dict[str, float]:
    """One cell: temporal ensembling (attenuation ``alpha``, chunk ``k``) of noisy chunks."""
    import torch

    from wamlab.policy import offline_temporal_ensemble

    g = torch.Generator().manual_seed(seed * 1000 + k)
    T = 40
    t = torch.arange(T + k, dtype=torch.float64)
    truth = torch.sin(t / 6.0)
    chunks = [(truth[s:s + k] + 0.1 * torch.randn(k, generator=g, dtype=torch.float64)).view(1, k, 1)
              for s in range(T)]
    est = offline_temporal_ensemble(chunks, alpha)[:, 0, 0]
    time.sleep(work_s)  # stands in for the rollouts of a real cell (a window to be killed in)
    err = (est - truth[:T]).abs()
    return {"alpha": alpha, "k": k, "mae": float(err.mean()), "max": float(err.max())}


def _grid(small: bool) -> tuple[tuple[float, ...], tuple[int, ...]]:
    return ((0.0, 0.1, 0.5), (4, 8)) if small else (ALPHAS, KS)


def run_sweep(out: Path, work_s: float, small: bool = False) -> None:
    """The sweep itself (``python kill_resume_all.py _sweep OUT``): cells through the cache."""
    from wamlab.cache import STATS, cached_json
    from wamlab.io import save_json

    cells = []
    alphas, ks = _grid(small)
    for alpha in alphas:
        for k in ks:
            cells.append(cached_json("hardening/sweep_cell", {"alpha": alpha, "k": k, "seed": 0},
                                     lambda a=alpha, kk=k: sweep_cell(a, kk, 0, work_s)))
    save_json(out / "sweep.json", {"cells": cells})
    save_json(out / "stats.json", {"hits": len(STATS.hits), "misses": len(STATS.misses)})


def sweep_cmd(out: Path, work_s: float, small: bool = False) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "_sweep", str(out), "--work-s", str(work_s),
            *(["--small"] if small else [])]


def inspect_sweep(cache: Path) -> tuple[list[str], int]:
    problems, finished = [], 0
    root = cache / "artifacts" / "hardening" / "sweep_cell"
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if p.suffix in (".lock", ".partial", ".old") or not p.is_dir():
            continue
        if not (p / "_artifact.json").is_file():
            problems.append(f"{p.name}: a final artifact folder without _artifact.json")
            continue
        try:
            json.loads((p / "result.json").read_text())
            json.loads((p / "_artifact.json").read_text())
            finished += 1
        except Exception as exc:  # noqa: BLE001 - reported
            problems.append(f"{p.name}: finished but unreadable: {exc}")
    return problems, finished


def check_sweep(out: Path, kills: int, rng: np.random.Generator, *, work_s: float = 0.25,
                small: bool = False, log=print) -> dict[str, Any]:
    ref, got = out / "reference", out / "killed"
    for p in (ref, got):
        shutil.rmtree(p, ignore_errors=True)
        p.mkdir(parents=True)
    cells = ref / "cache" / "artifacts" / "hardening" / "sweep_cell"
    alphas, ks = _grid(small)
    n_cells = len(alphas) * len(ks)
    got_cells = got / "cache" / "artifacts" / "hardening" / "sweep_cell"
    wall, t_first = run_ref(sweep_cmd(ref, work_s, small), _env({"WAMLAB_CACHE": str(ref / "cache")}),
                            marker=lambda: any(cells.glob("*/_artifact.json")))
    log(f"sweep: reference {wall:.1f} s ({n_cells} cells, first after {t_first:.1f} s)")
    env = _env({"WAMLAB_CACHE": str(got / "cache")})
    report: dict[str, Any] = {"reference_wall_s": wall, "cells": n_cells, "kills": []}
    for k in range(kills):
        done = inspect_sweep(got / "cache")[1]
        goal = min(n_cells, done + int(rng.integers(1, 4)))

        def ready(goal=goal) -> bool:
            return goal == 0 or len(list(got_cells.glob("*/_artifact.json"))) >= goal

        delay = float(rng.uniform(0.0, 1.5 * work_s))  # mid-cell, or the manifest / rename
        entry = kill_once(sweep_cmd(got, work_s, small), env, delay if goal else float(rng.uniform(0.5, t_first)),
                          ready=ready)
        entry["problems"], entry["finished_cells"] = inspect_sweep(got / "cache")
        if (got / "sweep.json").is_file() and not entry.get("finished_before_kill"):
            try:
                json.loads((got / "sweep.json").read_text())
            except Exception as exc:  # noqa: BLE001
                entry["problems"].append(f"sweep.json is half-written: {exc}")
        log(f"sweep kill {k} after {entry['after_s']:.2f} s: {entry['finished_cells']} cells finished"
            + (f", PROBLEMS {entry['problems']}" if entry["problems"] else ""))
        report["kills"].append(entry)
    finished_before = report["kills"][-1]["finished_cells"] if report["kills"] else 0
    report["resume_wall_s"] = run_ref(sweep_cmd(got, work_s, small), env)
    stats = json.loads((got / "stats.json").read_text())
    report["resume_hits"], report["resume_misses"] = stats["hits"], stats["misses"]
    report["identical"] = _digest(ref / "sweep.json") == _digest(got / "sweep.json")
    report["reused_all_finished"] = stats["hits"] >= finished_before
    report["ok"] = (report["identical"] and report["reused_all_finished"]
                    and not any(e["problems"] for e in report["kills"]))
    log(f"sweep: resumed ({stats['hits']} cells reused, {stats['misses']} computed); sweep.json "
        + ("byte-identical" if report["identical"] else "DIFFERENT"))
    return report


# ----------------------------------------------------------------------------------
# figures

_NOTEBOOK_CODE = """
import time
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import plotly.graph_objects as go
from wamlab.viz.save import save_figure, save_numbers

rng = np.random.default_rng(SEED + {offset})
for i in range({figures}):
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot(rng.normal(size=50).cumsum())
    save_figure(fig, f"fig_{{i}}", FIGURE_DIR)
    plt.close(fig)
    time.sleep({pause})
save_numbers([{{"i": i, "v": float(rng.normal())}} for i in range(5)], "numbers", FIGURE_DIR)
save_figure(go.Figure(go.Scatter(x=[0, 1, 2], y=[2, 0, 1])), "interactive", FIGURE_DIR)
"""


def write_notebooks(folder: Path, n: int = 2, figures: int = 3, pause: float = 0.3) -> None:
    import nbformat

    folder.mkdir(parents=True, exist_ok=True)
    for j in range(n):
        nb = nbformat.v4.new_notebook()
        nb.cells = [nbformat.v4.new_code_cell("QUICK = False\nSEED = 0\nFIGURE_DIR = None",
                                              metadata={"tags": ["parameters"]}),
                    nbformat.v4.new_code_cell(_NOTEBOOK_CODE.format(offset=j, figures=figures, pause=pause))]
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbformat.write(nb, folder / f"9{j}_hardening_{j}.ipynb")


def figures_cmd(nb: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "wamlab.cli", "figures", "--notebooks", str(nb), "--out", str(out)]


def _visible_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file()
                  and not any(part.startswith(".") for part in p.relative_to(root).parts))


def inspect_figures(root: Path) -> tuple[list[str], int]:
    """Problems with the visible files under ``root`` (each must be complete); hidden temps."""
    from PIL import Image

    problems = []
    for p in _visible_files(root) if root.is_dir() else []:
        rel = p.relative_to(root).as_posix()
        try:
            if p.suffix == ".png":
                with Image.open(p) as im:
                    im.load()
            elif p.suffix in (".json", ".ipynb"):
                json.loads(p.read_text())
            elif p.suffix == ".csv":
                if not p.read_text().strip():
                    raise ValueError("empty")
            elif p.suffix == ".html":
                if "</html>" not in p.read_text().lower():
                    raise ValueError("no closing </html>")
        except Exception as exc:  # noqa: BLE001 - reported
            problems.append(f"{rel}: half-written or corrupt: {exc}")
    hidden = [p for p in root.rglob(".*") if p.is_file()] if root.is_dir() else []
    return problems, len(hidden)


def _figure_digests(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): _digest(p) for p in _visible_files(root)
            if p.suffix in (".png", ".csv") or (p.suffix == ".json" and p.name not in ("index.json",))}


def check_figures(out: Path, kills: int, rng: np.random.Generator, *, notebooks: int = 2, figures: int = 3,
                  log=print) -> dict[str, Any]:
    nb = out / "notebooks"
    shutil.rmtree(out, ignore_errors=True)
    write_notebooks(nb, n=notebooks, figures=figures)
    ref, got = out / "reference", out / "killed"
    env = _env()
    wall, t_first = run_ref(figures_cmd(nb, ref), env, marker=lambda: any(ref.rglob("fig_0.png")))
    log(f"figures: reference {wall:.1f} s ({notebooks} notebooks, first figure after {t_first:.1f} s)")
    report: dict[str, Any] = {"reference_wall_s": wall, "kills": []}
    names = [f"fig_{i}.png" for i in range(figures)] + ["numbers.csv", "interactive.html", "index.json"]
    for k in range(kills):
        name = names[int(rng.integers(len(names)))]
        which = int(rng.integers(notebooks))

        t_start = time.time()

        def ready(name=name, which=which, t_start=t_start) -> bool:  # written by *this* run
            def fresh(ps) -> bool:
                return any(p.stat().st_mtime >= t_start for p in ps if p.exists())

            if name == "index.json":
                return fresh([got / name]) or fresh(got.glob(f"9{notebooks - 1}_*/*.ipynb"))
            return fresh(got.glob(f"9{which}_*/{name}"))

        delay = float(rng.uniform(0.0, 0.5))
        entry = kill_once(figures_cmd(nb, got), env, delay, ready=ready)
        entry["trigger"] = f"{name} of notebook {which} + {delay:.2f} s"
        entry["problems"], entry["hidden_temp_files"] = inspect_figures(got)
        entry["visible_files"] = len(_visible_files(got)) if got.is_dir() else 0
        if entry.get("surviving_children"):
            entry["problems"].append(f"children (kernels?) {entry['surviving_children']} survived the kill")
        log(f"figures kill {k} after {entry['after_s']:.2f} s: {entry['visible_files']} complete files, "
            f"{entry['hidden_temp_files']} hidden temp files"
            + (f", PROBLEMS {entry['problems']}" if entry["problems"] else ""))
        report["kills"].append(entry)
    report["resume_wall_s"] = run_ref(figures_cmd(nb, got), env)
    a, b = _figure_digests(ref), _figure_digests(got)
    report["files"] = len(a)
    report["differing"] = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    index = json.loads((got / "index.json").read_text())
    report["all_ok_after_rerun"] = all(r["status"] == "ok" for r in index["notebooks"])
    report["problems_after_rerun"], report["hidden_temp_files_after_rerun"] = inspect_figures(got)
    report["ok"] = (not report["differing"] and report["all_ok_after_rerun"]
                    and not report["problems_after_rerun"]
                    and not any(e["problems"] for e in report["kills"]))
    log(f"figures: rerun complete; {len(a)} figure/number files, "
        + ("identical to the reference" if not report["differing"] else f"DIFFERENT: {report['differing']}"))
    return report


# ----------------------------------------------------------------------------------
# collect


def check_collect(out: Path, kills: int, rng: np.random.Generator, *, small: bool, log=print) -> dict[str, Any]:
    from kill_resume_check import run_check

    extra = ["--max-steps", "30", "--image-size", "32", "--embodiment", "robot", "--track-grid", "8"]
    # "staged": each kill lands after one more staged episode, up to 0.3 s into the next one
    # (so every kill interrupts real work); the last one is before the finalize
    return run_check(out, task="PutInBowl", episodes=kills + 1, kills=kills, workers=1 if small else 2,
                     extra=extra, trigger="staged", rng_seed=int(rng.integers(1 << 31)), log=log)


# ----------------------------------------------------------------------------------


SCENARIOS = ("collect", "train", "sweep", "figures")


def run_all(out: str | os.PathLike, *, only: tuple[str, ...] = SCENARIOS, kills: int = 3, rng_seed: int = 0,
            small: bool = False, log=print) -> dict[str, Any]:
    out = Path(out)
    rng = np.random.default_rng(rng_seed)
    report: dict[str, Any] = {"kills_per_scenario": kills, "small": small, "scenarios": {}}
    for name in only:
        t0 = time.perf_counter()
        if name == "collect":
            r = check_collect(out / name, kills, rng, small=small, log=log)
        elif name == "train":
            r = check_train(out / name, kills, rng, steps=12 if small else 60, save_every=4, log=log)
        elif name == "sweep":
            r = check_sweep(out / name, kills, rng, work_s=0.1 if small else 0.25, small=small, log=log)
        elif name == "figures":
            r = check_figures(out / name, kills, rng, notebooks=1 if small else 2, figures=2 if small else 3,
                              log=log)
        else:
            raise ValueError(f"unknown scenario {name!r} (have: {', '.join(SCENARIOS)})")
        r["wall_s"] = time.perf_counter() - t0
        report["scenarios"][name] = r
    report["total_kills"] = sum(sum(1 for e in r["kills"] if not e.get("finished_before_kill"))
                                for r in report["scenarios"].values())
    report["ok"] = all(r["ok"] for r in report["scenarios"].values())
    return report


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_sweep":
        ap = argparse.ArgumentParser()
        ap.add_argument("out", type=Path)
        ap.add_argument("--work-s", type=float, default=0.25)
        ap.add_argument("--small", action="store_true")
        a = ap.parse_args(argv[1:])
        run_sweep(a.out, a.work_s, a.small)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--rng", type=int, default=0, help="seed of the kill times")
    ap.add_argument("--small", action="store_true", help="small budgets (the pytest version)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/wamlab_kill_all"))
    ap.add_argument("--json", type=Path, default=None, help="write the report here")
    args = ap.parse_args(argv)
    report = run_all(args.out, only=tuple(args.only), kills=args.kills, rng_seed=args.rng, small=args.small)
    if args.json is not None:
        from wamlab.io import save_json

        save_json(args.json, report)
    summary = {name: {k: v for k, v in r.items() if k != "kills"} for name, r in report["scenarios"].items()}
    print(json.dumps({"ok": report["ok"], "total_kills": report["total_kills"], "scenarios": summary},
                     indent=1, default=str))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
