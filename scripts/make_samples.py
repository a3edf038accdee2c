"""Regenerate the shipped sample datasets in ``data_samples/`` (``make samples``).

Usage::

    python scripts/make_samples.py [--only PutInBowl-robot ...] [--out data_samples] [--workers 1]

Each sample is deleted and collected again with the settings of
``wamlab.data.samples.SAMPLES``; the result is deterministic, so an unchanged library
reproduces the committed bytes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    from wamlab.data.collect import dataset_size
    from wamlab.data.samples import SAMPLES, make_samples, samples_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=sorted(SAMPLES), default=None)
    ap.add_argument("--out", type=Path, default=samples_dir())
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    make_samples(args.out, args.only, workers=args.workers)
    print(f"data samples: {dataset_size(args.out) / 1e6:.2f} MB in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
