"""wamlab figures: environment of the kernels (quick encoder preset, --fresh), the README
gallery built from executed notebooks, partial-run index merging and number comparison."""

import json
import os

import matplotlib
import nbformat
import pytest

matplotlib.use("Agg")

from wamlab import figures  # noqa: E402


def _notebook(cells, finding="## Finding\nours 0.5 vs paper 0.6"):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell("# 99 · A study title\nintro")]
    nb.cells.append(nbformat.v4.new_code_cell("QUICK = False\nSEED = 0\nFIGURE_DIR = None",
                                              metadata={"tags": ["parameters"]}))
    nb.cells += [nbformat.v4.new_code_cell(c) for c in cells]
    nb.cells.append(nbformat.v4.new_markdown_cell(finding))
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


ENV_CELL = """import os, json
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from wamlab.viz.save import save_figure, save_numbers
fig, ax = plt.subplots(); ax.plot([0, 1], [SEED, 1]); ax.set_title("the measured curve")
save_figure(fig, "curve", FIGURE_DIR)
save_numbers({"preset": os.environ.get("WAMLAB_ENCODER_PRESET"),
              "fresh_since": os.environ.get("WAMLAB_FRESH_SINCE"), "value": 0.25 + SEED,
              "wall_s": __import__("time").perf_counter()}, "numbers", FIGURE_DIR)
"""


def test_quick_and_fresh_environment_gallery_and_index(tmp_path, monkeypatch):
    monkeypatch.delenv("WAMLAB_ENCODER_PRESET", raising=False)
    monkeypatch.delenv("WAMLAB_FRESH_SINCE", raising=False)
    nb_dir, out = tmp_path / "nb", tmp_path / "fig"
    nb_dir.mkdir()
    nbformat.write(_notebook([ENV_CELL]), nb_dir / "01_a.ipynb")
    nbformat.write(_notebook([ENV_CELL], finding="## Finding\nsecond"), nb_dir / "02_b.ipynb")

    assert figures.run(quick=True, notebooks_dir=nb_dir, figures_dir=out) == 0
    q = json.loads((out / "_quick" / "01_a" / "numbers.json").read_text())
    assert q["preset"] == "test" and q["fresh_since"] is None
    assert "WAMLAB_ENCODER_PRESET" not in os.environ  # restored after the run
    assert not (out / "_quick" / "README.md").exists()  # quick runs write no gallery

    assert figures.run(notebooks_dir=nb_dir, figures_dir=out, fresh=True, seed=1) == 0
    f = json.loads((out / "01_a" / "numbers.json").read_text())
    assert f["preset"] is None and float(f["fresh_since"]) > 0
    assert "WAMLAB_FRESH_SINCE" not in os.environ
    gallery = (out / "README.md").read_text()
    assert "## 01_a" in gallery and "## 02_b" in gallery
    assert "![the measured curve](01_a/curve.png)" in gallery
    assert "> ours 0.5 vs paper 0.6" in gallery and "> second" in gallery
    assert "wamlab figures --only 01_a" in gallery
    assert "A study title" in gallery

    # a partial run keeps the other notebook's row in index.json
    assert figures.run(notebooks_dir=nb_dir, figures_dir=out, only=["02_b"], seed=1) == 0
    names = [r["name"] for r in json.loads((out / "index.json").read_text())["notebooks"]]
    assert names == ["01_a", "02_b"]


