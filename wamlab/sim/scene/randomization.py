"""Randomisation, all pure functions of an ``np.random.Generator``: placement samplers,
build-time distractors, and run-time appearance (colours, background, lighting) on the
compiled model."""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence

import mujoco
import numpy as np

from wamlab.sim.scene.builder import SEMANTIC_COLORS, SpecBuilder
from wamlab.sim.scene.config import WorldHandles
from wamlab.sim.scene.layout import ROBOT_START, SUPPORTS, support_point
from wamlab.sim.scene.objects import OBJECT_HALF_HEIGHT, RISE_OBJECTS, free_body

# --------------------------------------------------------------------------------------
# Sampling (pure functions of the generator)


def choose_target(rng: np.random.Generator, candidates: Sequence[str] = RISE_OBJECTS) -> str:
    """Pick which object is the task's target (object-identity randomisation)."""
    if not candidates:
        raise ValueError("choose_target needs at least one candidate")
    return str(candidates[int(rng.integers(len(candidates)))])


def sample_in_disc(rng: np.random.Generator, center: Sequence[float], radius: float) -> np.ndarray:
    """Uniform (x, y) in the disc of ``radius`` around ``center`` (area-uniform)."""
    r = radius * math.sqrt(rng.uniform())
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.asarray(center[:2], float) + r * np.array([math.cos(a), math.sin(a)])


def sample_in_annulus(
    rng: np.random.Generator, center: Sequence[float], r_min: float, r_max: float
) -> np.ndarray:
    """Uniform (x, y) with r_min <= distance to ``center`` <= r_max: out-of-range (OOD) places."""
    if not 0.0 <= r_min < r_max:
        raise ValueError(f"need 0 <= r_min < r_max, got r_min={r_min}, r_max={r_max}")
    r = math.sqrt(rng.uniform(r_min**2, r_max**2))
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.asarray(center[:2], float) + r * np.array([math.cos(a), math.sin(a)])


def sample_positions(
    rng: np.random.Generator,
    centers: dict[str, Sequence[float]],
    radius: float = 0.15,
    min_separation: float = 0.10,
    r_min: float = 0.0,
    max_tries: int = 200,
) -> dict[str, np.ndarray]:
    """Sample an (x, y) per name within ``radius`` of its centre, pairwise >= ``min_separation``.

    MIMO uses radius 0.15 (Box Stowing / Transport) and 0.20 (Object Sorting); with
    ``r_min > 0`` the samples come from the annulus instead (OOD positions).
    """
    out: dict[str, np.ndarray] = {}
    for name, c in centers.items():
        for _ in range(max_tries):
            p = (
                sample_in_annulus(rng, c, r_min, radius)
                if r_min > 0
                else sample_in_disc(rng, c, radius)
            )
            if all(np.linalg.norm(p - q) >= min_separation for q in out.values()):
                out[name] = p
                break
        else:
            raise RuntimeError(
                f"could not place {name!r} {min_separation} m from the others in {max_tries} tries"
            )
    return out


def sample_robot_start(
    rng: np.random.Generator,
    center: Sequence[float] = ROBOT_START,
    yaw: float = 0.0,
    radius: float = 0.30,
    yaw_range: float = math.radians(10.0),
) -> tuple[np.ndarray, float]:
    """Start (x, y) within ``radius`` (MIMO: 0.30 m) and yaw within +-``yaw_range``."""
    return sample_in_disc(rng, center, radius), float(yaw + rng.uniform(-yaw_range, yaw_range))


def sample_on_support(
    rng: np.random.Generator,
    support: str,
    center: tuple[float, float] = (0.0, 0.0),
    radius: float = 0.15,
    r_min: float = 0.0,
    margin: float = 0.06,
) -> tuple[float, float]:
    """(dx, dy) offset on ``support`` near ``center`` (support-relative), kept ``margin`` inside the edges."""
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}; known: {sorted(SUPPORTS)}")
    hx, hy = SUPPORTS[support][4:]
    for _ in range(200):
        p = (
            sample_in_annulus(rng, center, r_min, radius)
            if r_min > 0
            else sample_in_disc(rng, center, radius)
        )
        if abs(p[0]) <= hx - margin and abs(p[1]) <= hy - margin:
            return float(p[0]), float(p[1])
    raise RuntimeError(f"no point within {radius} m of {center} fits on {support!r}")


