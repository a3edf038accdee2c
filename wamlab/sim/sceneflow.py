"""Ground-truth point tracks and cumulative 3D scene flow from the simulator (FLOMO §3.2-3.3).

FLOMO §3.2 places query points on a regular grid over the first frame of a ``T = 16``
window (Q = 4096 = 64 x 64 there), lifts them to 3D, tracks them through the window and
expresses every track in the **camera frame of the window's first frame**. Ego-motion of
the camera then gives no flow. Its target is the *cumulative* scene flow (Eq. 2)

    F_i(u, v) = p_i(u, v) - p_0(u, v),     F_0 = 0.

FLOMO gets tracks from a learned 3D tracker. Here they are exact. A grid pixel is
back-projected with the rendered depth, attached to the body that the segmentation says
it lies on, and stored in that body's local frame (``data.xpos/xmat`` at frame 0). At
frame t it is ``p_t = xpos_t[b] + xmat_t[b] @ local``. Points on the world body (floor,
static furniture) have zero flow; background pixels (no geom) give no point.

§3.3 renders ``F`` as an RGB video. Each channel is clipped to its per-dataset 1st/99th
percentile range ``[lo, hi]`` (``flow_percentiles``) and mapped linearly to [0, 255]
(``flow_to_rgb``). ``rgb_to_flow`` inverts this for visualisation. For values inside
``[lo, hi]`` the quantisation error is at most ``(hi - lo) / 510`` per channel (half a
step of ``(hi - lo) / 255``, see ``flow_quantisation_error``); values outside are clipped.

Frames and shapes: world frame z up; camera frames OpenCV (``wamlab.sim.camera``); tracks
``[T, N, 3]``; visibility ``bool [T, N]``; pixel coordinates ``uv`` with pixel centres at
``+0.5``. A point is **visible** at frame t when it projects inside the image in front of
the camera, its depth is not more than ``tol`` behind the rendered depth at that pixel
(not occluded), and (if a segmentation is given) that pixel shows the point's own body.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from wamlab.sim.camera import backproject, project

__all__ = [
    "FLOMO_WINDOW",
    "QueryPoints",
    "SceneFlowRecorder",
    "SceneFlowWindow",
    "body_poses",
    "cumulative_flow",
    "flow_percentiles",
    "flow_quantisation_error",
    "flow_to_rgb",
    "grid_pixels",
    "rgb_to_flow",
    "sample_query_points",
    "scatter_to_grid",
    "to_camera_frame",
    "track_points",
    "visibility",
]

FLOMO_WINDOW = 16
"""Window length T of FLOMO §3.2."""


@dataclass
class QueryPoints:
    """Query points of one window, sampled on its first frame."""

    uv: np.ndarray  # [N, 2] pixel coordinates in frame 0 (pixel centres)
    body: np.ndarray  # [N] int, body id each point is attached to
    local: np.ndarray  # [N, 3] position in that body's frame
    world: np.ndarray  # [N, 3] world position at frame 0
    grid_index: np.ndarray  # [N] int, flat index into the (Gh, Gw) query grid
    grid: tuple[int, int]  # (Gh, Gw)

    def __len__(self) -> int:
        return int(self.body.shape[0])


def body_poses(data) -> tuple[np.ndarray, np.ndarray]:
    """Copy of ``(data.xpos [nbody, 3], data.xmat [nbody, 3, 3])``."""
    xpos = np.array(data.xpos, np.float64)
    return xpos, np.array(data.xmat, np.float64).reshape(xpos.shape[0], 3, 3)


def _as_poses(poses) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(poses, "xpos") and hasattr(poses, "xmat"):
        return body_poses(poses)
    xpos, xmat = (np.asarray(a, np.float64) for a in poses)
    xmat = xmat.reshape(*xpos.shape[:-1], 3, 3)
    return xpos, xmat


def grid_pixels(height: int, width: int, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices ``[Gh], [Gw]`` of a regular ``grid`` over an ``H x W`` image.

    Cell ``k`` of ``G`` cells picks pixel ``floor((k + 0.5) * size / G)``; ``G = size``
    picks every pixel.
    """
    gh, gw = int(grid[0]), int(grid[1])
    if not (0 < gh <= height and 0 < gw <= width):
        raise ValueError(f"grid must be within (1..{height}, 1..{width}), got {grid}")
    rows = np.floor((np.arange(gh) + 0.5) * height / gh).astype(np.int64)
    cols = np.floor((np.arange(gw) + 0.5) * width / gw).astype(np.int64)
    return rows, cols


