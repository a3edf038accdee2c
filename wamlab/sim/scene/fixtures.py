"""The room (floor, walls, lights, scene cameras) and the fixtures: tables, cart, counter with sink,
trash bin, sorting bins, cabinet with a hinged door, partition with a doorway."""

from __future__ import annotations

import math
from collections.abc import Iterable

import mujoco

from wamlab.sim.scene.builder import COLORS, FLOOR_STYLES, WALL_STYLES, SpecBuilder
from wamlab.sim.scene.config import SceneConfig
from wamlab.sim.scene.layout import (
    COUNTER_HEIGHT,
    DOOR_OPEN_MAX,
    DOORWAY_HALF_WIDTH,
    LAYOUT,
    ROOM_HEIGHT,
    ROOM_X,
    ROOM_Y,
    SINK_DEPTH,
    SORT_BIN_RIM,
    STAND_POSES,
    TABLE_HEIGHT,
    TRASH_HEIGHT,
)
from wamlab.sim.transforms import euler_quat, look_at_quat, yaw_quat

# --------------------------------------------------------------------------------------
# Room and fixtures


def add_room(b: SpecBuilder, config: SceneConfig) -> None:
    spec = b.spec
    for i, style in enumerate(FLOOR_STYLES):
        b.texture(f"tex/floor/{i}", style, size=128)
        b.material(
            f"mat/floor/{i}",
            (1, 1, 1, 1),
            texture=f"tex/floor/{i}",
            repeat=(2, 2),
            uniform=True,
            specular=0.1,
        )
    for i, style in enumerate(WALL_STYLES):
        b.texture(f"tex/wall/{i}", style, size=64)
        b.material(
            f"mat/wall/{i}",
            (1, 1, 1, 1),
            texture=f"tex/wall/{i}",
            repeat=(1, 1),
            uniform=True,
            specular=0.0,
        )
    b.material("mat/ceiling", COLORS["ceiling"], specular=0.0)

    (x0, x1), (y0, y1) = ROOM_X, ROOM_Y
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    hx, hy = 0.5 * (x1 - x0), 0.5 * (y1 - y0)
    wb = spec.worldbody
    wb.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[cx, cy, 0],
        size=[hx, hy, 1.0],
        material=f"mat/floor/{config.floor_style}",
    )
    wb.add_geom(
        name="ceiling",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[cx, cy, ROOM_HEIGHT],
        quat=[0, 1, 0, 0],
        size=[hx, hy, 2.0],
        material="mat/ceiling",
        contype=0,
        conaffinity=0,
    )
    t, h = 0.05, 0.5 * ROOM_HEIGHT
    wall = f"mat/wall/{config.wall_style}"
    b.box(wb, "wall/north", (cx, y1 + t, h), (hx + 2 * t, t, h), wall)
    b.box(wb, "wall/south", (cx, y0 - t, h), (hx + 2 * t, t, h), wall)
    b.box(wb, "wall/west", (x0 - t, cy, h), (t, hy, h), wall)
    b.box(wb, "wall/east", (x1 + t, cy, h), (t, hy, h), wall)

    # Lights: a soft directional key light, a spot over the main table, a fill spot.
    wb.add_light(
        name="light/main",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[1.5, 0.0, 2.5],
        dir=[0.3, 0.2, -1.0],
        diffuse=[0.55, 0.55, 0.52],
        ambient=[0.25, 0.25, 0.25],
        specular=[0.1, 0.1, 0.1],
        castshadow=False,
    )
    wb.add_light(
        name="light/table",
        type=mujoco.mjtLightType.mjLIGHT_SPOT,
        pos=[1.0, 0.5, 2.4],
        dir=[0.1, -0.2, -1.0],
        diffuse=[0.45, 0.43, 0.40],
        specular=[0.1, 0.1, 0.1],
        cutoff=60.0,
        exponent=2.0,
        castshadow=False,
    )
    wb.add_light(
        name="light/fill",
        type=mujoco.mjtLightType.mjLIGHT_SPOT,
        pos=[-1.5, -2.0, 2.4],
        dir=[1.0, 1.0, -1.0],
        diffuse=[0.25, 0.25, 0.28],
        specular=[0.0, 0.0, 0.0],
        cutoff=70.0,
        exponent=1.0,
        castshadow=False,
    )

    # Scene cameras (fixed). The embodiments bring their own head / wrist cameras.
    eye, target = (-1.8, -2.6, 2.3), (1.2, 0.3, 0.6)
    wb.add_camera(name="cam/overview", pos=list(eye), quat=list(look_at_quat(eye, target)), fovy=70)
    eye, target = (2.3, 0.0, 1.45), (0.9, 0.0, 0.85)
    wb.add_camera(
        name="cam/table_a_front", pos=list(eye), quat=list(look_at_quat(eye, target)), fovy=60
    )


