"""The source code a cached build depends on, found by reading imports.

A build names its *root* modules (the module that defines the build, plus any module it
reaches only by name at run time, such as a policy looked up in the registry).
:func:`module_closure` follows the ``import`` / ``from ... import`` statements of those
modules -- at module level and inside functions alike, since a lazy import runs as soon as
the build calls that function -- through the modules they reach, and returns the whole
set. Nothing is imported: sources are parsed with :mod:`ast`, so the answer is the same in
any process, whatever it has imported so far.

Rules:

* Only modules of the roots' top-level packages (``wamlab`` for every build in this
  repository) are followed; third-party imports are not code of this project.
* Importing ``a.b.c`` runs ``a/__init__.py`` and ``a/b/__init__.py`` first, so the parent
  packages of every module (roots included) are part of the closure.
* A module is *used* when the build may call into it: a root, or a module an import
  statement of a used module names (``import m``, ``from m import f``, ``from pkg import m``).
  Every import statement of a used module is followed.
* A module that is only *run* -- a parent package whose ``__init__.py`` executes because a
  submodule is imported (``from a.b.c import x`` runs ``a.b`` without naming it) -- is part of
  the closure, but only the imports that execute with its body are followed (module level,
  class bodies, top-level ``if`` / ``try`` blocks), not those inside its functions: those
  run only when the function is called, and code that calls one names the package in an
  import, which makes it used. A package may so offer its API lazily (a module
  ``__getattr__`` with ordinary imports inside) without every build of one of its
  submodules depending on the whole package. ``import a.b.c`` binds ``a``, so it uses ``a``
  and ``a.b`` too; ``import a.b.c as m`` and ``from a.b import c`` use only what they bind.
* ``from pkg import name`` adds the submodule ``pkg.name`` when there is one (otherwise
  ``name`` is an attribute of ``pkg``, which is then used).
* Relative imports are resolved against the importing module.
* Imports under ``if TYPE_CHECKING:`` never run and are not followed.
* Display code is not followed: :data:`DISPLAY` -- ``wamlab.viz`` (meshcat and Rerun live
  views, recordings, figure saving) and ``wamlab.studies.plots`` (the studies' plots), the
  homes DESIGN.md and issue 18 give to viewing and plotting -- shows or saves what was
  computed and never feeds back into it, so no cached artifact depends on it. Code that
  computes reaches it only inside functions that run for a live view, a recording or a
  figure (``wamlab.evaluate``'s ``live=`` hooks, a study's ``plot_*``); the modules that
  import it at module level are views and reports themselves (``wamlab.sim.view``, the
  benchmark's report). A module under it is followed only from another module under it,
  or when a build names it as a root.
* Imports by computed name (``importlib.import_module(f"...{x}")``) cannot be read from
  the source; a build that relies on one names that module as a root.

:func:`code_digest` hashes the closure's sources, sorted by module name and labelled with
their path inside the package (``wamlab/sim/world.py``), so a key does not change when the
checkout is moved or copied.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import ModuleType
from typing import NamedTuple

__all__ = ["DISPLAY", "SourceTree", "imported_modules", "module_closure", "code_digest"]

DISPLAY = ("wamlab.viz", "wamlab.studies.plots")
"""Packages of display code, not followed from modules outside them (module docstring)."""


class SourceTree:
    """Where the source of each followed top-level package lives.

    ``package_dirs`` maps a top-level package name to its folder (the one holding its
    ``__init__.py``); packages not given are located with :func:`importlib.util.find_spec`,
    which for a top-level name reads the import path without importing the package.
    """

    def __init__(self, package_dirs: Mapping[str, str | Path] | None = None):
        self._dirs: dict[str, Path | None] = {k: Path(v) for k, v in (package_dirs or {}).items()}

    def package_dir(self, top: str) -> Path | None:
        if top not in self._dirs:
            spec = importlib.util.find_spec(top)
            locations = list(spec.submodule_search_locations or []) if spec is not None else []
            self._dirs[top] = Path(locations[0]) if locations else None
        return self._dirs[top]

    def source_file(self, module: str) -> Path | None:
        """The file of ``module`` (``x.py`` or ``x/__init__.py``), or None if there is none."""
        top, *rest = module.split(".")
        base = self.package_dir(top)
        if base is None:
            return None
        path = base.joinpath(*rest)
        package_init = path / "__init__.py"
        if package_init.is_file():
            return package_init
        plain = path.with_name(path.name + ".py") if rest else None
        return plain if plain is not None and plain.is_file() else None

    def relative_path(self, module: str) -> str:
        """``wamlab/sim/world.py``: the file of ``module`` relative to its package's parent."""
        top = module.split(".")[0]
        path = self.source_file(module)
        assert path is not None and self.package_dir(top) is not None
        return f"{top}/{path.relative_to(self.package_dir(top)).as_posix()}"


