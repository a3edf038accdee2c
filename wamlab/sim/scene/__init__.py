"""The kitchen-like world, built with ``mujoco.MjSpec``.

One room holds every fixture and object the five papers' tasks need:

* RISE (§V-B): a table with an apple, a bottle, a cup and a can; a sink (a recessed
  basin in a counter) and a trash bin (open-top container) as placement goals.
* MIMO (§IV-B): white and black boxes, a black storage bin (Box Stowing), a turnover
  container "tote" (Box Transport, through a doorway to a second table), two colour
  coded sorting bins (Object Sorting) and a cart holding the second white box.
* FLOMO / LaST tabletop tasks: a bowl (put-in-bowl), a low cabinet with a real hinge
  (close the door), a block and a "mark" region (push / pull to the mark), and two
  unseen objects (banana, highlighter) for object-OOD evaluation.

Layout (world frame: x forward from the robot's default start, y left, z up, floor
at z = 0, metres)::

          y
          ^      counter+sink (1.25, 2.0)
          |   trash bin (1.05, 1.15)                      |
     bin_white (-0.1, 1.6)                                 |  table_b (4.0, 0)
   cart (-1.4, 0.9)                                     doorway
     start (-0.5, 0) ->   table_a (1.25, 0)      partition x = 2.6
                          cabinet (1.25, -1.4)             |
     bin_black (-0.1, -1.6)                                |
          +-------------------------------------------------------> x

Heights are chosen for the Unitree G1 (about 1.3 m tall; standing in this world its
pelvis is at 0.70 m, shoulders at 0.96 m, head camera at 1.20 m, arm reach about
0.45 m): tables and cart 0.72 m, counter 0.78 m with a 0.15 m deep basin near its front
edge, cabinet top 0.72 m (door handle at 0.57 m), trash bin rim 0.50 m, sorting-bin
rims 0.61 m (on pedestals). From its ``STAND_POSES`` the G1's palm reaches (position
IK, arms only) the front row of table_a (objects 16 cm behind the edge), the near half
of the basin, the trash and bin openings, the cart's box and the door handle. The
1.6 m human reaches the same points by bending its spine (``wamlab.sim.human``).

Names (everything is addressable by name in the compiled model):

* bodies: fixtures ``table_a table_b counter trash_bin cabinet cabinet/door cart
  bin_white bin_black partition``; objects ``apple bottle cup can white_box
  white_box_2 black_box storage_bin tote bowl block`` (+ OOD ``banana highlighter``),
  each with a free joint ``<name>/free``; distractors ``distractor/<i>``.
* region sites (boxes, render group 4, used by ``object_in_region``): supports
  ``region/table_a region/table_b region/cart``; containers ``region/sink region/trash
  region/bin_white region/bin_black region/cabinet`` (static) and ``region/bowl
  region/storage_bin region/tote`` (moving with their object); ``region/mark`` (push /
  pull goal on table_a, drawn by the geom ``mark``); ``region/doorway``; and
  ``region/stand_<fixture>`` floor areas where a body stands to work at a fixture (see
  ``STAND_POSES``).
* grasp sites: ``grasp/cabinet_handle grasp/tote_left grasp/tote_right
  grasp/storage_bin``.
* joint ``cabinet/hinge`` (0 = closed, positive opens towards -x, up to 110 deg).
* cameras ``cam/overview cam/table_a_front``; lights ``light/main light/table
  light/fill``; geoms ``floor ceiling wall/<side>``.

Randomisation comes in two kinds: build-time (``add_distractors``, object choice and
placement in ``SceneConfig``) and run-time on the compiled model (``randomize_colors``,
``randomize_background``, ``randomize_lighting``; undo with ``restore_appearance``).
All take an ``np.random.Generator`` and no global state: the same generator state
gives the same world.

Modules: ``layout`` (dimensions, fixture / stand poses, supports), ``builder`` (spec
primitives, textures, base colours), ``objects`` (the object catalogue and its geoms),
``fixtures`` (room and fixtures), ``config`` (``SceneConfig``, ``WorldHandles``),
``build`` (``build_world``, ``compile_world``), ``queries`` (regions, door, object
poses, placement) and ``randomization`` (samplers, distractors, appearance). Rotations
come from ``wamlab.sim.transforms``. Every public name is re-exported here.
"""

