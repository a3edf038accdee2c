"""LaST 1.0 (control-centric latent world-action model), scaled down for a CPU.

``config.py`` holds :class:`LaSTConfig` and its presets, ``model.py`` the policy
(registered as ``"last"``), ``targets.py`` the offline latent targets and ``bench.py`` the
``wamlab bench last`` suite. See ``model.py``'s docstring for the paper mapping.
"""

from wamlab.models.last.config import LATENT_TARGETS, LaSTConfig

__all__ = ["LATENT_TARGETS", "LaSTConfig"]
