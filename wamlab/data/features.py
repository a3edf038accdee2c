"""Feature specs and how each feature type is stored in parquet (LeRobot v3 conventions).

A dataset's columns are described by :class:`FeatureSpec` (``meta/info.json``
``features``: ``dtype``, ``shape``, ``names``, optional ``info``). dtypes:

=========== ===================================================================
dtype       stored as (one row per frame)
=========== ===================================================================
float32,    shape ``(1,)``: a scalar column; shape ``(d,)``: ``list<float>``;
float64,    shape ``(a, b, ...)``: nested lists (``list<list<...>>``), every list
int64, bool of fixed length. (float16, int8/16/32, uint8/16 are read too.)
string      a ``string`` column, shape ``(1,)``.
image       ``struct<bytes: binary, path: string>`` (the Hugging Face ``Image``
            layout), ``bytes`` a PNG, ``path`` null. Lossless.

            * RGB: shape ``(H, W, 3)``, uint8 in and out.
            * depth: shape ``(H, W)``, ``info = {"is_depth_map": true,
              "depth_unit": "mm"}``: a **16-bit grayscale PNG of millimetres**.
              ``uint16`` input is stored as is (exact round trip); float input is
              taken as metres and rounded to the nearest millimetre (error <= 0.5 mm,
              range 0 .. 65.535 m; larger values are clipped to 65535, negative or
              non-finite values are an error). Reading gives the uint16 millimetres
              back; :mod:`wamlab.data.windows` returns float32 metres. Depth that must
              stay float can instead be an ordinary float32 ``(H, W)`` array feature.
video       mp4 (LeRobot ``videos/``). Not supported here: no video encoder or
            decoder is available offline, so writing raises
            :class:`UnsupportedFeatureError` at :class:`~wamlab.data.writer.DatasetWriter`
            construction, and reading a ``video`` feature of a foreign dataset raises it
            when the feature is requested (other features still load).
=========== ===================================================================

Every frame also carries the standard LeRobot columns (:data:`DEFAULT_FEATURES`):
``timestamp`` (float32, ``= frame_index / fps``), ``frame_index``, ``episode_index``,
``index`` (global, contiguous) and ``task_index`` (all int64); the writer fills them.

Float features must be finite unless their spec sets ``info={"allow_nan": True}``
(e.g. tracks of points that are lost); ``action`` must always be finite.

wamlab's extras (point tracks, camera poses, depth, motion, privileged poses, subtask
labels, embodiment, action availability) are ordinary features; :func:`wamlab_features`
builds the usual set with the key names of :mod:`wamlab.keys`.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from PIL import Image, UnidentifiedImageError

from wamlab import keys
from wamlab.data.errors import FeatureError, NonFiniteError, UnsupportedFeatureError

__all__ = [
    "DEFAULT_FEATURES",
    "DTYPES",
    "RESERVED_KEYS",
    "FeatureSpec",
    "arrow_type",
    "decode_image",
    "depth_from_mm",
    "depth_to_mm",
    "encode_image",
    "from_arrow",
    "image_bytes",
    "to_arrow",
    "validate_values",
    "wamlab_features",
]

WRITE_DTYPES = ("float32", "float64", "int64", "bool", "string", "image")
READ_ONLY_NUMERIC = ("float16", "int8", "int16", "int32", "uint8", "uint16", "uint32")
NUMERIC_DTYPES = ("float32", "float64", "int64", "bool") + READ_ONLY_NUMERIC
DTYPES = NUMERIC_DTYPES + ("string", "image", "video")

PNG_COMPRESS_LEVEL = 1  # zlib level: lossless at any level; 1 writes fastest
DEPTH_INFO = {"is_depth_map": True, "depth_unit": "mm"}
_INT32_MAX = 2**31 - 1


@dataclass(frozen=True, eq=True)
class FeatureSpec:
    """One feature (column) of a dataset.

    Args:
        dtype: one of :data:`DTYPES`.
        shape: per-frame shape. ``(1,)`` is a scalar per frame (stored as a plain
            column, read back as ``[T]``); images ``(H, W, 3)`` (RGB) or ``(H, W)``
            (depth); strings ``(1,)``.
        names: optional names of the dimensions (LeRobot: a list, or a dict of lists).
        info: optional extra metadata; ``{"allow_nan": True}`` lets a float feature hold
            NaN, ``{"is_depth_map": True, "depth_unit": "mm"}`` marks depth images.
    """

    dtype: str
    shape: tuple[int, ...]
    names: Any = None
    info: Mapping[str, Any] | None = field(default=None, compare=True)

    def __post_init__(self):
        if self.dtype not in DTYPES:
            raise FeatureError(f"unknown dtype {self.dtype!r} (have: {', '.join(DTYPES)})")
        try:
            shape = tuple(int(s) for s in self.shape)
        except (TypeError, ValueError):
            raise FeatureError(f"shape must be a sequence of ints, got {self.shape!r}") from None
        if not shape or any(s < 1 for s in shape):
            raise FeatureError(f"shape must be non-empty with positive sizes, got {self.shape!r}")
        object.__setattr__(self, "shape", shape)
        if self.dtype == "string" and shape != (1,):
            raise FeatureError(f"string features have shape (1,), got {shape}")
        if self.dtype == "image" and not (
            (len(shape) == 3 and shape[2] == 3) or len(shape) == 2
        ):
            raise FeatureError(
                f"image features have shape (H, W, 3) (RGB) or (H, W) (depth), got {shape}"
            )
        if self.info is not None:
            object.__setattr__(self, "info", dict(self.info))

    # ---- kinds
    @property
    def is_image(self) -> bool:
        return self.dtype == "image"

    @property
    def is_depth(self) -> bool:
        return self.dtype == "image" and len(self.shape) == 2

    @property
    def is_video(self) -> bool:
        return self.dtype == "video"

    @property
    def is_visual(self) -> bool:
        return self.dtype in ("image", "video")

    @property
    def is_string(self) -> bool:
        return self.dtype == "string"

    @property
    def is_numeric(self) -> bool:
        return self.dtype in NUMERIC_DTYPES

    @property
    def is_float(self) -> bool:
        return self.dtype.startswith("float")

    @property
    def is_scalar(self) -> bool:
        return self.shape == (1,)

    @property
    def allow_nan(self) -> bool:
        return bool((self.info or {}).get("allow_nan", False))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    # ---- JSON (info.json)
    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"dtype": self.dtype, "shape": list(self.shape), "names": self.names}
        if self.info:
            out["info"] = dict(self.info)
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any], key: str | None = None) -> FeatureSpec:
        if not isinstance(d, Mapping) or "dtype" not in d or "shape" not in d:
            raise FeatureError("feature entry must be an object with 'dtype' and 'shape'", feature=key)
        try:
            return cls(d["dtype"], tuple(d["shape"]), d.get("names"), d.get("info"))
        except FeatureError as exc:
            raise FeatureError(exc.reason, feature=key) from None
        except TypeError:
            raise FeatureError(f"shape must be a list of ints, got {d['shape']!r}", feature=key) from None

    # ---- constructors
    @classmethod
    def vector(cls, n: int, dtype: str = "float32", names: Sequence[str] | None = None) -> FeatureSpec:
        return cls(dtype, (n,), list(names) if names is not None else None)

    @classmethod
    def scalar(cls, dtype: str = "float32") -> FeatureSpec:
        return cls(dtype, (1,))

    @classmethod
    def string(cls) -> FeatureSpec:
        return cls("string", (1,))

    @classmethod
    def image(cls, height: int, width: int) -> FeatureSpec:
        return cls("image", (height, width, 3), ["height", "width", "channel"])

    @classmethod
    def depth(cls, height: int, width: int) -> FeatureSpec:
        return cls("image", (height, width), ["height", "width"], dict(DEPTH_INFO))


def _spec(value: FeatureSpec | Mapping[str, Any], key: str) -> FeatureSpec:
    return value if isinstance(value, FeatureSpec) else FeatureSpec.from_json(value, key)


DEFAULT_FEATURES: dict[str, FeatureSpec] = {
    keys.TIMESTAMP: FeatureSpec("float32", (1,)),
    keys.FRAME_INDEX: FeatureSpec("int64", (1,)),
    keys.EPISODE_INDEX: FeatureSpec("int64", (1,)),
    keys.INDEX: FeatureSpec("int64", (1,)),
    keys.TASK_INDEX: FeatureSpec("int64", (1,)),
}
"""The standard LeRobot columns every frame carries (filled by the writer)."""

RESERVED_KEYS = frozenset(DEFAULT_FEATURES) | {keys.TASK}
"""Keys a user feature may not use (the writer computes them; ``task`` is derived)."""


def wamlab_features(
    *,
    state_dim: int | None,
    action_dim: int | None,
    cameras: Sequence[str] = keys.CAMERAS,
    image_hw: tuple[int, int] = (64, 64),
    motion_dim: int | None = 22,
    depth_cameras: Sequence[str] = (),
    pose_cameras: Sequence[str] = (),
    n_tracks: int | None = None,
    env_state_dim: int | None = None,
    subtasks: bool = True,
    embodiment: bool = True,
) -> dict[str, FeatureSpec]:
    """The usual wamlab feature set (key names from :mod:`wamlab.keys`).

    ``None`` / empty leaves a group out. Human (video + motion) episodes keep
    ``action`` (zeros) with ``action_available = False``.
    """
    h, w = image_hw
    out: dict[str, FeatureSpec] = {}
    for cam in cameras:
        out[keys.image_key(cam)] = FeatureSpec.image(h, w)
    for cam in depth_cameras:
        out[keys.depth_key(cam)] = FeatureSpec.depth(h, w)
    for cam in pose_cameras:
        out[keys.camera_pose_key(cam)] = FeatureSpec("float32", (4, 4))
        out[keys.intrinsics_key(cam)] = FeatureSpec("float32", (3, 3))
    if state_dim:
        out[keys.OBS_STATE] = FeatureSpec.vector(state_dim)
    if motion_dim:
        out[keys.OBS_MOTION] = FeatureSpec.vector(motion_dim)
    if env_state_dim:
        out[keys.OBS_ENV_STATE] = FeatureSpec.vector(env_state_dim)
    if n_tracks:
        out[keys.OBS_TRACKS] = FeatureSpec("float32", (n_tracks, 3), ["point", "xyz"])
        out[keys.OBS_TRACKS_VISIBLE] = FeatureSpec("bool", (n_tracks,))
    if action_dim:
        out[keys.ACTION] = FeatureSpec.vector(action_dim)
        out[keys.ACTION_AVAILABLE] = FeatureSpec.scalar("bool")
    if subtasks:
        out[keys.SUBTASK_INDEX] = FeatureSpec.scalar("int64")
        out[keys.SUBTASK] = FeatureSpec.string()
    if embodiment:
        out[keys.EMBODIMENT] = FeatureSpec.string()
    return out


# ----------------------------------------------------------------------------------
# images


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres (float) -> uint16 millimetres: rounded, clipped to 65535. NaN/negative raise."""
    d = np.asarray(depth_m, dtype=np.float64)
    if not np.isfinite(d).all():
        raise ValueError("depth must be finite")
    if (d < 0).any():
        raise ValueError("depth must be non-negative")
    return np.minimum(np.rint(d * 1000.0), 65535).astype(np.uint16)


