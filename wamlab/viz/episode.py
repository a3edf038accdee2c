"""Look at a collected episode: Rerun time line, camera grid, frames, motion, scene flow, meshcat.

``wamlab view episode DIR --episode i`` (:func:`view_episode`) logs episode ``i`` of the
dataset in ``DIR`` (a :func:`wamlab.data.collect.collect` output, or any LeRobot v3
dataset with wamlab's keys) through :func:`wamlab.viz.rerun_log.log_episode`: the three
cameras' images and depth, the point tracks (``Points3D``, grey when not visible) and the
scene flow since the track window's first frame (``Arrows3D``, world frame), the motion
representation, the actions (only where ``action_available``) and the subtask labels, on
the ``frame`` / ``time`` time lines; the head camera's pose and intrinsics place its image
in the 3D view (``scene/head_camera``). To an ``.rrd`` file and/or a live viewer bound to
127.0.0.1 (:func:`wamlab.viz.rerun_log.serve_viewer`).

The notebook helpers (:func:`camera_grid`, :func:`frames_figure`, :func:`motion_figure`,
:func:`flow_rgb_window`, :func:`flow_figure`, :func:`meshcat_html`) keep the tour thin.
Scene flow is rendered as RGB with FLOMO §3.3's per-dataset 1st / 99th percentiles
(:func:`dataset_flow_percentiles`, over the visible points of every track window, in
the window's first head-camera frame).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import types
import uuid
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wamlab import keys
from wamlab.data import WamDataset
from wamlab.data.collect import (
    COLLECTION_FILE,
    FLOW_WINDOW,
    CollectConfig,
    flow_window_starts,
    read_collection,
)
from wamlab.data.features import depth_from_mm
from wamlab.data.recording import _env_state, expert_rollout, start_attempt
from wamlab.data.windows import WindowDataset
from wamlab.errors import ConfigError
from wamlab.io import atomic_write
from wamlab.sim.experts import make_expert
from wamlab.sim.motion import MotionSpec, decode_head_position, decode_local_ee
from wamlab.sim.sceneflow import flow_percentiles, flow_to_rgb
from wamlab.sim.view import RecordingVisualizer
from wamlab.sim.world import World, WorldConfig
from wamlab.viz import rerun_log
from wamlab.viz.meshcat_view import MeshcatView
from wamlab.viz.rerun_log import stop_viewer
from wamlab.viz.save import set_caption

__all__ = [
    "camera_grid",
    "dataset_flow_percentiles",
    "episode_label",
    "episode_streams",
    "flow_colour_key",
    "flow_figure",
    "flow_rgb_window",
    "frames_figure",
    "largest_flow_window",
    "log_dataset_episode",
    "meshcat_html",
    "motion_figure",
    "stop_viewer",
    "view_episode",
]

HEAD_CAMERA_PATH = "scene/head_camera"


def _window(ds, key: str) -> int:
    return int((ds.features[key].info or {}).get("window", FLOW_WINDOW))


def episode_streams(ds, episode: int) -> dict[str, Any]:
    """Episode ``episode`` of ``ds`` as :func:`~wamlab.viz.rerun_log.log_episode` input.

    Depth in metres; tracks as per-frame lists of their finite points; ``observation.
    scene_flow`` the world-frame flow since the frame's track window start; actions only
    if ``action_available`` holds somewhere in the episode.
    """
    feats = ds.features
    want = [k for k in feats if k.startswith(keys.OBS_IMAGES + ".") or k.startswith(keys.OBS_DEPTH + ".")]
    want += [k for k in (keys.OBS_MOTION, keys.OBS_STATE, keys.ACTION, keys.ACTION_AVAILABLE, keys.SUBTASK_INDEX,
                         keys.SUBTASK, keys.OBS_TRACKS, keys.OBS_TRACKS_VISIBLE) if k in feats]
    ep = ds.episode(episode, want)
    out: dict[str, Any] = {}
    for k in want:
        if k.startswith(keys.OBS_DEPTH + "."):
            out[k] = depth_from_mm(ep[k])
        elif k in (keys.OBS_TRACKS, keys.OBS_TRACKS_VISIBLE, keys.ACTION_AVAILABLE):
            continue
        elif k == keys.ACTION:
            avail = ep.get(keys.ACTION_AVAILABLE)
            if avail is None or np.asarray(avail).any():
                out[k] = ep[k]
        else:
            out[k] = ep[k]
    if keys.OBS_TRACKS in ep:
        p = np.asarray(ep[keys.OBS_TRACKS], np.float32)
        vis = (np.asarray(ep[keys.OBS_TRACKS_VISIBLE], bool) if keys.OBS_TRACKS_VISIBLE in ep
               else np.ones(p.shape[:2], bool))
        T = _window(ds, keys.OBS_TRACKS)
        pts, seen, flow = [], [], []
        for t in range(len(p)):
            p0 = p[t - t % T]
            ok = np.isfinite(p[t]).all(-1)
            pts.append(p[t][ok])
            seen.append(vis[t][ok])
            flow.append(p[t][ok] - p0[ok])
        out[rerun_log.TRACKS], out[rerun_log.TRACKS_VISIBLE], out[rerun_log.SCENE_FLOW] = pts, seen, flow
    return out


def log_dataset_episode(rec, ds, episode: int, prefix: str = "") -> int:
    """Log episode ``episode`` of ``ds`` into the Rerun recording ``rec``; returns its frames."""
    import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

    names = {}
    for k in (keys.ACTION, keys.OBS_STATE):
        spec_names = getattr(ds.features.get(k), "names", None) if k in ds.features else None
        if isinstance(spec_names, list | tuple) and all(isinstance(x, str) for x in spec_names):
            names[k] = list(spec_names)
    n = rerun_log.log_episode(rec, episode_streams(ds, episode), fps=float(ds.fps), prefix=prefix,
                              names=names)
    pose_k, k_k = keys.camera_pose_key("head"), keys.intrinsics_key("head")
    if pose_k in ds.features and k_k in ds.features:
        cam = ds.episode(episode, [pose_k, k_k, keys.image_key("head")])
        root = f"{prefix.rstrip('/')}/" if prefix else ""
        h, w = cam[keys.image_key("head")].shape[1:3]
        for t in range(n):
            rec.set_time("frame", sequence=t)
            rec.set_time("time", duration=t / float(ds.fps))
            T = np.asarray(cam[pose_k][t], np.float64)
            rec.log(f"{root}{HEAD_CAMERA_PATH}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            rec.log(f"{root}{HEAD_CAMERA_PATH}",
                    rr.Pinhole(image_from_camera=np.asarray(cam[k_k][t], np.float64),
                               resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF))
            rec.log(f"{root}{HEAD_CAMERA_PATH}", rr.Image(cam[keys.image_key("head")][t]))
    return n


def view_episode(root: str | os.PathLike, episode: int, *, save: str | os.PathLike | None = None,
                 serve: bool = False, log=print) -> dict[str, Any]:
    """Log episode ``episode`` of the dataset ``root`` to ``save`` (.rrd) and/or a live viewer.

    Without either, saves ``<dataset folder name>_episode<i>.rrd`` in the working directory.
    Returns ``{"frames", "rrd", "viewer": (process, grpc_url, web_url) or None, "recording"}``;
    the caller owns the viewer process and the recording streaming to it: end both with
    :func:`wamlab.viz.rerun_log.close_live` (recording first, so Rerun prints no ERROR lines).
    """
    ds = WamDataset(root)
    if isinstance(episode, bool) or not isinstance(episode, int | np.integer) or not 0 <= int(episode) < ds.num_episodes:
        raise ConfigError(f"--episode {episode}: {root} has episodes 0..{ds.num_episodes - 1}")
    if save is None and not serve:
        save = Path.cwd() / f"{Path(root).resolve().name}_episode{int(episode)}.rrd"
    if save is not None and Path(save).suffix != ".rrd":
        raise ConfigError(f"--save {save}: Rerun recordings end in .rrd")
    viewer = rerun_log.serve_viewer() if serve else None
    rec = None
    try:
        app = f"wamlab-{Path(root).resolve().name}-episode{int(episode)}"
        if save is not None and viewer is not None:  # both sinks at once
            import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

            rec = rerun_log.open_recording(app)
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            rec.set_sinks(rr.FileSink(str(save)), rr.GrpcSink(viewer[1]))
        else:
            rec = rerun_log.open_recording(app, save=save, connect=viewer[1] if viewer else None)
        n = log_dataset_episode(rec, ds, int(episode))
        rec.flush()
        if viewer is None:
            rec.disconnect()  # closes the .rrd file
    except BaseException:  # Ctrl-C while logging too: what is queued reaches the viewer first
        if viewer is not None:
            rerun_log.close_live(rec, viewer[0])
        raise
    if save is not None:
        log(f"episode {episode} of {root}: {n} frames -> {save}")
    if viewer is not None:
        log(f"rerun viewer: {viewer[2]} (gRPC {viewer[1]})")
    return {"frames": n, "rrd": None if save is None else Path(save), "viewer": viewer,
            "recording": rec}


# ----------------------------------------------------------------------------- notebook helpers


def camera_grid(task: str, *, seed: int = 0, embodiment: str = "robot", size: int = 192,
                steps: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The world of ``task`` at ``seed`` (after ``steps`` expert steps) from the overview,
    head and both wrist cameras: ``(2x2 grid image, {camera: image})``."""
    cams = ("overview", *keys.CAMERAS)
    world = World(WorldConfig(task=task, embodiment=embodiment, cameras=cams, image_size=int(size)))
    try:
        world.reset(seed)
        expert = make_expert(world)
        expert.reset(world)
        for _ in range(int(steps)):
            if world.is_human:
                world.apply_human(*expert.act_human(world))
            else:
                world.apply_action(expert.act(world))
        images = {c: world.renderer.render(world.data, c).rgb for c in cams}
    finally:
        world.close()
    grid = np.concatenate([np.concatenate([images[cams[0]], images[cams[1]]], 1),
                           np.concatenate([images[cams[2]], images[cams[3]]], 1)], 0)
    return grid, images


