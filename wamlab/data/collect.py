"""Collect scripted-expert episodes into a LeRobot v3 dataset (``wamlab collect``).

DESIGN.md, "Data" and "Simulation". :func:`collect` runs the task's scripted expert
(``wamlab.sim.experts``) in a fresh :class:`~wamlab.sim.world.World` per episode and
writes every frame through :class:`~wamlab.data.writer.DatasetWriter`::

    wamlab collect PutInBowl --episodes 20 --out data/put_in_bowl --workers 2 --tracks

**Frames.** Frame ``t`` is the observation *before* action ``t`` (LeRobot convention);
an episode of ``T`` frames holds ``T`` actions (the state after the last one is not
recorded). The control rate is 20 Hz (``fps = 20``). Features (key names from
:mod:`wamlab.keys`):

* ``observation.images.<cam>``: RGB ``(S, S, 3)`` of head, wrist_left, wrist_right (PNG);
* ``observation.depth.<cam>``: with ``--depth``, the three cameras' depth (16-bit PNG, mm);
* ``observation.camera_pose.head``: ``T_world_cam [4, 4]`` (OpenCV, ``wamlab.sim.camera``)
  and ``observation.camera_intrinsics.head``: ``K [3, 3]`` at the image size;
* ``observation.state``: robot only, ``G1Robot.proprioception_vector`` (35);
* ``observation.motion``: the 22D head-root motion (``MotionTracker``; the canonical frame
  is fixed at frame 0 of the episode);
* ``observation.environment_state``: privileged ground truth, the pose (x, y, z, qw, qx,
  qy, qz) of each task object (``TaskSpec.scene.objects``, not the distractors) and of
  both palms, the base (x, y, yaw) and, with a cabinet, the door angle (its ``names``
  list them);
* ``observation.tracks`` ``[G*G, 3]`` / ``observation.tracks_visible`` ``[G*G]``: with
  ``--tracks``, see below;
* ``action``: robot, the expert's action (``--action-mode`` joint: 16, ee: 17); human,
  zeros of the same size; ``action_available``: True for the robot, False for the human;
* ``subtask_index`` / ``subtask``: the current subtask's index *in the parent task* and
  its instruction (the label);
* ``embodiment``: ``"robot"`` / ``"human"``;
* ``next.success``: the task (segment) succeeded after this frame's action (LeRobot's
  ``next.success``), so the episodes table's ``stats/next.success/max`` is the episode's
  success flag.

**Human episodes** (``--embodiment human``) are "human video" (Being-M0.7 / FLOMO): no
robot actions and no proprioception. They keep ``action`` zero-filled with
``action_available = False`` (the contract of :func:`~wamlab.data.features.wamlab_features`),
so :class:`~wamlab.data.windows.WindowDataset` gives ``mask.action = False`` for them while
windows of a human and a robot dataset of the same action mode still collate; they have no
``observation.state`` (:func:`~wamlab.data.windows.collate` pads it with ``_is_pad`` True).

**Point tracks** (``--tracks``, FLOMO §3.2 with :mod:`wamlab.sim.sceneflow` semantics):
every ``T = 16`` frames (frames 0, 16, 32, ...) a ``G x G`` grid of query pixels of the
head camera is lifted with its depth and attached to the bodies the segmentation shows;
until the next query frame the same points move rigidly with their bodies. Row ``g`` of
``observation.tracks`` is grid cell ``g`` (row-major), in the **world frame**; cells
without a surface are NaN and never visible. Visibility is
:func:`~wamlab.sim.sceneflow.visibility` (in the image, not occluded, on its own body). A
scene-flow window is therefore formed at a query frame ``t = 16 k``::

    windows = WindowDataset(ds, flow_window=16, flow_camera_key=keys.camera_pose_key("head"))
    sample = windows[i]  # for i in flow_window_starts(windows)

gives FLOMO's tracks in the head camera frame of frame ``t`` and the cumulative flow
``future.scene_flow`` (Eq. 2), equal to a :class:`~wamlab.sim.sceneflow.SceneFlowRecorder`
window started at ``t`` (tested). Windows starting elsewhere mix two query sets.

**Seeds, determinism, parallelism.** Episode ``i`` is attempt ``i`` with seed ``seed + i``
(for the exceptions see "Failures"); each attempt builds its own ``World``, so an
episode's bytes do not depend on which process ran it or what ran before. With
``workers > 1`` the episodes run in ``spawn`` processes; each stages its episodes with
their explicit index; the parent finalizes. Rendering never changes the physics, so the
dataset is byte-identical for any ``workers`` (tested).

**Resume.** Every staged episode is atomic (``DatasetWriter``); rerunning the same command
skips the staged ones, and an interrupted one is recorded again. ``out/.collect/`` holds
the collection's settings (a rerun with other settings is refused) and a record per
episode; after finalize the records go to ``meta/collection.json`` (settings, and per
episode its attempt, seed, subtask, success, progress, length, error) and the staging
area is removed (``keep_staging`` keeps it, so that a later run with more ``--episodes``
extends the dataset). A killed run, resumed, gives the bytes of an uninterrupted one
(``scripts/kill_resume_check.py``).

**Failures.** By default failed expert episodes are kept: ``next.success`` stays False and
``meta/collection.json`` has ``"success": false`` (and the divergence, if any). With
``only_success`` an attempt is first rolled out without rendering (a *probe*: the same
physics, about 5x cheaper), and episode ``i`` is the ``i``-th successful attempt in seed
order; the skipped attempts are listed in ``meta/collection.json``. Probing is also used
in segmented mode and for segment tasks, whose start state may be unreachable (the
expert fails on an earlier subtask): such attempts are skipped, also without
``only_success``. The choice of attempts depends only on the seeds, so it is
deterministic too.

**Segmented mode** (``segmented``, RISE §V-C): episode ``i`` records subtask
``k = i mod K`` of the task's ``K`` subtasks, from ``World.set_state_for_subtask(k)``
(the expert runs subtasks ``0..k-1`` unrecorded); the instruction is the subtask's, the
episode ends when that subtask is done (or after ``max_steps``, default the whole task's
limit: half of it, as the registered segment tasks have, is too short for BoxTransport's
carry). With ``only_success``, episode ``i`` is
the ``(i div K)``-th successful attempt among attempts ``a = k mod K``, so the subtasks
still cycle.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import secrets
import shutil
import signal
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from wamlab import keys
from wamlab.bounds import cpu_cores
from wamlab.data.errors import StagingError
from wamlab.data.features import FeatureSpec, wamlab_features
from wamlab.data.recording import (
    FLOW_WINDOW,
    NEXT_SUCCESS,
    _env_state_names,
    expert_rollout,
    probe_attempt,
    record_episode,
    start_attempt,
)
from wamlab.data.writer import DatasetWriter
from wamlab.errors import ConfigError
from wamlab.io import CorruptFileError, load_json, save_json
from wamlab.lock import LOCK_NAME, OutputLock
from wamlab.sim.robot import ARM_JOINTS, TORSO_JOINT
from wamlab.sim.tasks import get_task
from wamlab.sim.world import ACTION_MODES, CONTROL_DT, RANDOMIZATION_AXES, World, WorldConfig

__all__ = [
    "COLLECTION_FILE",
    "FLOW_WINDOW",
    "NEXT_SUCCESS",
    "CollectConfig",
    "CollectResult",
    "collect",
    "dataset_features",
    "flow_window_starts",
    "read_collection",
    "record_episode",
    "expert_rollout",
    "start_attempt",
]

COLLECTION_FILE = "meta/collection.json"
WORK_DIR = ".collect"
STAGING = ".staging"  # DatasetWriter's staging folder
FORMAT = 1
_MAX_ATTEMPTS_PER_EPISODE = 10  # probing gives up after 10 N + 10 attempts


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class CollectConfig:
    """What :func:`collect` records (see the module docstring)."""

    task: str
    episodes: int
    embodiment: str = "robot"
    segmented: bool = False
    randomize: tuple[str, ...] | None = None  # None: the task's own axes
    seed: int = 0
    image_size: int = 64
    depth: bool = False
    tracks: bool = False
    track_grid: int = 32
    only_success: bool = False
    action_mode: str = "joint"
    max_steps: int | None = None

    def __post_init__(self):
        try:
            spec = get_task(self.task)  # ValueError listing the known tasks
        except (ValueError, TypeError) as exc:
            raise ConfigError(str(exc)) from None
        if isinstance(self.episodes, bool) or int(self.episodes) != self.episodes or self.episodes < 1:
            raise ConfigError(f"episodes must be a positive int, got {self.episodes!r}")
        if self.embodiment not in ("robot", "human"):
            raise ConfigError(f"embodiment must be 'robot' or 'human', got {self.embodiment!r}")
        if self.action_mode not in ACTION_MODES:
            raise ConfigError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.randomize is not None:
            axes = (self.randomize,) if isinstance(self.randomize, str) else tuple(self.randomize)
            bad = [a for a in axes if a not in RANDOMIZATION_AXES]
            if bad:
                raise ConfigError(f"randomize: unknown axes {bad}; known: {list(RANDOMIZATION_AXES)}")
            object.__setattr__(self, "randomize", axes)
        if not 8 <= int(self.image_size) <= 1024:
            raise ConfigError(f"image_size must be in [8, 1024], got {self.image_size!r}")
        if self.tracks and not 1 <= int(self.track_grid) <= int(self.image_size):
            raise ConfigError(f"track_grid must be in [1, image_size={self.image_size}], "
                             f"got {self.track_grid!r}")
        if self.max_steps is not None and (int(self.max_steps) != self.max_steps or self.max_steps < 1):
            raise ConfigError(f"max_steps must be a positive int or None, got {self.max_steps!r}")
        if self.segmented and spec.segment_of is not None:
            raise ConfigError(f"{self.task!r} is a segment task; record it without --segmented, "
                             f"or its parent {spec.segment_of!r} with --segmented")

    # ---- derived
    @property
    def spec(self):
        return get_task(self.task)

    @property
    def axes(self) -> tuple[str, ...]:
        return self.spec.randomize if self.randomize is None else self.randomize

    @property
    def num_subtasks(self) -> int:
        return len(self.spec.subtasks)

    @property
    def classes(self) -> int:
        """Attempts are split into this many classes (segmented: one per subtask)."""
        return self.num_subtasks if self.segmented else 1

    @property
    def probing(self) -> bool:
        """Whether attempts are probed first (some may be skipped)."""
        return self.only_success or self.segmented or self.spec.segment_of is not None

    def seed_of(self, attempt: int) -> int:
        return int(self.seed) + int(attempt)

    def subtask_of(self, attempt: int) -> int | None:
        return int(attempt) % self.num_subtasks if self.segmented else None

    def step_limit(self) -> int:
        if self.max_steps is not None:
            return int(self.max_steps)
        return int(self.spec.max_steps)  # segmented: the whole task's budget bounds a subtask

    def world_config(self, *, render: bool = True):
        return WorldConfig(task=self.task, embodiment=self.embodiment, action_mode=self.action_mode,
                           randomize=self.axes, cameras=keys.CAMERAS if render else ("head",),
                           image_size=int(self.image_size))

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must repeat (all but ``episodes``)."""
        d = asdict(self)
        d.pop("episodes")
        d["randomize"] = list(self.axes)
        return d


