"""Config of the BC baseline (:mod:`wamlab.models.baselines.bc`), with its presets.

FLOMO (Sec. 4.2-4.3) compares against "BC": a policy of ~20M parameters trained on
robot data only, with no prediction target besides the action chunk. wamlab's BC keeps
that role: it regresses the chunk ``a_{t:t+H}`` from the current state and images
(one small conv encoder per camera, a state MLP, an MLP trunk) with an L1 or MSE loss.

Presets:
    ``"cpu"``:   64 px images from the head camera, ~0.24M parameters (for 14-d actions,
                 20-d state), small enough to train on the 2-core CPU.
    ``"paper"``: FLOMO's setting where the paper states it: 3 cameras (head, both
                 wrists), 256 px inputs (FLOMO App. "All inputs are processed at
                 256x256"), chunks of T = 16 actions all executed before re-planning
                 (Sec. 3, "The robot executes the full predicted chunk of T = 16
                 actions"), the instruction embedded by MiniLM, and ~20M parameters
                 ("a 20M behavior-cloning (BC) baseline"). FLOMO's BC is its own video
                 backbone reduced to 8 layers; this one is a conv + MLP regressor of the
                 same size (20.1M for 14-d actions and 20-d state), not that architecture.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab.policy import PolicyConfig

__all__ = ["BCConfig"]


@dataclasses.dataclass
class BCConfig(PolicyConfig):
    """BC baseline config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        image_size: side images are resized to before the conv encoder.
        vision_width: channels of the first conv stage (later stages up to 4x).
        vision_out_dim: feature size per camera.
        pooling: ``"spatial_softmax"`` or ``"avg"`` (see :mod:`wamlab.nn.vision`).
        num_keypoints: spatial-softmax maps per camera.
        share_vision: one encoder for all cameras instead of one per camera.
        state_hidden: width of the state MLP (2 layers).
        hidden_dim, n_layers: the trunk MLP (``n_layers`` hidden layers).
        dropout: dropout in the trunk.
        loss: ``"l1"`` (ACT / MIMO) or ``"mse"``; both are reported in the metrics.
        text_encoder: ``None`` (no instruction), ``"minilm"`` or ``"hashing"`` (see
            :mod:`wamlab.encoders.text`); ``"auto"`` is MiniLM when installed.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            "chunk_size": 16,
            "n_action_steps": 8,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "vision_out_dim": 64,
            "num_keypoints": 16,
            "state_hidden": 64,
            "hidden_dim": 256,
            "n_layers": 2,
            "text_encoder": None,
        },
        "paper": {
            "chunk_size": 16,
            "n_action_steps": 16,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 256,
            "vision_width": 64,
            "vision_out_dim": 512,
            "num_keypoints": 64,
            "state_hidden": 512,
            "hidden_dim": 1536,
            "n_layers": 3,
            "dropout": 0.1,
            "text_encoder": "minilm",
        },
    }

    name: str = "bc"
    image_size: int = 64
    vision_width: int = 16
    vision_out_dim: int = 64
    pooling: str = "spatial_softmax"
    num_keypoints: int = 16
    share_vision: bool = False
    state_hidden: int = 64
    hidden_dim: int = 256
    n_layers: int = 2
    dropout: float = 0.0
    loss: str = "l1"
    text_encoder: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("image_size", "vision_width", "vision_out_dim", "num_keypoints", "state_hidden", "hidden_dim"):
            self._check_int(f, minimum=1)
        self._check_int("n_layers", minimum=0)
        self._check_float("dropout", minimum=0.0, maximum=1.0)
        self._check_choice("pooling", ("spatial_softmax", "avg"))
        self._check_choice("loss", ("l1", "mse"))
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        if not isinstance(self.share_vision, bool):
            raise ValueError(f"{self._where('share_vision')} must be a bool, got {self.share_vision!r}")
