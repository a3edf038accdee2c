"""Artifact cache: datasets, checkpoints and study results keyed by config + code version.

One home for "build it once, reuse it on the next ``make figures``":

* :func:`artifact_key` -- the first 16 hex digits of SHA-256 over ``kind``, the
  canonical JSON of ``config`` and the *code version*: a hash of ``wamlab.__version__``
  and the source files of every module the *roots* named in ``code`` depend on. A build
  names as roots the module that defines it (and any module it reaches only by name,
  e.g. a policy through the registry: :func:`policy_module`); :mod:`wamlab.codekey`
  follows their imports -- in function bodies too, not into display code or into the
  functions of a package that only runs as a parent -- to the full set. Editing any module
  of that set, or changing the config, gives a new key; editing an unrelated module does not.
* :func:`cached` -- ``cached(kind, config, build, code=[__name__]) -> Path``. If
  ``<cache>/artifacts/<kind>/<key>/`` holds a finished artifact (``_artifact.json``
  written last) it is returned (a *hit*). Otherwise ``build(work_dir)`` is called with
  the persistent folder ``<key>.partial/`` -- a builder that checkpoints into it (e.g.
  ``wamlab.train.train`` with ``out_dir=work_dir``, or ``collect``) resumes after an
  interruption -- then the manifest is written and the folder renamed atomically to
  ``<key>/`` (a *miss*). Nothing half-built is ever returned. The build runs with the
  global RNGs seeded from the key (the caller's streams are restored afterwards), so what
  it produces does not depend on what the process did before. An exclusive file lock
  (``<key>.lock``) makes concurrent processes asking for the same artifact wait for one
  build instead of writing into the same folder.
* :func:`cached_dataset` -- a collected dataset (``wamlab.data.collect``) for a
  :class:`~wamlab.data.collect.CollectConfig`, keyed by its settings and the sim/data code.
* :func:`cached_json` -- a small JSON-serialisable result (e.g. one cell of a sweep).
* Fresh mode: ``fresh=True``, or ``WAMLAB_FRESH=1``, rebuilds instead of reusing (the old
  artifact is replaced only once the new one is complete). ``wamlab figures --fresh`` sets
  ``WAMLAB_FRESH_SINCE=<unix time of the run's start>`` instead: artifacts built before
  that moment are rebuilt, those built during the run are reused by later notebooks.
* :data:`STATS` records every hit and miss of this process; :func:`report` formats them
  (study notebooks print it beside their wall time).

The cache root is ``$WAMLAB_CACHE`` or ``~/.cache/wamlab`` (``wamlab.sim.assets.cache_dir``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import shutil
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

import wamlab
from wamlab.codekey import code_digest, module_closure
from wamlab.errors import CheckpointNotFoundError, ConfigError
from wamlab.io import atomic_write, load_json
from wamlab.lock import OutputLock
from wamlab.policy import policy_class
from wamlab.sim.assets import cache_dir

MANIFEST = "_artifact.json"


def cache_root() -> Path:
    """``$WAMLAB_CACHE`` or ``~/.cache/wamlab``."""
    return cache_dir()


def fresh_mode() -> bool:
    """Whether ``WAMLAB_FRESH`` asks to rebuild artifacts instead of reusing them."""
    return os.environ.get("WAMLAB_FRESH", "").strip().lower() in ("1", "true", "yes", "on")


def fresh_since() -> float | None:
    """``WAMLAB_FRESH_SINCE`` (unix time): artifacts finished before it count as stale."""
    v = os.environ.get("WAMLAB_FRESH_SINCE", "").strip()
    if not v:
        return None
    try:
        return float(v)
    except ValueError:
        raise ValueError(f"WAMLAB_FRESH_SINCE must be a unix time in seconds, got {v!r}") from None


def is_stale(path: str | os.PathLike) -> bool:
    """Whether a finished file/folder predates ``WAMLAB_FRESH_SINCE`` (False if unset)."""
    since = fresh_since()
    return since is not None and Path(path).stat().st_mtime < since


CACHE_PLACEHOLDER = "<cache>"
"""What a path inside the cache root becomes in a key: artifacts that name other artifacts
(a run folder, a dataset) keep their keys when ``$WAMLAB_CACHE`` is moved or copied."""


def _canonical(obj: Any, root: str = "") -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _canonical(asdict(obj), root)
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v, root) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v, root) for v in obj]
    if isinstance(obj, (str, Path)) and root and (str(obj) == root or str(obj).startswith(root + os.sep)):
        return CACHE_PLACEHOLDER + str(obj)[len(root):]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and obj == int(obj) and abs(obj) < 2**53:
        return obj  # keep floats as floats: 1.0 and 1 are different configs on purpose
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        return _canonical(obj.item(), root)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ConfigError(f"cache config: cannot hash value of type {type(obj).__name__}: {obj!r}")


def config_json(config: Any) -> str:
    """Canonical JSON of ``config`` (dataclasses, mappings, sequences, scalars); paths inside
    the cache root are written relative to it (:data:`CACHE_PLACEHOLDER`)."""
    root = str(cache_root().resolve())
    return json.dumps(_canonical(config, root), sort_keys=True, separators=(",", ":"))


def code_version(code: Iterable[str | ModuleType] = ()) -> str:
    """SHA-256 (16 hex) of wamlab's version and the source of every module the *root*
    modules ``code`` depend on (:func:`wamlab.codekey.module_closure`: the roots, their parent
    packages and what they import, inside functions too, by the rules of its docstring).
    ``code=()`` hashes the version only."""
    h = hashlib.sha256(f"wamlab {wamlab.__version__}".encode())
    roots = [m if isinstance(m, str) else m.__name__ for m in code]
    if roots:
        h.update(b"\0" + code_digest(roots).encode())
    return h.hexdigest()[:16]


def code_modules(code: Iterable[str | ModuleType] = ()) -> list[str]:
    """The modules whose source :func:`code_version` hashes for the roots ``code``."""
    roots = [m if isinstance(m, str) else m.__name__ for m in code]
    return module_closure(roots) if roots else []


def policy_module(name: str) -> str:
    """The module that defines the policy registered as ``name``: a root for a build that
    reaches its model only by name (through the policy registry or a checkpoint)."""
    return policy_class(name).__module__


def artifact_key(kind: str, config: Any, code: Iterable[str | ModuleType] = ()) -> str:
    """Key of an artifact: hash of ``kind``, canonical ``config`` and :func:`code_version`."""
    h = hashlib.sha256()
    h.update(kind.encode())
    h.update(b"\0" + config_json(config).encode())
    h.update(b"\0" + code_version(code).encode())
    return h.hexdigest()[:16]


@dataclass
class CacheStats:
    hits: list[str] = field(default_factory=list)
    misses: list[str] = field(default_factory=list)
    build_s: float = 0.0

    def reset(self) -> None:
        self.hits.clear()
        self.misses.clear()
        self.build_s = 0.0


STATS = CacheStats()

EVENTS_ENV = "WAMLAB_CACHE_EVENTS"
"""If set, a file every process (pool workers included) appends its hits and misses to, one
JSON line each; ``wamlab figures`` sets it per notebook so the notebook's report and the run's
index count the artifacts its worker processes used too."""


def _record(label: str, hit: bool, build_s: float = 0.0) -> None:
    (STATS.hits if hit else STATS.misses).append(label)
    STATS.build_s += build_s
    path = os.environ.get(EVENTS_ENV, "").strip()
    if path:  # one short O_APPEND write per event: lines from several processes never interleave
        line = json.dumps({"label": label, "hit": hit, "build_s": round(build_s, 3), "pid": os.getpid()})
        with open(path, "a", encoding="utf-8") as f:
            f.write(line + "\n")


def collected_stats(path: str | os.PathLike | None = None) -> CacheStats:
    """The hits and misses recorded in the events file (``$WAMLAB_CACHE_EVENTS`` by default)
    by every process; this process's :data:`STATS` when no events file is set."""
    path = path or os.environ.get(EVENTS_ENV, "").strip()
    if not path:
        return STATS
    out = CacheStats()
    p = Path(path)
    for line in (p.read_text(encoding="utf-8").splitlines() if p.is_file() else []):
        try:
            ev = json.loads(line)
        except ValueError:  # a line cut by a killed process
            continue
        (out.hits if ev.get("hit") else out.misses).append(str(ev.get("label")))
        out.build_s += float(ev.get("build_s", 0.0))
    return out