# --------------------------------------------------------------------------------------
# Build-time distractors


def add_distractors(
    spec: mujoco.MjSpec,
    rng: np.random.Generator,
    n: int,
    support: str = "table_a",
    occupied: Sequence[Sequence[float]] = (),
    clearance: float = 0.09,
    front_band: float = 0.35,
) -> list[str]:
    """Add ``n`` random primitive objects (free bodies ``distractor/<i>``) on ``support``.

    Shapes (box, sphere, cylinder, capsule), sizes (2-4 cm) and colours are random;
    positions avoid the world (x, y) points in ``occupied`` by ``clearance`` and stay
    within ``front_band`` of the support's front (-x) edge, where they are in view.
    Build-time: call before compiling. Returns the new body names.
    """
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}; known: {sorted(SUPPORTS)}")
    _, _, _, top, hx, hy = SUPPORTS[support]
    b = SpecBuilder(spec)
    taken = [np.asarray(p[:2], float) for p in occupied]
    names = []
    kinds = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
    )
    start = sum(1 for body in spec.bodies if body.name.startswith("distractor/"))
    for i in range(start, start + n):
        for _ in range(200):
            dx = rng.uniform(-hx + 0.05, -hx + front_band)
            dy = rng.uniform(-hy + 0.05, hy - 0.05)
            p = support_point(support, dx, dy)
            if all(np.linalg.norm(p[:2] - q) > clearance for q in taken):
                break
        else:
            raise RuntimeError(f"no free spot left on {support!r} for distractor {i}")
        taken.append(p[:2])
        kind = kinds[int(rng.integers(len(kinds)))]
        s = rng.uniform(0.02, 0.04)
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            size, half_h = [s, rng.uniform(0.02, 0.04), rng.uniform(0.02, 0.04)], None
            half_h = size[2]
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            size, half_h = [s, 0, 0], s
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            size = [s, rng.uniform(0.02, 0.05), 0]
            half_h = size[1]
        else:  # capsule standing up
            size = [0.6 * s, rng.uniform(0.015, 0.04), 0]
            half_h = size[0] + size[1]
        hue = rng.uniform()
        rgba = (*colorsys.hsv_to_rgb(hue, rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0)), 1.0)
        name = f"distractor/{i}"
        mat = b.material(f"mat/{name}", rgba)
        body = free_body(
            b, name, (p[0], p[1], top + half_h + 0.001), rng.uniform(-math.pi, math.pi)
        )
        body.add_geom(name=f"{name}/geom", type=kind, size=size, material=mat, density=500.0)
        names.append(name)
    return names


# --------------------------------------------------------------------------------------
# Appearance randomisation (run time, on the compiled model)