def test_a_rerun_leaves_no_stale_figure_and_a_failed_one_keeps_the_last_outputs(tmp_path):
    nb_dir, out = tmp_path / "nb", tmp_path / "fig"
    nb_dir.mkdir()
    both = ENV_CELL + 'fig2, _ = plt.subplots(); save_figure(fig2, "old_figure", FIGURE_DIR)\n'
    nbformat.write(_notebook([both]), nb_dir / "01_a.ipynb")
    assert figures.run(notebooks_dir=nb_dir, figures_dir=out) == 0
    assert (out / "01_a" / "old_figure.png").is_file()

    nbformat.write(_notebook([ENV_CELL]), nb_dir / "01_a.ipynb")  # the notebook no longer draws it
    assert figures.run(notebooks_dir=nb_dir, figures_dir=out) == 0
    assert (out / "01_a" / "curve.png").is_file() and not (out / "01_a" / "old_figure.png").exists()
    assert "old_figure" not in json.loads((out / "01_a" / "figures.json").read_text())
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
    kept = sorted(p.name for p in (out / "01_a").iterdir())

    nbformat.write(_notebook([ENV_CELL + "raise RuntimeError('boom')"]), nb_dir / "01_a.ipynb")
    assert figures.run(notebooks_dir=nb_dir, figures_dir=out) != 0
    assert sorted(p.name for p in (out / "01_a").iterdir()) == kept  # the last complete outputs
    assert (out / ".01_a.failed" / ".01_a.partial.ipynb").is_file()  # where the failed run stopped


def test_compare_numbers_ignores_timings_and_finds_changes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d, val, wall in ((a, 0.5, 1.0), (b, 0.5, 2.0)):
        d.mkdir()
        (d / "r.json").write_text(json.dumps({"sr": val, "wall_s": wall, "latency_ms": wall,
                                              "rows": [{"x": 1, "time": wall}]}))
        (d / "t.csv").write_text(f"k,v,elapsed\n1,{val},{wall}\n")
    assert figures.compare_numbers(a, b) == []
    (b / "r.json").write_text(json.dumps({"sr": 0.75, "wall_s": 3.0, "latency_ms": 1.0,
                                          "rows": [{"x": 1, "time": 9}]}))
    diffs = figures.compare_numbers(a, b)
    assert diffs == ["r.json.sr: 0.5 != 0.75"]
    (b / "t.csv").write_text("k,v,elapsed\n1,0.5\n")
    (b / "extra.json").write_text("{\"n\": 1}")
    diffs = figures.compare_numbers(a, b)
    assert any("only in" in d and "extra.json.n" in d for d in diffs)


