"""Building and compiling the world: room, fixtures, objects, distractors, then the embodiment."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from wamlab.sim.embodiment import Embodiment
from wamlab.sim.scene.builder import COLORS, FLOOR_STYLES, WALL_STYLES, SpecBuilder
from wamlab.sim.scene.config import SceneConfig, WorldHandles
from wamlab.sim.scene.fixtures import FIXTURE_BUILDERS, add_room, add_stand_regions
from wamlab.sim.scene.layout import ALL_FIXTURES, MARK_OFFSET, ROBOT_START, support_point
from wamlab.sim.scene.objects import ALL_OBJECTS, OBJECT_HALF_HEIGHT, build_object, object_rest_pose
from wamlab.sim.scene.randomization import add_distractors, appearance_snapshot

# --------------------------------------------------------------------------------------
# World building


def build_world(
    config: SceneConfig | None = None,
    embodiment: Embodiment | None = None,
    robot_pos: Sequence[float] | None = None,
    robot_yaw: float = 0.0,
) -> mujoco.MjSpec:
    """Build the world spec: room, fixtures, objects, distractors, then the embodiment.

    The embodiment adds itself with ``embodiment.attach(spec, pos, yaw)`` (pos is
    (x, y, 0) on the floor); if it has ``register_graspables(spec, body_names)`` it is
    told every object and distractor it may grasp.
    """
    config = config or SceneConfig()
    config.validate()
    spec = mujoco.MjSpec()
    spec.modelname = "wamlab_kitchen"
    spec.compiler.degree = False  # joint ranges in radians (attached models keep their own units)
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.shadowsize = 0  # shadows and multisampling off: ~30x faster on CPU
    spec.visual.quality.offsamples = 0
    # Coarser primitive tessellation: boxes are not subdivided (numquads 1) and round
    # primitives use 16 x 8 facets; together ~3.5x faster at 64x64, no visible change.
    spec.visual.quality.numquads = 1
    spec.visual.quality.numslices = 16
    spec.visual.quality.numstacks = 8
    spec.visual.map.znear = 0.005
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]

    b = SpecBuilder(spec)
    b.material("mat/legs", COLORS["legs"])
    add_room(b, config)
    for name in ALL_FIXTURES:  # fixed order -> stable ids
        if name in config.fixtures:
            FIXTURE_BUILDERS[name](b)
    add_stand_regions(b, config.fixtures)
    if "table_a" in config.fixtures:
        mx, my = MARK_OFFSET
        p = support_point("table_a", mx, my)
        site = b.region(spec.worldbody, "mark", (p[0], p[1], p[2] + 0.03), (0.03, 0.03, 0.03))
        site.rgba = [0.9, 0.1, 0.1, 0.25]
        mark = b.material("mat/mark", COLORS["mark"])
        spec.worldbody.add_geom(
            name="mark",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[p[0], p[1], p[2] + 0.0005],
            size=[0.03, 0.03, 0.0005],
            material=mark,
            contype=0,
            conaffinity=0,
        )

    occupied = []
    for name in ALL_OBJECTS:
        if name not in config.objects:
            continue
        support, dx, dy, yaw = config.placement(name)
        q = object_rest_pose(name, support, dx, dy, yaw)
        body = spec.worldbody.add_body(name=name, pos=list(q[:3]), quat=list(q[3:]))
        body.add_freejoint(name=f"{name}/free")
        build_object(b, name, body)
        if support == config.distractor_support:
            occupied.append(q[:2])
    if config.n_distractors:
        rng = np.random.default_rng(config.distractor_seed or 0)
        add_distractors(spec, rng, config.n_distractors, config.distractor_support, occupied)

    if embodiment is not None:
        pos = np.array([*(ROBOT_START if robot_pos is None else robot_pos[:2]), 0.0], float)
        embodiment.attach(spec, pos, float(robot_yaw))
        register = getattr(embodiment, "register_graspables", None)
        if register is not None:
            register(spec, graspable_names(spec))
    return spec


def graspable_names(spec: mujoco.MjSpec) -> list[str]:
    """Names of the scene's free-jointed objects and distractors in ``spec``."""
    names = [o for o in ALL_OBJECTS if spec.body(o) is not None]
    names += [body.name for body in spec.bodies if body.name.startswith("distractor/")]
    return names


