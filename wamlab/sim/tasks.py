"""Task definitions: ordered subtasks with success checks, composed into the papers' tasks.

DESIGN.md, "Simulation" ("Scene and tasks"). A ``TaskSpec`` names a scene
(``scene.SceneConfig``), the per-seed task parameters (which object, which goal), the
objects whose start positions are randomised, the body's start pose, and a function
that turns the parameters into an ordered list of ``Subtask``. Each subtask has a
``kind``, the object(s) it is about, a target (a region name, see
``scene.object_in_region``), an instruction, and ``check(world) -> bool``.

Task progress (TP, FLOMO §4.1) is the fraction of ordered subtasks done: ``World``
evaluates only the current subtask's check after every control step; once it holds,
the subtask is done for the rest of the episode (latched) and the next one becomes
current. Success = all subtasks done.

Subtask kinds and their checks (``World`` supplies ``held()``, ``base_pose()`` and
the object height when the subtask became current):

* ``move``: the body's heading-frame origin is inside the floor region ``target``
  (``stand_<fixture>``, 0.3 x 0.5 m) and its yaw within 0.5 rad of the region's;
* ``pick``: ``object`` is held by a hand and at least 3 cm above where it was when
  the subtask started;
* ``place``: ``object``'s centre is inside region ``target`` and no hand holds it;
* ``bimanual_grasp``: every object in ``objects`` is held (one object in both
  hands, e.g. the tote, or two objects, one per hand) and lifted by 2 cm;
* ``transfer``: like ``place`` (object in target region, released), named so because
  the body must walk between fetching and placing (MIMO Box Stowing's subtask 3);
* ``push``: ``object`` in region ``target`` (grown by ``margin``) and not held;
* ``close_door``: cabinet door angle below 5 deg (``scene.door_closed``).

Tasks (``task_names()``): the RISE compositions ``MovePick``, ``PickMovePlace``,
``MovePickMovePlace`` (target apple / bottle / cup and goal sink / trash bin chosen per
seed), the MIMO tasks ``BoxStowing``, ``BoxTransport``, ``ObjectSorting``, the FLOMO /
LaST tabletop tasks ``PutInBowl``, ``CloseCabinet``, ``PushToMark``, and single-subtask
segments for segmented recording (RISE §V-C): ``Move``, ``Pick``, ``CarryMove``,
``Place`` (the four segments of MovePickMovePlace), ``BimanualGrasp`` and
``CarryTote`` (of BoxTransport). A segment task starts where the scripted expert
leaves its parent task when that subtask begins (see ``World.set_state_for_subtask``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from wamlab.errors import ConfigError
from wamlab.sim import scene


class TaskWorld(Protocol):
    """What a subtask check reads from a world (``wamlab.sim.world.World`` provides it)."""

    model: Any  # mujoco.MjModel
    data: Any  # mujoco.MjData
    embodiment: Any  # has ``name``: "robot" or "human"

    def held(self) -> dict[str, str | None]: ...
    def base_pose(self) -> np.ndarray: ...
    def object_lift(self, name: str) -> float: ...


SUBTASK_KINDS = ("move", "pick", "place", "bimanual_grasp", "transfer", "push", "close_door")
PICK_LIFT = 0.03  # m: a pick counts once the object is this much above its start height
BIMANUAL_LIFT = 0.02
MOVE_YAW_TOL = 0.5  # rad
PUSH_MARGIN = 0.02  # m added to the 6 cm mark cube for push success

# region -> fixture whose stand pose is used to work at it
REGION_FIXTURE = {
    "sink": "counter",
    "trash": "trash_bin",
    "bin_white": "bin_white",
    "bin_black": "bin_black",
    "table_a": "table_a",
    "table_b": "table_b",
    "cart": "cart",
    "bowl": "table_a",
    "storage_bin": "table_a",
    "tote": "table_a",
    "mark": "table_a",
    "cabinet": "cabinet",
}
GOAL_NAMES = {"sink": "the sink", "trash": "the trash bin"}
# Default start: 15 cm behind table_a's stand pose, so the hands' ready posture clears the objects.
TABLE_START = (scene.STAND_POSES["table_a"][0] - 0.15, scene.STAND_POSES["table_a"][1], 0.0)


@dataclass
class Subtask:
    """One step of a task. ``objects`` holds the object(s); ``object`` is the first (or None)."""

    kind: str
    objects: tuple[str, ...] = ()
    target: str | None = None  # region name (without "region/")
    instruction: str = ""
    margin: float = 0.0

    def __post_init__(self):
        if self.kind not in SUBTASK_KINDS:
            raise ValueError(f"unknown subtask kind {self.kind!r}; known: {list(SUBTASK_KINDS)}")
        if isinstance(self.objects, str):
            self.objects = (self.objects,)
        self.objects = tuple(self.objects)

    @property
    def object(self) -> str | None:
        return self.objects[0] if self.objects else None

    def check(self, world: TaskWorld) -> bool:
        """Whether this subtask's goal holds in ``world`` now."""
        m, d = world.model, world.data
        held = world.held()
        holding = {o for o in held.values() if o is not None}
        k = self.kind
        if k == "move":
            x, y, yaw = world.base_pose()
            if not scene.point_in_region(m, d, (x, y, 0.5), self.target, ignore_z=True):
                return False
            sid = scene.region_site_id(m, self.target)
            r = d.site_xmat[sid].reshape(3, 3)
            region_yaw = math.atan2(r[1, 0], r[0, 0])
            return abs(_wrap(yaw - region_yaw)) < MOVE_YAW_TOL
        if k == "pick":
            o = self.object
            return o in holding and world.object_lift(o) >= PICK_LIFT
        if k == "bimanual_grasp":
            if len(self.objects) == 1:
                o = self.object
                ok = held.get("left") == o and held.get("right") == o
                if world.embodiment.name == "human":  # one kinematic carry stands for both hands
                    ok = o in holding
                return ok and world.object_lift(o) >= BIMANUAL_LIFT
            return all(o in holding and world.object_lift(o) >= BIMANUAL_LIFT for o in self.objects)
        if k in ("place", "transfer", "push"):
            o = self.object
            return o not in holding and scene.object_in_region(
                m, d, o, self.target, margin=self.margin
            )
        if k == "close_door":
            return scene.door_closed(m, d)
        raise AssertionError(k)  # pragma: no cover


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class TaskSpec:
    """A task: scene, per-seed parameters, start randomisation and its ordered subtasks.

    ``choices`` maps a parameter name to its candidates, sampled uniformly per seed
    (always: they are part of the task, like RISE's target object); ``defaults`` is
    used for ``subtasks`` / ``instruction`` without a seed. ``build(params)`` returns
    ``(subtasks, long_horizon_instruction)``. ``movable`` lists the objects whose
    (dx, dy) on their support is redrawn within ``object_radius`` under the
    "position" axis; ``sampler`` (optional) replaces that with a custom
    ``(rng, spec, params) -> {obj: (support, dx, dy, yaw)}``. The body starts at
    ``start`` (x, y, yaw), within ``start_radius`` (and +-``start_yaw`` rad) under
    "position"; ``start_sampler`` (optional) replaces that with a custom
    ``(rng, spec, params, placements) -> (x, y, yaw)`` (e.g. rejecting starts whose
    ready-posture hands would sit in an object). ``object_radii`` (optional) gives a
    radius per movable object (else ``object_radius`` for all); ``randomization_radii()``
    reports them. ``segment_of`` / ``segment`` make a single-subtask segment task.
    """

    name: str
    description: str
    scene: scene.SceneConfig
    build: Callable[[dict[str, Any]], tuple[list[Subtask], str]]
    choices: dict[str, tuple] = field(default_factory=dict)
    defaults: dict[str, Any] = field(default_factory=dict)
    movable: tuple[str, ...] = ()
    object_radius: float = 0.15
    sampler: Callable[..., dict[str, tuple[str, float, float, float]]] | None = None
    start: tuple[float, float, float] = TABLE_START
    start_radius: float = 0.30
    start_yaw: float = math.radians(10.0)
    door_angle: tuple[float, float] | None = None  # (lo, hi) sampled under "position"
    start_sampler: Callable[..., tuple[float, float, float]] | None = None
    object_radii: dict[str, float] | None = None  # per-object radius (reporting / samplers)
    randomization_note: str = ""
    randomize: tuple[str, ...] = ("position",)
    max_steps: int = 400
    source: str = ""
    segment_of: str | None = None
    segment: int | None = None

    @property
    def subtasks(self) -> list[Subtask]:
        return self.instantiate(self.defaults)[0]

    @property
    def instruction(self) -> str:
        return self.instantiate(self.defaults)[1]

    def randomization_radii(self) -> dict[str, Any]:
        """The "position" axis' ranges: object radius per movable object (m), start radius (m), yaw (deg)."""
        radii = self.object_radii or {o: self.object_radius for o in self.movable}
        out: dict[str, Any] = {
            "objects_m": {o: float(radii.get(o, self.object_radius)) for o in self.movable},
            "robot_start_m": float(self.start_radius),
            "robot_start_yaw_deg": round(math.degrees(self.start_yaw), 2),
        }
        if self.door_angle is not None:
            out["door_angle_deg"] = [round(math.degrees(a), 1) for a in self.door_angle]
        if self.randomization_note:
            out["note"] = self.randomization_note
        return out

    def sample_params(self, rng: np.random.Generator) -> dict[str, Any]:
        params = dict(self.defaults)
        for key, cands in self.choices.items():
            params[key] = cands[int(rng.integers(len(cands)))]
        return params

    def instantiate(self, params: dict[str, Any]) -> tuple[list[Subtask], str]:
        if self.segment_of is not None:
            parent = get_task(self.segment_of)
            subs, _ = parent.instantiate(params)
            st = subs[self.segment]
            return [st], st.instruction
        return self.build(params)


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, overwrite: bool = False) -> TaskSpec:
    """Add ``spec`` to ``TASKS`` (ValueError if the name is taken, unless ``overwrite``)."""
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"register_task needs a TaskSpec, got {type(spec).__name__}")
    if spec.name in TASKS and not overwrite:
        raise ValueError(f"task {spec.name!r} is already registered")
    spec.scene.validate()
    TASKS[spec.name] = spec
    return spec


