"""Evaluate the benchmark's saved part records again at the current rollout settings.

    python scripts/reevaluate_bench.py figures/bench/parts/*.json

Each record's cells are rolled out again (``wamlab.studies.benchmark.reevaluate``: same
trained policies, same held-out seeds) to the cap of ``BenchmarkConfig.rollout_factor``,
with the shorter caps of ``report_factors`` read off the same rollouts, and the record is
rewritten in place (atomically) with its training fields, curves and note kept. Rows from
before records named their run folder are matched to the cached run of the same policy,
task and training wall time (exactly one must match). As a check of the re-evaluation, a
record that was measured at a cap now reported again must give the same successes there,
cell for cell; a mismatch stops the script before anything is written.

When the evaluation code itself changed (``--code-changed WHY``: a fix of how observations or
actions are mapped), the successes are expected to differ: the check is skipped, the reason
is recorded, and the records go to ``--out DIR`` (the originals stay where they are, to be
shown as the earlier measurement). ``--cells policy/task ...`` re-evaluates only those cells.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
from pathlib import Path

from wamlab.cache import MANIFEST, cache_root
from wamlab.io import load_json, save_json
from wamlab.studies.benchmark.config import KIND_RUN, ROLLOUT_FACTOR, BenchmarkConfig
from wamlab.studies.benchmark.merge import load_results
from wamlab.studies.benchmark.reevaluate import reevaluate
from wamlab.studies.benchmark.report import summary


def cached_runs(policy: str, task: str, wall_s: float) -> list[Path]:
    """Cached run folders of ``policy`` trained on ``task``'s demonstrations whose stored
    training wall time is ``wall_s``."""
    out = []
    for manifest in sorted((cache_root() / "artifacts" / KIND_RUN / policy).glob(f"*/{MANIFEST}")):
        m = json.loads(manifest.read_text())
        if f"/datasets/{task}-" in m["config"]["data"] and abs(m.get("result", {}).get("wall_s", -1) - wall_s) < 1e-6:
            out.append(manifest.parent)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("records", nargs="+", type=Path)
    ap.add_argument("--rollout-factor", type=float, default=ROLLOUT_FACTOR)
    ap.add_argument("--report-factors", type=float, nargs="*", default=list(BenchmarkConfig().report_factors))
    ap.add_argument("--code-changed", metavar="WHY", default=None,
                    help="the evaluation code changed: skip the same-successes check and record WHY")
    ap.add_argument("--out", type=Path, default=None, help="write the records here (default: in place)")
    ap.add_argument("--cells", nargs="*", default=None, metavar="POLICY/TASK", help="only these cells")
    args = ap.parse_args(argv)
    if args.code_changed and args.out is None:
        raise SystemExit("--code-changed needs --out: the records measured before the change are kept")
    rewritten = []
    for path in args.records:
        record = load_json(path)
        old = load_results(path)
        if args.cells is not None:
            keep = [r for r in old.rows if f"{r['policy']}/{r['task']}" in args.cells]
            if not keep:
                continue
            old = dataclasses.replace(old, rows=keep)
        runs = {}
        for row in old.rows:
            if row.get("status") == "ok" and not row.get("run"):
                found = cached_runs(row["policy"], row["task"], float(row["train_wall_s"]))
                if len(found) != 1:
                    raise SystemExit(f"{path}: cell {row['policy']}/{row['task']}: {len(found)} cached runs match")
                runs[f"{row['policy']}/{row['task']}"] = found[0]
        new = reevaluate(old, runs=runs, rollout_factor=args.rollout_factor,
                         report_factors=tuple(args.report_factors))
        old_factor = float(old.config["rollout_factor"])
        for before, after in zip(old.rows, new.rows):
            if before.get("status") != "ok":
                continue
            at = {float(b["factor"]): b for b in after["by_cap"]}
            if (not args.code_changed and old_factor in at
                    and (at[old_factor]["k"], at[old_factor]["cap"]) != (before["k"], before["rollout_cap"])):
                raise SystemExit(f"{path}: cell {before['policy']}/{before['task']}: {at[old_factor]['k']} successes "
                                 f"within {at[old_factor]['cap']} steps now, {before['k']} within "
                                 f"{before['rollout_cap']} when recorded")
            print(f"{path.name}: {after['policy']}/{after['task']}: {before['k']}/{before['n']} within "
                  f"{before['rollout_cap']} steps -> {after['k']}/{after['n']} within {after['rollout_cap']}")
        record["results"] = summary(new)
        record["reevaluated"] = {"date": datetime.date.today().isoformat(),
                                 "rollout_factor": args.rollout_factor, "report_factors": args.report_factors,
                                 "from_rollout_factor": old_factor}
        if args.code_changed:
            record["reevaluated"]["code_changed"] = args.code_changed
            record["reevaluated"]["from_record"] = path.name
        rewritten.append((path if args.out is None else args.out / path.name, record))
    for path, record in rewritten:  # all checks passed: write every record
        path.parent.mkdir(parents=True, exist_ok=True)
        save_json(path, record)
    return 0


if __name__ == "__main__":  # spawn workers re-import this file
    sys.exit(main())
