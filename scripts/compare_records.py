"""Benchmark cells measured twice, side by side: the same trained policies before and after a
change (another budget, another evaluation rule).

    python scripts/compare_records.py --after NEW.json ... --before OLD.json ... --out FILE.json

Every cell present in both sets is listed at the shorter of the two records' headline caps
(``benchmark.compare_budgets``) with both Wilson 95 % intervals and the comparison of the
intervals (``wamlab.studies.findings.compare_intervals``: above, below, or within noise), in
ladder order. The JSON is written atomically.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from wamlab.io import save_json
from wamlab.studies import benchmark
from wamlab.studies.benchmark.merge import merge_files
from wamlab.studies.findings import compare_intervals


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--after", nargs="+", type=Path, required=True, help="records after the change")
    ap.add_argument("--before", nargs="+", type=Path, required=True, help="records before it")
    ap.add_argument("--note", default="", help="what changed, kept in the output")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    after, before = merge_files(args.after), merge_files(args.before)
    rows = []
    for row in benchmark.compare_budgets(after, before):
        verdict = compare_intervals((row["ci_lo"], row["ci_hi"]), (row["earlier_ci_lo"], row["earlier_ci_hi"]))
        rows.append({**row, "after_vs_before": verdict})
        print(f"{row['policy']}/{row['task']}: {row['earlier_k']}/{row['earlier_n']} -> {row['k']}/{row['n']} "
              f"(cap {row['cap']}): {verdict}")
    save_json(args.out, {"note": args.note, "after": [p.name for p in args.after],
                         "before": [p.name for p in args.before], "cells": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