def report() -> str:
    """One line: cache hits and misses (of every process of this notebook when ``wamlab
    figures`` runs it, else of this process) and the time spent building."""
    st = collected_stats()
    return (f"cache: {len(st.hits)} hit(s), {len(st.misses)} miss(es) "
            f"(built in {st.build_s:.1f} s)"
            + (f"; hits: {', '.join(sorted(st.hits))}" if st.hits else "")  # sorted: worker
            + (f"; built: {', '.join(sorted(st.misses))}" if st.misses else ""))  # order varies


def _check_kind(kind: str) -> None:
    parts = kind.split("/")
    if not kind or any(p in ("", ".", "..") or not all(c.isalnum() or c in "-_." for c in p)
                       for p in parts):
        raise ConfigError(f"cache kind must be '/'-separated names of [A-Za-z0-9-_.], got {kind!r}")


def artifact_path(kind: str, config: Any, code: Iterable[str | ModuleType] = ()) -> Path:
    """Where the finished artifact of (kind, config, code) lives (it may not exist yet)."""
    _check_kind(kind)
    return cache_root() / "artifacts" / kind / artifact_key(kind, config, code)


def is_cached(kind: str, config: Any, code: Iterable[str | ModuleType] = ()) -> bool:
    return (artifact_path(kind, config, code) / MANIFEST).is_file()


