"""Notebooks run outside ``wamlab figures`` write to a scratch folder, open on the project's
kernel unmodified, link their executed copies, and the library's progress bars are
notebook-aware."""

import json
import re
import shutil
import subprocess
from pathlib import Path

import nbformat
import pytest

from wamlab.viz import save

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
KERNEL = "wamlab"


def _ignored(path: Path) -> bool:
    done = subprocess.run(["git", "check-ignore", "-q", str(path)], cwd=REPO)
    return done.returncode == 0


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_opens_on_the_wamlab_kernel_with_language_info(path):
    meta = json.loads(path.read_text())["metadata"]
    assert meta["kernelspec"] == {"display_name": "wamlab (.venv)", "language": "python", "name": KERNEL}
    info = meta["language_info"]
    assert info["name"] == "python" and info["file_extension"] == ".py" and info["version"]


LINK = re.compile(r"\]\(([^)\s]+)\)")


def _heading_anchors(md: Path) -> set[str]:
    from wamlab.figures import heading_anchor

    return {heading_anchor(ln.lstrip("#")) for ln in md.read_text().splitlines() if ln.startswith("#")}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_first_cell_links_the_executed_copy_and_its_figures(path):
    """The committed notebooks carry no outputs; their first markdown cell links the copy
    `wamlab figures` executed and its figure folder, paths that exist in the repository."""
    nb = nbformat.read(str(path), as_version=4)
    first = next(c for c in nb.cells if c.cell_type == "markdown")
    targets = [t for t in LINK.findall(first.source) if not re.match(r"[A-Za-z][\w+.-]*:", t)]
    resolved = {}
    for t in targets:
        file, _, anchor = t.partition("#")
        where = (path.parent / file).resolve()
        assert where.exists(), f"{path.name}: first cell links {t}, which does not exist"
        assert REPO in where.parents and not _ignored(where), f"{path.name}: {t} is not in the repository"
        if anchor and where.suffix == ".md":
            assert anchor in _heading_anchors(where), f"{path.name}: {where.name} has no heading #{anchor}"
        resolved[where] = t
    executed = REPO / "figures" / path.stem / f"{path.stem}.ipynb"
    assert executed in resolved, f"{path.name}: the first cell does not link {executed.relative_to(REPO)}"
    assert executed.parent in resolved, f"{path.name}: the first cell does not link figures/{path.stem}/"
    assert not any(c.get("outputs") for c in nb.cells if c.cell_type == "code")  # outputs live in the copy


def _setup_lines(path: Path) -> tuple[str, str]:
    """The notebook's parameters cell and its ``FIGURE_DIR = ... default_figure_dir(...)`` line."""
    nb = nbformat.read(str(path), as_version=4)
    params = next(c.source for c in nb.cells if "parameters" in c.metadata.get("tags", []))
    line = next(ln for c in nb.cells if c.cell_type == "code" for ln in c.source.splitlines()
                if re.match(r"\s*FIGURE_DIR\s*=.*default_figure_dir\(", ln))
    return params, line.strip()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
@pytest.mark.parametrize("where", ["root", "notebooks"])
def test_notebook_setup_without_figure_dir_resolves_to_scratch(path, where, monkeypatch):
    monkeypatch.chdir(REPO if where == "root" else REPO / "notebooks")
    params, line = _setup_lines(path)
    prelude = "from pathlib import Path\nfrom wamlab.viz.save import default_figure_dir\n"
    plain: dict = {}
    exec(prelude + params + "\n" + line, plain)
    assert Path(plain["FIGURE_DIR"]) == REPO / "runs" / "notebooks" / path.stem
    quick: dict = {}
    exec(prelude + params + "\nQUICK = 1\n" + line, quick)  # papermill -p QUICK 1
    assert Path(quick["FIGURE_DIR"]) == REPO / "figures" / "_quick" / path.stem
    for ns in (plain, quick):
        assert _ignored(Path(ns["FIGURE_DIR"]) / "finding.md")


def test_default_figure_dir_arguments(tmp_path):
    (tmp_path / "pyproject.toml").write_text("")
    (tmp_path / "notebooks").mkdir()
    assert save.default_figure_dir("x", False, root=tmp_path / "notebooks") == tmp_path / "runs" / "notebooks" / "x"
    assert save.default_figure_dir("x", True, root=tmp_path) == tmp_path / "figures" / "_quick" / "x"
    QUICK = True  # noqa: F841 - a local is not the notebook's global parameter
    assert save.default_figure_dir("x", root=tmp_path) == tmp_path / "runs" / "notebooks" / "x"
    with pytest.raises(ValueError):
        save.default_figure_dir("../x")


def _has_kernel(name: str) -> bool:
    from jupyter_client.kernelspec import KernelSpecManager

    return name in KernelSpecManager().find_kernel_specs()


@pytest.mark.skipif(not _has_kernel(KERNEL), reason="the wamlab kernel is not installed (make venv)")
def test_papermill_without_figure_dir_leaves_figures_clean(tmp_path):
    import papermill

    stem = "zz_scratch_probe"
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": KERNEL, "display_name": "wamlab (.venv)", "language": "python"}
    nb.cells = [
        nbformat.v4.new_code_cell("QUICK = False\nSEED = 0\nFIGURE_DIR = None", metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell("from wamlab.viz.save import default_figure_dir, save_numbers\n"
                                  f"FIGURE_DIR = FIGURE_DIR or default_figure_dir({stem!r})\n"
                                  "save_numbers({'seed': SEED}, 'numbers', FIGURE_DIR)"),
    ]
    src = tmp_path / f"{stem}.ipynb"
    nbformat.write(nb, str(src))
    before = subprocess.run(["git", "status", "--porcelain", "--", "figures"], cwd=REPO,
                            capture_output=True, text=True).stdout
    scratch = REPO / "runs" / "notebooks" / stem
    try:
        papermill.execute_notebook(str(src), str(tmp_path / "out.ipynb"), cwd=str(REPO / "notebooks"),
                                   progress_bar=False)
        assert json.loads((scratch / "numbers.json").read_text()) == {"seed": 0}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    after = subprocess.run(["git", "status", "--porcelain", "--", "figures"], cwd=REPO,
                           capture_output=True, text=True).stdout
    assert after == before
    assert not (REPO / "figures" / stem).exists()


def test_library_progress_bars_are_notebook_aware():
    """Long cells show tqdm bars as notebook widgets: the library imports ``tqdm.auto``."""
    plain = [str(p.relative_to(REPO)) for p in (REPO / "wamlab").rglob("*.py")
             if re.search(r"^\s*(from tqdm import|import tqdm\b|from tqdm\.std import)", p.read_text(), re.M)]
    assert plain == []
