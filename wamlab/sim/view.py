"""Watch a scripted expert solve a task in meshcat (``wamlab view``; DESIGN.md, "Live views").

``view_task`` builds the task's ``World``, mirrors it into meshcat once
(``wamlab.viz.meshcat_view.MeshcatView``) and then, for each episode, resets the world,
lets the task's scripted expert act (``wamlab.sim.experts``) and streams the pose of every
moving body after each control step, with sphere markers on the current subtask's
targets (green: the region or place to reach, orange: the object to act on).

Two outputs:

* **live**: a meshcat server on 127.0.0.1 (meshcat 0.3 binds loopback only; reach it
  from elsewhere with SSH port forwarding); the URL is printed. ``realtime`` paces the
  stream at the control rate.
* **record** (``record="out.html"``): no server at all. ``RecordingVisualizer`` stands in
  for ``meshcat.Visualizer``, keeps meshcat's scene tree itself (objects, last transforms)
  and writes the same self-contained static HTML that meshcat's server would produce
  (``Visualizer.static_html``), with the episodes as a meshcat animation (play it from the
  "Animations" folder of the viewer's control panel); the still scene is the final frame.
"""

from __future__ import annotations

import base64
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from wamlab.sim.experts import make_expert
from wamlab.sim.world import World, WorldConfig
from wamlab.viz.meshcat_view import MeshcatView

__all__ = [
    "EpisodeResult",
    "RecordingVisualizer",
    "stream_episode",
    "subtask_targets",
    "view_task",
]

MARKER_COLORS = {"region": 0x00CC44, "object": 0xFF8800}
MAX_ANIMATION_FRAMES = 600  # recorded frames over all episodes (subsampled beyond)


# ----------------------------------------------------------------------------- offline visualizer


class _Tree:
    """meshcat's server-side scene tree: per path the last object, properties and transform.

    ``walk()`` visits nodes depth-first, parents before children, children in creation
    order, as meshcat's server does when it writes a static page.
    """

    def __init__(self) -> None:
        self.nodes: dict[tuple[str, ...], dict[str, Any]] = {}
        self.children: dict[tuple[str, ...], dict[str, None]] = {(): {}}
        self.animation: bytes | None = None

    def node(self, path: tuple[str, ...]) -> dict[str, Any]:
        n = self.nodes.get(path)
        if n is None:
            for k in range(1, len(path) + 1):
                parent, child = path[: k - 1], path[k - 1]
                self.children.setdefault(parent, {})[child] = None
                self.children.setdefault(path[:k], {})
            n = self.nodes[path] = {"object": None, "properties": [], "transform": None}
        return n

    def delete(self, path: tuple[str, ...]) -> None:
        k = len(path)
        for p in [p for p in self.nodes if p[:k] == path]:
            del self.nodes[p]
        for p in [p for p in self.children if p[:k] == path and len(p) > k]:
            del self.children[p]
        if k == 0:
            self.children = {(): {}}
            self.animation = None
        else:
            self.children.get(path[:-1], {}).pop(path[-1], None)
            self.children[path] = {}

    def walk(self):
        stack = [()]
        while stack:
            path = stack.pop()
            if path in self.nodes:
                yield self.nodes[path]
            stack.extend(path + (c,) for c in reversed(list(self.children.get(path, ()))))


