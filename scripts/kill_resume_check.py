"""Kill -9 check of ``wamlab collect``: SIGKILL it at random points, resume, compare bytes.

Usage::

    python scripts/kill_resume_check.py [--task PutInBowl] [--episodes 4] [--kills 3]
        [--workers 2] [--max-steps 30] [--image-size 32] [--tracks] [--depth]
        [--trigger time|staged|late] [--seed 0] [--rng 0] [--out /tmp/kill_resume] [--json report.json]

1. Runs ``wamlab collect`` uninterrupted into ``OUT/reference`` (its wall time and the
   moment its staging area appears time the kills).
2. ``--kills`` times: starts the same command into ``OUT/killed`` (in its own process
   group) and sends ``SIGKILL`` to the main process at a random moment: ``time`` draws it
   uniformly over the work still left (estimated from the reference run, staging
   appearance to end; the finalize included), ``staged`` waits until one more episode is
   staged and then up to 0.3 s more (mid-way through the next episode), ``late`` until
   every episode is staged and then up to 1 s more (finalize and clean-up). After each
   kill it checks that (a) no worker of the killed run survives (they die with it), (b)
   every episode the writer counts as staged is complete (``DatasetWriter``'s commit
   marker matches its parquet), (c) a dataset is either absent or complete
   (``WamDataset(...).check()`` passes whenever ``meta/info.json`` exists).
3. Reruns the command to completion and compares every file under ``OUT/killed`` with
   ``OUT/reference`` (sha256): they must be identical.

Prints a report and exits 0 when everything held, 1 otherwise. ``tests/data/test_collect.py``
runs a small version (``run_check`` with 1 kill).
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

os.environ.setdefault("MUJOCO_GL", "egl")


def tree_digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root``."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(root).rglob("*")) if p.is_file()}


def command(out: Path, task: str, episodes: int, *, workers: int, seed: int,
            extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "wamlab.cli", "collect", task, "--episodes", str(episodes),
            "--out", str(out), "--workers", str(workers), "--seed", str(seed), "--no-progress",
            *extra]


def _staged(root: Path) -> set[int]:
    staging = root / ".staging"
    done = set()
    if staging.is_dir():
        for p in staging.glob("episode_*.json"):
            done.add(int(p.stem.split("_")[1]))
    return done


def _group_alive(pgid: int) -> list[int]:
    """Pids of live (non-zombie) processes in process group ``pgid``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def inspect(root: Path) -> dict[str, Any]:
    """State of an interrupted collection: staged episodes valid, dataset absent or complete."""
    from wamlab.data import WamDataset

    state: dict[str, Any] = {"staged": sorted(_staged(root)), "problems": []}
    staging = root / ".staging"
    if staging.is_dir() and (staging / "writer.json").is_file():
        from wamlab.data.writer import DatasetWriter
        from wamlab.io import load_json

        cfg = load_json(staging / "writer.json")
        w = DatasetWriter(root, cfg["fps"], cfg["features"], robot_type=cfg["robot_type"],
                          chunks_size=cfg["chunks_size"], data_file_size_mb=cfg["data_files_size_in_mb"])
        committed = w.completed_episodes()
        bad = sorted(set(state["staged"]) - committed)
        if bad:
            state["problems"].append(f"episodes {bad} have a commit marker but are incomplete")
        state["partial_parquets"] = sorted(
            int(p.stem.split("_")[1]) for p in staging.glob("episode_*.parquet")
            if int(p.stem.split("_")[1]) not in committed)
    state["dataset"] = (root / "meta/info.json").is_file()
    if state["dataset"]:
        try:
            WamDataset(root).check()
        except Exception as exc:  # noqa: BLE001 - reported
            state["problems"].append(f"meta/info.json exists but the dataset is broken: {exc}")
    return state


