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

# wamlab extras stored as ordinary dataset features (wamlab.data)
OBS_DEPTH = "observation.depth"  # + ".<camera>": 16-bit PNG of millimetres (wamlab.data.features)
OBS_CAMERA_POSE = "observation.camera_pose"  # + ".<camera>": T_world_cam [4, 4]
OBS_CAMERA_INTRINSICS = "observation.camera_intrinsics"  # + ".<camera>": K [3, 3]
OBS_TRACKS = "observation.tracks"  # point tracks [N, 3]
OBS_TRACKS_VISIBLE = "observation.tracks_visible"  # visibility [N] (bool)
SUBTASK = "subtask"  # subtask label (string), beside SUBTASK_INDEX
FUTURE_TRACKS = "future.tracks"  # [T, N, 3] window of tracks from the start frame
FUTURE_TRACKS_VISIBLE = "future.tracks_visible"  # [T, N]
FUTURE_SCENE_FLOW = "future.scene_flow"  # [T, N, 3] cumulative flow p_t - p_0 (FLOMO Eq. 2)
MASK_PREFIX = "mask."  # per-sample modality masks: mask.video, mask.motion, mask.action
MASK_VIDEO = "mask.video"
MASK_MOTION = "mask.motion"
MASK_ACTION = "mask.action"
SOURCE = "source"  # name of the source dataset of a sample in a mixture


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


def _camera_word(camera: str) -> str:
    if not camera or "." in camera:
        raise ValueError(f"camera name must be a non-empty word without dots, got {camera!r}")
    return camera


def depth_key(camera: str) -> str:
    """``observation.depth.<camera>``."""
    return f"{OBS_DEPTH}.{_camera_word(camera)}"


def camera_pose_key(camera: str) -> str:
    """``observation.camera_pose.<camera>`` (camera-to-world, 4x4)."""
    return f"{OBS_CAMERA_POSE}.{_camera_word(camera)}"


def intrinsics_key(camera: str) -> str:
    """``observation.camera_intrinsics.<camera>`` (3x3)."""
    return f"{OBS_CAMERA_INTRINSICS}.{_camera_word(camera)}"