def cached(kind: str, config: Any, build: Callable[[Path], Any], *,
           code: Iterable[str | ModuleType] = (), fresh: bool | None = None) -> Path:
    """The folder of the artifact (kind, config, code), built by ``build(work_dir)`` if needed.

    ``build`` writes its files into ``work_dir`` (persistent across interruptions, so a
    resumable builder continues where it stopped; call with ``fresh=True`` to start over).
    Whatever ``build`` returns, if JSON-serialisable, is stored in the manifest under
    ``"result"`` (read it back with :func:`manifest`).
    """
    code = list(code)
    final = artifact_path(kind, config, code)
    fresh = fresh_mode() if fresh is None else fresh
    label = f"{kind}/{final.name}"

    def usable() -> bool:
        m = final / MANIFEST
        return not fresh and m.is_file() and not is_stale(m)

    if usable():
        _record(label, True)
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    with _locked(final.with_name(final.name + ".lock")):
        if usable():  # built by another process meanwhile
            _record(label, True)
            return final
        dt = _build(kind, config, build, code, final, fresh or final.exists())
    _record(label, False, dt)
    return final


@contextlib.contextmanager
def _seeded_from(key: str):
    """Run a build with the global RNGs (torch, numpy, random) seeded from the artifact key,
    and give the caller its own streams back afterwards. A build is then a function of its
    config and code only -- not of what the process drew before (e.g. which other artifacts a
    pool worker built first) -- and building on a cache miss does not shift the caller."""
    seed = int(key, 16) % (2**32)
    py_state, np_state = random.getstate(), np.random.get_state()  # noqa: NPY002
    with torch.random.fork_rng(devices=[]):
        random.seed(seed)
        np.random.seed(seed)  # noqa: NPY002 - the legacy global stream is what code draws from
        torch.manual_seed(seed)
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)  # noqa: NPY002


