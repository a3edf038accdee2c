"""RISE (Kee et al.): responsibility-induced specialized experts with gating-based transitions.

* :mod:`~wamlab.models.rise.config`: :class:`RISEConfig` (presets ``cpu``, ``paper``, ``test``).
* :mod:`~wamlab.models.rise.model`: :class:`RISEPolicy` (registered as ``"rise"``).
* :mod:`~wamlab.models.rise.losses`: Eq. 13-22.
* :mod:`~wamlab.models.rise.transitions`: Eq. 23-24 and the subtask-advancing runtime.
"""

from wamlab.models.rise.config import TRAINING_MODES, RISEConfig

__all__ = ["TRAINING_MODES", "RISEConfig"]