BODY_NAMES = {"unitree_g1": "Unitree G1", "cmu_humanoid": "CMU humanoid"}
"""Display names of the datasets' ``robot_type`` (``meta/info.json``)."""


def episode_label(ds, episode: int) -> str:
    """Which embodiment, task and dataset episode ``episode`` of ``ds`` is, for captions:
    ``"robot embodiment (Unitree G1), task PutInBowl, episode 0 of PutInBowl-robot"``."""
    settings = read_collection(ds.root).get("settings", {}) if (Path(ds.root) / COLLECTION_FILE).is_file() else {}
    embodiment = settings.get("embodiment")
    if embodiment is None and keys.EMBODIMENT in ds.features:
        embodiment = str(np.asarray(ds.episode(episode, [keys.EMBODIMENT])[keys.EMBODIMENT])[0])
    body = BODY_NAMES.get(ds.robot_type, ds.robot_type) if ds.robot_type else None
    who = f"{embodiment} embodiment" if embodiment else "embodiment"
    who = f"{who} ({body})" if body else who
    task = f", task {settings['task']}" if settings.get("task") else ""
    return f"{who}{task}, episode {int(episode)} of {Path(ds.root).resolve().name}"


def _instruction(ds, episode: int) -> str:
    tasks = ds.episode_tasks(episode)
    return tasks[0] if tasks else ""


