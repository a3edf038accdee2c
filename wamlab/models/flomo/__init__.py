"""FLOMO (../shared/papers/flomo_scene-flow-wam.md): 3D scene flow as the WAM prediction target.

Modules:
    config    :class:`FlomoConfig` (variants FLOMO / FLOMO w/ Video / Joint Video-Action,
              the inverse-dynamics probe; presets ``test``, ``cpu``, ``paper``) and batch keys
    tokenize  cumulative scene flow -> percentile-clipped RGB -> frozen latents and back
    data      windows as precomputed latents, weighted per-source step sampler
    model     :class:`FlomoPolicy` ("flomo"): the joint flow/video/action denoiser
    bench     ``wamlab bench flomo``: one planning cycle (N = 10) of the cpu preset
"""

from wamlab.models.flomo.config import FlomoConfig
from wamlab.models.flomo.model import FlomoDenoiser, FlomoPolicy
from wamlab.models.flomo.tokenize import FlowTokenizer

__all__ = ["FlomoConfig", "FlomoDenoiser", "FlomoPolicy", "FlowTokenizer"]