def depth_from_mm(mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres -> float32 metres."""
    return (np.asarray(mm, dtype=np.float32) / np.float32(1000.0)).astype(np.float32)


def encode_image(frame: np.ndarray) -> bytes:
    """PNG bytes of one frame: uint8 ``(H, W, 3)`` (RGB) or uint16 ``(H, W)`` (16-bit gray)."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(
        buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL
    )
    return buf.getvalue()


def decode_image(data: bytes, spec: FeatureSpec, *, feature: str | None = None,
                 frame: int | None = None) -> np.ndarray:
    """Decode one stored frame: uint8 ``(H, W, 3)`` for RGB, uint16 ``(H, W)`` for depth."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            if spec.is_depth:
                arr = np.asarray(im)
                if arr.ndim == 3:
                    raise FeatureError(
                        f"depth image has {arr.shape[2]} channels, expected 1",
                        feature=feature, frame=frame,
                    )
                if arr.dtype != np.uint16:
                    if arr.dtype.kind not in "iu" or arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
                        raise FeatureError(f"depth image of dtype {arr.dtype} is not 16-bit",
                                           feature=feature, frame=frame)
                    arr = arr.astype(np.uint16)
            else:
                if im.mode != "RGB":
                    im = im.convert("RGB")
                arr = np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        if isinstance(exc, FeatureError):
            raise
        raise FeatureError(f"cannot decode image: {exc}", feature=feature, frame=frame) from None
    if arr.shape != spec.shape:
        raise FeatureError(
            f"image shape {arr.shape} disagrees with info.json shape {list(spec.shape)}",
            feature=feature, frame=frame,
        )
    return arr


def image_bytes(array: pa.Array | pa.ChunkedArray, *, feature: str | None = None) -> pa.Array:
    """The PNG bytes of an image column (``struct<bytes, path>`` or plain binary)."""
    if isinstance(array, pa.ChunkedArray):
        array = array.combine_chunks()
    if pa.types.is_struct(array.type):
        if array.type.get_field_index("bytes") < 0:
            raise FeatureError("image column is a struct without a 'bytes' field", feature=feature)
        if array.null_count:
            bad = int(np.flatnonzero(~array.is_valid().to_numpy(zero_copy_only=False))[0])
            raise FeatureError("null image", feature=feature, frame=bad)
        out = array.field("bytes")
    elif pa.types.is_binary(array.type) or pa.types.is_large_binary(array.type):
        out = array
    else:
        raise FeatureError(f"image column has arrow type {array.type}, expected struct<bytes, path>",
                           feature=feature)
    if out.null_count:
        bad = int(np.flatnonzero(~out.is_valid().to_numpy(zero_copy_only=False))[0])
        raise FeatureError("image bytes missing (images stored only as paths are not supported)",
                           feature=feature, frame=bad)
    return out


IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


# ----------------------------------------------------------------------------------
# arrow types and conversion


def arrow_type(spec: FeatureSpec) -> pa.DataType:
    """Parquet/arrow type of a feature's column."""
    if spec.is_image:
        return IMAGE_ARROW_TYPE
    if spec.is_string:
        return pa.string()
    if spec.is_video:
        raise UnsupportedFeatureError("video features are not stored in the data files")
    t = pa.from_numpy_dtype(np.dtype(spec.dtype))
    if spec.is_scalar:
        return t
    for _ in spec.shape:
        t = pa.list_(t)
    return t


