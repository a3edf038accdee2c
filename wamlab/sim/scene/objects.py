"""The object catalogue: names, sizes, default placements, and the geoms of each object."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from wamlab.sim.scene.builder import COLORS, SpecBuilder
from wamlab.sim.scene.layout import LAYOUT, SUPPORTS, support_point
from wamlab.sim.transforms import euler_quat, yaw_quat

# Objects: name -> half height (so the origin sits at surface + half height)
OBJECT_HALF_HEIGHT: dict[str, float] = {
    "apple": 0.040,
    "bottle": 0.090,
    "cup": 0.050,
    "can": 0.060,
    "white_box": 0.040,
    "white_box_2": 0.040,
    "black_box": 0.040,
    "storage_bin": 0.070,
    "tote": 0.090,
    "bowl": 0.025,
    "block": 0.030,
    "banana": 0.018,
    "highlighter": 0.010,
}
DEFAULT_OBJECTS: tuple[str, ...] = (
    "apple",
    "bottle",
    "cup",
    "can",
    "white_box",
    "white_box_2",
    "black_box",
    "storage_bin",
    "tote",
    "bowl",
    "block",
)
OOD_OBJECTS: tuple[str, ...] = ("banana", "highlighter")
ALL_OBJECTS: tuple[str, ...] = DEFAULT_OBJECTS + OOD_OBJECTS
RISE_OBJECTS: tuple[str, ...] = ("apple", "bottle", "cup")  # RISE sim target categories

# Default placement: object -> (support, dx, dy, yaw) relative to the support centre.
# table_a's front edge is at x = 0.85 (dx = -0.40).
DEFAULT_PLACEMENT: dict[str, tuple[str, float, float, float]] = {
    "apple": ("table_a", -0.24, 0.10, 0.0),
    "bottle": ("table_a", -0.24, -0.10, 0.0),
    "cup": ("table_a", -0.24, 0.30, 0.0),
    "can": ("table_a", -0.24, -0.30, 0.0),
    "bowl": ("table_a", -0.24, 0.50, 0.0),
    "block": ("table_a", -0.30, -0.50, 0.0),
    "white_box": ("table_a", -0.12, 0.12, 0.0),
    "black_box": ("table_a", -0.12, -0.12, 0.0),
    "storage_bin": ("table_a", 0.22, 0.45, 0.0),
    "tote": ("table_a", 0.20, -0.45, 0.0),
    "white_box_2": ("cart", 0.18, 0.0, 0.0),
    "banana": ("table_a", -0.10, 0.40, 0.5 * math.pi),
    "highlighter": ("table_a", -0.10, -0.40, 0.5 * math.pi),
}


# --------------------------------------------------------------------------------------
# Objects


def free_body(b: SpecBuilder, name: str, pos, yaw: float):
    body = b.spec.worldbody.add_body(name=name, pos=list(pos), quat=list(yaw_quat(yaw)))
    body.add_freejoint(name=f"{name}/free")
    return body


def build_object(b: SpecBuilder, name: str, body) -> None:
    """Add the geoms of object ``name`` to ``body`` (origin at its geometric centre)."""
    mat = b.material(f"mat/{name}", COLORS[name])
    nc = {"contype": 0, "conaffinity": 0}
    if name == "apple":
        body.add_geom(
            name="apple/flesh",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[0.04, 0, 0],
            material=mat,
            density=700.0,
        )
        b.cylinder(body, "apple/stem", (0, 0, 0.045), 0.004, 0.012, "mat/legs", **nc)
    elif name == "bottle":
        b.cylinder(body, "bottle/body", (0, 0, 0), 0.032, 0.09, mat, density=500.0)
        b.cylinder(body, "bottle/neck", (0, 0, 0.115), 0.014, 0.025, mat, density=500.0)
        b.cylinder(body, "bottle/cap", (0, 0, 0.145), 0.016, 0.008, "mat/legs", density=500.0)
    elif name == "can":
        b.cylinder(body, "can/body", (0, 0, 0), 0.033, 0.06, mat, density=400.0)
    elif name == "cup":  # hollow: a base and eight wall staves, plus a handle
        r, h, t = 0.04, 0.05, 0.006
        b.cylinder(body, "cup/base", (0, 0, -h + 0.004), r, 0.004, mat, density=900.0)
        w = r * math.tan(math.pi / 8) + 0.001
        for i in range(8):
            a = i * math.pi / 4
            b.box(
                body,
                f"cup/wall{i}",
                ((r - t / 2) * math.cos(a), (r - t / 2) * math.sin(a), 0.004),
                (t / 2, w, h - 0.004),
                mat,
                quat=yaw_quat(a),
                density=900.0,
            )
        b.box(body, "cup/handle", (r + 0.012, 0, 0.005), (0.006, 0.006, 0.028), mat, density=900.0)
    elif name in ("white_box", "white_box_2", "black_box"):
        b.box(body, f"{name}/shell", (0, 0, 0), (0.04, 0.06, 0.04), mat, density=250.0)
    elif name == "storage_bin":
        c, half = b.open_box(body, name, (0, 0, 0), (0.12, 0.16, 0.07), 0.008, mat, density=900.0)
        b.region(body, name, c, half)
        body.add_site(
            name="grasp/storage_bin", pos=[0, -0.16 + 0.004, 0.05], size=[0.01, 0, 0], group=4
        )
    elif name == "tote":
        c, half = b.open_box(body, name, (0, 0, 0), (0.16, 0.22, 0.09), 0.01, mat, density=400.0)
        b.region(body, name, c, half)
        for s, side in ((1, "left"), (-1, "right")):
            b.box(
                body,
                f"tote/handle_{side}",
                (0, s * 0.235, 0.06),
                (0.06, 0.015, 0.012),
                mat,
                density=400.0,
            )
            body.add_site(
                name=f"grasp/tote_{side}", pos=[0, s * 0.235, 0.06], size=[0.01, 0, 0], group=4
            )
    elif name == "bowl":
        r, h, t, n, tilt = 0.085, 0.025, 0.008, 10, math.radians(30)
        b.cylinder(body, "bowl/base", (0, 0, -h + 0.004), 0.05, 0.004, mat, density=1500.0)
        w = r * math.tan(math.pi / n) + 0.002
        rc = r - 0.5 * (h * math.tan(tilt))  # wall centres lean out by tilt
        for i in range(n):
            a = 2 * math.pi * i / n
            b.box(
                body,
                f"bowl/wall{i}",
                (rc * math.cos(a), rc * math.sin(a), 0.002),
                (t / 2, w, h / math.cos(tilt) - 0.002),
                mat,
                quat=euler_quat(0, tilt, a),
                density=1500.0,
            )
        b.region(body, "bowl", (0, 0, 0.005), (0.06, 0.06, h + 0.01))
    elif name == "block":
        b.box(body, "block/box", (0, 0, 0), (0.03, 0.03, 0.03), mat, density=600.0)
    elif name == "banana":  # three capsule segments on a gentle arc, lying along y
        for i, a in enumerate((-0.35, 0.0, 0.35)):
            body.add_geom(
                name=f"banana/seg{i}",
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[0.018, 0.04, 0],
                pos=[0.02 * (abs(a) > 0) - 0.01, 0.075 * math.sin(a), 0.0],
                quat=list(euler_quat(0.5 * math.pi, 0, a)),
                material=mat,
                density=900.0,
            )
    elif name == "highlighter":
        body.add_geom(
            name="highlighter/body",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[0.01, 0.06, 0],
            quat=list(euler_quat(0, 0.5 * math.pi, 0)),
            material=mat,
            density=800.0,
        )
        b.cylinder(
            body,
            "highlighter/cap",
            (0.055, 0, 0),
            0.011,
            0.018,
            "mat/legs",
            quat=euler_quat(0, 0.5 * math.pi, 0),
            density=800.0,
        )
    else:  # pragma: no cover - guarded by SceneConfig.validate
        raise ValueError(f"unknown object {name!r}")


def object_rest_pose(name: str, support: str, dx: float, dy: float, yaw: float = 0.0) -> np.ndarray:
    """7-vector free-joint qpos of object ``name`` resting on ``support`` at (dx, dy)."""
    if name not in OBJECT_HALF_HEIGHT:
        raise ValueError(f"unknown object {name!r}; known: {list(ALL_OBJECTS)}")
    p = support_point(support, dx, dy)
    p[2] += OBJECT_HALF_HEIGHT[name] + 0.001
    fyaw = LAYOUT[SUPPORTS[support][0]][2]
    return np.concatenate([p, yaw_quat(yaw + fyaw)])
