"""MIMO (CVAE with ECM-Net encoder and MRF-Net decoder); importing registers the ``"mimo"`` policy."""

from wamlab.models.mimo.config import MIMOConfig
from wamlab.models.mimo.model import MIMOPolicy

__all__ = ["MIMOConfig", "MIMOPolicy"]