def to_arrow(values: np.ndarray | list, spec: FeatureSpec) -> pa.Array:
    """Arrow array (one row per frame) of values already checked by :func:`validate_values`."""
    if spec.is_string:
        return pa.array(list(values), type=pa.string())
    if spec.is_image:
        blobs = [encode_image(f) for f in values]
        return pa.StructArray.from_arrays(
            [pa.array(blobs, type=pa.binary()), pa.nulls(len(blobs), pa.string())],
            fields=list(IMAGE_ARROW_TYPE),
        )
    arr = np.ascontiguousarray(values, dtype=np.dtype(spec.dtype))
    t = arr.shape[0]
    if spec.is_scalar:
        return pa.array(arr.reshape(t))
    if arr.size > _INT32_MAX:
        raise FeatureError(f"{arr.size} values in one episode exceed the 2^31 list limit")
    out: pa.Array = pa.array(arr.reshape(-1))
    n = arr.size
    for dim in reversed(spec.shape):
        n //= dim
        offsets = pa.array(np.arange(0, n * dim + 1, dim, dtype=np.int32))
        out = pa.ListArray.from_arrays(offsets, out)
    return out


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def from_arrow(
    array: pa.Array | pa.ChunkedArray, spec: FeatureSpec, *, feature: str | None = None
) -> np.ndarray:
    """Numeric or string column -> ``np.ndarray`` ``[T, *shape]`` (``[T]`` for scalars).

    Raises :class:`FeatureError` when the stored shape disagrees with ``spec`` (naming
    the first bad frame) or values are null.
    """
    if isinstance(array, pa.ChunkedArray):
        array = array.combine_chunks() if array.num_chunks != 1 else array.chunk(0)
    n = len(array)
    if spec.is_string:
        if not (pa.types.is_string(array.type) or pa.types.is_large_string(array.type)):
            raise FeatureError(f"column has arrow type {array.type}, expected string", feature=feature)
        if array.null_count:
            raise FeatureError("null string", feature=feature,
                               frame=_first_bad(~array.is_valid().to_numpy(zero_copy_only=False)))
        return np.asarray(array.to_pylist(), dtype=object)
    if spec.is_visual:
        raise FeatureError("use image_bytes/decode_image for image features", feature=feature)
    dims = list(spec.shape)
    if spec.is_scalar and not _is_list(array.type):
        dims = []
    out = array
    for dim in dims:
        if not _is_list(out.type):
            raise FeatureError(
                f"shape disagrees with info.json shape {list(spec.shape)}: column has arrow "
                f"type {array.type}", feature=feature)
        if out.null_count:
            raise FeatureError("null value", feature=feature,
                               frame=_first_bad(~array.is_valid().to_numpy(zero_copy_only=False)))
        lengths = pc.list_value_length(out).to_numpy(zero_copy_only=False)
        if (lengths != dim).any():
            bad = _first_bad(lengths != dim)
            frame = bad // (len(lengths) // n) if n else bad
            raise FeatureError(
                f"shape disagrees with info.json shape {list(spec.shape)}: a list of length "
                f"{int(lengths[bad])} where {dim} is declared", feature=feature, frame=frame)
        out = out.flatten()
    if _is_list(out.type):
        raise FeatureError(f"shape disagrees with info.json shape {list(spec.shape)}: column has "
                           f"arrow type {array.type} (more dimensions)", feature=feature)
    if out.null_count:
        raise FeatureError("null value", feature=feature)
    try:
        values = out.to_numpy(zero_copy_only=False)
    except (pa.ArrowException, ValueError) as exc:
        raise FeatureError(f"cannot convert column of type {array.type}: {exc}", feature=feature) from None
    want = np.dtype(spec.dtype)
    if values.dtype != want:
        if values.dtype.kind not in "biuf" or (want.kind in "iub" and values.dtype.kind == "f"):
            raise FeatureError(f"stored dtype {values.dtype} does not match info.json dtype {spec.dtype}",
                               feature=feature)
        values = values.astype(want)
    return values.reshape((n,) if spec.is_scalar else (n, *spec.shape))


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