@dataclass
class CollectResult:
    root: Path
    episodes: int
    frames: int
    successes: int
    wall_s: float
    skipped: bool = False  # the dataset was already complete
    records: list[dict[str, Any]] = field(default_factory=list)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else float("nan")


# ----------------------------------------------------------------------------- features


def _action_names(action_mode: str) -> list[str]:
    if action_mode == "joint":
        head = [TORSO_JOINT, *ARM_JOINTS["left"], *ARM_JOINTS["right"]]
    else:
        head = [f"ee_{s}.{c}" for s in ("left", "right") for c in ("dx", "dy", "dz", "rx", "ry", "rz")]
    return [*head, "hand_left", "hand_right", "vx", "vy", "yaw_rate"]


def _state_names(world) -> list[str]:
    robot = world.embodiment
    p = robot.proprioception(world.model, world.data)
    return [f"{k}.{i}" for k in robot.PROPRIO_KEYS for i in range(len(p[k]))]


def dataset_features(cfg: CollectConfig, world=None) -> dict[str, FeatureSpec]:
    """The features :func:`collect` writes for ``cfg`` (builds a ``World`` if none is given)."""
    own = world is None
    if own:
        world = World(cfg.world_config(render=False))
    try:
        s = int(cfg.image_size)
        human = cfg.embodiment == "human"
        env_names = _env_state_names(world)
        action_dim = 16 if cfg.action_mode == "joint" else 17
        feats = wamlab_features(
            state_dim=None if human else int(world.state_vector().shape[0]),
            action_dim=action_dim, cameras=keys.CAMERAS, image_hw=(s, s),
            depth_cameras=keys.CAMERAS if cfg.depth else (), pose_cameras=("head",),
            n_tracks=None, env_state_dim=len(env_names))
        feats[keys.OBS_ENV_STATE] = FeatureSpec.vector(len(env_names), names=env_names)
        feats[keys.ACTION] = FeatureSpec.vector(action_dim, names=_action_names(cfg.action_mode))
        if not human:
            feats[keys.OBS_STATE] = FeatureSpec.vector(feats[keys.OBS_STATE].shape[0],
                                                       names=_state_names(world))
        if cfg.tracks:
            g = int(cfg.track_grid)
            info = {"allow_nan": True, "frame": "world", "camera": "head", "grid": [g, g],
                    "window": FLOW_WINDOW}
            feats[keys.OBS_TRACKS] = FeatureSpec("float32", (g * g, 3), ["point", "xyz"], info)
            feats[keys.OBS_TRACKS_VISIBLE] = FeatureSpec("bool", (g * g,), ["point"],
                                                         {"window": FLOW_WINDOW})
        feats[NEXT_SUCCESS] = FeatureSpec.scalar("bool")
        order = [k for k in feats if k not in (keys.OBS_TRACKS, keys.OBS_TRACKS_VISIBLE)]
        return {k: feats[k] for k in order + [k for k in feats if k not in order]}
    finally:
        if own:
            world.close()


