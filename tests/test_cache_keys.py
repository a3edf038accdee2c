"""Cache keys derived from the imports of a build's root modules (``wamlab.codekey``).

Edits are made in a temporary copy of the ``wamlab`` sources (a :class:`SourceTree` pointed at
it), so the checkout is never touched.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import wamlab
from wamlab import cache
from wamlab.codekey import SourceTree, code_digest, imported_modules, module_closure

PACKAGE_DIR = Path(wamlab.__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parent


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def package_copy(tmp_path) -> Path:
    """A copy of the ``wamlab`` sources to edit."""
    dst = tmp_path / "src" / "wamlab"
    shutil.copytree(PACKAGE_DIR, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _append(path: Path, text: str = "\n# an edit\n") -> None:
    path.write_text(path.read_text() + text)


def test_a_copy_of_the_sources_gives_the_same_digest(package_copy):
    roots = ["wamlab.studies.sensitivity"]
    assert code_digest(roots, SourceTree({"wamlab": package_copy})) == code_digest(roots)


def test_editing_a_module_of_the_build_changes_its_digest(package_copy):
    roots = ["wamlab.data.collect"]
    tree = SourceTree({"wamlab": package_copy})
    before = code_digest(roots, tree)
    _append(package_copy / "sim" / "world.py")  # reached through collect's imports, not named
    assert code_digest(roots, tree) != before


def test_editing_an_unrelated_module_keeps_the_digest(package_copy):
    roots = ["wamlab.data.collect"]
    tree = SourceTree({"wamlab": package_copy})
    closure = module_closure(roots, tree)
    assert "wamlab.studies.sensitivity" not in closure
    before = code_digest(roots, tree)
    _append(package_copy / "studies" / "sensitivity.py")
    assert code_digest(roots, tree) == before


def test_closure_follows_function_local_imports(package_copy):
    # no module wamlab.cache imports at module level imports the recorder; cached_dataset()
    # reaches it only from inside a function
    source = (PACKAGE_DIR / "cache.py").read_text()
    assert "    from wamlab.data.collect import collect" in source
    assert "wamlab.data.collect" in imported_modules("wamlab.cache")
    assert {"wamlab.data.collect", "wamlab.sim.assets", "wamlab.lock", "wamlab.codekey"} <= set(
        module_closure(["wamlab.cache"]))
    tree = SourceTree({"wamlab": package_copy})
    before = code_digest(["wamlab.cache"], tree)
    _append(package_copy / "data" / "collect.py")
    assert code_digest(["wamlab.cache"], tree) != before


def test_closure_includes_parent_packages_and_imported_submodules(package_copy):
    (package_copy / "extra").mkdir()
    (package_copy / "extra" / "__init__.py").write_text("")
    (package_copy / "extra" / "leaf.py").write_text("VALUE = 1\n")
    (package_copy / "extra" / "other.py").write_text("VALUE = 2\n")
    (package_copy / "extra" / "typed.py").write_text("VALUE = 3\n")
    (package_copy / "extra" / "user.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "from wamlab.extra import leaf, VALUE_NOT_A_MODULE\n"
        "if TYPE_CHECKING:\n"
        "    from wamlab.extra import typed\n"
        "def load():\n"
        "    from . import other\n"
        "    import numpy\n"
    )
    closure = module_closure(["wamlab.extra.user"], SourceTree({"wamlab": package_copy}))
    assert closure == ["wamlab", "wamlab.extra", "wamlab.extra.leaf", "wamlab.extra.other", "wamlab.extra.user"]


def test_a_package_only_run_as_a_parent_is_not_followed_into_its_functions(package_copy):
    """``from pkg.sub import x`` runs ``pkg/__init__.py``: its module-level imports are followed,
    the imports inside its functions (a lazy ``__getattr__``) only when the package is named."""
    (package_copy / "lazy").mkdir()
    (package_copy / "lazy" / "__init__.py").write_text(
        "from wamlab.lazy import eager\n"
        "def __getattr__(name):\n"
        "    from wamlab.lazy import heavy\n"
        "    return getattr(heavy, name)\n"
    )
    for name in ("eager", "heavy", "light", "other"):
        (package_copy / "lazy" / f"{name}.py").write_text("VALUE = 1\n")
    (package_copy / "lazy" / "by_attribute.py").write_text("from wamlab.lazy import VALUE\n")
    (package_copy / "lazy" / "by_submodule.py").write_text("def f():\n    from wamlab.lazy import light, other\n")
    (package_copy / "lazy" / "plain.py").write_text("import wamlab.lazy.light\n")
    (package_copy / "lazy" / "aliased.py").write_text("import wamlab.lazy.light as light\n")
    tree = SourceTree({"wamlab": package_copy})
    closure = lambda root: set(module_closure([f"wamlab.lazy.{root}"], tree))  # noqa: E731
    parent = {"wamlab", "wamlab.lazy", "wamlab.lazy.eager"}
    assert closure("light") == parent | {"wamlab.lazy.light"}
    assert closure("by_submodule") == parent | {"wamlab.lazy.by_submodule", "wamlab.lazy.light", "wamlab.lazy.other"}
    assert closure("aliased") == parent | {"wamlab.lazy.aliased", "wamlab.lazy.light"}
    # an attribute of the package, or ``import a.b.c`` (which binds ``a``): the package is used
    assert "wamlab.lazy.heavy" in closure("by_attribute")
    assert "wamlab.lazy.heavy" in closure("plain")


def test_display_code_is_followed_only_from_display_code(package_copy):
    (package_copy / "viz" / "extra_view.py").write_text("from wamlab.viz import save\n")
    (package_copy / "live_user.py").write_text(
        "def show(live):\n"
        "    if live:\n"
        "        from wamlab.viz.extra_view import draw\n"
    )
    tree = SourceTree({"wamlab": package_copy})
    assert module_closure(["wamlab.live_user"], tree) == ["wamlab", "wamlab.live_user"]
    assert {"wamlab.viz", "wamlab.viz.extra_view", "wamlab.viz.save"} <= set(
        module_closure(["wamlab.viz.extra_view"], tree))  # a root is followed, display or not
    assert "wamlab.viz.extra_view" in module_closure(["wamlab.live_user"], tree, display=())


# ----------------------------------------------------------------------------------
# the benchmark's cells: keyed by what trains and evaluates, not by the report or the CLI

ACT_CELL_EXCLUDES = ("wamlab.figures", "wamlab.viz", "wamlab.studies.plots", "wamlab.export",
                     "wamlab.studies.benchmark.report", "wamlab.studies.benchmark.verdicts",
                     "wamlab.studies.benchmark.ladder", "wamlab.cli")
ACT_CELL_INCLUDES = ("wamlab.train", "wamlab.policy", "wamlab.models.baselines.act", "wamlab.sim.world",
                     "wamlab.evaluate")


def _act_cell_code() -> tuple[str, ...]:
    from wamlab.studies.benchmark import cells

    return cells._cell_code("act")


def test_the_act_cell_closure_holds_what_it_runs_and_no_display_report_or_cli():
    closure = cache.code_modules(_act_cell_code())
    assert closure == module_closure(_act_cell_code())
    leaked = [m for m in closure if any(m == p or m.startswith(p + ".") for p in ACT_CELL_EXCLUDES)]
    assert not leaked, f"the act cell's key depends on {leaked}"
    assert set(ACT_CELL_INCLUDES) | {"wamlab.train_entry", "wamlab.prepare"} <= set(closure)


def test_the_act_cell_closure_holds_no_other_baseline_nor_the_verdict_vocabulary():
    # the registry imports wamlab.models.baselines.act, which runs the package's light __init__;
    # the benchmark's config has no constant from wamlab.studies.findings, and its package no suite
    closure = set(module_closure(["wamlab.studies.benchmark.cells", cache.policy_module("act")]))
    others = {f"wamlab.models.baselines.{name}" for name in ("bc", "bet", "diffusion", "flow_dit")}
    assert {"wamlab.models.baselines", "wamlab.models.baselines.act"} <= closure
    assert not closure & others, f"the act cell's key depends on {sorted(closure & others)}"
    assert not closure & {"wamlab.studies.findings", "wamlab.bench"}


@pytest.mark.parametrize("edited", [*ACT_CELL_INCLUDES, "wamlab.studies.plots.benchmark", "wamlab.figures"])
def test_the_act_cell_key_follows_its_code_only(monkeypatch, package_copy, edited):
    import wamlab.codekey as codekey
    from wamlab.studies.benchmark.config import KIND_RUN

    code = _act_cell_code()
    config = {"policy": "act", "steps": 1}
    key = lambda: cache.artifact_key(f"{KIND_RUN}/act", config, code=code)  # noqa: E731
    tree = SourceTree({"wamlab": package_copy})
    monkeypatch.setattr(codekey, "SourceTree", lambda: tree)
    before = key()
    _append(tree.source_file(edited))
    assert (key() != before) == (edited in ACT_CELL_INCLUDES)


_LAZY_SCRIPT = """
import sys
from wamlab import bench
from wamlab.studies.benchmark import cells
print(sorted(m for m in sys.modules if m.startswith("wamlab.studies.benchmark.")), "policies" in bench.SUITES)
"""


def test_the_benchmark_package_offers_its_api_lazily():
    from wamlab.studies import benchmark
    from wamlab.studies.benchmark import ladder, report

    assert benchmark.run is ladder.run and benchmark.figures is report.figures
    assert set(benchmark.__all__) <= set(dir(benchmark))
    with pytest.raises(AttributeError, match="no_such_name"):
        benchmark.no_such_name  # noqa: B018
    # a cell's process imports no report (which registers `wamlab bench policies` when the runner imports it)
    out = subprocess.run([sys.executable, "-c", _LAZY_SCRIPT], check=True, capture_output=True, text=True).stdout
    assert out.strip().splitlines()[-1] == "['wamlab.studies.benchmark.cells', 'wamlab.studies.benchmark.config'] False"


def test_train_cli_lives_outside_the_cli_package():
    from wamlab import cli, train_entry
    from wamlab.cli import train as cli_train

    assert cli.train_cli is cli_train.train_cli is train_entry.train_cli
    assert cli.parse_overrides is train_entry.parse_overrides
    assert not any(m.startswith("wamlab.cli") for m in module_closure(["wamlab.train_entry"]))


def test_artifact_key_follows_the_roots_closure(monkeypatch, package_copy):
    import wamlab.codekey as codekey

    config = {"n": 1}
    before = cache.artifact_key("unit/derived", config, code=["wamlab.data.collect"])
    monkeypatch.setattr(codekey, "SourceTree", lambda: SourceTree({"wamlab": package_copy}))
    assert cache.artifact_key("unit/derived", config, code=["wamlab.data.collect"]) == before
    _append(package_copy / "sim" / "tasks.py")
    assert cache.artifact_key("unit/derived", config, code=["wamlab.data.collect"]) != before
    assert cache.artifact_key("unit/derived", config, code=["wamlab.bounds"]) == cache.artifact_key(
        "unit/derived", config, code=["wamlab.bounds"])


def test_the_manifest_lists_the_modules_that_keyed_it():
    path = cache.cached("unit/manifest", {"k": 1}, lambda work: None, code=["wamlab.bounds"])
    meta = cache.manifest(path)
    assert meta["code"] == ["wamlab.bounds"]
    assert meta["code_modules"] == cache.code_modules(["wamlab.bounds"])
    assert {"wamlab", "wamlab.bounds"} <= set(meta["code_modules"])


def test_unknown_root_is_an_error():
    with pytest.raises(ValueError, match="no source file"):
        cache.code_version(["wamlab.no_such_module"])


_KEY_SCRIPT = """
import json, sys
from wamlab import cache
roots = ["wamlab.studies.gating.training", "wamlab.data.collect"]
print(json.dumps({"version": cache.code_version(roots), "modules": cache.code_modules(roots)}))
"""


def test_keys_are_the_same_in_other_processes_and_from_a_moved_copy(tmp_path, package_copy):
    """Another process, another working directory, and a copy of the sources elsewhere on
    disk: the same key (paths inside the package, not absolute paths, are hashed)."""
    results = []
    for cwd, src in ((tmp_path, REPO_ROOT), (REPO_ROOT, REPO_ROOT), (tmp_path, package_copy.parent)):
        env = {**os.environ, "PYTHONPATH": str(src), "PYTHONDONTWRITEBYTECODE": "1"}
        out = subprocess.run([sys.executable, "-c", _KEY_SCRIPT], cwd=cwd, env=env, check=True,
                             capture_output=True, text=True).stdout
        results.append(json.loads(out.strip().splitlines()[-1]))
    assert results[0] == results[1] == results[2]
    roots = ["wamlab.studies.gating.training", "wamlab.data.collect"]
    assert results[0]["version"] == cache.code_version(roots)
