"""The slow reliability checks (``make kill-check``): kill -9 and resume, concurrent runs on one
output folder, and viewers stopped by SIGTERM / SIGHUP / kill -9 of their CLI.

Usage::

    python scripts/reliability_check.py [--only kill concurrent viewers | collect train sweep figures]
        [--kills N] [--small]
        [--rng 0] [--out /tmp/wamlab_reliability] [--json report.json]

* ``kill``: ``scripts/kill_resume_all.py`` (collect, train, a cached sweep and figures, each
  killed ``--kills`` times at random moments, resumed and compared byte for byte).
* ``concurrent``: two ``wamlab collect`` runs (seeds 0 and 100) started together into one
  folder, and two ``wamlab train`` runs into one ``--out``: exactly one of each pair runs,
  the other is refused at once (exit 2, one line naming the holder's PID and command); the
  winner's dataset passes ``check()`` and holds only its own seeds, its frame count is the
  one printed; the winner's checkpoints and metric rows are its own (equal to a solo run).
* ``viewers``: ``wamlab view TASK`` (meshcat) and ``wamlab view episode DIR --serve``
  (Rerun) are stopped with SIGTERM, SIGHUP and kill -9; after each, no process the CLI
  started is left and none of their ports listens, within a few seconds. After SIGTERM /
  SIGHUP the CLI exits 128 + signal and prints no ERROR line.

Prints one closing summary with the counts of each group and exits 0 when all held.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("MUJOCO_GL", "egl")
SAMPLE = ROOT / "data_samples" / "PutInBowl-robot"

from kill_resume_all import SCENARIOS, _env, descendants, run_all  # noqa: E402
from listening_ports import listening  # noqa: E402

WAMLAB = [sys.executable, "-m", "wamlab.cli"]


# ----------------------------------------------------------------------------------
# processes and ports


def _listening_ports(pids: set[int] | None = None) -> set[int]:
    """Ports of the listening TCP sockets, only those owned by ``pids`` when given."""
    return set(listening(pids))


def _alive(pids: set[int]) -> set[int]:
    out = set()
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if stat[stat.rindex(")") + 2:].split()[0] != "Z":
            out.add(pid)
    return out


# ----------------------------------------------------------------------------------
# concurrent runs


def _start(cmd: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _pair(cmd_a: list[str], cmd_b: list[str], env: dict[str, str], gap_s: float = 0.3,
          timeout_s: float = 900) -> list[dict[str, Any]]:
    """Start ``cmd_a``, then ``cmd_b`` ``gap_s`` later; both run to the end."""
    a = _start(cmd_a, env)
    time.sleep(gap_s)
    t_b = time.perf_counter()
    b = _start(cmd_b, env)
    ended: dict[int, float] = {}
    while len(ended) < 2 and time.perf_counter() - t_b < timeout_s:
        for proc in (a, b):
            if proc.pid not in ended and proc.poll() is not None:
                ended[proc.pid] = time.perf_counter() - t_b
        time.sleep(0.05)
    out = []
    for proc in (a, b):
        if proc.poll() is None:
            proc.kill()
        so, se = proc.communicate()
        out.append({"rc": proc.returncode, "stdout": so, "stderr": se, "pid": proc.pid,
                    "ended_after_s": round(ended.get(proc.pid, timeout_s), 2)})
    out[1]["refused_after_s"] = out[1]["ended_after_s"] if out[1]["rc"] != 0 else None
    return out


def _refusal_ok(run: dict[str, Any], holder_pid: int) -> bool:
    lines = [ln for ln in run["stderr"].splitlines() if ln.strip()]
    return (run["rc"] == 2 and len(lines) == 1 and f"PID {holder_pid}" in lines[0]
            and "in use by" in lines[0] and "delete" not in lines[0].lower())


def check_concurrent_collect(out: Path, small: bool, log=print) -> dict[str, Any]:
    from wamlab.data import WamDataset
    from wamlab.data.collect import read_collection

    ds = out / "ds"
    shutil.rmtree(out, ignore_errors=True)
    extra = ["--episodes", "2", "--max-steps", "20" if small else "40", "--image-size", "32", "--no-progress"]
    cmd = lambda seed: [*WAMLAB, "collect", "PutInBowl", "--out", str(ds), "--seed", str(seed), *extra]  # noqa: E731
    a, b = _pair(cmd(0), cmd(100), _env())
    problems = []
    if a["rc"] != 0:
        problems.append(f"the first collect failed ({a['rc']}): {a['stderr'][-500:]}")
    if not _refusal_ok(b, a["pid"]):
        problems.append(f"the second collect was not refused naming PID {a['pid']}: rc {b['rc']}, {b['stderr'][-500:]}")
    if b.get("refused_after_s") is not None and b["refused_after_s"] > 60:
        problems.append(f"the refusal took {b['refused_after_s']} s")
    if not problems:
        WamDataset(ds).check()
        meta = read_collection(ds)
        seeds = sorted(int(r["seed"]) for r in meta["episodes"])
        if meta["settings"]["seed"] != 0 or seeds != [0, 1]:
            problems.append(f"the dataset mixes seeds: settings seed {meta['settings']['seed']}, episodes {seeds}")
        m = re.search(r"(\d+) frames", a["stdout"])
        if m is None or int(m.group(1)) != WamDataset(ds).num_frames:
            problems.append(f"printed frames {m.group(1) if m else '?'} != {WamDataset(ds).num_frames} on disk")
        if (ds / ".wamlab.lock").exists():
            problems.append("the lock file stayed in the finished dataset")
    log(f"concurrent collect: first rc {a['rc']}, second rc {b['rc']} "
        f"(refused after {b.get('refused_after_s')} s)" + (f", PROBLEMS {problems}" if problems else ""))
    return {"ok": not problems, "problems": problems, "second_stderr": b["stderr"].strip()[-300:]}


def check_concurrent_train(out: Path, small: bool, log=print) -> dict[str, Any]:
    import torch

    from wamlab.checkpoint import load_checkpoint

    shutil.rmtree(out, ignore_errors=True)
    steps = "6" if small else "20"

    def cmd(run: Path, seed: int) -> list[str]:
        return [*WAMLAB, "train", "bc", "--data", str(SAMPLE), "--steps", steps, "--out", str(run),
                "--set", "save_every=2", "log_every=1", "batch_size=8", "progress=false", f"seed={seed}"]

    env = _env()
    a, b = _pair(cmd(out / "run", 0), cmd(out / "run", 1), env, gap_s=1.0)
    problems = []
    if a["rc"] != 0:
        problems.append(f"the first train failed ({a['rc']}): {a['stderr'][-500:]}")
    if not _refusal_ok(b, a["pid"]):
        problems.append(f"the second train was not refused naming PID {a['pid']}: rc {b['rc']}, {b['stderr'][-500:]}")
    if not problems:  # the winner's files are its own: equal to a solo run of the same command
        solo = subprocess.run(cmd(out / "solo", 0), env=env, capture_output=True, text=True)
        if solo.returncode != 0:
            problems.append(f"the solo train failed: {solo.stderr[-500:]}")
        else:
            names = sorted(p.name for p in (out / "run" / "checkpoints").glob("step_*"))
            if names != sorted(p.name for p in (out / "solo" / "checkpoints").glob("step_*")):
                problems.append(f"checkpoints differ from a solo run: {names}")
            for n in names:
                wa = load_checkpoint(out / "run" / "checkpoints" / n)[0]
                wb = load_checkpoint(out / "solo" / "checkpoints" / n)[0]
                if not all(torch.equal(wa[k], wb[k]) for k in wa):
                    problems.append(f"{n}: weights are not the first run's")
                if ((out / "run" / "checkpoints" / n / "model.safetensors").read_bytes()
                        != (out / "solo" / "checkpoints" / n / "model.safetensors").read_bytes()):
                    problems.append(f"{n}: model.safetensors is not byte-identical to the solo run's")

            def rows(r: Path) -> list[dict]:
                return [{k: v for k, v in json.loads(line).items() if k != "samples_per_s"}
                        for line in (r / "metrics.jsonl").read_text().splitlines()]

            if rows(out / "run") != rows(out / "solo"):
                problems.append("metrics.jsonl rows are not the first run's alone")
    log(f"concurrent train: first rc {a['rc']}, second rc {b['rc']} "
        f"(refused after {b.get('refused_after_s')} s)" + (f", PROBLEMS {problems}" if problems else ""))
    return {"ok": not problems, "problems": problems, "second_stderr": b["stderr"].strip()[-300:]}


# ----------------------------------------------------------------------------------
# viewers


def _viewer_cmd(kind: str) -> tuple[list[str], str]:
    if kind == "meshcat":
        return [*WAMLAB, "view", "Pick", "--no-browser", "--max-steps", "3"], "stays up until Ctrl-C"
    return [*WAMLAB, "view", "episode", str(SAMPLE), "--serve"], "stays up until Ctrl-C"


def check_viewer(kind: str, how: str, log=print, wait_s: float = 5.0) -> dict[str, Any]:
    """Start a viewer CLI, wait until it serves, stop it with ``how``; check what is left."""
    cmd, ready_text = _viewer_cmd(kind)
    before = _listening_ports()
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    t0 = time.perf_counter()
    ready = False
    while time.perf_counter() - t0 < 180:
        line = proc.stdout.readline()
        if not line:
            break
        if ready_text in line:
            ready = True
            break
    problems: list[str] = []
    if not ready:
        proc.kill()
        _, err = proc.communicate()
        return {"ok": False, "problems": [f"the viewer did not come up: {err[-500:]}"]}
    time.sleep(0.5)
    kids = descendants(proc.pid)
    ports = _listening_ports(kids) - before
    if not ports:
        problems.append("no listening port found for the viewer's processes")
    sig = {"SIGTERM": signal.SIGTERM, "SIGHUP": signal.SIGHUP, "SIGKILL": signal.SIGKILL}[how]
    os.kill(proc.pid, sig)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        problems.append(f"the CLI did not exit within 30 s of {how}")
    deadline = time.perf_counter() + wait_s
    left, still = _alive(kids), ports & _listening_ports()
    while (left or still) and time.perf_counter() < deadline:
        time.sleep(0.1)
        left, still = _alive(kids), ports & _listening_ports()
    gone_after = round(time.perf_counter() - (deadline - wait_s), 2)
    if left:
        problems.append(f"processes {sorted(left)} outlived the CLI by {wait_s} s")
    if still:
        problems.append(f"ports {sorted(still)} still listen {wait_s} s after {how}")
    if how != "SIGKILL":
        if proc.returncode != 128 + sig:
            problems.append(f"exit status {proc.returncode}, expected {128 + sig}")
        bad = [ln for ln in (out + err).splitlines() if "ERROR" in ln or "Traceback" in ln]
        if bad:
            problems.append(f"ERROR lines on shutdown: {bad[:3]}")
    for pid in left:  # never leave them running
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    log(f"viewer {kind} {how}: {len(kids)} child process(es), ports {sorted(ports)}, all gone after "
        f"{gone_after} s" + (f", PROBLEMS {problems}" if problems else ""))
    return {"ok": not problems, "problems": problems, "children": len(kids), "ports": sorted(ports),
            "gone_after_s": gone_after}


# ----------------------------------------------------------------------------------


GROUPS = ("kill", "concurrent", "viewers")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=GROUPS + SCENARIOS, default=list(GROUPS),
                    help="groups, or kill -9 scenarios (collect train sweep figures: only those are killed)")
    ap.add_argument("--kills", type=int, default=5, help="kills per kill -9 scenario")
    ap.add_argument("--rng", type=int, default=0)
    ap.add_argument("--small", action="store_true", help="small budgets")
    ap.add_argument("--out", type=Path, default=Path("/tmp/wamlab_reliability"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    report: dict[str, Any] = {}
    t0 = time.perf_counter()
    scenarios = tuple(s for s in args.only if s in SCENARIOS)
    if "kill" in args.only or scenarios:
        report["kill"] = run_all(args.out / "kill", only=scenarios or SCENARIOS, kills=args.kills,
                                 rng_seed=args.rng, small=args.small)
    if "concurrent" in args.only:
        report["concurrent"] = {
            "collect": check_concurrent_collect(args.out / "concurrent_collect", args.small),
            "train": check_concurrent_train(args.out / "concurrent_train", args.small),
        }
    if "viewers" in args.only:
        report["viewers"] = {f"{kind} {how}": check_viewer(kind, how)
                             for kind in ("meshcat", "rerun") for how in ("SIGTERM", "SIGHUP", "SIGKILL")}
    if args.json is not None:
        from wamlab.io import save_json

        save_json(args.json, report)
    lines = ["", "reliability check summary"]
    ok = True
    if "kill" in report:
        k = report["kill"]
        for name, r in k["scenarios"].items():
            kills = sum(1 for e in r["kills"] if not e.get("finished_before_kill"))
            lines.append(f"  kill -9   {name:<10} {kills} kill(s), resumed {'identical' if r['ok'] else 'DIFFERENT'}")
        lines.append(f"  kill -9   total      {k['total_kills']} kill(s) in {len(k['scenarios'])} scenario(s): "
                     + ("ok" if k["ok"] else "FAILED"))
        ok &= bool(k["ok"])
    if "concurrent" in report:
        c = report["concurrent"]
        held = sum(r["ok"] for r in c.values())
        for name, r in c.items():
            lines.append(f"  concurrent {name:<9} second run refused, first run's output intact: "
                         + ("ok" if r["ok"] else f"FAILED {r['problems']}"))
        lines.append(f"  concurrent total      {held}/{len(c)} case(s) held")
        ok &= held == len(c)
    if "viewers" in report:
        v = report["viewers"]
        held = sum(r["ok"] for r in v.values())
        for name, r in v.items():
            lines.append(f"  viewer    {name:<16} " + ("ok" if r["ok"] else f"FAILED {r['problems']}"))
        sig = sum(1 for name in v if "SIGKILL" not in name)
        lines.append(f"  viewer    total      {held}/{len(v)} case(s) held ({sig} SIGTERM/SIGHUP, "
                     f"{len(v) - sig} kill -9)")
        ok &= held == len(v)
    lines.append(f"  {'all held' if ok else 'SOME FAILED'} in {time.perf_counter() - t0:.0f} s")
    print("\n".join(lines))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