def get_task(name: str) -> TaskSpec:
    """The registered task ``name``; ValueError listing the known names otherwise."""
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known tasks: {task_names()}")
    return TASKS[name]


def task_names(include_segments: bool = True) -> list[str]:
    """Registered task names (registration order); optionally without segment tasks."""
    return [n for n, t in TASKS.items() if include_segments or t.segment_of is None]


# ------------------------------------------------------------------------------ scenes

_RISE_OBJECTS = ("apple", "bottle", "cup", "can")
_RISE_FIXTURES = ("table_a", "counter", "trash_bin")
RISE_SCENE = scene.SceneConfig(
    fixtures=_RISE_FIXTURES,
    objects=_RISE_OBJECTS,
    placements={
        "apple": ("table_a", -0.24, 0.12, 0.0),
        "bottle": ("table_a", -0.24, -0.12, 0.0),
        "cup": ("table_a", -0.24, 0.34, 0.0),
        "can": ("table_a", -0.24, -0.34, 0.0),
    },
)


def _pretty(obj: str) -> str:
    return {"white_box_2": "second white box", "storage_bin": "storage bin"}.get(
        obj, obj.replace("_", " ")
    )


def _rise_subtasks(params, with_first_move: bool, with_place: bool) -> tuple[list[Subtask], str]:
    o, g = params["object"], params["goal"]
    subs = []
    if with_first_move:
        subs.append(Subtask("move", (), "stand_table_a", "walk to the table"))
    subs.append(Subtask("pick", (o,), None, f"pick up the {o}"))
    if with_place:
        fixture = REGION_FIXTURE[g]
        subs.append(Subtask("move", (o,), f"stand_{fixture}", f"carry the {o} to {GOAL_NAMES[g]}"))
        subs.append(Subtask("place", (o,), g, f"put the {o} in {GOAL_NAMES[g]}"))
    text = {
        (True, False): f"Walk to the table and pick up the {o}.",
        (False, True): f"Pick up the {o} and put it in {GOAL_NAMES[g]}.",
        (True, True): f"Walk to the table, pick up the {o} and put it in {GOAL_NAMES[g]}.",
    }[(with_first_move, with_place)]
    return subs, text


