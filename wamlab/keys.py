"""Batch and dataset key names, in LeRobot spellings (DESIGN.md, "Batch keys").

Every module that reads or writes a batch uses these constants, never string literals,
so that a renamed key is renamed in one place.
"""

from __future__ import annotations

OBS_PREFIX = "observation."
OBS_IMAGES = "observation.images"  # + ".<camera>"
OBS_STATE = "observation.state"
OBS_MOTION = "observation.motion"  # unified head-root motion representation (Being-M0.7 §3.2)
OBS_ENV_STATE = "observation.environment_state"  # privileged object / EE poses
ACTION = "action"
TASK = "task"  # instruction string
TASK_INDEX = "task_index"
SUBTASK_INDEX = "subtask_index"
EMBODIMENT = "embodiment"  # "robot" | "human"
ACTION_AVAILABLE = "action_available"
FUTURE_PREFIX = "future."  # future targets: future.<name>
PAD_SUFFIX = "_is_pad"

TIMESTAMP = "timestamp"
FRAME_INDEX = "frame_index"
EPISODE_INDEX = "episode_index"
INDEX = "index"

CAMERAS = ("head", "wrist_left", "wrist_right")


def image_key(camera: str) -> str:
    """``observation.images.<camera>``."""
    if not camera or "." in camera:
        raise ValueError(f"camera name must be a non-empty word without dots, got {camera!r}")
    return f"{OBS_IMAGES}.{camera}"


def future_key(name: str) -> str:
    """``future.<name>`` (e.g. ``future.motion``, ``future.scene_flow``)."""
    if not name:
        raise ValueError("future target name must be non-empty")
    return f"{FUTURE_PREFIX}{name}"


def pad_key(key: str) -> str:
    """``<key>_is_pad``: True where a window position lies outside its episode."""
    if key.endswith(PAD_SUFFIX):
        raise ValueError(f"{key!r} is already a padding-mask key")
    return f"{key}{PAD_SUFFIX}"