def sample_query_points(
    depth: np.ndarray,
    seg_body: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    grid: tuple[int, int] = (64, 64),
    bodies: Iterable[int] | None = None,
    *,
    body_poses0: tuple[np.ndarray, np.ndarray] | object,
) -> QueryPoints:
    """Grid pixels of the first frame -> 3D points attached to the bodies they lie on.

    Args:
        depth: ``[H, W]`` camera-z depth (metres) of frame 0.
        seg_body: ``[H, W]`` body id per pixel (-1 background), e.g. ``Renderer`` ``seg``.
        K, T_world_cam: intrinsics and OpenCV pose of the camera at frame 0.
        grid: ``(Gh, Gw)`` query grid (FLOMO: 64 x 64).
        bodies: keep only points on these body ids (``None``: every body, world included).
        body_poses0: ``(xpos [nbody, 3], xmat [nbody, 3, 3] or [nbody, 9])`` at frame 0, or
            an ``MjData`` to read them from.
    """
    depth = np.asarray(depth)
    seg_body = np.asarray(seg_body)
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got {depth.shape}")
    if seg_body.shape != depth.shape:
        raise ValueError(f"seg_body must match depth {depth.shape}, got {seg_body.shape}")
    H, W = depth.shape
    rows, cols = grid_pixels(H, W, grid)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    gidx = np.arange(rr.size).reshape(rr.shape)
    rr, cc, gidx = rr.ravel(), cc.ravel(), gidx.ravel()
    b = seg_body[rr, cc].astype(np.int64)
    z = depth[rr, cc]
    keep = (b >= 0) & np.isfinite(z) & (z > 0)
    if bodies is not None:
        keep &= np.isin(b, np.fromiter(bodies, dtype=np.int64))
    rr, cc, gidx, b = rr[keep], cc[keep], gidx[keep], b[keep]
    uv = np.stack([cc + 0.5, rr + 0.5], axis=-1).astype(np.float64)
    world = backproject(depth, K, T_world_cam, uv) if len(b) else np.zeros((0, 3))
    xpos, xmat = _as_poses(body_poses0)
    if xpos.ndim != 2 or (len(b) and b.max() >= xpos.shape[0]):
        raise ValueError(
            f"body_poses0 must be per body [nbody, 3] covering the segmentation ids, got {xpos.shape}"
        )
    local = np.einsum("nji,nj->ni", xmat[b], world - xpos[b])  # R_b^T (p - x_b)
    return QueryPoints(
        uv=uv, body=b, local=local, world=world, grid_index=gidx, grid=(len(rows), len(cols))
    )


def track_points(query: QueryPoints, body_poses_over_time) -> np.ndarray:
    """World tracks ``[T, N, 3]`` of the query points moving rigidly with their bodies.

    ``body_poses_over_time``: ``(xpos [T, nbody, 3], xmat [T, nbody, 3, 3] or [T, nbody, 9])``.
    """
    xpos, xmat = _as_poses(body_poses_over_time)
    if xpos.ndim != 3 or xpos.shape[-1] != 3:
        raise ValueError(f"body_poses_over_time xpos must be [T, nbody, 3], got {xpos.shape}")
    b = query.body
    return xpos[:, b] + np.einsum("tnij,nj->tni", xmat[:, b], query.local)


def to_camera_frame(points_world: np.ndarray, T_world_cam0: np.ndarray) -> np.ndarray:
    """World points ``[..., 3]`` -> the (first frame's) OpenCV camera frame: ``R^T (p - t)``."""
    T = np.asarray(T_world_cam0, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_cam0 must be [4, 4], got {T.shape}")
    return (np.asarray(points_world, np.float64) - T[:3, 3]) @ T[:3, :3]


def cumulative_flow(p: np.ndarray) -> np.ndarray:
    """FLOMO Eq. 2: ``F_t = p_t - p_0`` for tracks ``[T, N, 3]`` (any fixed frame); ``F_0 = 0``."""
    p = np.asarray(p)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"p must be [T, ..., 3], got {p.shape}")
    return p - p[:1]