_RISE_COMMON = dict(
    scene=RISE_SCENE,
    choices={"object": scene.RISE_OBJECTS, "goal": ("sink", "trash")},
    defaults={"object": "apple", "goal": "sink"},
    movable=_RISE_OBJECTS,
    object_radius=0.05,
    source="RISE §V-B",
)
_FAR_START = (*scene.ROBOT_START, 0.0)

register_task(TaskSpec(
    name="MovePick",
    description="Walk from the room's start area to the table and pick up the target object.",
    build=lambda p: _rise_subtasks(p, True, False),
    start=_FAR_START, max_steps=300, **_RISE_COMMON,
))  # fmt: skip
register_task(TaskSpec(
    name="PickMovePlace",
    description="At the table: pick the target object, carry it to the sink or trash bin, drop it in.",
    build=lambda p: _rise_subtasks(p, False, True),
    start_radius=0.05, max_steps=400, **_RISE_COMMON,
))  # fmt: skip
register_task(TaskSpec(
    name="MovePickMovePlace",
    description="Walk to the table, pick the target object, carry it to the sink or trash bin, drop it in.",
    build=lambda p: _rise_subtasks(p, True, True),
    start=_FAR_START, max_steps=500, **_RISE_COMMON,
))  # fmt: skip


# Collision-free placement sampling (MIMO radii) ---------------------------------------

