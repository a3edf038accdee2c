"""Lookups on a compiled world (regions, cabinet door, object poses), placing objects, settling."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from wamlab.sim.scene.layout import DOOR_CLOSED_TOL
from wamlab.sim.scene.objects import OBJECT_HALF_HEIGHT, object_rest_pose
from wamlab.sim.transforms import yaw_quat

# --------------------------------------------------------------------------------------
# Lookups, placement and success checks


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, what: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        n = {
            mujoco.mjtObj.mjOBJ_BODY: model.nbody,
            mujoco.mjtObj.mjOBJ_SITE: model.nsite,
            mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
        }[kind]
        known = [mujoco.mj_id2name(model, kind, k) for k in range(n)]
        if what == "region":
            known = sorted(k[len("region/") :] for k in known if k and k.startswith("region/"))
        else:
            known = sorted(k for k in known if k)
        raise KeyError(f"unknown {what} {name!r}; known: {known}")
    return i


def region_site_id(model: mujoco.MjModel, region: str) -> int:
    """Site id of a region, given as "sink" or "region/sink"."""
    full = region if region.startswith("region/") else f"region/{region}"
    return _id(model, mujoco.mjtObj.mjOBJ_SITE, full, "region")


def region_names(model: mujoco.MjModel) -> list[str]:
    """All region names in ``model`` (without the "region/" prefix)."""
    names = (model.site(i).name for i in range(model.nsite))
    return sorted(n[len("region/") :] for n in names if n.startswith("region/"))


def point_in_region(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    point: Sequence[float],
    region: str,
    margin: float = 0.0,
    ignore_z: bool = False,
) -> bool:
    """Whether world ``point`` lies inside the region's box (grown by ``margin``)."""
    sid = region_site_id(model, region)
    local = data.site_xmat[sid].reshape(3, 3).T @ (np.asarray(point, float) - data.site_xpos[sid])
    inside = np.abs(local) <= model.site_size[sid] + margin
    return bool(inside[:2].all() if ignore_z else inside.all())


def object_in_region(
    model: mujoco.MjModel, data: mujoco.MjData, body: str, region: str, margin: float = 0.0
) -> bool:
    """Whether the origin (geometric centre) of ``body`` lies inside ``region``.

    Regions are boxes: ``table_a`` is the 20 cm above the table top, ``sink`` the
    basin below the counter top, ``trash`` / ``bin_*`` / ``bowl`` / ``tote`` /
    ``storage_bin`` the container interiors, ``mark`` a 6 cm cube on table_a,
    ``stand_<fixture>`` floor areas (see ``STAND_POSES``).
    """
    bid = _id(model, mujoco.mjtObj.mjOBJ_BODY, body, "body")
    return point_in_region(model, data, data.xpos[bid], region, margin)


def door_angle(model: mujoco.MjModel, data: mujoco.MjData, joint: str = "cabinet/hinge") -> float:
    """Hinge angle of the cabinet door (rad): 0 closed, positive open."""
    jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, joint, "joint")
    return float(data.qpos[model.jnt_qposadr[jid]])


def door_closed(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    tol: float = DOOR_CLOSED_TOL,
    joint: str = "cabinet/hinge",
) -> bool:
    """Success check of Close Cabinet: the door angle is below ``tol`` (default 5 deg)."""
    return door_angle(model, data, joint) < tol


def set_door_angle(
    model: mujoco.MjModel, data: mujoco.MjData, angle: float, joint: str = "cabinet/hinge"
) -> None:
    """Set the door angle (rad) and zero its velocity."""
    jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, joint, "joint")
    data.qpos[model.jnt_qposadr[jid]] = angle
    data.qvel[model.jnt_dofadr[jid]] = 0.0


def object_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """World pose (x, y, z, qw, qx, qy, qz) of a free object from its joint."""
    jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}/free", "joint")
    a = model.jnt_qposadr[jid]
    return data.qpos[a : a + 7].copy()


def place_object(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    name: str,
    pos: Sequence[float],
    yaw: float = 0.0,
    quat: Sequence[float] | None = None,
) -> None:
    """Teleport free object ``name`` to ``pos`` with ``yaw`` (or ``quat``); zero its velocity."""
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}/free")
    if jid < 0:
        raise KeyError(f"unknown object {name!r} (no free joint {name}/free in the model)")
    a, v = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
    data.qpos[a : a + 3] = pos
    data.qpos[a + 3 : a + 7] = yaw_quat(yaw) if quat is None else quat
    data.qvel[v : v + 6] = 0.0


def place_on_support(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    name: str,
    support: str,
    dx: float,
    dy: float,
    yaw: float = 0.0,
) -> None:
    """Put object ``name`` at rest on ``support`` at offset (dx, dy) from its centre."""
    q = object_rest_pose(name, support, dx, dy, yaw)
    place_object(model, data, name, q[:3], quat=q[3:])


def swap_objects(model: mujoco.MjModel, data: mujoco.MjData, a: str, b: str) -> None:
    """Exchange the (x, y) places of objects ``a`` and ``b`` (each keeps its height).

    Object-identity randomisation: the layout stays, which object is where changes.
    """
    pa, pb = object_pose(model, data, a), object_pose(model, data, b)
    za, zb = pa[2] - OBJECT_HALF_HEIGHT.get(a, 0.0), pb[2] - OBJECT_HALF_HEIGHT.get(b, 0.0)
    place_object(model, data, a, (pb[0], pb[1], zb + OBJECT_HALF_HEIGHT.get(a, 0.0)), quat=pa[3:])
    place_object(model, data, b, (pa[0], pa[1], za + OBJECT_HALF_HEIGHT.get(b, 0.0)), quat=pb[3:])


def settle(model: mujoco.MjModel, data: mujoco.MjData, seconds: float = 0.3) -> None:
    """Step physics for ``seconds`` so objects come to rest on their supports."""
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
