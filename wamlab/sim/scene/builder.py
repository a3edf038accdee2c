"""Building blocks of the world spec: the primitive builder, background textures, base colours."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco


@dataclass(frozen=True)
class TextureStyle:
    """A builtin MuJoCo texture (floor / wall backgrounds)."""

    builtin: mujoco.mjtBuiltin
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    mark: mujoco.mjtMark = mujoco.mjtMark.mjMARK_NONE
    markrgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    random: float = 0.0


_CHECKER, _FLAT, _GRADIENT = (
    mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
    mujoco.mjtBuiltin.mjBUILTIN_FLAT,
    mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
)
_EDGE, _RANDOM = mujoco.mjtMark.mjMARK_EDGE, mujoco.mjtMark.mjMARK_RANDOM
FLOOR_STYLES = (
    TextureStyle(_CHECKER, (0.55, 0.42, 0.30), (0.47, 0.35, 0.24), _EDGE, (0.3, 0.22, 0.15)),
    TextureStyle(_CHECKER, (0.75, 0.75, 0.72), (0.60, 0.60, 0.58), _EDGE, (0.4, 0.4, 0.4)),
    TextureStyle(_FLAT, (0.35, 0.38, 0.42), (0.35, 0.38, 0.42), _RANDOM, (0.5, 0.5, 0.5), 0.05),
    TextureStyle(_GRADIENT, (0.62, 0.55, 0.45), (0.30, 0.25, 0.20)),
)
WALL_STYLES = (
    TextureStyle(_FLAT, (0.85, 0.83, 0.78), (0.85, 0.83, 0.78)),
    TextureStyle(_CHECKER, (0.80, 0.85, 0.88), (0.70, 0.76, 0.80), _EDGE, (0.6, 0.6, 0.6)),
    TextureStyle(_FLAT, (0.55, 0.65, 0.55), (0.55, 0.65, 0.55), _RANDOM, (0.7, 0.7, 0.7), 0.02),
)

# Colours (rgba) of fixtures and objects before randomisation.
COLORS: dict[str, tuple[float, float, float, float]] = {
    "table_a": (0.62, 0.45, 0.30, 1),
    "table_b": (0.55, 0.40, 0.28, 1),
    "legs": (0.25, 0.25, 0.27, 1),
    "counter": (0.85, 0.85, 0.82, 1),
    "steel": (0.65, 0.67, 0.70, 1),
    "trash_bin": (0.20, 0.22, 0.25, 1),
    "cabinet": (0.78, 0.72, 0.62, 1),
    "cabinet_door": (0.70, 0.60, 0.48, 1),
    "handle": (0.30, 0.30, 0.32, 1),
    "cart": (0.30, 0.45, 0.65, 1),
    "bin_white": (0.93, 0.93, 0.92, 1),
    "bin_black": (0.08, 0.08, 0.09, 1),
    "pedestal": (0.45, 0.45, 0.48, 1),
    "partition": (0.80, 0.78, 0.74, 1),
    "ceiling": (0.90, 0.90, 0.90, 1),
    "mark": (0.90, 0.10, 0.10, 1),
    "apple": (0.80, 0.08, 0.08, 1),
    "bottle": (0.15, 0.55, 0.30, 1),
    "cup": (0.20, 0.45, 0.85, 1),
    "can": (0.85, 0.75, 0.15, 1),
    "white_box": (0.95, 0.95, 0.93, 1),
    "white_box_2": (0.95, 0.95, 0.93, 1),
    "black_box": (0.07, 0.07, 0.08, 1),
    "storage_bin": (0.10, 0.10, 0.11, 1),
    "tote": (0.25, 0.40, 0.60, 1),
    "bowl": (0.90, 0.55, 0.45, 1),
    "block": (0.72, 0.55, 0.35, 1),
    "banana": (0.95, 0.85, 0.20, 1),
    "highlighter": (0.90, 0.95, 0.15, 1),
}

# Objects whose colour is part of the task (sorting by colour): only jittered slightly.
SEMANTIC_COLORS: dict[str, str] = {
    "white_box": "white",
    "white_box_2": "white",
    "black_box": "black",
    "storage_bin": "black",
    "bin_white": "white",
    "bin_black": "black",
}


class SpecBuilder:
    """Adds primitives and materials to a spec with consistent naming."""

    def __init__(self, spec: mujoco.MjSpec):
        self.spec = spec

    def material(
        self,
        name: str,
        rgba,
        texture: str | None = None,
        repeat=(1, 1),
        uniform=False,
        specular=0.2,
        shininess=0.2,
    ) -> str:
        mat = self.spec.add_material(
            name=name, rgba=list(rgba), specular=specular, shininess=shininess
        )
        if texture is not None:
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
            mat.texrepeat = list(repeat)
            mat.texuniform = uniform
        return name

    def texture(self, name: str, style: TextureStyle, size: int = 64) -> str:
        self.spec.add_texture(
            name=name,
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=style.builtin,
            width=size,
            height=size,
            rgb1=list(style.rgb1),
            rgb2=list(style.rgb2),
            mark=style.mark,
            markrgb=list(style.markrgb),
            random=style.random,
        )
        return name

    @staticmethod
    def box(body, name: str, pos, half, material: str, quat=None, **kw):
        g = body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=list(pos),
            size=list(half),
            material=material,
            **kw,
        )
        if quat is not None:
            g.quat = list(quat)
        return g

    @staticmethod
    def cylinder(
        body, name: str, pos, radius: float, half_len: float, material: str, quat=None, **kw
    ):
        g = body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            pos=list(pos),
            size=[radius, half_len, 0],
            material=material,
            **kw,
        )
        if quat is not None:
            g.quat = list(quat)
        return g

    @staticmethod
    def region(body, name: str, pos, half):
        """A box site used by object_in_region (hidden: render group 4)."""
        return body.add_site(
            name=f"region/{name}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=list(pos),
            size=list(half),
            group=4,
            rgba=[0.1, 0.9, 0.2, 0.25],
        )

    def open_box(self, body, prefix: str, centre, outer_half, wall: float, material: str, **kw):
        """Open-top container: a floor and four walls inside ``outer_half`` around ``centre``.

        Returns the interior as (centre, half extents), from the floor's top to the rim.
        """
        cx, cy, cz = centre
        ox, oy, oz = outer_half
        self.box(
            body,
            f"{prefix}/floor",
            (cx, cy, cz - oz + wall / 2),
            (ox, oy, wall / 2),
            material,
            **kw,
        )
        hz, zc = oz - wall / 2, cz + wall / 2
        for s, side in ((1, "px"), (-1, "nx")):
            self.box(
                body,
                f"{prefix}/wall_{side}",
                (cx + s * (ox - wall / 2), cy, zc),
                (wall / 2, oy, hz),
                material,
                **kw,
            )
        for s, side in ((1, "py"), (-1, "ny")):
            self.box(
                body,
                f"{prefix}/wall_{side}",
                (cx, cy + s * (oy - wall / 2), zc),
                (ox - wall, wall / 2, hz),
                material,
                **kw,
            )
        return (cx, cy, zc), (ox - wall, oy - wall, hz)