# Footprint half extents (x, y) in the object's frame, handles included (scene.objects.build_object).
FOOTPRINT: dict[str, tuple[float, float]] = {
    "white_box": (0.04, 0.06), "white_box_2": (0.04, 0.06), "black_box": (0.04, 0.06),
    "storage_bin": (0.12, 0.16), "tote": (0.16, 0.245), "bowl": (0.08, 0.08),
    "apple": (0.04, 0.04), "cup": (0.05, 0.05), "bottle": (0.035, 0.035), "can": (0.035, 0.035),
    "block": (0.03, 0.03),
}  # fmt: skip
# Ready posture (G1Robot.reset): palms and fingers occupy this heading-frame box (x0, x1, |y|)
# just above table height, so a start must keep it clear of the objects.
READY_HANDS_BOX = (0.20, 0.48, 0.19)
BODY_BOX = (-0.16, 0.09, 0.26)  # the standing body (x0, x1, |y|), kept clear of support edges


def _rect(cx: float, cy: float, yaw: float, hx: float, hy: float) -> np.ndarray:
    """Corners [4, 2] of an oriented rectangle."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _rects_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Separating-axis test of two convex quads; ``gap`` is the clearance still counted as overlap."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]]) / (np.linalg.norm(e) + 1e-12)
            pa, pb = a @ n, b @ n
            if pa.max() + gap <= pb.min() or pb.max() + gap <= pa.min():
                return False
    return True


def _object_rect(obj: str, support: str, dx: float, dy: float, yaw: float) -> np.ndarray:
    """World footprint of ``obj`` resting on ``support`` at (dx, dy, yaw)."""
    hx, hy = FOOTPRINT.get(obj, (0.05, 0.05))
    p = scene.support_point(support, dx, dy)
    fyaw = scene.LAYOUT[scene.SUPPORTS[support][0]][2]
    return _rect(float(p[0]), float(p[1]), yaw + fyaw, hx, hy)


def _fits_support(obj: str, support: str, dx: float, dy: float, yaw: float,
                  overhang: float) -> bool:  # fmt: skip
    """The footprint stays on ``support`` (corners at most ``overhang`` past its edges)."""
    hx, hy = FOOTPRINT.get(obj, (0.05, 0.05))
    c = _rect(dx, dy, yaw, hx, hy)
    shx, shy = scene.SUPPORTS[support][4:]
    return bool((np.abs(c[:, 0]) <= shx + overhang).all() and (np.abs(c[:, 1]) <= shy + overhang).all())


def sample_clear_placements(
    rng: np.random.Generator,
    spec: TaskSpec,
    fixed: dict[str, tuple[str, float, float, float]],
    yaw_range: float = 0.3,
    gap: float = 0.03,
    overhang: float | dict[str, float] = 0.0,
    accept: Callable[[str, tuple[str, float, float, float]], bool] | None = None,
    max_tries: int = 400,
) -> dict[str, tuple[str, float, float, float]]:
    """Each of ``spec.movable`` uniformly in the disc of its radius (``object_radii`` /
    ``object_radius``) around its scene placement, yaw +-``yaw_range``; rejects draws that
    overhang the support (more than ``overhang``), come within ``gap`` of an object already
    placed (``fixed`` ones included) or fail ``accept(obj, placement)``. Deterministic in ``rng``;
    falls back to the nominal placement if nothing fits in ``max_tries``."""
    placed = dict(fixed)
    out = {}
    for o in spec.movable:
        sup, dx0, dy0, yaw0 = spec.scene.placement(o)
        radius = (spec.object_radii or {}).get(o, spec.object_radius)
        over = overhang.get(o, 0.0) if isinstance(overhang, dict) else overhang
        choice = (sup, dx0, dy0, yaw0)
        for _ in range(max_tries):
            dx, dy = scene.sample_in_disc(rng, (dx0, dy0), radius)
            cand = (sup, float(dx), float(dy), float(yaw0 + rng.uniform(-yaw_range, yaw_range)))
            if not _fits_support(o, *cand, overhang=over):
                continue
            rect = _object_rect(o, *cand)
            if any(_rects_overlap(rect, _object_rect(q, *pq), gap) for q, pq in placed.items()):
                continue
            if accept is not None and not accept(o, cand):
                continue
            choice = cand
            break
        placed[o] = out[o] = choice
    return out


def start_is_clear(spec: TaskSpec, placements: dict, x: float, y: float, yaw: float,
                   gap: float = 0.02) -> bool:  # fmt: skip
    """Whether the body standing at (x, y, yaw) in its ready posture keeps its hands clear of every
    object in ``placements`` and its body clear of the scene's support surfaces (tables, cart)."""
    c, s = math.cos(yaw), math.sin(yaw)

    def box(x0, x1, hy):
        cx = 0.5 * (x0 + x1)
        return _rect(x + c * cx, y + s * cx, yaw, 0.5 * (x1 - x0), hy)

    hands, body = box(*READY_HANDS_BOX), box(*BODY_BOX)
    for o, pl in placements.items():
        if _rects_overlap(hands, _object_rect(o, *pl), gap) or _rects_overlap(body, _object_rect(o, *pl), gap):
            return False
    for name, (fixture, *_r) in scene.SUPPORTS.items():
        if fixture in spec.scene.fixtures and _rects_overlap(body, _object_rect_support(name), gap):
            return False
    return True


