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
    # wamlab.sim.assets imports nothing of wamlab at module level; cache_root() reaches it
    # only from inside a function
    source = (PACKAGE_DIR / "cache.py").read_text()
    assert "    from wamlab.sim.assets import cache_dir" in source
    assert "wamlab.sim.assets" in imported_modules("wamlab.cache")
    assert {"wamlab.sim.assets", "wamlab.lock", "wamlab.codekey"} <= set(module_closure(["wamlab.cache"]))
    tree = SourceTree({"wamlab": package_copy})
    before = code_digest(["wamlab.cache"], tree)
    _append(package_copy / "sim" / "assets.py")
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
