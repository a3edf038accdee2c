"""Being-M0.7 latent world-action model (``make_policy("being")``).

``config.BeingConfig`` (presets ``test`` / ``cpu`` / ``paper``), ``model.BeingPolicy``
(prior MoT WAM + future-conditioned action expert), ``inference.BeingRuntime``
(cached-prior runtime), ``data`` (windows over frozen latents and window-canonical
motion), ``bench`` (``wamlab bench being``).
"""

from wamlab.models.being.config import BeingConfig
from wamlab.models.being.model import BeingPolicy

__all__ = ["BeingConfig", "BeingPolicy"]