def _object_rect_support(name: str) -> np.ndarray:
    fixture, cx, cy, _top, hx, hy = scene.SUPPORTS[name]
    p = scene.support_point(name, 0.0, 0.0)
    return _rect(float(p[0]), float(p[1]), scene.LAYOUT[fixture][2], hx, hy)


def clear_start_sampler(rng: np.random.Generator, spec: TaskSpec, params, placements,
                        max_tries: int = 200) -> tuple[float, float, float]:  # fmt: skip
    """Body start uniform in the disc of ``spec.start_radius`` (yaw +-``start_yaw``) around
    ``spec.start``, rejecting starts that are not ``start_is_clear``; nominal start as fallback."""
    for _ in range(max_tries):
        (x, y), yaw = scene.sample_robot_start(rng, spec.start[:2], spec.start[2], spec.start_radius,
                                               spec.start_yaw)  # fmt: skip
        if start_is_clear(spec, placements, float(x), float(y), float(yaw)):
            return float(x), float(y), float(yaw)
    return tuple(float(v) for v in spec.start)  # type: ignore[return-value]


# MIMO Box Stowing ---------------------------------------------------------------------

STOW_SCENE = scene.SceneConfig(
    fixtures=("table_a", "cart"),
    objects=("white_box", "white_box_2", "storage_bin"),
    placements={
        "white_box": ("table_a", -0.26, 0.14, 0.0),
        "storage_bin": ("table_a", -0.04, -0.17, 0.0),
        "white_box_2": ("cart", 0.18, 0.0, 0.0),  # near the cart's +x edge, which faces stand_cart
    },
)