def test_compare_numbers_rtol_forgives_last_bits_only(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d, val in ((a, "3.0354170161332585"), (b, "3.035417016133407")):
        d.mkdir()
        (d / "t.csv").write_text(f"k,v\n1,{val}\n")
    assert figures.compare_numbers(a, b) == ["t.csv[0].v: '3.0354170161332585' != '3.035417016133407'"]
    assert figures.compare_numbers(a, b, rtol=1e-9) == []
    (b / "t.csv").write_text("k,v\n1,3.0364\n")
    assert len(figures.compare_numbers(a, b, rtol=1e-9)) == 1


def test_compare_numbers_maps_only_absolute_run_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for run in ("figures", "copy"):
        d = tmp_path / run / "01_x"
        d.mkdir(parents=True)
        (d / "n.json").write_text(json.dumps({"rrd": str(d.resolve() / "x.rrd"),
                                              "command": "make --out figures/baselines"}))
    # the run folders' absolute paths are equal up to the folder; a relative "figures/..." in a
    # string is data, not a path into the run, and must not be rewritten in one run only
    assert figures.compare_numbers("figures", "copy") == []


def test_save_numbers_writes_non_finite_as_null(tmp_path):
    import numpy as np

    from wamlab.viz.save import save_numbers

    save_numbers({"a": float("nan"), "b": [1.5, np.float32("inf")], "c": np.int64(3)}, "n", tmp_path)
    assert json.loads((tmp_path / "n.json").read_text()) == {"a": None, "b": [1.5, None], "c": 3}
    save_numbers([{"a": float("nan"), "b": 2}], "r", tmp_path)
    assert (tmp_path / "r.csv").read_text().splitlines() == ["a,b", ",2"]


CACHE_CELL = """import subprocess, sys
from wamlab import cache
from wamlab.studies.findings import Claim, holds, report
# one artifact built in a child process (like a study's pool worker), one in the kernel itself
child = "from wamlab.cache import cached; cached('test/child', {'a': 1}, lambda w: None)"
subprocess.run([sys.executable, "-c", child], check=True)
cache.cached("test/kernel", {"b": 2}, lambda w: None)
print(cache.report())
report([Claim("value", 0.25, 0.5, holds(0.25 < 0.5), "Table 9")], FIGURE_DIR)
"""


def test_cache_hits_of_worker_processes_are_counted_and_finding_table_reaches_gallery(tmp_path, monkeypatch):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("WAMLAB_FRESH_SINCE", raising=False)
    nb_dir, out = tmp_path / "nb", tmp_path / "fig"
    nb_dir.mkdir()
    nbformat.write(_notebook([CACHE_CELL]), nb_dir / "01_c.ipynb")

    assert figures.run(notebooks_dir=nb_dir, figures_dir=out) == 0
    row = json.loads((out / "index.json").read_text())["notebooks"][0]
    assert row["cache"]["hits"] == 0 and row["cache"]["built"] == 2  # the child's build counted too
    nb = nbformat.read(out / "01_c" / "01_c.ipynb", as_version=4)
    printed = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "cache: 0 hit(s), 2 miss(es)" in printed and "test/child/" in printed
    gallery = (out / "README.md").read_text()
    assert "| value | 0.25 | 0.5 | Table 9 | agrees |" in gallery
    assert "| 0 / 2 |" in gallery  # reused / built column of the overview table

    assert figures.run(notebooks_dir=nb_dir, figures_dir=out) == 0  # second run: both reused
    row = json.loads((out / "index.json").read_text())["notebooks"][0]
    assert row["cache"]["hits"] == 2 and row["cache"]["built"] == 0
    assert "WAMLAB_CACHE_EVENTS" not in os.environ


def test_compare_figures_cli(tmp_path, capsys):
    from wamlab.cli import main

    a, b = tmp_path / "a" / "01_x", tmp_path / "b" / "01_x"
    for d in (a, b):
        d.mkdir(parents=True)
        (d / "plot.png").write_bytes(b"same")
        (d / "latency_ms.png").write_bytes(os.urandom(8))  # a timing plot: ignored
        (d / "numbers.json").write_text(json.dumps({"sr": 0.5, "wall_s": float(len(str(d)))}))
    assert main(["compare-figures", str(a.parent), str(b.parent)]) == 0
    assert "0 number(s) and 0 figure file(s) differ" in capsys.readouterr().out
    (b / "plot.png").write_bytes(b"other")
    (b / "numbers.json").write_text(json.dumps({"sr": 0.25, "wall_s": 1.0}))
    assert main(["compare-figures", str(a.parent), str(b.parent)]) == 1
    out = capsys.readouterr().out
    assert "01_x/numbers.json.sr: 0.5 != 0.25" in out and "01_x/plot.png: bytes differ" in out
    assert main(["compare-figures", str(a.parent), str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_compare_files_skips_timing_plots_and_recordings(tmp_path):
    import matplotlib.pyplot as plt

    from wamlab.viz.save import save_figure

    for run, t in (("a", [1.0, 2.0]), ("b", [1.5, 2.5])):  # two runs measured different timings
        d = tmp_path / run / "04_x"
        fig, ax = plt.subplots()
        ax.plot(t)
        save_figure(fig, "encoder_scaling", d, timing=True)
        fig, ax = plt.subplots()
        ax.plot([0.0, 1.0])
        save_figure(fig, "heatmap", d)
        plt.close("all")
        (d / "rollout.rrd").write_bytes(os.urandom(16))
    assert json.loads((tmp_path / "a" / "04_x" / "figures.json").read_text())["encoder_scaling"]["timing"]
    assert figures.compare_files(tmp_path / "a", tmp_path / "b") == []
    fig, ax = plt.subplots()
    ax.plot([1.0, 0.0])
    save_figure(fig, "heatmap", tmp_path / "b" / "04_x")
    assert figures.compare_files(tmp_path / "a", tmp_path / "b") == ["04_x/heatmap.png: bytes differ"]


def test_executed_notebooks_carry_no_random_ids_or_addresses(tmp_path):
    nb_dir, out = tmp_path / "nb", tmp_path / "fig"
    nb_dir.mkdir()
    nbformat.write(_notebook(["object()"]), nb_dir / "01_d.ipynb")
    copies = []
    for run in ("a", "b"):
        assert figures.run(notebooks_dir=nb_dir, figures_dir=out / run) == 0
        copies.append(nbformat.read(out / run / "01_d" / "01_d.ipynb", as_version=4))
    for nb in copies:
        injected = [c for c in nb.cells if "injected-parameters" in c.metadata.get("tags", [])]
        assert [c.id for c in injected] == ["injected-parameters"]
        shown = [o["data"]["text/plain"] for c in nb.cells if c.cell_type == "code"
                 for o in c.get("outputs", []) if "data" in o]
        assert shown == ["<object at 0x...>"]
    assert [c.id for c in copies[0].cells] == [c.id for c in copies[1].cells]


def test_notebooks_run_on_their_own_kernel_else_this_interpreter_and_say_so(tmp_path, capsys):
    """The project's notebooks name the `wamlab` kernel (installed by `make venv`); a notebook whose
    kernel is missing runs on ipykernel's native kernel (this interpreter), with a note."""
    import sys
    from pathlib import Path

    from jupyter_client.kernelspec import NATIVE_KERNEL_NAME, KernelSpecManager

    installed = set(KernelSpecManager().find_kernel_specs())
    repo = Path(__file__).resolve().parents[1]
    for path in sorted((repo / "notebooks").glob("*.ipynb")):
        want = (figures.KERNEL, None) if figures.KERNEL in installed else (NATIVE_KERNEL_NAME,)
        assert figures.notebook_kernel(path)[:len(want)] == want, path.name
    nb_dir = tmp_path / "nb"
    nb_dir.mkdir()
    missing = _notebook(["print('ran')"])
    missing.metadata["kernelspec"] = {"name": "zz_no_such_kernel", "display_name": "gone", "language": "python"}
    nbformat.write(missing, nb_dir / "01_missing.ipynb")
    kernel, note = figures.notebook_kernel(nb_dir / "01_missing.ipynb")
    assert kernel == NATIVE_KERNEL_NAME and "'zz_no_such_kernel' is not installed" in note and sys.executable in note
    if figures.KERNEL in installed:
        own = _notebook(["print('ran')"])
        own.metadata["kernelspec"] = {"name": figures.KERNEL, "display_name": "wamlab (.venv)", "language": "python"}
        nbformat.write(own, nb_dir / "02_own.ipynb")
    assert figures.run(notebooks_dir=nb_dir, figures_dir=tmp_path / "fig", progress=False) == 0
    assert "note: 01_missing.ipynb: its kernel 'zz_no_such_kernel' is not installed" in capsys.readouterr().out
    rows = {r["name"]: r for r in json.loads((tmp_path / "fig" / "index.json").read_text())["notebooks"]}
    assert rows["01_missing"]["kernel"] == NATIVE_KERNEL_NAME
    if figures.KERNEL in installed:
        assert rows["02_own"]["kernel"] == figures.KERNEL
        ran = nbformat.read(tmp_path / "fig" / "02_own" / "02_own.ipynb", as_version=4)
        assert ran.metadata["kernelspec"]["name"] == figures.KERNEL


def test_executed_copies_keep_their_relative_links_and_anchors_match_headings(tmp_path):
    src, copy = tmp_path / "notebooks", tmp_path / "figures" / "01_x"
    md = ("[copy](../figures/01_x/01_x.ipynb), [folder](../figures/01_x/), [gallery](../figures/README.md#01_x), "
          "[paper](../papers/p.md), [web](https://example.org/a), [here](#finding)")
    assert figures.rebase_links(md, src, copy) == (
        "[copy](01_x.ipynb), [folder](./), [gallery](../README.md#01_x), [paper](../../papers/p.md), "
        "[web](https://example.org/a), [here](#finding)")
    assert figures.heading_anchor("00_tour") == "00_tour"  # GitHub keeps underscores
    assert figures.heading_anchor(" Not produced yet ") == "not-produced-yet"


def test_gallery_captions_name_committed_figures_and_win_over_titles(tmp_path):
    """Every GALLERY_CAPTIONS entry names a figure its notebook records; the gallery shows the
    entry rather than the recorded title (a legend fragment such as 'overview')."""
    from pathlib import Path

    repo_figures = Path(__file__).resolve().parents[1] / "figures"
    for stem, entries in figures.GALLERY_CAPTIONS.items():
        recorded = json.loads((repo_figures / stem / "figures.json").read_text())
        assert set(entries) <= set(recorded), (stem, set(entries) - set(recorded))
        assert all(len(c) > 60 for c in entries.values()), stem
    out = tmp_path / "00_tour"
    out.mkdir()
    nbformat.write(_notebook([]), out / "00_tour.ipynb")
    (out / "world_cameras.png").write_bytes(b"png")
    (out / "figures.json").write_text(json.dumps({"world_cameras": {"files": ["world_cameras.png"],
                                                                    "caption": "overview"}}))
    gallery = figures.write_gallery(tmp_path).read_text()
    want = figures.GALLERY_CAPTIONS["00_tour"]["world_cameras"]
    assert f"*{want}*" in gallery and "*overview*" not in gallery
    assert "[`00_tour`](#00_tour)" in gallery


def test_committed_gallery_captions_say_what_each_figure_shows():
    """figures/README.md: no legend-fragment captions, one caption per sample-frame figure (robot and
    human told apart), a section per executed notebook (08 included), table links to headings."""
    import re
    from pathlib import Path

    repo_figures = Path(__file__).resolve().parents[1] / "figures"
    text = (repo_figures / "README.md").read_text()
    shown = re.findall(r"^!\[(.*)\]\(([^)]+\.png)\)$", text, re.M)  # (caption, file) per image
    caps, by_file = {c for c, _ in shown}, {f: c for c, f in shown}
    assert shown
    for fragment in ("overview", "eight_gaussians", "gray: two data samples (floor)", "head view (t=0)"):
        assert fragment not in caps, fragment
    robot, human = by_file["00_tour/sample_frames_robot.png"], by_file["00_tour/sample_frames_human.png"]
    assert robot != human and "robot embodiment" in robot and "human embodiment" in human
    assert "PutInBowl" in robot and "PutInBowl" in human
    executed = sorted(p.name for p in repo_figures.iterdir() if (p / f"{p.name}.ipynb").is_file())
    assert "08_policy_benchmark" in executed
    headings = {figures.heading_anchor(h) for h in re.findall(r"^## (.+)$", text, re.M)}
    for stem in executed:
        assert f"## {stem}" in text and f"[`{stem}`](#{stem})" in text and stem in headings


def test_param_values_are_json_else_strings_and_the_reserved_ones_are_refused():
    from wamlab.errors import ConfigError
    from wamlab.figures import parse_params

    got = parse_params(['RESULTS=["a.json", "b.json"]', "N=3", "FLAG=true", "NAME=PushToMark", "EMPTY="])
    assert got == {"RESULTS": ["a.json", "b.json"], "N": 3, "FLAG": True, "NAME": "PushToMark", "EMPTY": ""}
    for bad, why in (("QUICK=1", "set by wamlab figures itself"), ("no-equals", "NAME=VALUE"),
                     ("1X=2", "NAME=VALUE")):
        with pytest.raises(ConfigError, match=why):
            parse_params([bad])


def test_params_need_the_notebooks_they_are_for(tmp_path):
    from wamlab.errors import ConfigError
    from wamlab.figures import run

    with pytest.raises(ConfigError, match="name them with --only"):
        run(params={"TASKS": ["PushToMark"]}, notebooks_dir=tmp_path, figures_dir=tmp_path / "out")