def frames_figure(ds, episode: int, n: int = 6):
    """Matplotlib figure: the three cameras (rows) at ``n`` evenly spaced frames (columns),
    captioned (:func:`wamlab.viz.save.set_caption`) with the embodiment, task and episode."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    T = ds.episode_length(episode)
    idx = np.unique(np.linspace(0, T - 1, n).round().astype(int))
    cams = [c for c in keys.CAMERAS if keys.image_key(c) in ds.features]
    want = [keys.image_key(c) for c in cams]
    if keys.SUBTASK_INDEX in ds.features:
        want.append(keys.SUBTASK_INDEX)
    data = ds.episode_frames(episode, idx, want)
    fig, axes = plt.subplots(len(cams), len(idx), figsize=(1.8 * len(idx), 1.9 * len(cams)),
                             squeeze=False)
    for r, c in enumerate(cams):
        for j, t in enumerate(idx):
            ax = axes[r, j]
            ax.imshow(data[keys.image_key(c)][j])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                sub = f" · sub {int(data[keys.SUBTASK_INDEX][j])}" if keys.SUBTASK_INDEX in data else ""
                ax.set_title(f"t={t}{sub}", fontsize=8)
            if j == 0:
                ax.set_ylabel(c, fontsize=8)
    instruction = _instruction(ds, episode)
    fig.suptitle(f"episode {episode}: {instruction}", fontsize=9)
    fig.tight_layout()
    sub = ", sub = subtask index" if keys.SUBTASK_INDEX in data else ""
    return set_caption(fig, f"Camera frames of the {episode_label(ds, episode)}: the {', '.join(cams)} "
                            f"camera{'s' if len(cams) > 1 else ''} (rows) at {len(idx)} evenly spaced frames "
                            f"(columns; t = frame index{sub}). Instruction: \"{instruction}\"")


def motion_figure(ds, episode: int):
    """Matplotlib figure of the 22D motion representation of one episode and its decoding:
    the head trajectory g(m) seen from above and the local hand / foot positions l(m)
    (captioned with the embodiment, task and episode)."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    m = np.asarray(ds.episode(episode, [keys.OBS_MOTION])[keys.OBS_MOTION], np.float64)
    t = np.arange(len(m)) / float(ds.fps)
    g = decode_head_position(m)
    ee = decode_local_ee(m).reshape(len(m), 4, 3)
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.2))
    names = MotionSpec.NAMES
    for i in range(4):
        axes[0].plot(t, m[:, i], label=names[i])
    axes[0].set_title("root: planar vel, height, yaw rate")
    axes[0].legend(fontsize=6)
    for i in range(4, 10):
        axes[1].plot(t, m[:, i], label=names[i])
    axes[1].set_title("head tilt (6D rotation)")
    axes[1].legend(fontsize=6, ncol=2)
    for j, name in enumerate(MotionSpec.EE_NAMES):
        axes[2].plot(t, ee[:, j, 0], label=f"{name} x")
        axes[2].plot(t, ee[:, j, 2], "--", label=f"{name} z")
    axes[2].set_title("l(m): hands and feet in the head frame")
    axes[2].legend(fontsize=5, ncol=2)
    axes[3].plot(g[:, 0], g[:, 1], "-o", ms=2)
    axes[3].set_aspect("equal", adjustable="datalim")
    axes[3].set_title("g(m): head path (canonical frame, top view)")
    for ax in axes[:3]:
        ax.set_xlabel("s")
    fig.tight_layout()
    return set_caption(fig, f"Unified head-root motion representation (Being-M0.7 §3.2) of the "
                            f"{episode_label(ds, episode)}, against time: root planar velocity, height "
                            "and yaw rate; head tilt (6D rotation); l(m), the hands and feet in the head "
                            "frame; and g(m), the decoded head path seen from above (canonical frame).")