def _stow(params):
    subs = [
        Subtask("pick", ("white_box",), None, "grasp the white box"),
        Subtask("place", ("white_box",), "storage_bin", "put the white box into the storage bin"),
        Subtask("transfer", ("white_box_2",), "storage_bin",
                "fetch the second white box from the cart and put it into the storage bin"),
    ]  # fmt: skip
    return subs, ("Put the white box into the black storage bin, then fetch the other white box "
                  "from the cart and stow it in the bin too.")  # fmt: skip


def _stow_sampler(rng: np.random.Generator, spec: TaskSpec, params) -> dict:
    """Both white boxes within MIMO's 15 cm of their nominal spots (table / cart), on the
    surface, 4 cm clear of the storage bin and each other."""
    fixed = {"storage_bin": spec.scene.placement("storage_bin")}
    return sample_clear_placements(rng, spec, fixed, yaw_range=0.3, gap=0.04, overhang=-0.02)


# MIMO: boxes within 15 cm, robot start within 30 cm. The start disc is centred 35 cm
# behind table_a's stand pose; starts whose ready hands would sit in a box are redrawn.
register_task(TaskSpec(
    name="BoxStowing",
    description="Stow a white box into the storage bin on the table, then fetch a second one from the cart.",
    scene=STOW_SCENE, build=_stow, movable=("white_box", "white_box_2"), sampler=_stow_sampler,
    object_radius=0.15, start=(0.30, 0.0, 0.0), start_radius=0.30, start_sampler=clear_start_sampler,
    max_steps=900, source="MIMO §IV-B (Box Stowing; the bin stays on the table)",
    randomization_note=("disc sampling with rejection: footprint 2 cm inside the support, 4 cm clear of "
                        "the bin / other box; starts with the ready hands over an object redrawn"),
))  # fmt: skip


# MIMO Box Transport -------------------------------------------------------------------

TRANSPORT_SCENE = scene.SceneConfig(
    fixtures=("table_a", "table_b", "partition"),
    objects=("tote",),
    placements={"tote": ("table_a", -0.25, 0.0, 0.0)},
)


def _transport(params):
    subs = [
        Subtask("bimanual_grasp", ("tote",), None, "grasp the container with both hands"),
        Subtask(
            "move",
            ("tote",),
            "stand_table_b",
            "carry the container through the door to the other table",
        ),
        Subtask("place", ("tote",), "table_b", "put the container down on the table"),
    ]
    return (
        subs,
        "Pick up the turnover container with both hands, carry it through the doorway and put it on the far table.",
    )


TOTE_REACH_DX = -0.08  # tote centres further onto table_a than this are out of the arms' reach


def _transport_sampler(rng: np.random.Generator, spec: TaskSpec, params) -> dict:
    """The tote within MIMO's 15 cm of its nominal spot, overhanging table_a's edge by at most
    4 cm and with its handles within reach from the table's edge (yaw +-0.2 rad)."""
    return sample_clear_placements(
        rng, spec, {}, yaw_range=0.2, overhang=0.04, accept=lambda o, pl: pl[1] <= TOTE_REACH_DX
    )