def _is_type_checking_guard(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


class _Import(NamedTuple):
    """One import statement: ``import target`` (``names`` empty; ``binds_top``: without
    ``as``, so the top-level package is the bound name) or ``from target import names``
    (``"*"`` included); ``at_import``: outside every function, so it runs with the module."""

    target: str
    names: tuple[str, ...]
    binds_top: bool
    at_import: bool


class _ImportCollector(ast.NodeVisitor):
    """Every import statement of a module (functions and classes included), as :class:`_Import`."""

    def __init__(self, module: str, is_package: bool):
        self.module = module
        self.is_package = is_package
        self.depth = 0  # functions around the node being visited
        self.found: list[_Import] = []

    def _in_function(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _in_function

    def visit_If(self, node: ast.If) -> None:
        if not _is_type_checking_guard(node):
            self.visit(node.test)
            for child in node.body:
                self.visit(child)
        for child in node.orelse:
            self.visit(child)

    def visit_Import(self, node: ast.Import) -> None:
        self.found.extend(_Import(alias.name, (), alias.asname is None, self.depth == 0) for alias in node.names)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.module.split(".") if self.is_package else self.module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        if target:
            self.found.append(_Import(target, tuple(alias.name for alias in node.names), False, self.depth == 0))


_PARSED: dict[tuple[str, bytes], tuple[_Import, ...]] = {}


def _imports_of_source(module: str, is_package: bool, source: bytes) -> tuple[_Import, ...]:
    """The import statements of one module's source, memoised on the source's hash."""
    memo_key = (f"{module}:{int(is_package)}", hashlib.sha256(source).digest())
    if memo_key not in _PARSED:
        collector = _ImportCollector(module, is_package)
        collector.visit(ast.parse(source, filename=module))
        _PARSED[memo_key] = tuple(collector.found)
    return _PARSED[memo_key]


def _with_parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def _module_name(root: str | ModuleType) -> str:
    return root if isinstance(root, str) else root.__name__


def _within(module: str, packages: Iterable[str]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def _edges(module: str, used: bool, tree: SourceTree, tops: set[str],
           display: tuple[str, ...]) -> dict[str, bool]:
    """``{module it reaches: whether it is used}`` for the statements of ``module`` that run:
    all of them when ``module`` is used, those at import only when it is only run."""
    path = tree.source_file(module)
    if path is None:
        raise ValueError(f"cache code: no source file for module {module!r}")
    out: dict[str, bool] = {}

    def add(name: str, is_used: bool) -> None:
        if tree.source_file(name) is not None:
            out[name] = out.get(name, False) or is_used

    for imp in _imports_of_source(module, path.name == "__init__.py", path.read_bytes()):
        if (not used and not imp.at_import) or imp.target.split(".")[0] not in tops:
            continue
        chain = _with_parents(imp.target)
        if not imp.names:  # import a.b.c [as m]
            for name in chain[:-1]:
                add(name, imp.binds_top)
            add(imp.target, True)
            continue
        subs = [f"{imp.target}.{n}" for n in imp.names if n != "*" and tree.source_file(f"{imp.target}.{n}")]
        for name in chain[:-1]:
            add(name, False)
        add(imp.target, len(subs) < len(imp.names))  # a name that is not a submodule: an attribute
        for name in subs:
            add(name, True)
    out.pop(module, None)
    if not _within(module, display):
        out = {m: u for m, u in out.items() if not _within(m, display)}
    return out


def imported_modules(module: str, tree: SourceTree | None = None, *,
                     followed: Iterable[str] = ("wamlab",), display: Iterable[str] = DISPLAY) -> set[str]:
    """The modules of the ``followed`` top-level packages that ``module`` imports directly
    (any statement in its source, parent packages included; display code only from display
    code)."""
    return set(_edges(module, True, tree or SourceTree(), set(followed), tuple(display)))


def module_closure(roots: Iterable[str | ModuleType], tree: SourceTree | None = None, *,
                   display: Iterable[str] = DISPLAY) -> list[str]:
    """Sorted names of every module the ``roots`` depend on: the roots, their parent
    packages and everything reachable from them by import statements that run (module
    docstring: used and run modules, display code)."""
    tree = tree or SourceTree()
    display = tuple(display)
    names = [_module_name(r) for r in roots]
    followed = {"wamlab"} | {n.split(".")[0] for n in names}
    todo: list[tuple[str, bool]] = []
    for name in names:
        if tree.source_file(name) is None:
            raise ValueError(f"cache code: no source file for module {name!r}")
        todo.extend((p, False) for p in _with_parents(name)[:-1] if tree.source_file(p) is not None)
        todo.append((name, True))
    seen: dict[str, bool] = {}  # module -> used (False: only run)
    while todo:
        module, used = todo.pop()
        if module in seen and (seen[module] or not used):
            continue
        seen[module] = used
        for dep, dep_used in _edges(module, used, tree, followed, display).items():
            if not seen.get(dep, False) and (dep not in seen or dep_used):
                todo.append((dep, dep_used))
    return sorted(seen)


def code_digest(roots: Iterable[str | ModuleType], tree: SourceTree | None = None, *,
                display: Iterable[str] = DISPLAY) -> str:
    """SHA-256 (hex) of the sources of :func:`module_closure` of ``roots``: each file's path
    inside its package, then its bytes, in module-name order."""
    tree = tree or SourceTree()
    h = hashlib.sha256()
    for module in module_closure(roots, tree, display=display):
        path = tree.source_file(module)
        assert path is not None
        h.update(f"\0{tree.relative_path(module)}\0".encode())
        h.update(path.read_bytes())
    return h.hexdigest()