def _flow_windows(ds, episodes: Sequence[int] | None = None):
    T = _window(ds, keys.OBS_TRACKS)
    windows = WindowDataset(ds, horizon=0, keys=[], flow_window=T, episodes=episodes,
                            flow_camera_key=keys.camera_pose_key("head"))
    return windows, flow_window_starts(windows, T)


def dataset_flow_percentiles(ds, q: tuple[float, float] = (1.0, 99.0)) -> tuple[np.ndarray, np.ndarray]:
    """FLOMO §3.3 clipping range ``(lo, hi)`` of the dataset's cumulative flow (visible points,
    frames after each window's first, in that frame's head camera frame)."""
    windows, starts = _flow_windows(ds)
    flows, masks = [], []
    for i in starts:
        s = windows[i]
        f = s[keys.FUTURE_SCENE_FLOW].numpy()
        mask = (s[keys.FUTURE_TRACKS_VISIBLE].numpy() & ~s[keys.pad_key(keys.FUTURE_TRACKS)].numpy()[:, None]
                & np.isfinite(f).all(-1))
        mask[0] = False
        flows.append(np.nan_to_num(f))
        masks.append(mask)
    return flow_percentiles(flows, q=q, masks=masks)


def flow_rgb_window(ds, episode: int, window: int = 0, lo=None, hi=None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track window ``window`` of ``episode``: ``(head RGB [T, H, W, 3], flow RGB [T, G, G, 3],
    valid [T, G, G])`` with the flow clipped to ``(lo, hi)`` (default: the dataset's
    percentiles) and mapped by :func:`wamlab.sim.sceneflow.flow_to_rgb`; invalid cells black."""
    if lo is None or hi is None:
        lo, hi = dataset_flow_percentiles(ds)
    windows, starts = _flow_windows(ds, episodes=[episode])
    if not 0 <= window < len(starts):
        raise ConfigError(f"window {window}: episode {episode} has {len(starts)} track windows")
    s = windows[starts[window]]
    f = s[keys.FUTURE_SCENE_FLOW].numpy()
    valid = s[keys.FUTURE_TRACKS_VISIBLE].numpy() & np.isfinite(f).all(-1)
    pad = s[keys.pad_key(keys.FUTURE_TRACKS)].numpy()
    g = int(round(np.sqrt(f.shape[1])))
    rgb = flow_to_rgb(np.nan_to_num(f), lo, hi)
    rgb[~valid] = 0
    T = len(f)
    t0 = int(s[keys.FRAME_INDEX])
    idx = np.minimum(t0 + np.arange(T), ds.episode_length(episode) - 1)
    frames = ds.episode_frames(episode, idx, [keys.image_key("head")])[keys.image_key("head")]
    frames = frames.copy()
    frames[pad] = 0
    return frames, rgb.reshape(T, g, g, 3), valid.reshape(T, g, g)


FLOW_AXES = ("x (right)", "y (down)", "z (forward)")
"""The head camera's axes (OpenCV) that the R, G, B channels of a scene-flow image encode."""


def flow_colour_key(axes: Sequence[Any], lo, hi) -> None:
    """Draw the colour key of :func:`wamlab.sim.sceneflow.flow_to_rgb` on three matplotlib
    axes: for each channel, the colour of a flow along that camera axis alone, from ``lo`` to
    ``hi`` (metres; the other two components zero)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    for c, ax in enumerate(axes):
        f = np.zeros((1, 256, 3))
        f[0, :, c] = np.linspace(lo[c], hi[c], 256)
        ax.imshow(flow_to_rgb(f, lo, hi), aspect="auto", extent=(lo[c], hi[c], 0, 1), interpolation="nearest")
        ax.set_yticks([])
        ax.set_xticks([lo[c], hi[c]], [f"{lo[c]:+.2f}", f"{hi[c]:+.2f}"], fontsize=6)
        if lo[c] < 0 < hi[c]:
            ax.axvline(0.0, color="k", lw=0.6)
        ax.set_title(f"{'RGB'[c]}: {FLOW_AXES[c]}, m", fontsize=7, pad=2)


def flow_figure(ds, episode: int, window: int | None = None, n: int = 6, lo=None, hi=None):
    """Head frames (top) beside the scene flow as RGB (bottom) of one track window
    (default: :func:`largest_flow_window`), with the colour key (:func:`flow_colour_key`)
    at the right, captioned with the embodiment, task and episode."""
    import matplotlib.pyplot as plt  # lazy: matplotlib only when a figure is drawn

    if window is None:
        window = largest_flow_window(ds, episode)
    if lo is None or hi is None:
        lo, hi = dataset_flow_percentiles(ds)
    frames, rgb, _ = flow_rgb_window(ds, episode, window, lo, hi)
    idx = np.unique(np.linspace(0, len(frames) - 1, n).round().astype(int))
    fig = plt.figure(figsize=(1.8 * (len(idx) + 1), 3.8))
    grid = fig.add_gridspec(2, len(idx) + 1, width_ratios=[1.0] * len(idx) + [1.15])
    axes = np.array([[fig.add_subplot(grid[r, j]) for j in range(len(idx))] for r in range(2)])
    for j, t in enumerate(idx):
        axes[0, j].imshow(frames[t])
        axes[1, j].imshow(rgb[t], interpolation="nearest")
        axes[0, j].set_title(f"+{t}", fontsize=8)
        for r in range(2):
            axes[r, j].set_xticks([])
            axes[r, j].set_yticks([])
    axes[0, 0].set_ylabel("head RGB", fontsize=8)
    axes[1, 0].set_ylabel("flow (RGB)", fontsize=8)
    note = fig.add_subplot(grid[0, -1])
    note.set_axis_off()
    note.text(0.0, 0.5, "colour key (below):\nflow along one camera\naxis, clipped to the\ndataset's 1st-99th\n"
              "percentiles;\nblack: no visible point", fontsize=6.5, va="center", ha="left")
    key = grid[1, -1].subgridspec(3, 1, hspace=1.6)
    flow_colour_key([fig.add_subplot(key[c]) for c in range(3)], lo, hi)
    fig.suptitle(f"episode {episode}, track window {window}: cumulative scene flow F_t = p_t - p_0 "
                 "(head frame of the window's first frame)", fontsize=8)
    fig.tight_layout()
    return set_caption(fig, f"Cumulative scene flow F_t = p_t - p_0 (FLOMO §3.3) of the {episode_label(ds, episode)}, "
                            f"track window {window}, in the head camera frame of the window's first frame: "
                            "head RGB (top) and the flow as RGB (bottom) at frame offsets +t; R, G, B = the "
                            "flow along the camera's x (right), y (down), z (forward), each clipped to the "
                            "dataset's 1st-99th percentiles (colour key at the right); black: no visible point.")


def largest_flow_window(ds, episode: int) -> int:
    """The track window of ``episode`` whose visible points move the most (mean distance
    from the window's first to its last frame)."""
    ep = ds.episode(episode, [keys.OBS_TRACKS, keys.OBS_TRACKS_VISIBLE])
    p, vis = ep[keys.OBS_TRACKS], ep[keys.OBS_TRACKS_VISIBLE]
    T = _window(ds, keys.OBS_TRACKS)
    sizes = []
    for t0 in range(0, len(p), T):
        t1 = min(t0 + T - 1, len(p) - 1)
        d = np.linalg.norm(p[t1] - p[t0], axis=-1)
        ok = vis[t0] & np.isfinite(d)
        sizes.append(float(d[ok].mean()) if ok.any() else 0.0)
    return int(np.argmax(sizes))


class _Stop(Exception):
    pass


@contextlib.contextmanager
def deterministic_meshcat_uuids():
    """meshcat names every geometry and material by ``uuid.uuid1()`` (clock and MAC address),
    so two exports of the same scene differ byte for byte. Inside this block the ids are
    version-1-shaped UUIDs numbered from 1 in creation order instead."""
    import meshcat.geometry as mg  # lazy: meshcat only for an HTML recording

    counter = itertools.count(1)
    original = mg.uuid
    mg.uuid = types.SimpleNamespace(uuid1=lambda: uuid.UUID(int=next(counter), version=1))
    try:
        yield
    finally:
        mg.uuid = original


def meshcat_html(ds, episode: int, path: str | os.PathLike, window: int | None = None) -> Path:
    """A static meshcat page (:class:`wamlab.sim.view.RecordingVisualizer`) of ``episode``
    at the first frame of track window ``window`` (default: the one with the largest flow),
    with that window's tracks (points) and scene flow (arrows to its last frame).

    The state is reproduced by replaying the episode's seed with the scripted expert
    (``meta/collection.json``; the simulation is deterministic).
    """
    meta = read_collection(ds.root)
    settings = dict(meta["settings"])
    settings["randomize"] = tuple(settings["randomize"])
    cfg = CollectConfig(episodes=1, **settings)
    attempt = int(meta["episodes"][episode]["attempt"])
    if window is None:
        window = largest_flow_window(ds, episode)
    ep = ds.episode(episode, [keys.OBS_TRACKS, keys.OBS_TRACKS_VISIBLE])
    p, vis = ep[keys.OBS_TRACKS], ep[keys.OBS_TRACKS_VISIBLE]
    T = _window(ds, keys.OBS_TRACKS)
    starts = list(range(0, len(p), T))
    t0 = starts[window]
    t1 = min(t0 + T - 1, len(p) - 1)
    world, expert = start_attempt(cfg, attempt, render=False)
    try:
        count = [0]

        def on_frame(w):
            if count[0] == t0:
                raise _Stop
            count[0] += 1

        try:
            expert_rollout(world, expert, cfg.step_limit(), on_frame=on_frame)
        except _Stop:
            pass
        recorded = ds.episode_frames(episode, [t0], [keys.OBS_ENV_STATE])[keys.OBS_ENV_STATE][0]
        err = float(np.abs(_env_state(world, world.privileged()) - recorded).max())
        if err > 1e-3:
            warnings.warn(f"meshcat_html: the replay of episode {episode} differs from the recording "
                          f"by {err:.3g} (were the experts changed since it was collected?); the "
                          "scene is the replay's, the tracks are the recording's", stacklevel=2)
        vis_html = RecordingVisualizer()
        with deterministic_meshcat_uuids():  # the same episode gives the same page bytes
            view = MeshcatView(world.model, vis_html)
            view.update(world.data)
            ok = vis[t0] & np.isfinite(p[t0]).all(-1) & np.isfinite(p[t1]).all(-1)
            if ok.any():
                view.set_points("tracks", p[t0][ok], color=0x2266FF, size=0.012)
                view.set_arrows("scene_flow", p[t0][ok], p[t1][ok] - p[t0][ok])
    finally:
        world.close()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out, "w") as f:
        f.write(vis_html.static_html())
    return out