register_task(TaskSpec(
    name="BoxTransport",
    description="Bimanually carry the tote from table_a through the partition's doorway to table_b.",
    scene=TRANSPORT_SCENE, build=_transport, movable=("tote",), sampler=_transport_sampler, object_radius=0.15,
    start=(0.10, 0.0, 0.0), start_radius=0.30, start_sampler=clear_start_sampler, max_steps=800,
    source="MIMO §IV-B (Box Transport)",
    randomization_note=("disc sampling with rejection: tote overhang <= 4 cm, handles within reach "
                        "(centre dx <= -0.08 on table_a); starts with the ready hands over the tote redrawn"),
))  # fmt: skip


# MIMO Object Sorting ------------------------------------------------------------------

SORT_SCENE = scene.SceneConfig(
    fixtures=("table_a", "bin_white", "bin_black"),
    objects=("white_box", "black_box"),
    placements={
        "white_box": ("table_a", -0.26, 0.13, 0.0),
        "black_box": ("table_a", -0.26, -0.13, 0.0),
    },
)


def _sort_sampler(rng: np.random.Generator, spec: TaskSpec, params) -> dict:
    """Boxes mixed within a 0.2 m radius: random colour per side, a hand's width apart."""
    for _ in range(500):
        p = [scene.sample_in_disc(rng, (-0.22, 0.0), 0.20) for _ in range(2)]
        if any(not -0.32 <= q[0] <= -0.14 for q in p):
            continue
        if abs(p[0][1] - p[1][1]) < 0.20 or abs(p[0][0] - p[1][0]) > 0.10:
            continue
        break
    yaws = rng.uniform(-0.15, 0.15, size=2)
    return {
        "white_box": ("table_a", float(p[0][0]), float(p[0][1]), float(yaws[0])),
        "black_box": ("table_a", float(p[1][0]), float(p[1][1]), float(yaws[1])),
    }


def _sort(params):
    subs = [
        Subtask(
            "bimanual_grasp",
            ("white_box", "black_box"),
            None,
            "grasp the white box and the black box",
        ),
        Subtask("move", ("white_box",), "stand_bin_white", "go to the white bin"),
        Subtask("place", ("white_box",), "bin_white", "put the white box into the white bin"),
        Subtask("move", ("black_box",), "stand_bin_black", "go to the black bin"),
        Subtask("place", ("black_box",), "bin_black", "put the black box into the black bin"),
    ]
    return (
        subs,
        "Sort the boxes by colour: the white box into the white bin, the black box into the black bin.",
    )


register_task(TaskSpec(
    name="ObjectSorting",
    description="Grasp a white and a black box at once and drop each into the bin of its colour.",
    scene=SORT_SCENE, build=_sort, movable=("white_box", "black_box"), sampler=_sort_sampler,
    object_radius=0.20, start=(0.25, 0.0, 0.0), start_radius=0.30, start_sampler=clear_start_sampler,
    max_steps=700, source="MIMO §IV-B (Object Sorting)",
    randomization_note=("boxes in a 20 cm disc about (-0.22, 0) on table_a, one each side (>= 20 cm apart "
                        "in y, depth difference <= 10 cm, 8-26 cm from the front edge); starts with the "
                        "ready hands over a box redrawn"),
))  # fmt: skip


# FLOMO / LaST tabletop ----------------------------------------------------------------

TABLETOP_SCENE = scene.SceneConfig(
    fixtures=("table_a", "cabinet"),
    objects=("apple", "cup", "bowl", "block"),
    placements={
        "apple": ("table_a", -0.24, 0.06, 0.0),
        "cup": ("table_a", -0.24, -0.14, 0.0),
        "bowl": ("table_a", -0.22, 0.26, 0.0),
        "block": ("table_a", -0.32, -0.36, 0.0),
    },
)