def _fixture_body(spec: mujoco.MjSpec, name: str):
    x, y, yaw = LAYOUT[name]
    return spec.worldbody.add_body(name=name, pos=[x, y, 0.0], quat=list(yaw_quat(yaw)))


def _add_table(b: SpecBuilder, name: str, hx: float = 0.40, hy: float = 0.80) -> None:
    body = _fixture_body(b.spec, name)
    top = b.material(f"mat/{name}", COLORS[name])
    legs = "mat/legs"
    H, th = TABLE_HEIGHT, 0.02
    b.box(body, f"{name}/top", (0, 0, H - th), (hx, hy, th), top)
    lh = 0.5 * (H - 2 * th)
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        b.box(
            body,
            f"{name}/leg{i}",
            (sx * (hx - 0.05), sy * (hy - 0.05), lh),
            (0.025, 0.025, lh),
            legs,
        )
    b.region(body, name, (0, 0, H + 0.10), (hx, hy, 0.10))


def _add_cart(b: SpecBuilder) -> None:
    body = _fixture_body(b.spec, "cart")
    mat = b.material("mat/cart", COLORS["cart"])
    hx, hy, H = 0.30, 0.40, TABLE_HEIGHT
    b.box(body, "cart/top", (0, 0, H - 0.015), (hx, hy, 0.015), mat)
    b.box(body, "cart/shelf", (0, 0, 0.25), (hx, hy, 0.012), mat)
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        b.box(
            body,
            f"cart/post{i}",
            (sx * (hx - 0.02), sy * (hy - 0.02), 0.5 * (H - 0.03) + 0.04),
            (0.015, 0.015, 0.5 * (H - 0.03) - 0.04),
            "mat/legs",
        )
        b.cylinder(
            body,
            f"cart/wheel{i}",
            (sx * (hx - 0.02), sy * (hy - 0.02), 0.04),
            0.04,
            0.012,
            "mat/legs",
            quat=euler_quat(0.5 * math.pi, 0, 0),
        )
    # push handle on the far (-x) side
    b.box(body, "cart/handle", (-hx - 0.02, 0, H + 0.18), (0.012, hy - 0.05, 0.012), "mat/legs")
    for s in (1, -1):
        b.box(
            body,
            f"cart/handle_post{'lr'[s < 0]}",
            (-hx - 0.02, s * (hy - 0.05), H + 0.09),
            (0.012, 0.012, 0.09),
            "mat/legs",
        )
    b.region(body, "cart", (0, 0, H + 0.10), (hx, hy, 0.10))


