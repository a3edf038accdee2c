"""Where things are in the kitchen: room dimensions, fixture and stand poses, support surfaces.

World frame: x forward from the robot's default start, y left, z up, floor at z = 0
(metres, radians).
"""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------------------
# Dimensions and layout (metres, radians)

TABLE_HEIGHT = 0.72
COUNTER_HEIGHT = 0.78
SINK_DEPTH = 0.15
TRASH_HEIGHT = 0.50
SORT_BIN_RIM = 0.61
ROOM_X = (-2.0, 6.5)
ROOM_Y = (-3.0, 3.0)
ROOM_HEIGHT = 2.6
PARTITION_X = 2.6
DOORWAY_HALF_WIDTH = 0.5

ROBOT_START = (-0.5, 0.0)  # default (x, y) of the embodiment; yaw 0 faces table_a
DOOR_OPEN_MAX = math.radians(110.0)
DOOR_CLOSED_TOL = math.radians(5.0)  # door_closed(): angle below this counts as shut

# fixture name -> (x, y, yaw) of its body origin on the floor
LAYOUT: dict[str, tuple[float, float, float]] = {
    "table_a": (1.25, 0.0, 0.0),
    "table_b": (4.0, 0.0, 0.0),
    "counter": (1.25, 2.0, 0.0),
    "trash_bin": (1.05, 1.15, 0.0),
    "cabinet": (1.25, -1.4, 0.0),
    "cart": (-1.4, 0.9, 0.0),
    "bin_white": (-0.1, 1.6, 0.0),
    "bin_black": (-0.1, -1.6, 0.0),
    "partition": (PARTITION_X, 0.0, 0.0),
}
ALL_FIXTURES: tuple[str, ...] = tuple(LAYOUT)

# Where a body stands (x, y, yaw) to work at a fixture; region/stand_<name> is a
# 0.3 x 0.5 m floor box around it.
STAND_POSES: dict[str, tuple[float, float, float]] = {
    "table_a": (0.65, 0.0, 0.0),
    "table_b": (3.40, 0.0, 0.0),
    "counter": (0.80, 2.0, 0.0),
    "trash_bin": (0.68, 1.15, 0.0),
    "cabinet": (0.45, -1.30, 0.0),  # beside the open door's sweep (radius 0.6 m about (1.02, -1.7))
    "cart": (-0.80, 0.9, math.pi),
    "bin_white": (-0.1, 1.20, 0.5 * math.pi),
    "bin_black": (-0.1, -1.20, -0.5 * math.pi),
}

# Support surfaces for objects: name -> (fixture, local centre x, y, top z, half x, half y)
SUPPORTS: dict[str, tuple[str, float, float, float, float, float]] = {
    "table_a": ("table_a", 0.0, 0.0, TABLE_HEIGHT, 0.40, 0.80),
    "table_b": ("table_b", 0.0, 0.0, TABLE_HEIGHT, 0.40, 0.80),
    "cart": ("cart", 0.0, 0.0, TABLE_HEIGHT, 0.30, 0.40),
    "cabinet_top": ("cabinet", 0.0, 0.0, TABLE_HEIGHT, 0.22, 0.30),
}

MARK_OFFSET = (-0.15, -0.50)  # region/mark on table_a: 15 cm behind the block (push it there)


def support_point(support: str, dx: float, dy: float) -> np.ndarray:
    """World (x, y, z) of a point on support ``support`` offset (dx, dy) from its centre."""
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}; known: {sorted(SUPPORTS)}")
    fixture, cx, cy, top, _, _ = SUPPORTS[support]
    fx, fy, fyaw = LAYOUT[fixture]
    c, s = math.cos(fyaw), math.sin(fyaw)
    lx, ly = cx + dx, cy + dy
    return np.array([fx + c * lx - s * ly, fy + s * lx + c * ly, top])