def _bowl(params):
    o = params["object"]
    return ([Subtask("pick", (o,), None, f"pick up the {o}"),
             Subtask("place", (o,), "bowl", f"put the {o} in the bowl")],
            f"Put the {o} in the bowl.")  # fmt: skip


register_task(TaskSpec(
    name="PutInBowl",
    description="Tabletop: pick the apple or the cup and put it into the bowl.",
    scene=TABLETOP_SCENE, build=_bowl, choices={"object": ("apple", "cup")}, defaults={"object": "apple"},
    movable=("apple", "cup", "bowl"), object_radius=0.05, start_radius=0.10, start_sampler=clear_start_sampler,
    start_yaw=math.radians(3),
    max_steps=250, source="FLOMO / LaST tabletop (put object in bowl)",
))  # fmt: skip

CABINET_SCENE = replace(TABLETOP_SCENE, door_angle=0.9)


def _cabinet(params):
    return (
        [Subtask("close_door", (), "cabinet", "close the cabinet door")],
        "Close the cabinet door.",
    )


register_task(TaskSpec(
    name="CloseCabinet",
    description="Tabletop: push the open hinged cabinet door shut (door starts 50-63 deg open).",
    scene=CABINET_SCENE, build=_cabinet, start=(0.50, -2.05, 1.2), start_radius=0.10,
    start_sampler=clear_start_sampler,
    start_yaw=math.radians(3), door_angle=(0.85, 1.1), max_steps=300,
    source="FLOMO / LaST tabletop (close a hinged cabinet door)",
))  # fmt: skip


def _push(params):
    return ([Subtask("push", ("block",), "mark", "push the block onto the red mark", margin=PUSH_MARGIN)],
            "Push the wooden block forward onto the red mark.")  # fmt: skip


def _push_sampler(rng, spec, params) -> dict:
    """Block 13-17 cm in front of the mark (so it must be pushed forward), +-2 cm sideways."""
    mx, my = scene.MARK_OFFSET
    return {
        "block": (
            "table_a",
            mx - rng.uniform(0.13, 0.17),
            my + rng.uniform(-0.02, 0.02),
            rng.uniform(-0.2, 0.2),
        )
    }


register_task(TaskSpec(
    name="PushToMark",
    description="Tabletop: push the block forward (away from the body) onto the red mark.",
    scene=replace(TABLETOP_SCENE, placements={**TABLETOP_SCENE.placements,
                                               "block": ("table_a", scene.MARK_OFFSET[0] - 0.15, scene.MARK_OFFSET[1], 0.0)}),
    build=_push, movable=("block",), sampler=_push_sampler, start=(0.50, scene.MARK_OFFSET[1] + 0.09, 0.0),
    start_radius=0.10, start_sampler=clear_start_sampler, start_yaw=math.radians(3), max_steps=250,
    source="FLOMO / LaST tabletop (push to a mark)", object_radii={"block": 0.02},
    randomization_note="block 13-17 cm in front of the mark, +-2 cm sideways (custom sampler)",
))  # fmt: skip


# Segments for segmented recording (RISE §V-C) -----------------------------------------

for _name, _parent, _k, _desc in (
    ("Move", "MovePickMovePlace", 0, "Segment: walk to the table."),
    ("Pick", "MovePickMovePlace", 1, "Segment: pick the target object, standing at the table."),
    (
        "CarryMove",
        "MovePickMovePlace",
        2,
        "Segment: carry the held object to the sink or trash bin.",
    ),
    ("Place", "MovePickMovePlace", 3, "Segment: put the held object into the sink or trash bin."),
    ("BimanualGrasp", "BoxTransport", 0, "Segment: grasp the tote with both hands."),
    ("CarryTote", "BoxTransport", 1, "Segment: carry the tote through the doorway."),
):
    _p = TASKS[_parent]
    register_task(replace(_p, name=_name, description=_desc, segment_of=_parent, segment=_k,
                          max_steps=_p.max_steps))  # fmt: skip
