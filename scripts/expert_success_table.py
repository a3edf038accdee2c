"""Success table of the scripted experts: every task, N seeded episodes, default randomisation.

Usage::

    python scripts/expert_success_table.py [--episodes 40] [--tasks MovePick,BoxTransport]
        [--embodiment robot|human] [--action-mode joint|ee] [--seed0 0] [--out PATH]

Prints one row per task (successes/N, success rate, mean task progress TP, mean
steps, mean wall seconds per episode) and writes the table atomically as JSON
(``wamlab.io.save_json``), each row with the task's "position" randomisation ranges
(``TaskSpec.randomization_radii``). Seeds are ``seed0 .. seed0 + N - 1``. Cameras are not
rendered (the experts use privileged state only), so wall times are simulation +
expert time. Segment tasks are skipped unless named in ``--tasks``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from wamlab.io import save_json  # noqa: E402
from wamlab.sim.experts import make_expert, run_episode  # noqa: E402
from wamlab.sim.tasks import get_task, task_names  # noqa: E402
from wamlab.sim.world import World, WorldConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument(
        "--tasks",
        type=str,
        default="",
        help="comma-separated task names (default: all non-segment tasks)",
    )
    ap.add_argument("--embodiment", choices=("robot", "human"), default="robot")
    ap.add_argument("--action-mode", choices=("joint", "ee"), default="joint")
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None,
                    help="default figures/sim/expert_success.json (robot, joint mode); other settings get a suffix")  # fmt: skip
    args = ap.parse_args(argv)
    if args.out is None:
        suffix = "" if args.embodiment == "robot" else "_human"
        suffix += "" if args.action_mode == "joint" or args.embodiment == "human" else "_ee"
        args.out = ROOT / "figures" / "sim" / f"expert_success{suffix}.json"
    if args.episodes <= 0:
        ap.error("--episodes must be positive")
    names = [t for t in args.tasks.split(",") if t] or task_names(include_segments=False)
    for n in names:
        try:
            get_task(n)
        except ValueError as e:
            ap.error(str(e))

    rows = []
    header = f"{'task':<20} {'succ/N':>8} {'SR':>6} {'mean TP':>8} {'steps':>7} {'wall s/ep':>10}"
    print(f"embodiment={args.embodiment} action_mode={args.action_mode} episodes={args.episodes}")
    print(header)
    print("-" * len(header))
    t_all = time.perf_counter()
    for name in names:
        spec = get_task(name)
        world = World(WorldConfig(task=name, embodiment=args.embodiment, action_mode=args.action_mode,
                                  randomize=spec.randomize, cameras=("head",)))  # fmt: skip
        expert = make_expert(world)
        results = []
        for i in range(args.episodes):
            r = run_episode(world, expert, seed=args.seed0 + i)
            results.append(r)
        world.close()
        n = len(results)
        succ = sum(r.success for r in results)
        row = {
            "task": name,
            "episodes": n,
            "successes": succ,
            "success_rate": succ / n,
            "mean_progress": sum(r.progress for r in results) / n,
            "mean_steps": sum(r.steps for r in results) / n,
            "mean_wall_s": sum(r.wall_s for r in results) / n,
            "failed_seeds": [r.seed for r in results if not r.success],
            "errors": sorted({r.error for r in results if r.error}),
            "randomize": list(spec.randomize),
            "randomization_radii": spec.randomization_radii(),
            "subtasks": [st.kind for st in spec.subtasks],
        }
        rows.append(row)
        print(f"{name:<20} {succ:>4}/{n:<3} {row['success_rate']:>6.2f} {row['mean_progress']:>8.2f} "
              f"{row['mean_steps']:>7.1f} {row['mean_wall_s']:>10.2f}", flush=True)  # fmt: skip
    total = time.perf_counter() - t_all
    print(f"total wall time {total:.1f} s")
    save_json(args.out, {
        "embodiment": args.embodiment, "action_mode": args.action_mode, "episodes": args.episodes,
        "seed0": args.seed0, "total_wall_s": total, "python": sys.version.split()[0], "rows": rows,
    })  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