# ----------------------------------------------------------------------------------
# input validation (writer)


def validate_values(
    key: str, spec: FeatureSpec, values: Any, length: int, *, episode: int | None = None
) -> np.ndarray | list[str]:
    """Check one feature's per-frame values for an episode of ``length`` frames.

    Returns the values converted to their stored form (numeric: an array of the spec's
    dtype ``[T, *shape]``; RGB images uint8; depth uint16 millimetres; strings a list).
    Raises :class:`FeatureError` / :class:`NonFiniteError` naming the episode, feature
    and, where it applies, the first bad frame.
    """
    where = {"episode": episode, "feature": key}
    if spec.is_video:
        raise UnsupportedFeatureError("dtype 'video' cannot be written (no video encoder)", **where)
    if spec.is_string:
        if isinstance(values, str):
            return [values] * length
        if isinstance(values, np.ndarray):
            values = values.reshape(-1).tolist() if values.ndim == 2 and values.shape[1:] == (1,) else values.tolist()
        try:
            values = list(values)
        except TypeError:
            raise FeatureError(f"expected a string or a list of {length} strings, got "
                               f"{type(values).__name__}", **where) from None
        if len(values) != length:
            raise FeatureError(f"has {len(values)} frames, expected {length}", **where)
        for i, v in enumerate(values):
            if not isinstance(v, str):
                raise FeatureError(f"expected str, got {type(v).__name__}", frame=i, **where)
        return values
    try:
        arr = np.asarray(values)
    except (ValueError, TypeError) as exc:
        raise FeatureError(f"cannot make an array: {exc}", **where) from None
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise FeatureError(f"expected numeric values, got dtype {arr.dtype}", **where)
    if arr.ndim == 0 or arr.shape[0] != length:
        got = arr.shape[0] if arr.ndim else "a scalar"
        raise FeatureError(f"has {got} frames, expected {length}", **where)
    if spec.is_scalar and arr.ndim == 1:
        arr = arr.reshape(length, 1)
    if arr.shape[1:] != spec.shape:
        raise FeatureError(f"per-frame shape {arr.shape[1:]} disagrees with spec shape {spec.shape}",
                           **where)
    if spec.is_image:
        if spec.is_depth:
            if arr.dtype == np.uint16:
                return arr
            if arr.dtype.kind != "f":
                raise FeatureError(f"depth must be uint16 millimetres or float metres, got {arr.dtype}",
                                   **where)
            bad = ~np.isfinite(arr).reshape(length, -1).all(axis=1)
            if bad.any():
                raise NonFiniteError("non-finite depth", frame=_first_bad(bad), **where)
            neg = (arr < 0).reshape(length, -1).any(axis=1)
            if neg.any():
                raise FeatureError("negative depth", frame=_first_bad(neg), **where)
            return depth_to_mm(arr)
        if arr.dtype != np.uint8:
            raise FeatureError(f"RGB images must be uint8, got {arr.dtype}", **where)
        return arr
    want = np.dtype(spec.dtype)
    if want.kind == "b":
        if arr.dtype.kind == "b":
            return arr
        if arr.dtype.kind in "iu":
            bad = ~np.isin(arr, (0, 1)).reshape(length, -1).all(axis=1)
            if bad.any():
                raise FeatureError("bool feature holds values other than 0/1", frame=_first_bad(bad),
                                   **where)
            return arr.astype(bool)
        raise FeatureError(f"expected bool values, got dtype {arr.dtype}", **where)
    if want.kind in "iu":
        if arr.dtype.kind not in "biu":
            raise FeatureError(f"expected integers for dtype {spec.dtype}, got {arr.dtype}", **where)
        info = np.iinfo(want)
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise FeatureError(f"values out of range of {spec.dtype}", **where)
        return arr.astype(want)
    # float
    with np.errstate(over="ignore"):
        out = arr.astype(want)
    if not spec.allow_nan or key == keys.ACTION:
        bad = ~np.isfinite(out).reshape(length, -1).all(axis=1)
        if bad.any():
            i = _first_bad(bad)
            what = "NaN" if np.isnan(out[i]).any() else "infinite value (or overflow)"
            raise NonFiniteError(f"{what} in a float feature", frame=i, **where)
    return out