from __future__ import annotations

from wamlab.sim.scene.build import build_world, compile_world, graspable_names
from wamlab.sim.scene.builder import (
    COLORS,
    FLOOR_STYLES,
    SEMANTIC_COLORS,
    WALL_STYLES,
    SpecBuilder,
    TextureStyle,
)
from wamlab.sim.scene.config import SceneConfig, WorldHandles
from wamlab.sim.scene.layout import (
    ALL_FIXTURES,
    COUNTER_HEIGHT,
    DOOR_CLOSED_TOL,
    DOOR_OPEN_MAX,
    DOORWAY_HALF_WIDTH,
    LAYOUT,
    MARK_OFFSET,
    PARTITION_X,
    ROBOT_START,
    ROOM_HEIGHT,
    ROOM_X,
    ROOM_Y,
    SINK_DEPTH,
    SORT_BIN_RIM,
    STAND_POSES,
    SUPPORTS,
    TABLE_HEIGHT,
    TRASH_HEIGHT,
    support_point,
)
from wamlab.sim.scene.objects import (
    ALL_OBJECTS,
    DEFAULT_OBJECTS,
    DEFAULT_PLACEMENT,
    OBJECT_HALF_HEIGHT,
    OOD_OBJECTS,
    RISE_OBJECTS,
    object_rest_pose,
)
from wamlab.sim.scene.queries import (
    door_angle,
    door_closed,
    object_in_region,
    object_pose,
    place_object,
    place_on_support,
    point_in_region,
    region_names,
    region_site_id,
    set_door_angle,
    settle,
    swap_objects,
)
from wamlab.sim.scene.randomization import (
    add_distractors,
    choose_target,
    randomize_background,
    randomize_colors,
    randomize_lighting,
    restore_appearance,
    sample_in_annulus,
    sample_in_disc,
    sample_on_support,
    sample_positions,
    sample_robot_start,
)
from wamlab.sim.transforms import look_at_quat, yaw_quat

__all__ = [
    "ALL_FIXTURES", "ALL_OBJECTS", "COLORS", "COUNTER_HEIGHT", "DEFAULT_OBJECTS",
    "DEFAULT_PLACEMENT", "DOOR_CLOSED_TOL", "DOOR_OPEN_MAX", "DOORWAY_HALF_WIDTH",
    "FLOOR_STYLES", "LAYOUT", "MARK_OFFSET", "OBJECT_HALF_HEIGHT", "OOD_OBJECTS", "PARTITION_X",
    "RISE_OBJECTS", "ROBOT_START", "ROOM_HEIGHT", "ROOM_X", "ROOM_Y", "SEMANTIC_COLORS",
    "SINK_DEPTH", "SORT_BIN_RIM", "STAND_POSES", "SUPPORTS", "TABLE_HEIGHT", "TRASH_HEIGHT",
    "WALL_STYLES", "SceneConfig", "SpecBuilder", "TextureStyle", "WorldHandles",
    "add_distractors", "build_world", "choose_target", "compile_world", "door_angle",
    "door_closed", "graspable_names", "look_at_quat", "object_in_region", "object_pose",
    "object_rest_pose", "place_object", "place_on_support", "point_in_region",
    "randomize_background", "randomize_colors", "randomize_lighting", "region_names",
    "region_site_id", "restore_appearance", "sample_in_annulus", "sample_in_disc",
    "sample_on_support", "sample_positions", "sample_robot_start", "set_door_angle", "settle",
    "support_point", "swap_objects", "yaw_quat",
]
