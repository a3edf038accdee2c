"""Saving what a notebook shows: figures as PNG (+ HTML for plotly) and numbers as JSON/CSV.

Notebooks receive ``FIGURE_DIR`` from ``wamlab figures`` and pass it here. Run any other
way (JupyterLab, nbconvert, papermill without ``FIGURE_DIR``) they fall back to
:func:`default_figure_dir`: a git-ignored scratch folder ``runs/notebooks/<notebook>/``
(``figures/_quick/<notebook>/`` for a ``QUICK`` run), never the committed ``figures/``.
Every file is written atomically, so an interrupted regeneration never leaves half a figure.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from wamlab.io import atomic_write, save_json


def _check_name(name: str) -> str:
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ValueError(f"figure name must be a plain file stem, got {name!r}")
    return name


def figure_title(fig: Any) -> str:
    """The title of a matplotlib (suptitle, else first axes title) or plotly figure, or ''."""
    if hasattr(fig, "savefig"):
        sup = getattr(fig, "_suptitle", None)
        if sup is not None and sup.get_text().strip():
            return sup.get_text().strip()
        for ax in fig.get_axes():
            if ax.get_title().strip():
                return ax.get_title().strip()
        return ""
    title = getattr(getattr(getattr(fig, "layout", None), "title", None), "text", None)
    return str(title or "").strip()


CAPTION_ATTR = "_wamlab_caption"


def set_caption(fig: Any, caption: str) -> Any:
    """Attach ``caption`` to ``fig`` and return ``fig``: the gallery caption a plotting function
    knows best, saying what the figure shows and for which embodiment, model and task (a
    figure's title is often a panel's or a legend's). :func:`save_figure` records it unless it
    is given a ``caption`` of its own."""
    if not isinstance(caption, str) or not caption.strip():
        raise ValueError(f"set_caption: caption must be a non-empty string, got {caption!r}")
    object.__setattr__(fig, CAPTION_ATTR, " ".join(caption.split()))
    return fig


def figure_caption(fig: Any) -> str:
    """The caption attached by :func:`set_caption`, else :func:`figure_title`."""
    return getattr(fig, CAPTION_ATTR, None) or figure_title(fig)


FIGURE_INDEX = "figures.json"


def _record(out: Path, name: str, files: list[Path], caption: str, timing: bool = False) -> None:
    """Add ``name`` to ``<figure_dir>/figures.json`` (files, caption and whether it plots timings;
    the gallery and ``wamlab compare-figures`` read it)."""
    index_path = out / FIGURE_INDEX
    try:
        index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    except ValueError:
        index = {}
    entry = index.get(name, {"files": []})
    entry["files"] = sorted(set(entry["files"]) | {p.name for p in files})
    entry["caption"] = caption or entry.get("caption", "")
    if timing:
        entry["timing"] = True
    else:
        entry.pop("timing", None)
    index[name] = entry
    save_json(index_path, dict(sorted(index.items())))


def save_figure(fig: Any, name: str, figure_dir: str | os.PathLike, *, dpi: int = 150,
                caption: str | None = None, timing: bool = False) -> list[Path]:
    """Save a matplotlib figure as PNG, or a plotly figure as HTML (plotly.js shared, offline).

    ``caption`` (default: the caption attached by :func:`set_caption`, else the figure's
    title) is recorded with the file names in
    ``<figure_dir>/figures.json``, which the README gallery of ``wamlab figures`` reads.
    ``timing=True`` marks a figure that plots measured wall times: its bytes change on every
    run, so ``wamlab compare-figures`` does not compare them.
    Plotly HTML gets the div id ``name`` so re-saving the same figure gives the same bytes.
    """
    _check_name(name)
    out = Path(figure_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if hasattr(fig, "savefig"):  # matplotlib
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
        path = out / f"{name}.png"
        with atomic_write(path, "wb") as f:
            f.write(buf.getvalue())
        written.append(path)
    elif hasattr(fig, "to_html"):  # plotly
        # plotly.js (~4.6 MB) is written once, beside the figure folders, and referenced
        # relatively: the HTML works offline and the repository holds one copy.
        js = _ensure_plotly_js(out.parent)
        path = out / f"{name}.html"
        with atomic_write(path, "w") as f:
            f.write(fig.to_html(include_plotlyjs=os.path.relpath(js, out), full_html=True,
                                div_id=name))
        written.append(path)
    else:
        raise TypeError(f"save_figure({name!r}): expected a matplotlib or plotly figure, got {type(fig)}")
    _record(out, name, written, figure_caption(fig) if caption is None else caption, timing)
    return written


PLOTLY_JS = "plotly.min.js"


def _ensure_plotly_js(folder: Path) -> Path:
    """Write plotly's bundled JavaScript to ``folder/plotly.min.js`` if missing or stale."""
    from plotly.offline import get_plotlyjs  # lazy: plotly only when a plotly figure is saved

    path = folder / PLOTLY_JS
    source = get_plotlyjs()
    if not path.exists() or path.stat().st_size != len(source.encode()):
        with atomic_write(path, "w") as f:
            f.write(source)
    return path


def _finite_or_null(v: Any) -> Any:
    """NaN / inf floats become None (JSON null; an empty CSV cell): strict JSON has no NaN."""
    if isinstance(v, float) or (getattr(getattr(v, "dtype", None), "kind", "") == "f"
                                and getattr(v, "ndim", 1) == 0):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, Mapping):
        return {k: _finite_or_null(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite_or_null(x) for x in v]
    return v


def save_numbers(
    data: Mapping[str, Any] | Sequence[Mapping[str, Any]], name: str, figure_dir: str | os.PathLike
) -> Path:
    """Save the numbers behind a figure: a mapping as JSON, a list of rows as CSV (and JSON).

    Non-finite floats are written as null (JSON) / an empty cell (CSV)."""
    _check_name(name)
    out = Path(figure_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = _finite_or_null(data)
    if isinstance(data, Mapping):
        path = out / f"{name}.json"
        save_json(path, dict(data))
        return path
    rows = list(data)
    if not rows:
        raise ValueError(f"save_numbers({name!r}): no rows")
    fields = list(dict.fromkeys(k for row in rows for k in row))
    path = out / f"{name}.csv"
    with atomic_write(path, "w") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    save_json(out / f"{name}.json", {"rows": rows})
    return path


SCRATCH_DIR = Path("runs") / "notebooks"  # notebooks run outside `wamlab figures`
QUICK_DIR = Path("figures") / "_quick"  # QUICK runs (git-ignored, like `wamlab figures --quick`)


def repository_root(start: str | os.PathLike | None = None) -> Path:
    """The wamlab checkout: the first of ``start`` (default: the working directory) and its
    parents that holds ``pyproject.toml`` and ``notebooks/``; else the checkout this package
    was installed from (editable install); else ``start`` itself."""
    here = Path.cwd() if start is None else Path(start)
    here = here.resolve()
    for folder in (here, *here.parents):
        if (folder / "pyproject.toml").is_file() and (folder / "notebooks").is_dir():
            return folder
    source = Path(__file__).resolve().parents[2]
    if (source / "pyproject.toml").is_file() and (source / "notebooks").is_dir():
        return source
    return here


def default_figure_dir(notebook_stem: str, quick: bool | None = None, *,
                       root: str | os.PathLike | None = None) -> Path:
    """Where a notebook run outside ``wamlab figures`` (no ``FIGURE_DIR``) saves its files.

    ``runs/notebooks/<stem>/`` under the repository root (:func:`repository_root`), a
    git-ignored scratch folder, so JupyterLab, nbconvert or papermill runs never overwrite
    the committed ``figures/``; ``figures/_quick/<stem>/`` when ``quick`` (also git-ignored,
    where ``wamlab figures --quick`` writes). ``quick=None`` reads the notebook's ``QUICK``
    parameter: the global ``QUICK`` of the calling namespace (the notebook's, where the
    parameters cell and papermill's ``-p QUICK 1`` set it), False if it has none.
    """
    _check_name(notebook_stem)
    if quick is None:
        quick = bool(sys._getframe(1).f_globals.get("QUICK", False))
    base = repository_root(root)
    return base / (QUICK_DIR if quick else SCRATCH_DIR) / notebook_stem
