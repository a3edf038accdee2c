"""wamlab — a research workbench for world-action models (WAMs).

World-action models are robot policies that generate action chunks by flow matching
while predicting something about the future (latent visual states, whole-body motion,
3D scene flow, geometry latents). See DESIGN.md in the repository for the layout and
the contracts every module follows.
"""

from __future__ import annotations

import os

__version__ = "0.1.0"

# Headless rendering by default (DESIGN.md, "Rendering"); a user's own setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