# ----------------------------------------------------------------------------- workers


def _name(prefix: str, i: int) -> str:
    return f"{prefix}_{int(i):06d}.json"


def _load(path: Path) -> Any | None:
    try:
        return load_json(path)
    except (FileNotFoundError, CorruptFileError):
        return None


_WRITERS: dict[str, Any] = {}
_PARENT: int | None = None


def _worker_init(parent_pid: int) -> None:
    """Die with the parent (a ``kill -9`` of ``wamlab collect`` must not leave workers)."""
    global _PARENT
    _PARENT = parent_pid
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def _writer(root: Path, fps: int, features: dict[str, Any], robot_type: str, token: str):
    """This process's writer for one :func:`collect` call (``token``)."""
    w = _WRITERS.get(token)
    if w is None:
        _WRITERS.clear()
        w = _WRITERS[token] = DatasetWriter(root, fps, features, robot_type=robot_type)
    return w


def _job_probe(cfg: CollectConfig, root: str, attempt: int) -> dict[str, Any]:
    if _PARENT is not None and os.getppid() != _PARENT:
        os._exit(1)
    path = Path(root) / WORK_DIR / "probe" / _name("attempt", attempt)
    done = _load(path)
    if done is not None:
        return done
    res = probe_attempt(cfg, attempt)
    save_json(path, res)
    return res