def _add_counter(b: SpecBuilder) -> None:
    """Counter with a sink: a basin recessed SINK_DEPTH below the top, near the front edge."""
    body = _fixture_body(b.spec, "counter")
    mat = b.material("mat/counter", COLORS["counter"])
    steel = b.material("mat/steel", COLORS["steel"], specular=0.6, shininess=0.6)
    dx, hy, H = 0.25, 0.50, COUNTER_HEIGHT  # half depth, half width, height
    bx, by, cx = 0.14, 0.22, -0.05  # basin half extents and centre (x) in the counter frame
    front, back = cx - bx, cx + bx  # basin edges along x
    floor_z = H - SINK_DEPTH
    b.box(
        body, "counter/base", (0, 0, 0.5 * (floor_z - 0.01)), (dx, hy, 0.5 * (floor_z - 0.01)), mat
    )
    b.box(body, "counter/basin_floor", (cx, 0, floor_z - 0.005), (bx, by, 0.005), steel)
    zc, hz = 0.5 * (floor_z - 0.01 + H), 0.5 * (H - floor_z + 0.01)
    b.box(
        body, "counter/top_front", (0.5 * (-dx + front), 0, zc), (0.5 * (front + dx), hy, hz), mat
    )
    b.box(body, "counter/top_back", (0.5 * (back + dx), 0, zc), (0.5 * (dx - back), hy, hz), mat)
    b.box(body, "counter/top_left", (cx, 0.5 * (hy + by), zc), (bx, 0.5 * (hy - by), hz), mat)
    b.box(body, "counter/top_right", (cx, -0.5 * (hy + by), zc), (bx, 0.5 * (hy - by), hz), mat)
    # faucet (decoration, no collisions)
    nc = {"contype": 0, "conaffinity": 0}
    b.cylinder(body, "counter/faucet", (back + 0.05, 0, H + 0.12), 0.012, 0.12, steel, **nc)
    b.cylinder(
        body,
        "counter/spout",
        (back - 0.01, 0, H + 0.23),
        0.01,
        0.06,
        steel,
        quat=euler_quat(0, 0.5 * math.pi, 0),
        **nc,
    )
    b.region(body, "sink", (cx, 0, 0.5 * (floor_z + H)), (bx, by, 0.5 * SINK_DEPTH))


def _add_trash_bin(b: SpecBuilder) -> None:
    body = _fixture_body(b.spec, "trash_bin")
    mat = b.material("mat/trash_bin", COLORS["trash_bin"])
    c, half = b.open_box(
        body, "trash_bin", (0, 0, 0.5 * TRASH_HEIGHT), (0.18, 0.18, 0.5 * TRASH_HEIGHT), 0.015, mat
    )
    b.region(body, "trash", c, half)


def _add_sort_bin(b: SpecBuilder, name: str) -> None:
    """A colour-coded sorting bin on a pedestal (MIMO Object Sorting)."""
    body = _fixture_body(b.spec, name)
    mat = b.material(f"mat/{name}", COLORS[name])
    ped = b.material(f"mat/{name}_pedestal", COLORS["pedestal"])
    ped_h, bin_h = 0.45, SORT_BIN_RIM - 0.45
    b.box(body, f"{name}/pedestal", (0, 0, 0.5 * ped_h), (0.20, 0.24, 0.5 * ped_h), ped)
    c, half = b.open_box(
        body, name, (0, 0, ped_h + 0.5 * bin_h), (0.18, 0.22, 0.5 * bin_h), 0.01, mat
    )
    b.region(body, name, c, half)