class RecordingVisualizer:
    """A server-less stand-in for ``meshcat.Visualizer`` that can write static HTML.

    Supports what ``MeshcatView`` uses (``vis[path]``, ``set_object``, ``set_transform``,
    ``set_property``, ``delete``) plus ``set_animation`` and ``static_html()``. Commands are
    lowered and msgpack-encoded exactly as meshcat sends them to its server.
    """

    def __init__(self, _tree: _Tree | None = None, _path=None) -> None:
        from meshcat.path import Path as MeshcatPath  # lazy: viewer-only dependency

        self._tree = _tree if _tree is not None else _Tree()
        self.path = _path if _path is not None else MeshcatPath(("meshcat",))

    def __getitem__(self, path: str) -> RecordingVisualizer:
        return RecordingVisualizer(self._tree, self.path.append(path))

    @staticmethod
    def _pack(command) -> bytes:
        import umsgpack  # lazy: viewer-only dependency (comes with meshcat)

        return umsgpack.packb(command.lower())

    def set_object(self, geometry, material=None) -> None:
        from meshcat.commands import SetObject  # lazy: viewer-only dependency

        node = self._tree.node(self.path.entries)
        node["object"] = self._pack(SetObject(geometry, material, self.path))
        node["properties"] = []

    def set_transform(self, matrix=None) -> None:
        from meshcat.commands import SetTransform  # lazy: viewer-only dependency

        matrix = np.eye(4) if matrix is None else np.asarray(matrix, dtype=np.float64)
        self._tree.node(self.path.entries)["transform"] = self._pack(
            SetTransform(matrix, self.path)
        )

    def set_property(self, key: str, value) -> None:
        from meshcat.commands import SetProperty  # lazy: viewer-only dependency

        self._tree.node(self.path.entries)["properties"].append(
            self._pack(SetProperty(key, value, self.path))
        )

    def set_animation(self, animation, play: bool = True, repetitions: int = 1) -> None:
        from meshcat.commands import SetAnimation  # lazy: viewer-only dependency

        self._tree.animation = self._pack(
            SetAnimation(animation, play=play, repetitions=repetitions)
        )

    def delete(self) -> None:
        self._tree.delete(self.path.entries)

    def url(self) -> str:
        return "(recording: no server)"

    def commands(self) -> list[bytes]:
        """The scene as meshcat commands, in the server's order (per node: object, properties, transform)."""
        out: list[bytes] = []
        for node in self._tree.walk():
            if node["object"] is not None:
                out.append(node["object"])
            out.extend(node["properties"])
            if node["transform"] is not None:
                out.append(node["transform"])
        if self._tree.animation is not None:
            out.append(self._tree.animation)
        return out

    def static_html(self) -> str:
        """A self-contained HTML page (viewer JS inlined) showing the recorded scene."""
        import meshcat  # lazy: viewer-only dependency

        js = (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text(
            encoding="utf-8"
        )
        cmds = "".join(
            'fetch("data:application/octet-binary;base64,{}").then(r => r.arrayBuffer())'
            ".then(b => viewer.handle_command_bytearray(new Uint8Array(b)));\n".format(
                base64.b64encode(c).decode("ascii")
            )
            for c in self.commands()
        )
        return (
            "<!DOCTYPE html>\n<html>\n<head><meta charset=utf-8><title>wamlab view</title>"
            "<style>body {margin: 0;} #meshcat-pane {width: 100vw; height: 100vh; overflow: hidden;}"
            '</style></head>\n<body>\n<div id="meshcat-pane"></div>\n'
            f"<script>\n{js}\n</script>\n"
            '<script>\nvar viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));\n'
            f"{cmds}</script>\n</body>\n</html>\n"
        )


# ----------------------------------------------------------------------------- targets


def _names_of(subtask) -> dict[str, list[str]]:
    """Region and object names of a ``tasks.Subtask`` (``target`` region, ``objects``)."""
    out: dict[str, list[str]] = {"region": [], "object": []}
    if subtask is None:
        return out
    target = getattr(subtask, "target", None)
    if isinstance(target, str):
        out["region"].append(target)
    objects = getattr(subtask, "objects", ()) or ()
    out["object"].extend(o for o in objects if isinstance(o, str))
    return out


def subtask_targets(world) -> dict[str, tuple[str, np.ndarray]]:
    """Marker points of the current subtask: ``{name: (kind, world position)}``.

    Regions resolve to the site ``region/<name>`` (or ``region/stand_<name>``, or a site
    of that name), objects to the body of that name; names that resolve to nothing are
    skipped.
    """
    model, data = world.model, world.data
    subtasks = list(getattr(world.task, "subtasks", ()) or ())
    idx = int(world.subtask_index())
    sub = subtasks[idx] if 0 <= idx < len(subtasks) else None
    out: dict[str, tuple[str, np.ndarray]] = {}
    S, B = mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY
    for kind, names in _names_of(sub).items():
        for name in names:
            pos = None
            if kind == "region":
                for cand in (f"region/{name}", f"region/stand_{name}", name):
                    i = mujoco.mj_name2id(model, S, cand)
                    if i >= 0:
                        pos = data.site_xpos[i].copy()
                        break
            if pos is None:
                i = mujoco.mj_name2id(model, B, name)
                if i >= 0:
                    pos = data.xpos[i].copy()
            if pos is not None:
                out[name] = (kind, pos)
    return out


# ----------------------------------------------------------------------------- streaming


@dataclass
class EpisodeResult:
    seed: int
    steps: int
    success: bool
    progress: float
    error: str | None = None
    wall_s: float = 0.0
    subtasks_done: list[bool] = field(default_factory=list)


class _Markers:
    def __init__(self, view) -> None:
        self.view = view
        self.shown: set[str] = set()

    def path(self, name: str) -> str:
        return f"{self.view.prefix}/overlays/target_{name.replace('/', '_')}"

    def update(self, targets: dict[str, tuple[str, np.ndarray]]) -> None:
        for name in self.shown - set(targets):
            self.view.vis[self.path(name)].delete()
        for name, (kind, pos) in targets.items():
            if name in self.shown:
                T = np.eye(4)
                T[:3, 3] = pos
                self.view.vis[self.path(name)].set_transform(T)
            else:
                self.view.set_marker(
                    f"target_{name.replace('/', '_')}", pos, radius=0.03, color=MARKER_COLORS[kind]
                )
        self.shown = set(targets)


def _expert_step(world, expert) -> None:
    if world.embodiment.name == "human":
        cmd = expert.act_human(world)
        if isinstance(cmd, dict):
            world.apply_human(**cmd)
        else:
            world.apply_human(*cmd)
    else:
        world.apply_action(expert.act(world))


def stream_episode(
    world,
    expert,
    view,
    seed: int,
    *,
    max_steps: int | None = None,
    realtime: bool = False,
    markers: bool = True,
    on_frame: Callable[[int], None] | None = None,
    linger_steps: int = 0,
) -> EpisodeResult:
    """Reset ``world`` with ``seed``, run ``expert`` and stream every control step to ``view``.

    Stops at success, when the expert is done, at a divergence, or after ``max_steps``
    (default: the task's). ``on_frame(t)`` is called after each streamed frame (t = 0 is
    the reset state); ``linger_steps`` extra expert steps are streamed after success.
    """
    t0 = time.perf_counter()
    world.reset(seed=seed)
    expert.reset(world)
    limit = max_steps or getattr(world.task, "max_steps", None) or world.config.max_steps or 1000
    mk = _Markers(view) if markers else None
    view.update(world.data)
    if mk is not None:
        mk.update(subtask_targets(world))
    if on_frame is not None:
        on_frame(0)
    dt = float(world.control_dt)
    steps, error, after = 0, None, -1
    next_t = time.perf_counter()
    while steps < limit:
        _expert_step(world, expert)
        steps += 1
        error = world.diverged()
        if error:
            break
        view.update(world.data)
        if mk is not None:
            mk.update(subtask_targets(world))
        if on_frame is not None:
            on_frame(steps)
        if realtime:
            next_t += dt
            time.sleep(max(0.0, next_t - time.perf_counter()))
        if after < 0 and (world.success() or getattr(expert, "done", False)):
            after = 0
        if after >= 0:
            if after >= linger_steps:
                break
            after += 1
    return EpisodeResult(
        seed=seed,
        steps=steps,
        success=bool(world.success()) if not error else False,
        progress=float(world.progress()) if not error else 0.0,
        error=error or None,
        wall_s=time.perf_counter() - t0,
        subtasks_done=[] if error else [bool(x) for x in world.subtasks_done()],
    )


class _AnimationRecorder:
    """Captures the moving bodies (and markers) of a ``MeshcatView`` into a meshcat Animation."""

    def __init__(self, view, data, fps: float, stride: int = 1) -> None:
        from meshcat.animation import Animation  # lazy: viewer-only dependency

        self.view, self.data = view, data
        self.anim = Animation(default_framerate=max(1, round(fps / stride)))
        self.stride = max(1, int(stride))
        self.frame = 0
        self.calls = 0

    def __call__(self, t: int) -> None:
        self.calls += 1
        if (self.calls - 1) % self.stride:
            return
        real = self.view.vis
        frame_vis = self.anim.at_frame(real, self.frame)
        self.view.vis = frame_vis
        try:
            self.view.update(self.data)
        finally:
            self.view.vis = real
        self.frame += 1

    def finish(self, vis) -> None:
        if self.frame > 1:
            vis.set_animation(self.anim, play=True, repetitions=1)


def view_task(
    task: str,
    *,
    embodiment: str = "robot",
    seed: int = 0,
    episodes: int = 1,
    realtime: bool = False,
    open_browser: bool = True,
    record: str | Path | None = None,
    vis: Any | None = None,
    max_steps: int | None = None,
    randomize: tuple[str, ...] | None = None,
    log: Callable[[str], None] = print,
    world=None,
) -> list[EpisodeResult]:
    """Stream ``episodes`` expert episodes of ``task`` (seeds ``seed, seed+1, ...``) to meshcat.

    ``vis``: a meshcat-like visualizer to use (tests pass a fake); otherwise a live
    server on 127.0.0.1 is started (its URL is logged and, with ``open_browser``, opened),
    or, with ``record``, a ``RecordingVisualizer`` whose static HTML (final frame + an
    animation of all episodes) is written to ``record``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if world is None:
        kw: dict[str, Any] = {"task": task, "embodiment": embodiment, "cameras": ("head",)}
        if randomize is not None:
            kw["randomize"] = tuple(randomize)
        world = World(WorldConfig(**kw))
    recording = record is not None
    if vis is None and recording:
        vis = RecordingVisualizer()
    view = MeshcatView(world.model, vis)  # vis None: starts the server on 127.0.0.1
    if not recording:
        log(f"meshcat: {view.url()}")
        if open_browser and hasattr(view.vis, "open"):
            view.vis.open()
    expert = make_expert(world)
    recorder = None
    if recording:
        limit = max_steps or getattr(world.task, "max_steps", None) or 1000
        stride = max(1, -(-(limit * episodes) // MAX_ANIMATION_FRAMES))
        recorder = _AnimationRecorder(
            view, world.data, fps=1.0 / float(world.control_dt), stride=stride
        )
    results = []
    for e in range(episodes):
        res = stream_episode(
            world, expert, view, seed + e, max_steps=max_steps, realtime=realtime, on_frame=recorder
        )
        results.append(res)
        status = (
            "success" if res.success else (f"error: {res.error}" if res.error else "not solved")
        )
        log(
            f"episode {e} (seed {res.seed}): {res.steps} steps, {status}, "
            f"progress {res.progress:.2f}, {res.wall_s:.1f} s"
        )
    if recording:
        recorder.finish(view.vis)
        out = Path(record)
        out.parent.mkdir(parents=True, exist_ok=True)
        html = view.vis.static_html()
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(html, encoding="utf-8")
        tmp.replace(out)
        log(f"recorded {len(results)} episode(s) to {out} ({len(html) / 1e6:.1f} MB)")
    return results
