"""What goes into a world (``SceneConfig``) and the ids of a compiled one (``WorldHandles``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wamlab.sim.scene.builder import FLOOR_STYLES, WALL_STYLES
from wamlab.sim.scene.layout import ALL_FIXTURES, DOOR_OPEN_MAX, LAYOUT, SUPPORTS
from wamlab.sim.scene.objects import (
    ALL_OBJECTS,
    DEFAULT_OBJECTS,
    DEFAULT_PLACEMENT,
    OBJECT_HALF_HEIGHT,
)

# --------------------------------------------------------------------------------------
# Configuration and handles


@dataclass
class SceneConfig:
    """What goes into the world and how it starts.

    fixtures: fixture names from ``ALL_FIXTURES`` (the room itself is always built).
    objects: object names from ``ALL_OBJECTS`` (each gets a free joint).
    placements: per-object override ``name -> (support, dx, dy, yaw)`` of
        ``DEFAULT_PLACEMENT`` (support from ``SUPPORTS``; dx, dy from its centre).
    door_angle: initial cabinet door angle (rad, 0 = closed); FLOMO's Close Cabinet
        starts open, e.g. 1.2.
    n_distractors / distractor_seed / distractor_support: build-time distractors
        (random primitives) via ``add_distractors``; seed None means 0.
    floor_style / wall_style: initial background (index into FLOOR_STYLES / WALL_STYLES);
        all styles are compiled in, so ``randomize_background`` switches at run time.
    timestep: physics step (s).
    """

    fixtures: tuple[str, ...] = ALL_FIXTURES
    objects: tuple[str, ...] = DEFAULT_OBJECTS
    placements: dict[str, tuple[str, float, float, float]] = field(default_factory=dict)
    door_angle: float = 0.0
    n_distractors: int = 0
    distractor_seed: int | None = None
    distractor_support: str = "table_a"
    floor_style: int = 0
    wall_style: int = 0
    timestep: float = 0.002

    def validate(self) -> None:
        """Raise ValueError naming any unknown fixture, object, support or style."""
        for f in self.fixtures:
            if f not in LAYOUT:
                raise ValueError(f"unknown fixture {f!r}; known: {sorted(LAYOUT)}")
        for o in self.objects:
            if o not in OBJECT_HALF_HEIGHT:
                raise ValueError(f"unknown object {o!r}; known: {list(ALL_OBJECTS)}")
        for o, p in self.placements.items():
            if o not in OBJECT_HALF_HEIGHT:
                raise ValueError(f"placement for unknown object {o!r}; known: {list(ALL_OBJECTS)}")
            if len(p) != 4:
                raise ValueError(f"placement of {o!r} must be (support, dx, dy, yaw), got {p!r}")
        for o in self.objects:
            support = self.placement(o)[0]
            if support not in SUPPORTS:
                raise ValueError(
                    f"object {o!r}: unknown support {support!r}; known: {sorted(SUPPORTS)}"
                )
            if SUPPORTS[support][0] not in self.fixtures:
                raise ValueError(
                    f"object {o!r} sits on {support!r}, but fixture {SUPPORTS[support][0]!r} "
                    f"is not in config.fixtures"
                )
        if self.n_distractors and self.distractor_support in SUPPORTS:
            if SUPPORTS[self.distractor_support][0] not in self.fixtures:
                raise ValueError(
                    f"distractor_support {self.distractor_support!r} needs fixture "
                    f"{SUPPORTS[self.distractor_support][0]!r} in config.fixtures"
                )
        if self.n_distractors and self.distractor_support not in SUPPORTS:
            raise ValueError(
                f"unknown distractor_support {self.distractor_support!r}; known: {sorted(SUPPORTS)}"
            )
        if not 0 <= self.floor_style < len(FLOOR_STYLES):
            raise ValueError(
                f"floor_style must be in [0, {len(FLOOR_STYLES)}), got {self.floor_style}"
            )
        if not 0 <= self.wall_style < len(WALL_STYLES):
            raise ValueError(
                f"wall_style must be in [0, {len(WALL_STYLES)}), got {self.wall_style}"
            )
        if not 0.0 <= self.door_angle <= DOOR_OPEN_MAX:
            raise ValueError(
                f"door_angle must be in [0, {DOOR_OPEN_MAX:.3f}] rad, got {self.door_angle}"
            )

    def placement(self, name: str) -> tuple[str, float, float, float]:
        """(support, dx, dy, yaw) of object ``name``: the override or the default."""
        return self.placements.get(name, DEFAULT_PLACEMENT[name])


@dataclass
class WorldHandles:
    """Ids in the compiled model, plus appearance defaults for the randomisers."""

    config: SceneConfig
    objects: dict[str, int]  # object / distractor name -> body id
    object_qpos: dict[str, int]  # name -> qpos address of its free joint (7 values)
    object_dof: dict[str, int]  # name -> dof address of its free joint (6 values)
    fixtures: dict[str, int]  # fixture name -> body id
    regions: dict[str, int]  # region name without "region/" -> site id
    lights: dict[str, int]  # light name -> id
    cameras: dict[str, int]  # camera name -> id (scene cameras only)
    door_joint: int  # cabinet hinge joint id (-1 without a cabinet)
    door_qpos: int  # its qpos address (-1 without a cabinet)
    floor_geom: int
    wall_geoms: list[int]
    floor_materials: list[int]  # one per FLOOR_STYLES entry
    wall_materials: list[int]  # one per WALL_STYLES entry
    object_materials: dict[str, int]  # object / fixture colour name -> material id
    distractors: list[str]
    defaults: dict[str, np.ndarray]  # appearance arrays at compile time
    robot_pos: np.ndarray
    robot_yaw: float