def visibility(
    points: np.ndarray,
    depth_images: np.ndarray,
    K: np.ndarray,
    T_world_cam_t: np.ndarray,
    seg_body_t: np.ndarray | None = None,
    body_of_point: np.ndarray | None = None,
    tol: float = 0.02,
) -> np.ndarray:
    """Per-frame visibility ``bool [T, N]`` of world tracks ``points [T, N, 3]``.

    Args:
        depth_images: ``[T, H, W]`` rendered camera-z depth per frame.
        K: ``[3, 3]`` intrinsics.
        T_world_cam_t: ``[T, 4, 4]`` camera pose per frame (or one ``[4, 4]`` for a fixed camera).
        seg_body_t: optional ``[T, H, W]`` body id images; with ``body_of_point [N]`` the
            pixel must show the point's own body.
        tol: depth slack in metres (a point may lie this far behind the rendered surface).
    """
    points = np.asarray(points, np.float64)
    depth_images = np.asarray(depth_images)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be [T, N, 3], got {points.shape}")
    T, N = points.shape[:2]
    if depth_images.ndim != 3 or depth_images.shape[0] != T:
        raise ValueError(f"depth_images must be [T={T}, H, W], got {depth_images.shape}")
    poses = np.asarray(T_world_cam_t, np.float64)
    if poses.shape == (4, 4):
        poses = np.broadcast_to(poses, (T, 4, 4))
    if poses.shape != (T, 4, 4):
        raise ValueError(f"T_world_cam_t must be [T={T}, 4, 4] or [4, 4], got {poses.shape}")
    check_seg = seg_body_t is not None
    if check_seg:
        seg_body_t = np.asarray(seg_body_t)
        if seg_body_t.shape != depth_images.shape:
            raise ValueError(
                f"seg_body_t must match depth_images {depth_images.shape}, got {seg_body_t.shape}"
            )
        if body_of_point is None or np.asarray(body_of_point).shape != (N,):
            raise ValueError(f"body_of_point must be [N={N}] when seg_body_t is given")
        body_of_point = np.asarray(body_of_point)
    H, W = depth_images.shape[1:]
    vis = np.zeros((T, N), dtype=bool)
    for t in range(T):
        uv, z = project(points[t], K, poses[t])
        ok = np.isfinite(uv).all(-1) & (z > 0)
        col = np.floor(np.where(ok, uv[:, 0], -1)).astype(np.int64)
        row = np.floor(np.where(ok, uv[:, 1], -1)).astype(np.int64)
        ok &= (col >= 0) & (col < W) & (row >= 0) & (row < H)
        rc, cc = np.where(ok, row, 0), np.where(ok, col, 0)
        ok &= z <= depth_images[t, rc, cc] + tol
        if check_seg:
            ok &= seg_body_t[t, rc, cc] == body_of_point
        vis[t] = ok
    return vis