def appearance_snapshot(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    return {
        "mat_rgba": model.mat_rgba.copy(),
        "geom_matid": model.geom_matid.copy(),
        "light_pos": model.light_pos.copy(),
        "light_dir": model.light_dir.copy(),
        "light_diffuse": model.light_diffuse.copy(),
        "light_ambient": model.light_ambient.copy(),
        "light_specular": model.light_specular.copy(),
        "headlight": np.concatenate([model.vis.headlight.ambient, model.vis.headlight.diffuse]),
    }


def restore_appearance(model: mujoco.MjModel, handles: WorldHandles) -> None:
    """Undo every randomize_* call: colours, background and lights as compiled."""
    d = handles.defaults
    model.mat_rgba[:] = d["mat_rgba"]
    model.geom_matid[:] = d["geom_matid"]
    for k in ("light_pos", "light_dir", "light_diffuse", "light_ambient", "light_specular"):
        getattr(model, k)[:] = d[k]
    model.vis.headlight.ambient[:] = d["headlight"][:3]
    model.vis.headlight.diffuse[:] = d["headlight"][3:]


def _jitter_rgb(
    rng: np.random.Generator, rgb: np.ndarray, hue: float, sat: float, val: float
) -> np.ndarray:
    h, s, v = colorsys.rgb_to_hsv(*np.clip(rgb, 0, 1))
    h = (h + rng.uniform(-hue, hue)) % 1.0
    s = float(np.clip(s + rng.uniform(-sat, sat), 0, 1))
    v = float(np.clip(v + rng.uniform(-val, val), 0, 1))
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def randomize_colors(
    model: mujoco.MjModel,
    handles: WorldHandles,
    rng: np.random.Generator,
    strength: float = 1.0,
    objects: bool = True,
    fixtures: bool = True,
) -> None:
    """Re-colour fixtures and objects (from their compiled colours, not cumulative).

    Fixtures get any hue at ``strength`` 1; ordinary objects a hue shift of up to
    0.15 * strength; colour-coded objects and bins (``SEMANTIC_COLORS``) keep their
    class (white stays white, black stays black) with a small brightness jitter.
    """
    base = handles.defaults["mat_rgba"]
    for key, mid in handles.object_materials.items():
        is_object = key in OBJECT_HALF_HEIGHT or key.startswith("distractor/")
        if (is_object and not objects) or (not is_object and not fixtures):
            continue
        rgb = base[mid, :3]
        if key in SEMANTIC_COLORS:
            new = np.clip(rgb + rng.uniform(-0.06, 0.06) * strength, 0, 1)
        elif is_object:
            new = _jitter_rgb(rng, rgb, 0.15 * strength, 0.2 * strength, 0.15 * strength)
        else:
            new = _jitter_rgb(rng, rgb, 0.5 * strength, 0.4 * strength, 0.25 * strength)
        model.mat_rgba[mid, :3] = new


def randomize_background(
    model: mujoco.MjModel, handles: WorldHandles, rng: np.random.Generator, strength: float = 1.0
) -> None:
    """Switch floor and wall textures among the compiled styles and tint them (FLOMO/LaST background OOD)."""
    fm = handles.floor_materials[int(rng.integers(len(handles.floor_materials)))]
    wm = handles.wall_materials[int(rng.integers(len(handles.wall_materials)))]
    model.geom_matid[handles.floor_geom] = fm
    for g in handles.wall_geoms:
        model.geom_matid[g] = wm
    base = handles.defaults["mat_rgba"]
    for mid in (*handles.floor_materials, *handles.wall_materials):
        tint = 1.0 - strength * rng.uniform(0.0, 0.4, size=3)
        model.mat_rgba[mid, :3] = np.clip(base[mid, :3] * tint, 0, 1)


def randomize_lighting(
    model: mujoco.MjModel, handles: WorldHandles, rng: np.random.Generator, strength: float = 1.0
) -> None:
    """Random intensity (x0.5..1.4), colour temperature, light positions and directions."""
    d = handles.defaults
    for lid in handles.lights.values():
        gain = math.exp(strength * rng.uniform(math.log(0.5), math.log(1.4)))
        tint = 1.0 + strength * rng.uniform(-0.15, 0.15, size=3)
        model.light_diffuse[lid] = np.clip(d["light_diffuse"][lid] * gain * tint, 0, 1)
        model.light_ambient[lid] = np.clip(d["light_ambient"][lid] * gain, 0, 1)
        model.light_pos[lid] = d["light_pos"][lid] + strength * rng.normal(0, [0.5, 0.5, 0.1])
        dirv = d["light_dir"][lid] + strength * rng.normal(0, 0.25, size=3)
        dirv[2] = -abs(dirv[2]) - 0.2  # keep pointing down
        model.light_dir[lid] = dirv / np.linalg.norm(dirv)
    amb = d["headlight"][:3] * math.exp(strength * rng.uniform(math.log(0.5), math.log(1.5)))
    model.vis.headlight.ambient[:] = np.clip(amb, 0, 1)