def _add_cabinet(b: SpecBuilder, door_damping: float = 1.0) -> None:
    """Low cabinet, open face towards -x, one door on a real hinge at its -y edge."""
    body = _fixture_body(b.spec, "cabinet")
    mat = b.material("mat/cabinet", COLORS["cabinet"])
    dmat = b.material("mat/cabinet_door", COLORS["cabinet_door"])
    hmat = b.material("mat/handle", COLORS["handle"], specular=0.5)
    dx, hy, H, t = 0.22, 0.30, TABLE_HEIGHT, 0.02
    b.box(body, "cabinet/back", (dx - t / 2, 0, H / 2), (t / 2, hy, H / 2), mat)
    for s, side in ((1, "left"), (-1, "right")):
        b.box(body, f"cabinet/{side}", (0, s * (hy - t / 2), H / 2), (dx, t / 2, H / 2), mat)
    b.box(body, "cabinet/top", (0, 0, H - t / 2), (dx, hy, t / 2), mat)
    b.box(body, "cabinet/bottom", (0, 0, 0.05 + t / 2), (dx, hy - t, t / 2), mat)
    b.box(body, "cabinet/plinth", (-dx + 0.03, 0, 0.025), (0.01, hy - t, 0.025), mat)
    b.box(body, "cabinet/shelf", (0, 0, 0.39), (dx - t, hy - t, t / 2), mat)
    b.region(
        body, "cabinet", (0.0, 0, 0.5 * (0.07 + H - t)), (dx - t, hy - t, 0.5 * (H - t - 0.07))
    )

    # Door: hinge axis vertical at the front-right corner; +angle swings it out to -x.
    dz0, dz1 = 0.05, H
    door = body.add_body(name="cabinet/door", pos=[-dx - 0.012, -hy, 0.5 * (dz0 + dz1)])
    door.add_joint(
        name="cabinet/hinge",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0, 0, 1],
        range=[0.0, DOOR_OPEN_MAX],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=door_damping,
        frictionloss=0.05,
        armature=0.02,
        solref_limit=[0.005, 1.0],
        solimp_limit=[0.95, 0.99, 0.001, 0.5, 2.0],
    )  # a stiff stop at 0: the frame
    b.box(
        door,
        "cabinet/door_panel",
        (0, hy, 0),
        (0.01, hy - 0.003, 0.5 * (dz1 - dz0) - 0.003),
        dmat,
        density=400.0,
    )
    hz, hzc = 0.07, 0.18  # handle half length and height above the door centre (z ~ 0.57 m)
    b.box(door, "cabinet/handle_bar", (-0.045, 2 * hy - 0.07, hzc), (0.01, 0.01, hz), hmat)
    for s, tag in ((1, "top"), (-1, "bottom")):
        b.box(
            door,
            f"cabinet/handle_{tag}",
            (-0.025, 2 * hy - 0.07, hzc + s * (hz - 0.01)),
            (0.015, 0.006, 0.006),
            hmat,
        )
    door.add_site(
        name="grasp/cabinet_handle", pos=[-0.045, 2 * hy - 0.07, hzc], size=[0.01, 0, 0], group=4
    )


def _add_partition(b: SpecBuilder) -> None:
    """Wall across the room at x = PARTITION_X with a doorway (MIMO Box Transport)."""
    body = _fixture_body(b.spec, "partition")
    mat = b.material("mat/partition", COLORS["partition"], specular=0.0)
    h = 0.5 * 2.2
    (y0, y1), w = ROOM_Y, DOORWAY_HALF_WIDTH
    b.box(body, "partition/left", (0, 0.5 * (y1 + w), h), (0.05, 0.5 * (y1 - w), h), mat)
    b.box(body, "partition/right", (0, 0.5 * (y0 - w), h), (0.05, 0.5 * (w - y0), h), mat)
    b.region(body, "doorway", (0, 0, 0.75), (0.3, w, 0.75))


def add_stand_regions(b: SpecBuilder, fixtures: Iterable[str]) -> None:
    for name in fixtures:
        if name not in STAND_POSES:
            continue
        x, y, yaw = STAND_POSES[name]
        site = b.region(b.spec.worldbody, f"stand_{name}", (x, y, 0.75), (0.15, 0.25, 0.75))
        site.quat = list(yaw_quat(yaw))


FIXTURE_BUILDERS = {
    "table_a": lambda b: _add_table(b, "table_a"),
    "table_b": lambda b: _add_table(b, "table_b"),
    "cart": _add_cart,
    "counter": _add_counter,
    "trash_bin": _add_trash_bin,
    "cabinet": _add_cabinet,
    "bin_white": lambda b: _add_sort_bin(b, "bin_white"),
    "bin_black": lambda b: _add_sort_bin(b, "bin_black"),
    "partition": _add_partition,
}