def _job_record(cfg: CollectConfig, root: str, fps: int, features: dict[str, Any],
                robot_type: str, token: str, episode: int, attempt: int,
                expect_success: bool | None) -> dict[str, Any]:
    if _PARENT is not None and os.getppid() != _PARENT:
        os._exit(1)
    root_p = Path(root)
    writer = _writer(root_p, fps, features, robot_type, token)
    frames, instruction, record = record_episode(cfg, attempt)
    if expect_success is not None and record["success"] != expect_success:
        raise RuntimeError(
            f"episode {episode} (seed {record['seed']}): the recorded rollout "
            f"({'success' if record['success'] else 'failure'}) disagrees with its probe; "
            "the simulation is not deterministic")
    record = {"episode_index": int(episode), **record}
    save_json(root_p / WORK_DIR / "episodes" / _name("episode", episode), record)  # before staging
    try:
        writer.add_episode(frames, instruction, episode_index=episode)
    except StagingError:
        if episode not in writer.completed_episodes():
            raise
        # staged meanwhile by a process of an interrupted run: same bytes (deterministic)
    return record


# ----------------------------------------------------------------------------- planning


class _Runner:
    """Runs jobs in this process (workers = 1) or in a ``spawn`` process pool."""

    def __init__(self, workers: int):
        self.workers = int(workers)
        self.pool = None
        if self.workers > 1:
            self.pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                            initializer=_worker_init, initargs=(os.getpid(),))

    def map(self, fn, jobs: Sequence[tuple], on_result: Callable[[Any], None]) -> list[Any]:
        if self.pool is None:
            out = []
            for job in jobs:
                out.append(fn(*job))
                on_result(out[-1])
            return out
        futures = {self.pool.submit(fn, *job): n for n, job in enumerate(jobs)}
        out: list[Any] = [None] * len(jobs)
        try:
            for fut in as_completed(futures):
                out[futures[fut]] = fut.result()
                on_result(out[futures[fut]])
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
        return out

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def _plan(cfg: CollectConfig, root: Path, runner: _Runner, progress: bool
          ) -> tuple[list[tuple[int, bool | None]], list[dict[str, Any]]]:
    """Episode -> (attempt, expected success or None), and the skipped attempts."""
    n, c = int(cfg.episodes), cfg.classes
    if not cfg.probing:
        return [(i, None) for i in range(n)], []
    need = [len(range(k, n, c)) for k in range(c)]  # episodes per class
    probes: dict[int, dict[str, Any]] = {}
    pdir = root / WORK_DIR / "probe"
    if pdir.is_dir():
        for p in sorted(pdir.glob("attempt_*.json")):
            rec = _load(p)
            if rec is not None:
                probes[int(rec["attempt"])] = rec
    cap = _MAX_ATTEMPTS_PER_EPISODE * n + 10

    def ok(rec: dict[str, Any]) -> bool:
        return bool(rec["usable"]) and (bool(rec["success"]) or not cfg.only_success)

    def scan() -> tuple[list[list[int]], list[int]]:
        """Chosen attempts per class so far, and each class's first unprobed attempt."""
        per: list[list[int]] = [[] for _ in range(c)]
        frontier = [cap] * c
        for k in range(c):
            a = k
            while len(per[k]) < need[k] and a < cap:
                rec = probes.get(a)
                if rec is None:
                    break
                if ok(rec):
                    per[k].append(a)
                a += c
            frontier[k] = a
        return per, frontier

    bar = tqdm(total=n, desc=f"probe {cfg.task}", unit="ep", disable=not progress, leave=False)
    try:
        while True:
            per, frontier = scan()
            bar.n = sum(len(p) for p in per)
            bar.refresh()
            deficit = [need[k] - len(per[k]) for k in range(c)]
            if max(deficit) <= 0:
                break
            todo = []
            for k in range(c):
                if deficit[k] > 0:
                    todo += [a for a in range(frontier[k], cap, c)][: max(deficit[k], runner.workers)]
            if not todo:
                raise RuntimeError(
                    f"collect {cfg.task}: only {sum(len(p) for p in per)} of {n} episodes after "
                    f"{cap} attempts ({'successful' if cfg.only_success else 'usable'} ones)")
            todo.sort()
            for rec in runner.map(_job_probe, [(cfg, str(root), a) for a in todo], lambda r: None):
                probes[int(rec["attempt"])] = rec
    finally:
        bar.close()
    plan: list[tuple[int, bool | None]] = []
    for i in range(n):
        a = per[i % c][i // c]
        plan.append((a, bool(probes[a]["success"])))
    used = {a for a, _ in plan}
    skipped = []
    for k in range(c):
        last = max((a for a in used if a % c == k), default=-1)
        for a in range(k, last, c):
            if a not in used:
                r = probes[a]
                skipped.append({"attempt": a, "seed": r["seed"], "subtask": r["subtask"],
                                "reason": r["reason"] or "failed"})
    skipped.sort(key=lambda r: r["attempt"])
    return plan, skipped


# ----------------------------------------------------------------------------- collect


def read_collection(root: str | os.PathLike) -> dict[str, Any]:
    """``meta/collection.json`` of a collected dataset (settings and per-episode records)."""
    return load_json(Path(root) / COLLECTION_FILE)


def _remove(path: Path) -> None:
    """Delete a folder: renamed aside first, so a kill mid-way never leaves half of it in place."""
    if not path.exists():
        return
    aside = path.with_name(f"{path.name}.removing")
    if aside.exists():
        shutil.rmtree(aside, ignore_errors=True)
    os.replace(path, aside)
    shutil.rmtree(aside, ignore_errors=True)


def _cleanup(root: Path, staging: bool = True) -> None:
    """Remove what a finished collection leaves: leftovers, and the staging area if ``staging``."""
    for name in (STAGING, WORK_DIR) if staging else ():
        _remove(root / name)
    for pattern in (".build-*", ".old-*", "*.removing"):
        for p in root.glob(pattern):
            shutil.rmtree(p, ignore_errors=True)


def _check_out_folder(root: Path) -> None:
    """Refuse an output that is a file, or a non-empty folder that is not a collection.

    A collection writes ``meta/``, ``data/``, ``.staging/`` and ``.collect/`` into its folder
    (and cleans up its own temp folders there): pointing ``--out`` at an unrelated folder
    must not mix (or later clean up) anything in it.
    """
    if not root.exists():
        return
    if not root.is_dir():
        raise ConfigError(f"--out {root}: exists and is not a folder")
    names = {p.name for p in root.iterdir()} - {LOCK_NAME}
    if not names or names & {WORK_DIR, STAGING} or (root / COLLECTION_FILE).is_file():
        return  # empty, a collection in progress, or a finished one
    what = ("a dataset that wamlab did not collect" if (root / "meta" / "info.json").is_file()
            else f"files that are not a wamlab collection ({', '.join(sorted(names)[:5])})")
    raise ConfigError(f"--out {root}: the folder holds {what}; collect into an empty or new folder")


def _complete(root: Path, cfg: CollectConfig) -> dict[str, Any] | None:
    """The collection record if ``root`` already holds this collection, complete."""
    done = _load(root / COLLECTION_FILE)
    if done is None or not (root / "meta/info.json").is_file():
        return None
    old = done.get("settings") if isinstance(done.get("settings"), dict) else {}
    if old != cfg.identity():
        diff = {k: (old.get(k), v) for k, v in cfg.identity().items() if old.get(k) != v}
        raise StagingError(
            f"{root} holds a finished dataset of {done['summary']['episodes']} episodes collected with "
            f"other settings (theirs, yours: {diff}); it is kept as it is: collect these settings "
            "into another --out")
    if int(done["summary"]["episodes"]) != int(cfg.episodes):
        if (root / STAGING).is_dir():
            return None  # extend it (kept staging)
        raise StagingError(
            f"{root} holds a finished dataset of {done['summary']['episodes']} episodes of this "
            f"collection, not {cfg.episodes}; it is kept as it is (rerun with --episodes "
            f"{done['summary']['episodes']} to use it). Its staging area is gone, so it cannot be "
            "extended: collect into another --out (with --keep-staging to allow extending later)")
    return done


def collect(cfg: CollectConfig, out: str | os.PathLike, *, workers: int = 1,
            progress: bool = True, keep_staging: bool = False,
            log: Callable[[str], None] | None = None) -> CollectResult:
    """Record ``cfg.episodes`` expert episodes into the dataset ``out`` (see module doc).

    Resumes an interrupted run of the same settings; a complete one is left as it is.
    """
    t0 = time.perf_counter()
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ConfigError(f"workers must be a positive int, got {workers!r}")
    workers = cap_workers(int(workers), cfg.episodes, log=log)
    root = Path(out)
    _check_out_folder(root)
    with OutputLock(root, what="wamlab collect"):
        return _collect_locked(cfg, root, workers, progress, keep_staging, log, t0)


def cap_workers(workers: int, episodes: int, *, log: Callable[[str], None] | None = None) -> int:
    """``workers`` bounded by the episodes and the CPU cores (more only slow the run down);
    a note says so when the request is lowered."""
    limit = max(1, min(int(episodes), cpu_cores()))
    if workers > limit:
        note = (f"wamlab collect: --workers {workers} lowered to {limit} "
                f"({cpu_cores()} CPU core(s), {episodes} episode(s))")
        (log or _note)(note)
        return limit
    return workers


def _note(text: str) -> None:
    print(text, file=sys.stderr)


def _collect_locked(cfg: CollectConfig, root: Path, workers: int, progress: bool, keep_staging: bool,
                    log: Callable[[str], None] | None, t0: float) -> CollectResult:
    done = _complete(root, cfg)
    if done is not None:
        _cleanup(root, staging=not keep_staging)
        return CollectResult(root, int(done["summary"]["episodes"]), int(done["summary"]["frames"]),
                             int(done["summary"]["successes"]), time.perf_counter() - t0,
                             skipped=True, records=done["episodes"])
    settings_path = root / WORK_DIR / "settings.json"
    old = _load(settings_path)
    if old is not None and old != cfg.identity():
        diff = {k: (old.get(k), v) for k, v in cfg.identity().items() if old.get(k) != v}
        raise StagingError(f"{root} holds an unfinished collection with other settings "
                         f"(old, new: {diff}); rerun it with its settings or use another --out")
    fps = int(round(1.0 / CONTROL_DT))
    robot_type = "unitree_g1" if cfg.embodiment == "robot" else "cmu_humanoid"
    features = dataset_features(cfg)
    writer = DatasetWriter(root, fps, features, robot_type=robot_type)
    save_json(settings_path, cfg.identity())
    staged = writer.completed_episodes()
    extra = sorted(i for i in staged if i >= cfg.episodes)
    if extra:
        raise StagingError(f"{root} has {len(staged)} staged episodes, more than episodes="
                         f"{cfg.episodes}; rerun with --episodes {max(staged) + 1} or more")
    feats_json = {k: v.to_json() for k, v in features.items()}
    runner = _Runner(workers)
    try:
        plan, skipped = _plan(cfg, root, runner, progress)
        todo = [i for i in range(cfg.episodes) if i not in staged]
        bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), unit="ep",
                   desc=f"collect {cfg.task} ({cfg.embodiment})", disable=not progress)
        token = secrets.token_hex(8)
        jobs = [(cfg, str(root), fps, feats_json, robot_type, token, i, plan[i][0], plan[i][1])
                for i in todo]
        try:
            runner.map(_job_record, jobs, lambda r: bar.update(1))
        finally:
            bar.close()
    finally:
        runner.close()

    records = []
    for i in range(cfg.episodes):
        path = root / WORK_DIR / "episodes" / _name("episode", i)
        rec = _load(path)
        if rec is None or rec["attempt"] != plan[i][0]:
            found = ("no record" if rec is None else
                     f"a record of attempt {rec['attempt']} (seed {rec.get('seed')}), not attempt {plan[i][0]}")
            raise StagingError(
                f"{root}: staged episode {i} has {found} in {path.parent}; it was staged by another "
                f"collection. Nothing was finalized: remove {root / STAGING / f'episode_{i:06d}.json'} "
                "(that one staged episode) and rerun the same command to record it again")
        records.append(rec)
    writer.finalize()
    frames = sum(int(r["length"]) for r in records)
    successes = sum(bool(r["success"]) for r in records)
    save_json(root / COLLECTION_FILE, {
        "format": FORMAT,
        "settings": cfg.identity(),
        "fps": fps,
        "features": list(features),
        "summary": {"episodes": cfg.episodes, "frames": frames, "successes": successes,
                    "attempts_used": 1 + max(a for a, _ in plan)},
        "episodes": records,
        "skipped_attempts": skipped,
    })
    if not keep_staging:
        _cleanup(root)
    res = CollectResult(root, cfg.episodes, frames, successes, time.perf_counter() - t0,
                        records=records)
    if log is not None:
        log(f"collected {res.episodes} episodes ({res.successes} successful), {res.frames} frames "
            f"in {res.wall_s:.1f} s ({res.frames_per_s:.1f} frames/s) -> {root}")
    return res


def flow_window_starts(windows, window: int = FLOW_WINDOW) -> list[int]:
    """Sample indices of a :class:`~wamlab.data.windows.WindowDataset` whose frame starts a
    track query window (frames ``0, T, 2T, ...`` of every selected episode)."""
    out: list[int] = []
    start = 0
    for ep in windows.episodes:
        length = windows.dataset.episode_length(int(ep))
        out.extend(start + t for t in range(0, length, int(window)))
        start += length
    return out


def dataset_size(root: str | os.PathLike) -> int:
    """Bytes of every file under ``root``."""
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())