def run_check(out: str | os.PathLike, *, task: str = "PutInBowl", episodes: int = 4, kills: int = 3,
              workers: int = 1, seed: int = 0, extra: list[str] | None = None,
              trigger: str = "time", rng_seed: int = 0, reference: str | os.PathLike | None = None,
              timeout_s: float = 600.0, log=print) -> dict[str, Any]:
    """Run the check (see the module docstring); returns the report (``ok`` says if it held).

    ``reference``: an existing uninterrupted output of the same command (skips step 1;
    then ``trigger="staged"`` is the only timing available).
    """
    out = Path(out)
    extra = list(extra or [])
    rng = np.random.default_rng(rng_seed)
    report: dict[str, Any] = {"task": task, "episodes": episodes, "workers": workers, "extra": extra,
                              "trigger": trigger, "kills": []}
    killed = out / "killed"
    shutil.rmtree(killed, ignore_errors=True)
    if reference is None:
        ref = out / "reference"
        shutil.rmtree(ref, ignore_errors=True)
        t0 = time.perf_counter()
        proc = subprocess.Popen(command(ref, task, episodes, workers=workers, seed=seed, extra=extra))
        t_stage = None
        while proc.poll() is None:
            if t_stage is None and (ref / ".staging" / "writer.json").is_file():
                t_stage = time.perf_counter() - t0
            time.sleep(0.02)
        if proc.returncode != 0:
            raise RuntimeError(f"reference run failed with exit code {proc.returncode}")
        wall = time.perf_counter() - t0
        report["reference_wall_s"] = wall
        report["reference_staging_s"] = t_stage
        log(f"reference: {wall:.1f} s (staging after {t_stage:.1f} s)")
    else:
        ref = Path(reference)
        if trigger == "time":
            raise ValueError("with a given reference only the 'staged' / 'late' triggers can time kills")
        wall = t_stage = None
    for k in range(kills):
        before = _staged(killed)
        proc = subprocess.Popen(command(killed, task, episodes, workers=workers, seed=seed, extra=extra),
                                start_new_session=True)
        t0 = time.perf_counter()
        if trigger == "time":
            left = max(0.1, (episodes - len(before)) / episodes)
            delay = float(rng.uniform(t_stage, t_stage + (wall - t_stage) * left))
            while proc.poll() is None and time.perf_counter() - t0 < delay:
                time.sleep(0.01)
        else:  # "staged": the next episode staged; "late": all staged (finalize, clean-up)
            goal = episodes if trigger == "late" else len(before) + 1
            while proc.poll() is None and len(_staged(killed)) < goal:
                if time.perf_counter() - t0 > timeout_s:
                    break
                time.sleep(0.005)
            delay = float(rng.uniform(0.0, 0.3 if trigger == "staged" else 1.0))
            time.sleep(delay)
        entry: dict[str, Any] = {"kill": k, "after_s": time.perf_counter() - t0}
        if proc.poll() is not None:
            entry["finished_before_kill"] = True
            log(f"kill {k}: the run finished before the kill (exit {proc.returncode})")
        else:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            deadline = time.perf_counter() + 10
            alive = _group_alive(proc.pid)
            while alive and time.perf_counter() < deadline:
                time.sleep(0.1)
                alive = _group_alive(proc.pid)
            entry["surviving_workers"] = alive
            for pid in alive:  # do not leave them running whatever the check says
                os.kill(pid, signal.SIGKILL)
        entry.update(inspect(killed))
        if entry.get("surviving_workers"):
            entry["problems"].append(f"workers {entry['surviving_workers']} survived the kill")
        log(f"kill {k} after {entry['after_s']:.2f} s: staged {entry['staged']}, partial parquets "
            f"{entry.get('partial_parquets', [])}, dataset {'complete' if entry['dataset'] else 'absent'}"
            + (f", PROBLEMS: {entry['problems']}" if entry["problems"] else ""))
        report["kills"].append(entry)
    t0 = time.perf_counter()
    rc = subprocess.run(command(killed, task, episodes, workers=workers, seed=seed, extra=extra),
                        timeout=timeout_s).returncode
    report["resume_wall_s"] = time.perf_counter() - t0
    if rc != 0:
        raise RuntimeError(f"resumed run failed with exit code {rc}")
    a, b = tree_digest(ref), tree_digest(killed)
    report["files"] = len(a)
    report["differing"] = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    report["identical"] = not report["differing"]
    report["ok"] = report["identical"] and not any(e["problems"] for e in report["kills"])
    log(f"resumed in {report['resume_wall_s']:.1f} s; {len(a)} files, "
        + ("byte-identical to the uninterrupted run" if report["identical"]
           else f"DIFFERENT: {report['differing']}"))
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PutInBowl")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--kills", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=30)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--tracks", action="store_true")
    ap.add_argument("--depth", action="store_true")
    ap.add_argument("--embodiment", choices=("robot", "human"), default="robot")
    ap.add_argument("--trigger", choices=("time", "staged", "late"), default="time")
    ap.add_argument("--rng", type=int, default=0, help="seed of the kill times")
    ap.add_argument("--out", type=Path, default=Path("/tmp/wamlab_kill_resume"))
    ap.add_argument("--json", type=Path, default=None, help="write the report here")
    args = ap.parse_args(argv)
    extra = ["--max-steps", str(args.max_steps), "--image-size", str(args.image_size),
             "--embodiment", args.embodiment, "--track-grid", "8"]
    extra += ["--tracks"] if args.tracks else []
    extra += ["--depth"] if args.depth else []
    report = run_check(args.out, task=args.task, episodes=args.episodes, kills=args.kills,
                       workers=args.workers, seed=args.seed, extra=extra, trigger=args.trigger,
                       rng_seed=args.rng)
    if args.json is not None:
        from wamlab.io import save_json

        save_json(args.json, report)
    print(json.dumps({k: v for k, v in report.items() if k != "kills"}, indent=1))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
