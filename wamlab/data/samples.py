"""The small datasets shipped in ``data_samples/`` (tests and the tour use them).

``make samples`` (``scripts/make_samples.py``) regenerates every sample with
:func:`wamlab.data.collect.collect` from the settings in :data:`SAMPLES`; the output is
deterministic (same bytes for the same code and library versions), and each sample's
``meta/collection.json`` records the settings it was made with. They are successful
scripted-expert episodes (``only_success``) at 64 x 64.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from wamlab.data.collect import CollectConfig, collect, dataset_size
from wamlab.io import atomic_write

__all__ = ["SAMPLES", "make_samples", "sample_config", "sample_path", "samples_dir"]

SAMPLES: dict[str, dict[str, Any]] = {
    # robot tabletop pick-and-place with depth and head-camera point tracks (FLOMO-style)
    "PutInBowl-robot": {"task": "PutInBowl", "episodes": 2, "depth": True, "tracks": True,
                        "track_grid": 16, "only_success": True},
    # the same task performed by the human body: video + motion, no robot actions
    "PutInBowl-human": {"task": "PutInBowl", "episodes": 1, "embodiment": "human",
                        "tracks": True, "track_grid": 16, "only_success": True},
    # a second robot task, plain (three RGB cameras, state, actions, motion)
    "PushToMark-robot": {"task": "PushToMark", "episodes": 1, "only_success": True},
}


def samples_dir() -> Path:
    """``data_samples/`` of the repository this package is installed from."""
    return Path(__file__).resolve().parents[2] / "data_samples"


def sample_path(name: str) -> Path:
    """The folder of shipped sample ``name`` (FileNotFoundError naming the fix if absent)."""
    if name not in SAMPLES:
        raise ValueError(f"unknown sample {name!r}; have: {sorted(SAMPLES)}")
    path = samples_dir() / name
    if not (path / "meta/info.json").is_file():
        raise FileNotFoundError(f"sample {name!r} is missing at {path}; run `make samples`")
    return path


def sample_config(name: str) -> CollectConfig:
    return CollectConfig(**SAMPLES[name])


def make_samples(out: str | os.PathLike | None = None, names: list[str] | None = None, *,
                 workers: int = 1, progress: bool = True, log=print) -> dict[str, int]:
    """Regenerate the samples (all, or ``names``) under ``out``; returns their sizes in bytes."""
    out = Path(out) if out is not None else samples_dir()
    sizes = {}
    for name in names or list(SAMPLES):
        cfg = sample_config(name)
        root = out / name
        if root.exists():
            shutil.rmtree(root)
        res = collect(cfg, root, workers=workers, progress=progress)
        sizes[name] = dataset_size(root)
        log(f"{name}: {res.episodes} episodes, {res.frames} frames, {sizes[name] / 1e6:.2f} MB")
    _write_readme(out)
    return sizes


def _write_readme(out: Path) -> None:
    lines = ["# data_samples", "",
             "Small datasets (LeRobot v3 layout) for tests and `notebooks/00_tour.ipynb`, made by",
             "`make samples` (`scripts/make_samples.py`, settings in `wamlab/data/samples.py`).",
             "Do not edit by hand: regenerate. Each folder's `meta/collection.json` records how it",
             "was collected (`wamlab.data.collect`).", "",
             "| sample | task | embodiment | episodes | frames | extras |", "|---|---|---|---|---|---|"]
    for name in SAMPLES:
        path = out / name / "meta/collection.json"
        if not path.is_file():
            continue
        meta = json.loads(path.read_text())
        s = meta["settings"]
        extras = ", ".join(x for x, on in (("depth", s["depth"]), (f"tracks {s['track_grid']}x{s['track_grid']}",
                                                                     s["tracks"])) if on) or "-"
        lines.append(f"| `{name}` | {s['task']} | {s['embodiment']} | {meta['summary']['episodes']} | "
                     f"{meta['summary']['frames']} | {extras} |")
    with atomic_write(out / "README.md", "w") as f:
        f.write("\n".join(lines) + "\n")
