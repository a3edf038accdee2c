"""The source code a cached build depends on, found by reading imports.

A build names its *root* modules (the module that defines the build, plus any module it
reaches only by name at run time, such as a policy looked up in the registry).
:func:`module_closure` follows every ``import`` / ``from ... import`` statement of those
modules -- at module level and inside functions alike, since a lazy import runs as soon as
the build calls that function -- through the modules they reach, and returns the whole
set. Nothing is imported: sources are parsed with :mod:`ast`, so the answer is the same in
any process, whatever it has imported so far.

Rules:

* Only modules of the roots' top-level packages (``wamlab`` for every build in this
  repository) are followed; third-party imports are not code of this project.
* Importing ``a.b.c`` runs ``a/__init__.py`` and ``a/b/__init__.py`` first, so the parent
  packages of every module (roots included) are part of the closure.
* ``from pkg import name`` adds the submodule ``pkg.name`` when there is one (otherwise
  ``name`` is an attribute of ``pkg``).
* Relative imports are resolved against the importing module.
* Imports under ``if TYPE_CHECKING:`` never run and are not followed.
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

__all__ = ["SourceTree", "imported_modules", "module_closure", "code_digest"]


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


class _ImportCollector(ast.NodeVisitor):
    """Every import statement of a module (functions and classes included), as
    ``(module, names)``: ``names`` is empty for ``import module`` and holds the imported
    names for ``from module import a, b``."""

    def __init__(self, module: str, is_package: bool):
        self.module = module
        self.is_package = is_package
        self.found: list[tuple[str, tuple[str, ...]]] = []

    def visit_If(self, node: ast.If) -> None:
        if not _is_type_checking_guard(node):
            self.visit(node.test)
            for child in node.body:
                self.visit(child)
        for child in node.orelse:
            self.visit(child)

    def visit_Import(self, node: ast.Import) -> None:
        self.found.extend((alias.name, ()) for alias in node.names)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.module.split(".") if self.is_package else self.module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        if target:
            self.found.append((target, tuple(alias.name for alias in node.names if alias.name != "*")))


_PARSED: dict[tuple[str, bytes], tuple[tuple[str, tuple[str, ...]], ...]] = {}


def _imports_of_source(module: str, is_package: bool, source: bytes) -> tuple[tuple[str, tuple[str, ...]], ...]:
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


def imported_modules(module: str, tree: SourceTree | None = None, *,
                     followed: Iterable[str] = ("wamlab",)) -> set[str]:
    """The modules of the ``followed`` top-level packages that ``module`` imports directly
    (any statement in its source, parent packages included)."""
    tree = tree or SourceTree()
    tops = set(followed)
    path = tree.source_file(module)
    if path is None:
        raise ValueError(f"cache code: no source file for module {module!r}")
    out: set[str] = set()
    for target, names in _imports_of_source(module, path.name == "__init__.py", path.read_bytes()):
        if target.split(".")[0] not in tops:
            continue
        candidates = _with_parents(target) + [f"{target}.{name}" for name in names]
        out.update(c for c in candidates if tree.source_file(c) is not None)
    out.discard(module)
    return out


def module_closure(roots: Iterable[str | ModuleType], tree: SourceTree | None = None) -> list[str]:
    """Sorted names of every module the ``roots`` depend on: the roots, their parent
    packages and everything reachable from them by import statements (module docstring)."""
    tree = tree or SourceTree()
    names = [_module_name(r) for r in roots]
    followed = {"wamlab"} | {n.split(".")[0] for n in names}
    todo: list[str] = []
    for name in names:
        if tree.source_file(name) is None:
            raise ValueError(f"cache code: no source file for module {name!r}")
        todo.extend(p for p in _with_parents(name) if tree.source_file(p) is not None)
    seen: set[str] = set()
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        todo.extend(imported_modules(module, tree, followed=followed) - seen)
    return sorted(seen)


def code_digest(roots: Iterable[str | ModuleType], tree: SourceTree | None = None) -> str:
    """SHA-256 (hex) of the sources of :func:`module_closure` of ``roots``: each file's path
    inside its package, then its bytes, in module-name order."""
    tree = tree or SourceTree()
    h = hashlib.sha256()
    for module in module_closure(roots, tree):
        path = tree.source_file(module)
        assert path is not None
        h.update(f"\0{tree.relative_path(module)}\0".encode())
        h.update(path.read_bytes())
    return h.hexdigest()