def scatter_to_grid(
    values: np.ndarray, query: QueryPoints, fill: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-point values ``[T, N, C]`` -> grid images ``[T, Gh, Gw, C]`` plus a valid mask ``[Gh, Gw]``.

    Grid cells without a query point (background) get ``fill``. This yields FLOMO's dense
    flow video over the query grid.
    """
    values = np.asarray(values)
    if values.ndim != 3 or values.shape[1] != len(query):
        raise ValueError(f"values must be [T, N={len(query)}, C], got {values.shape}")
    gh, gw = query.grid
    out = np.full((values.shape[0], gh * gw, values.shape[2]), fill, dtype=values.dtype)
    out[:, query.grid_index] = values
    valid = np.zeros(gh * gw, dtype=bool)
    valid[query.grid_index] = True
    return out.reshape(values.shape[0], gh, gw, values.shape[2]), valid.reshape(gh, gw)


# ----------------------------------------------------------------------------- RGB encoding (§3.3)


def flow_percentiles(
    flows: np.ndarray | Sequence[np.ndarray],
    q: tuple[float, float] = (1.0, 99.0),
    masks: np.ndarray | Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dataset, per-channel clipping range ``(lo [3], hi [3])`` of cumulative flows.

    Args:
        flows: one array ``[..., 3]`` or a sequence of them (e.g. one per window).
        q: lower and upper percentiles (FLOMO: 1st / 99th).
        masks: optional boolean arrays matching ``flows`` without the channel axis; only
            selected vectors count (e.g. visible points, or frames t > 0).
    A degenerate channel (``hi == lo``) is widened by 1e-6 so the map stays invertible.
    """
    if not (0.0 <= q[0] < q[1] <= 100.0):
        raise ValueError(f"q must satisfy 0 <= q[0] < q[1] <= 100, got {q}")
    flow_list = [flows] if isinstance(flows, np.ndarray) else list(flows)
    mask_list = (
        None if masks is None else ([masks] if isinstance(masks, np.ndarray) else list(masks))
    )
    if mask_list is not None and len(mask_list) != len(flow_list):
        raise ValueError(
            f"masks must pair with flows: {len(mask_list)} masks for {len(flow_list)} flows"
        )
    chunks = []
    for i, f in enumerate(flow_list):
        f = np.asarray(f, np.float64)
        if f.shape[-1] != 3:
            raise ValueError(f"flows must be [..., 3], got {f.shape}")
        if mask_list is not None:
            f = f[np.asarray(mask_list[i], dtype=bool)]
        chunks.append(f.reshape(-1, 3))
    allf = np.concatenate(chunks, axis=0) if chunks else np.zeros((0, 3))
    if allf.shape[0] == 0:
        raise ValueError("flows: no flow vectors selected")
    lo = np.percentile(allf, q[0], axis=0)
    hi = np.percentile(allf, q[1], axis=0)
    hi = np.where(hi - lo < 1e-6, lo + 1e-6, hi)
    return lo, hi


def _check_range(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lo, np.float64).reshape(-1)
    hi = np.asarray(hi, np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"lo and hi must have 3 channels, got {lo.shape} and {hi.shape}")
    if np.any(hi <= lo):
        raise ValueError(f"hi must exceed lo per channel, got lo={lo}, hi={hi}")
    return lo, hi


def flow_to_rgb(F: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Cumulative flow ``[..., 3]`` -> ``uint8 [..., 3]``: per channel clip to ``[lo, hi]``, map to [0, 255]."""
    lo, hi = _check_range(lo, hi)
    F = np.asarray(F, np.float64)
    if F.shape[-1] != 3:
        raise ValueError(f"F must be [..., 3], got {F.shape}")
    x = (np.clip(F, lo, hi) - lo) / (hi - lo)
    return np.round(x * 255.0).astype(np.uint8)


def rgb_to_flow(rgb: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Inverse of ``flow_to_rgb`` (up to clipping and the quantisation of ``flow_quantisation_error``)."""
    lo, hi = _check_range(lo, hi)
    rgb = np.asarray(rgb)
    if rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be [..., 3], got {rgb.shape}")
    return lo + rgb.astype(np.float64) / 255.0 * (hi - lo)


def flow_quantisation_error(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Worst-case per-channel round-trip error ``(hi - lo) / 510`` for flows inside ``[lo, hi]``."""
    lo, hi = _check_range(lo, hi)
    return (hi - lo) / 510.0


# ----------------------------------------------------------------------------- recorder


@dataclass
class SceneFlowWindow:
    """Ground truth of one window of ``T`` frames (frame 0 = ``start``)."""

    query: QueryPoints
    tracks_world: np.ndarray  # [T, N, 3]
    tracks: np.ndarray  # [T, N, 3] in the OpenCV camera frame of frame 0
    flow: np.ndarray  # [T, N, 3] cumulative flow (Eq. 2) in that frame
    visible: np.ndarray  # bool [T, N]
    uv: np.ndarray  # [T, N, 2] projection into each frame's camera (nan behind it)
    K: np.ndarray  # [3, 3]
    T_world_cam: np.ndarray  # [T, 4, 4] camera pose per frame
    rgb: np.ndarray | None  # uint8 [T, H, W, 3] when recorded


class SceneFlowRecorder:
    """Record point tracks, cumulative scene flow and visibility over a rollout window.

    Usage::

        rec = SceneFlowRecorder(renderer, "head")
        rec.start(model, data)           # frame 0: sample the query grid
        while not rec.done:
            ...advance the simulation...
            rec.step(model, data)        # frames 1 .. T-1
        window = rec.result()

    Each frame renders depth and segmentation (for visibility) of ``camera`` through the
    ``wamlab.sim.render.Renderer``; the camera may move (a head camera), since flow is
    expressed in the frame-0 camera frame.
    """

    def __init__(
        self,
        renderer,
        camera: str,
        T: int = FLOMO_WINDOW,
        grid: tuple[int, int] = (64, 64),
        bodies: Iterable[int] | None = None,
        tol: float = 0.02,
        record_rgb: bool = False,
    ) -> None:
        if T < 1:
            raise ValueError(f"T must be >= 1, got {T}")
        renderer.camera_id(camera)  # validates the name
        self.renderer, self.camera, self.T = renderer, camera, int(T)
        self.grid = grid
        self.bodies = None if bodies is None else list(bodies)
        self.tol, self.record_rgb = float(tol), bool(record_rgb)
        self._query: QueryPoints | None = None
        self._frames: list = []
        self._poses: list[tuple[np.ndarray, np.ndarray]] = []

    @property
    def done(self) -> bool:
        return len(self._frames) >= self.T

    def _capture(self, data) -> None:
        frame = self.renderer.render(
            data, self.camera, rgb=self.record_rgb, depth=True, segmentation=True
        )
        self._frames.append(frame)
        self._poses.append(body_poses(data))

    def start(self, model, data) -> QueryPoints:
        """Begin a window at the current state (frame 0) and sample the query points."""
        if model is not self.renderer.model:
            raise ValueError("model must be the model the renderer was built for")
        self._frames, self._poses = [], []
        self._capture(data)
        f0 = self._frames[0]
        self._query = sample_query_points(
            f0.depth,
            f0.seg,
            f0.K,
            f0.T_world_cam,
            grid=self.grid,
            bodies=self.bodies,
            body_poses0=self._poses[0],
        )
        return self._query

    def step(self, model, data) -> bool:
        """Record the current state as the next frame; returns ``done``."""
        if self._query is None:
            raise RuntimeError("SceneFlowRecorder.step called before start")
        if self.done:
            raise RuntimeError(
                f"SceneFlowRecorder window is full (T={self.T}); call result() or start()"
            )
        self._capture(data)
        return self.done

    def result(self) -> SceneFlowWindow:
        """Tracks, flow and visibility of the recorded frames (requires ``done``)."""
        if self._query is None or not self.done:
            raise RuntimeError(f"SceneFlowRecorder has {len(self._frames)} of T={self.T} frames")
        q = self._query
        xpos = np.stack([p[0] for p in self._poses])
        xmat = np.stack([p[1] for p in self._poses])
        tracks_world = track_points(q, (xpos, xmat))
        poses = np.stack([f.T_world_cam for f in self._frames])
        K = self._frames[0].K
        tracks = to_camera_frame(tracks_world, poses[0])
        vis = visibility(
            tracks_world,
            np.stack([f.depth for f in self._frames]),
            K,
            poses,
            np.stack([f.seg for f in self._frames]),
            q.body,
            tol=self.tol,
        )
        uv = np.stack([project(tracks_world[t], K, poses[t])[0] for t in range(self.T)])
        rgb = np.stack([f.rgb for f in self._frames]) if self.record_rgb else None
        return SceneFlowWindow(
            query=q,
            tracks_world=tracks_world,
            tracks=tracks,
            flow=cumulative_flow(tracks),
            visible=vis,
            uv=uv,
            K=K,
            T_world_cam=poses,
            rgb=rgb,
        )
