import json
import subprocess
import sys

import nbformat
import pytest

from wamlab import cli, figures, keys
from wamlab.viz.save import save_figure, save_numbers


def test_help_lists_implemented_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in ("figures", "bench", "info"):
        assert name in out


def test_console_script_runs_from_the_venv():
    proc = subprocess.run([sys.executable, "-m", "wamlab.cli", "info"], capture_output=True, text=True, check=True)
    assert "torch" in proc.stdout and "mujoco" in proc.stdout


def test_unknown_only_names_the_missing_notebook(tmp_path, capsys):
    nb_dir = tmp_path / "nb"
    nb_dir.mkdir()
    nbformat.write(nbformat.v4.new_notebook(), nb_dir / "00_tour.ipynb")
    rc = cli.main(["figures", "--notebooks", str(nb_dir), "--out", str(tmp_path / "f"), "--only", "99_nope"])
    assert rc == 2
    assert "99_nope" in capsys.readouterr().err


def _notebook(cells):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("QUICK = False\nSEED = 0\nFIGURE_DIR = None", metadata={"tags": ["parameters"]})]
    nb.cells += [nbformat.v4.new_code_cell(c) for c in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


def test_figures_runs_notebooks_reports_missing_and_names_failing_cell(tmp_path):
    nb_dir, out = tmp_path / "notebooks", tmp_path / "figures"
    nb_dir.mkdir()
    nbformat.write(_notebook([
        "from wamlab.viz.save import save_numbers\nsave_numbers({'quick': QUICK, 'seed': SEED}, 'params', FIGURE_DIR)"
    ]), nb_dir / "00_tour.ipynb")
    nbformat.write(_notebook(["x = 1", "raise RuntimeError('boom in cell')"]), nb_dir / "06_being_latent_wam.ipynb")
    rc = figures.run(quick=True, seed=7, notebooks_dir=nb_dir, figures_dir=out)
    assert rc == 1  # one notebook failed
    summary = json.loads((out / "_quick" / "index.json").read_text())
    by_name = {r["name"]: r for r in summary["notebooks"]}
    assert by_name["00_tour"]["status"] == "ok"
    assert json.loads((out / "_quick" / "00_tour" / "params.json").read_text()) == {"quick": True, "seed": 7}
    failed = by_name["06_being_latent_wam"]
    assert failed["status"] == "failed"
    assert "06_being_latent_wam.ipynb" in failed["error"] and "boom in cell" in failed["error"]
    assert "cell" in failed["error"]
    assert set(summary["missing_studies"]) == set(figures.EXPECTED_STUDIES) - {"00_tour", "06_being_latent_wam"}
    assert not (out / "00_tour").exists()  # quick runs never touch the full-budget folder


def test_keys_are_lerobot_spellings():
    assert keys.image_key("head") == "observation.images.head"
    assert keys.pad_key(keys.ACTION) == "action_is_pad"
    assert keys.future_key("motion") == "future.motion"
    with pytest.raises(ValueError, match="a.b"):
        keys.image_key("a.b")
    with pytest.raises(ValueError):
        keys.pad_key("action_is_pad")


def test_save_numbers_and_figure(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [{"a": 1, "b": 2.5}, {"a": 2, "b": 3.5}]
    path = save_numbers(rows, "table", tmp_path)
    assert path.read_text().splitlines() == ["a,b", "1,2.5", "2,3.5"]
    assert json.loads((tmp_path / "table.json").read_text())["rows"] == rows
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    (png,) = save_figure(fig, "line", tmp_path)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="plain file stem"):
        save_numbers({"x": 1}, "../escape", tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures.json", "line.png", "table.csv", "table.json"]
    import plotly.graph_objects as go

    (html,) = save_figure(go.Figure(go.Scatter(x=[0, 1], y=[1, 0])), "inter", tmp_path / "nb")
    text = html.read_text()
    assert 'src="../plotly.min.js"' in text and len(text) < 100_000
    assert (tmp_path / "plotly.min.js").stat().st_size > 1_000_000
