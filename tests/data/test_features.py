"""FeatureSpec and value validation / arrow conversion."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from wamlab import keys
from wamlab.data import FeatureError, FeatureSpec, NonFiniteError, wamlab_features
from wamlab.data.features import (
    decode_image,
    depth_from_mm,
    depth_to_mm,
    encode_image,
    from_arrow,
    to_arrow,
    validate_values,
)


def test_spec_validation_and_json():
    s = FeatureSpec("float32", [4, 4], None)
    assert s.shape == (4, 4) and FeatureSpec.from_json(s.to_json()) == s
    d = FeatureSpec.depth(3, 2)
    assert d.is_depth and d.to_json()["info"] == {"is_depth_map": True, "depth_unit": "mm"}
    for bad in [("float8", (1,)), ("float32", ()), ("float32", (0,)), ("string", (2,)),
                ("image", (4, 4, 4))]:
        with pytest.raises(FeatureError):
            FeatureSpec(*bad)
    with pytest.raises(FeatureError) as e:
        FeatureSpec.from_json({"dtype": "nope", "shape": [1]}, "k")
    assert e.value.feature == "k"
    f = wamlab_features(state_dim=3, action_dim=2, n_tracks=4, pose_cameras=("head",))
    assert f[keys.OBS_TRACKS].shape == (4, 3) and f[keys.OBS_MOTION].shape == (22,)
    assert f[keys.camera_pose_key("head")].shape == (4, 4)
    assert f[keys.EMBODIMENT].is_string and f[keys.ACTION_AVAILABLE].dtype == "bool"


def test_validate_values_conversions():
    b = validate_values("m", FeatureSpec.scalar("bool"), [0, 1, 1], 3)
    assert b.dtype == bool and b.shape == (3, 1)
    with pytest.raises(FeatureError, match="0/1") as e:
        validate_values("m", FeatureSpec.scalar("bool"), [0, 2, 1], 3, episode=4)
    assert (e.value.episode, e.value.frame) == (4, 1)
    assert validate_values("e", FeatureSpec.string(), "human", 2) == ["human", "human"]
    with pytest.raises(FeatureError, match="str"):
        validate_values("e", FeatureSpec.string(), ["a", 3], 2)
    with pytest.raises(NonFiniteError) as e:
        validate_values("x", FeatureSpec.vector(2), np.array([[0, 0], [np.inf, 0]]), 2)
    assert e.value.frame == 1
    with pytest.raises(NonFiniteError):  # float64 overflow to float32 inf
        validate_values("x", FeatureSpec.vector(1), np.array([[1e300]]), 1)
    ok = validate_values("t", FeatureSpec("float32", (1,), info={"allow_nan": True}), [np.nan], 1)
    assert np.isnan(ok).all()
    with pytest.raises(NonFiniteError):  # action is always checked
        validate_values(keys.ACTION, FeatureSpec("float32", (1,), info={"allow_nan": True}), [np.nan], 1)


def test_nested_arrow_round_trip_and_shape_errors():
    spec = FeatureSpec("float32", (3, 2))
    x = np.arange(4 * 6, dtype=np.float32).reshape(4, 3, 2)
    arr = to_arrow(x, spec)
    assert arr.type == pa.list_(pa.list_(pa.float32()))
    np.testing.assert_array_equal(from_arrow(arr, spec), x)
    np.testing.assert_array_equal(from_arrow(arr.slice(1, 2), spec), x[1:3])
    bad = pa.array([[[1.0, 2.0]] * 3, [[1.0, 2.0]] * 2], type=arr.type)
    with pytest.raises(FeatureError, match="shape disagrees") as e:
        from_arrow(bad, spec, feature="f")
    assert e.value.frame == 1 and e.value.feature == "f"
    with pytest.raises(FeatureError, match="shape disagrees"):
        from_arrow(pa.array([1.0, 2.0]), FeatureSpec.vector(2))
    sc = from_arrow(pa.array([1, 2, 3]), FeatureSpec.scalar("int64"))
    assert sc.shape == (3,)


def test_png_round_trip_and_depth_units():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3)).astype(np.uint8)
    np.testing.assert_array_equal(decode_image(encode_image(rgb), FeatureSpec.image(5, 7)), rgb)
    mm = rng.integers(0, 65536, (5, 7)).astype(np.uint16)
    np.testing.assert_array_equal(decode_image(encode_image(mm), FeatureSpec.depth(5, 7)), mm)
    assert encode_image(rgb) == encode_image(rgb.copy())  # deterministic bytes
    m = np.array([0.0, 0.0004, 0.0006, 1.2345, 70.0])
    np.testing.assert_array_equal(depth_to_mm(m), [0, 0, 1, 1234, 65535])
    assert depth_from_mm(np.array([1500], np.uint16))[0] == np.float32(1.5)
    with pytest.raises(FeatureError, match="shape"):
        decode_image(encode_image(rgb), FeatureSpec.image(5, 8))
    with pytest.raises(FeatureError, match="decode"):
        decode_image(b"not a png", FeatureSpec.image(5, 7))