def compile_world(
    config: SceneConfig | None = None,
    embodiment: Embodiment | None = None,
    robot_pos: Sequence[float] | None = None,
    robot_yaw: float = 0.0,
) -> tuple[mujoco.MjModel, mujoco.MjData, WorldHandles]:
    """Build and compile the world; bind and reset the embodiment; return handles.

    The cabinet door starts at ``config.door_angle``; objects start resting on their
    supports (call ``settle`` to let contacts relax).
    """
    config = config or SceneConfig()
    spec = build_world(config, embodiment, robot_pos, robot_yaw)
    model = spec.compile()
    data = mujoco.MjData(model)
    handles = _make_handles(model, config)
    pos = np.array([*(ROBOT_START if robot_pos is None else robot_pos[:2]), 0.0], float)
    handles.robot_pos, handles.robot_yaw = pos, float(robot_yaw)
    if handles.door_qpos >= 0:
        data.qpos[handles.door_qpos] = config.door_angle
    mujoco.mj_forward(model, data)
    if embodiment is not None:
        embodiment.bind(model, data)
        embodiment.reset(model, data, pos, float(robot_yaw))
        mujoco.mj_forward(model, data)
    return model, data, handles


def _make_handles(model: mujoco.MjModel, config: SceneConfig) -> WorldHandles:
    objects, qpos, dof, mats = {}, {}, {}, {}
    for i in range(model.nbody):
        name = model.body(i).name
        if name in OBJECT_HALF_HEIGHT or name.startswith("distractor/"):
            j = model.joint(f"{name}/free").id
            objects[name], qpos[name], dof[name] = (
                i,
                int(model.jnt_qposadr[j]),
                int(model.jnt_dofadr[j]),
            )
    for i in range(model.nmat):
        name = model.mat(i).name
        if name.startswith("mat/") and not name.startswith(("mat/floor/", "mat/wall/")):
            mats[name[4:]] = i
    fixtures = {f: model.body(f).id for f in ALL_FIXTURES if f in config.fixtures}
    if "cabinet" in fixtures:
        fixtures["cabinet/door"] = model.body("cabinet/door").id
    regions = {}
    for i in range(model.nsite):
        name = model.site(i).name
        if name.startswith("region/"):
            regions[name[len("region/") :]] = i
    lights = {
        model.light(i).name: i
        for i in range(model.nlight)
        if model.light(i).name.startswith("light/")
    }
    cameras = {
        model.cam(i).name: i for i in range(model.ncam) if model.cam(i).name.startswith("cam/")
    }
    door_joint = model.joint("cabinet/hinge").id if "cabinet" in fixtures else -1
    walls = [model.geom(f"wall/{s}").id for s in ("north", "south", "west", "east")]
    if "partition" in fixtures:
        walls += [model.geom("partition/left").id, model.geom("partition/right").id]
    h = WorldHandles(
        config=config,
        objects=objects,
        object_qpos=qpos,
        object_dof=dof,
        fixtures=fixtures,
        regions=regions,
        lights=lights,
        cameras=cameras,
        door_joint=door_joint,
        door_qpos=int(model.jnt_qposadr[door_joint]) if door_joint >= 0 else -1,
        floor_geom=model.geom("floor").id,
        wall_geoms=walls,
        floor_materials=[model.mat(f"mat/floor/{i}").id for i in range(len(FLOOR_STYLES))],
        wall_materials=[model.mat(f"mat/wall/{i}").id for i in range(len(WALL_STYLES))],
        object_materials=mats,
        distractors=[n for n in objects if n.startswith("distractor/")],
        defaults={},
        robot_pos=np.array([*ROBOT_START, 0.0]),
        robot_yaw=0.0,
    )
    h.defaults = appearance_snapshot(model)
    return h