@contextlib.contextmanager
def _locked(path: Path):
    """Hold the build lock ``<key>.lock`` (:class:`wamlab.lock.OutputLock`, waiting for
    another process's build instead of refusing; the file stays, as older versions expect)."""
    with OutputLock(path.with_suffix(""), what="the cache", wait=True, remove=False, lock_file=path):
        yield


def _build(kind: str, config: Any, build: Callable[[Path], Any], code: list, final: Path,
           fresh: bool) -> float:
    work = final.with_name(final.name + ".partial")
    old = final.with_name(final.name + ".old")
    if old.exists():  # a kill between the two renames of a fresh rebuild left it
        if not final.exists():
            os.replace(old, final)
        else:
            shutil.rmtree(old)
    if fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with _seeded_from(final.name):
        result = build(work)
    dt = time.perf_counter() - t0
    meta = {"kind": kind, "key": final.name, "config": json.loads(config_json(config)),
            "code_version": code_version(code), "code": sorted(
                m if isinstance(m, str) else m.__name__ for m in code),
            "code_modules": code_modules(code),
            "build_s": dt, "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    try:
        json.dumps(result)
        meta["result"] = result
    except (TypeError, ValueError):
        pass
    with atomic_write(work / MANIFEST, "w") as f:
        json.dump(meta, f, indent=2)
    if final.exists():  # fresh rebuild: swap the old one out only now
        old = final.with_name(final.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
        os.replace(work, final)
        shutil.rmtree(old)
    else:
        os.replace(work, final)
    return dt


def manifest(path: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a finished artifact folder (config, code version, build time, result)."""
    p = Path(path) / MANIFEST
    if not p.is_file():
        raise CheckpointNotFoundError(f"{path} is not a finished cache artifact (no {MANIFEST})")
    return load_json(p)


def cached_json(kind: str, config: Any, compute: Callable[[], Any], *,
                code: Iterable[str | ModuleType] = (), fresh: bool | None = None) -> Any:
    """A JSON-serialisable result of ``compute()``, cached like :func:`cached`."""

    def build(work: Path) -> None:
        value = compute()
        with atomic_write(work / "result.json", "w") as f:
            json.dump(value, f)

    path = cached(kind, config, build, code=code, fresh=fresh)
    return load_json(path / "result.json")


DATASET_CODE = ("wamlab.data.collect",)
"""The root of a collected dataset's key: the collector, and through its imports the
simulator, tasks, experts, rendering and writers that produce the recorded frames."""


def cached_dataset(cfg: Any, *, workers: int = 1, progress: bool = True,
                   fresh: bool | None = None) -> Path:
    """A collected dataset for ``cfg`` (a :class:`wamlab.data.collect.CollectConfig`).

    Keyed by all of ``cfg`` (episodes included) and the source :data:`DATASET_CODE` depends on;
    built with ``wamlab.data.collect.collect`` into the artifact folder
    (``<artifact>/data``), which resumes an interrupted collection.
    """
    # lazy: the recorder (simulator, pyarrow) only when a dataset is built
    from wamlab.data.collect import collect

    def build(work: Path) -> dict[str, Any]:
        res = collect(cfg, work / "data", workers=workers, progress=progress)
        return {"episodes": int(getattr(res, "episodes", cfg.episodes))}

    return cached(f"datasets/{cfg.task}-{cfg.embodiment}", cfg, build,
                  code=DATASET_CODE, fresh=fresh) / "data"


__all__ = ["cache_root", "fresh_mode", "fresh_since", "is_stale", "config_json", "code_version", "code_modules",
           "policy_module", "artifact_key",
           "artifact_path", "is_cached", "cached", "manifest", "cached_json", "cached_dataset",
           "STATS", "CacheStats", "report", "collected_stats", "EVENTS_ENV", "DATASET_CODE",
           "CACHE_PLACEHOLDER", "MANIFEST"]
