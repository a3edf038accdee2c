"""Hardening, issue 12 item 5: hypothesis fuzzing of the public API.

The dataset reader (corrupted parquet, wrong dtypes / shapes, broken or missing meta
files), env ``step`` (out-of-range, NaN, wrong-shape, wrong-type actions) and policy
``forward`` / ``predict_action_chunk`` of the baseline policies (missing keys, wrong
shapes, dtypes, values): the only outcomes allowed are a correct result or a
``wamlab.errors.WamlabError``. (The CLI arguments are fuzzed in test_hardening_errors.py.)
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from wamlab import keys
from wamlab.errors import SimError, WamlabError

FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


pytestmark = pytest.mark.usefixtures("one_thread_per_module")


# ---------------------------------------------------------------------------- dataset reader

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
TASKS = "meta/tasks.parquet"
META = ("meta/info.json", "meta/stats.json", TASKS, EPISODES, DATA)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    from wamlab.data import DatasetWriter, wamlab_features

    root = tmp_path_factory.mktemp("fuzz") / "ds"
    feats = wamlab_features(state_dim=3, action_dim=2, cameras=("head",), image_hw=(6, 6), motion_dim=None,
                            subtasks=False, embodiment=False)
    w = DatasetWriter(root, 10, feats)
    rng = np.random.default_rng(0)
    for e, n in enumerate((4, 3)):
        ep = {}
        for k, s in feats.items():
            shape = (n, *s.shape) if not s.is_scalar else (n,)
            if s.is_image:
                ep[k] = rng.integers(0, 256, shape).astype(np.uint8)
            elif s.dtype == "bool":
                ep[k] = np.ones(shape, bool)
            elif s.is_string:
                ep[k] = ["x"] * n
            else:
                ep[k] = rng.standard_normal(shape).astype(s.dtype)
        w.add_episode(ep, f"task {e}")
    w.finalize()
    from wamlab.data import WamDataset

    WamDataset(root).check()
    return root


def _read_all(root: Path) -> None:
    """Open and fully read a dataset: the outcome must be a result or a WamlabError."""
    from wamlab.data import WamDataset

    try:
        ds = WamDataset(root)
        ds.check()
        for i in range(ds.num_episodes):
            ep = ds.episode(i)
            assert all(len(v) == ds.episode_length(i) for v in ep.values())
            if keys.ACTION in ep:  # a foreign dataset may have no action
                assert np.isfinite(ep[keys.ACTION]).all()
    except WamlabError:
        pass


def _copy(root: Path) -> tuple[tempfile.TemporaryDirectory, Path]:
    tmp = tempfile.TemporaryDirectory()
    dst = Path(tmp.name) / "ds"
    shutil.copytree(root, dst)
    return tmp, dst


@FUZZ
@given(which=st.sampled_from(META), where=st.floats(0, 1), how=st.sampled_from(["truncate", "flip", "zero", "junk"]),
       n=st.integers(1, 64), junk=st.binary(min_size=1, max_size=64))
def test_fuzz_reader_corrupted_files(tiny_dataset, which, where, how, n, junk):
    tmp, root = _copy(tiny_dataset)
    with tmp:
        p = root / which
        b = bytearray(p.read_bytes())
        i = min(int(where * len(b)), len(b) - 1)
        if how == "truncate":
            b = b[:i]
        elif how == "flip":
            for j in range(i, min(len(b), i + n)):
                b[j] ^= 0xFF
        elif how == "zero":
            b[i:i + n] = bytes(min(n, len(b) - i))
        else:
            b[i:i + len(junk)] = junk
        p.write_bytes(bytes(b))
        _read_all(root)


@FUZZ
@given(missing=st.sets(st.sampled_from(META), min_size=1))
def test_fuzz_reader_missing_meta_files(tiny_dataset, missing):
    tmp, root = _copy(tiny_dataset)
    with tmp:
        for m in missing:
            (root / m).unlink()
        _read_all(root)


_json = st.recursive(st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats(allow_nan=True)
                     | st.text(max_size=20), lambda c: st.lists(c, max_size=3)
                     | st.dictionaries(st.text(max_size=8), c, max_size=3), max_leaves=8)
_templates = st.sampled_from([
    "../outside/{chunk_index}.parquet", "/etc/passwd", "data/../../x.parquet", "~/x.parquet",
    "data/{chunk_index:03d}/{file_index!r}.parquet", "data/{0}.parquet", "data/{chunk_index.real}.parquet",
    "data/{__class__}.parquet", "C:\\data\\x.parquet", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "", "data/{chunk_index:>99999999}.parquet"])


@FUZZ
@given(field=st.sampled_from(["codebase_version", "fps", "features", "data_path", "video_path", "total_episodes",
                              "total_frames", "total_tasks", "features.action", "features.action.shape",
                              "features.action.dtype", "features.index"]),
       value=st.one_of(_json, _templates), delete=st.booleans())
def test_fuzz_reader_info_json(tiny_dataset, field, value, delete):
    tmp, root = _copy(tiny_dataset)
    with tmp:
        info = json.loads((root / "meta/info.json").read_text())
        *parents, last = field.split(".")
        node = info
        for k in parents:
            node = node[k]
        if delete:
            node.pop(last, None)
        else:
            node[last] = value
        (root / "meta/info.json").write_text(json.dumps(info))
        _read_all(root)


_dtypes = st.sampled_from(["string", "int", "bool", "float64", "list_wrong_len", "nested", "null", "binary",
                           "nan", "inf", "huge_int", "struct"])


def _bad_column(kind: str, n: int, rng: np.random.Generator) -> pa.Array:
    if kind == "string":
        return pa.array(["a"] * n)
    if kind == "int":
        return pa.array(rng.integers(-5, 5, n))
    if kind == "bool":
        return pa.array([True] * n)
    if kind == "float64":
        return pa.array(rng.standard_normal(n))
    if kind == "list_wrong_len":
        return pa.array([[1.0] * int(rng.integers(0, 5)) for _ in range(n)], type=pa.list_(pa.float32()))
    if kind == "nested":
        return pa.array([[[1.0, 2.0]] for _ in range(n)])
    if kind == "null":
        return pa.nulls(n, pa.float32())
    if kind == "binary":
        return pa.array([b"\x00\x01"] * n)
    if kind == "nan":
        return pa.array([[math.nan, 0.0]] * n, type=pa.list_(pa.float32()))
    if kind == "inf":
        return pa.array([[math.inf, 0.0]] * n, type=pa.list_(pa.float32()))
    if kind == "huge_int":
        return pa.array([2**62] * n, type=pa.int64())
    return pa.array([{"bytes": b"junk", "path": None}] * n)


@FUZZ
@given(table=st.sampled_from([DATA, EPISODES, TASKS]), kind=_dtypes, col=st.integers(0, 100), drop=st.booleans(),
       seed=st.integers(0, 2**16))
def test_fuzz_reader_wrong_dtypes_and_shapes(tiny_dataset, table, kind, col, drop, seed):
    tmp, root = _copy(tiny_dataset)
    with tmp:
        t = pq.read_table(root / table)
        name = t.column_names[col % len(t.column_names)]
        i = t.column_names.index(name)
        if drop:
            t = t.remove_column(i)
        else:
            t = t.set_column(i, name, _bad_column(kind, t.num_rows, np.random.default_rng(seed)))
        pq.write_table(t, root / table)
        _read_all(root)


def test_reader_refuses_paths_outside_the_dataset(tiny_dataset, tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.errors import UnsafePathError

    tmp, root = _copy(tiny_dataset)
    with tmp:
        info = json.loads((root / "meta/info.json").read_text())
        for bad in ("../../secret/{chunk_index}.parquet", "/tmp/{chunk_index}.parquet"):
            (root / "meta/info.json").write_text(json.dumps({**info, "data_path": bad}))
            with pytest.raises(UnsafePathError):
                WamDataset(root)
        # a symlink inside the dataset that points out of it
        (root / "meta/info.json").write_text(json.dumps(info))
        outside = tmp_path / "outside"
        shutil.move(root / "data", outside)
        (root / "data").symlink_to(outside, target_is_directory=True)
        with pytest.raises(UnsafePathError):
            WamDataset(root).check()


# ---------------------------------------------------------------------------- env step


@pytest.fixture(scope="module")
def env():
    from wamlab.sim.env import make

    e = make("PutInBowl", cameras=("head",), image_size=8)
    e.reset(seed=0)
    yield e
    e.close()


_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_action = st.one_of(
    st.lists(_floats, min_size=16, max_size=16),  # right shape, any values (huge, NaN, inf)
    st.lists(st.floats(-1e6, 1e6), min_size=0, max_size=40),  # wrong sizes
    st.lists(st.lists(st.floats(-2, 2), min_size=1, max_size=4), min_size=1, max_size=5),  # ragged / 2-D
    st.sampled_from([None, "forward", {"a": 1}, object(), 3.0, b"\x00" * 16, [1j] * 16, [True] * 16,
                     np.zeros(16, dtype=np.complex64), np.zeros((16, 1)), np.zeros((1, 16)), np.zeros(16, dtype=object),
                     np.iinfo(np.int64).max * np.ones(16, dtype=np.int64), torch.zeros(16, requires_grad=True)]),
)


@FUZZ
@given(action=_action)
def test_fuzz_env_step(env, action):
    assume(True)
    before = env.elapsed_steps
    try:
        obs, reward, terminated, truncated, info = env.step(action)
    except SimError as exc:
        assert env.elapsed_steps == before, "a rejected action must not step the world"
        if "reset" in str(exc):  # diverged earlier: the env asks for a reset
            env.reset(seed=1)
        return
    except WamlabError:
        env.reset(seed=1)
        return
    assert env.observation_space["images"].contains(obs["images"])
    assert np.isfinite(obs["state"]).all() and np.isfinite(obs["motion"]).all()
    a = np.asarray(action, dtype=np.float64)
    assert np.isfinite(a).all() and a.shape == env.action_space.shape  # only valid actions step
    if terminated or truncated:
        env.reset(seed=1)


def test_env_clips_out_of_range_actions(env):
    env.reset(seed=0)
    big = np.full(env.action_space.shape, 1e9)
    assert np.array_equal(env.validate_action(big), env.action_space.high.astype(np.float64))
    with pytest.raises(SimError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(SimError, match="NaN"):
        env.step(np.full(env.action_space.shape, np.nan))


# ---------------------------------------------------------------------------- policy forward

H, A, S, IMG = 4, 3, 5, 12
_TINY = {
    "bc": dict(vision_out_dim=8, num_keypoints=4, state_hidden=8, hidden_dim=16),
    "act": dict(dim=16, n_heads=2, ffn_dim=32, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
                latent_dim=4, temporal_ensemble_m=None),
    "diffusion": dict(num_keypoints=4, vision_out_dim=8, down_dims=(16, 32), n_groups=4, time_embed_dim=16),
    "flow_dit": dict(dim=16, n_heads=2, n_layers=1),
    "bet": dict(num_keypoints=4, vision_out_dim=8, dim=16, n_heads=2, n_layers=1, n_bins=4, window=2),
}
_T = {"diffusion": 2, "bet": 2}  # observation history the policy is built for


@pytest.fixture(scope="module")
def policies():
    from wamlab.policy import make_policy

    torch.manual_seed(0)
    out = {name: make_policy(name, chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG,
                             vision_width=4, device="cpu", **kw) for name, kw in _TINY.items()}
    out["bet"].prepare(torch.randn(32, H, A, generator=torch.Generator().manual_seed(1)))  # k-means bins
    return out


def _good_batch(name: str, b: int = 2) -> dict:
    g = torch.Generator().manual_seed(0)
    t = _T.get(name)
    lead = (b, t) if t else (b,)
    return {keys.OBS_STATE: torch.randn(*lead, S, generator=g),
            keys.image_key("head"): torch.rand(*lead, 3, IMG, IMG, generator=g),
            keys.ACTION: torch.randn(b, H, A, generator=g),
            keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool)}


_shape = st.lists(st.integers(0, 6), min_size=0, max_size=6)
_value = st.one_of(
    _shape.map(lambda s: torch.randn(tuple(s))),
    _shape.map(lambda s: torch.randint(0, 255, s, dtype=torch.uint8)),
    _shape.map(lambda s: torch.zeros(s, dtype=torch.bool)),
    _shape.map(lambda s: torch.zeros(s, dtype=torch.complex64)),
    _shape.map(lambda s: torch.full(s, float("nan"))),
    _shape.map(lambda s: np.zeros(s, dtype=np.float32)),
    st.sampled_from([None, "head", 3, [1.0, 2.0], {"x": 1}, ["a", "b"]]),
)
_mutation = st.one_of(
    st.tuples(st.just("drop"), st.sampled_from([keys.OBS_STATE, keys.image_key("head"), keys.ACTION])),
    st.tuples(st.just("set"), st.sampled_from([keys.OBS_STATE, keys.image_key("head"), keys.ACTION,
                                              keys.pad_key(keys.ACTION), keys.TASK])),
    st.tuples(st.just("batch"), st.sampled_from([keys.OBS_STATE, keys.image_key("head"), keys.ACTION])),
    st.tuples(st.just("nan"), st.sampled_from([keys.OBS_STATE, keys.ACTION])),
    st.tuples(st.just("dims"), st.sampled_from([keys.OBS_STATE, keys.image_key("head"), keys.ACTION])),
)


def _mutate(batch: dict, mutations, values: list, dims: list) -> dict:
    batch = dict(batch)
    for j, (kind, key) in enumerate(mutations):
        if kind == "drop":
            batch.pop(key, None)
        elif kind == "set":
            batch[key] = values[j % len(values)]
        elif kind == "batch" and isinstance(batch.get(key), torch.Tensor) and batch[key].ndim > 0:
            batch[key] = torch.cat([batch[key], batch[key][:1]])
        elif kind == "nan" and isinstance(batch.get(key), torch.Tensor) and batch[key].is_floating_point():
            batch[key] = batch[key].clone().view(-1).index_fill(0, torch.tensor([0]), float("nan")).view_as(batch[key])
        elif kind == "dims" and isinstance(batch.get(key), torch.Tensor) and batch[key].ndim > 0:
            shape = list(batch[key].shape)
            d = dims[j % len(dims)]
            shape[d % len(shape)] = max(1, shape[d % len(shape)] + (1 if d >= 0 else -1))
            batch[key] = torch.randn(shape) if batch[key].is_floating_point() else torch.zeros(shape, dtype=batch[key].dtype)
    return batch


@FUZZ
@given(name=st.sampled_from(sorted(_TINY)), mutations=st.lists(_mutation, min_size=1, max_size=3),
       values=st.lists(_value, min_size=1, max_size=3), dims=st.lists(st.integers(-6, 6), min_size=1, max_size=3),
       training=st.booleans())
def test_fuzz_policy_forward_and_predict(policies, name, mutations, values, dims, training):
    policy = policies[name]
    batch = _mutate(_good_batch(name), mutations, values, dims)
    try:
        if training:
            policy.train()
            loss, metrics = policy(batch)
            assert loss.ndim == 0 and math.isfinite(float(loss)), (name, mutations)
            assert all(math.isfinite(v) for v in metrics.values())
        else:
            policy.eval()
            chunk = policy.predict_action_chunk(batch)
            assert chunk.shape[1:] == (H, A) and torch.isfinite(chunk).all(), (name, mutations)
    except WamlabError:
        pass


@pytest.mark.parametrize("name", sorted(_TINY))
def test_policy_errors_name_the_key(policies, name):
    from wamlab.errors import MissingKeyError, PolicyInputError

    policy = policies[name]
    good = _good_batch(name)
    loss, _ = policy(good)
    assert math.isfinite(float(loss))
    with pytest.raises(MissingKeyError, match=keys.ACTION):
        policy({k: v for k, v in good.items() if k != keys.ACTION})
    with pytest.raises(PolicyInputError, match=keys.OBS_STATE):
        policy({**good, keys.OBS_STATE: good[keys.OBS_STATE][..., :2]})
    with pytest.raises(PolicyInputError, match=keys.ACTION):
        policy({**good, keys.ACTION: torch.full_like(good[keys.ACTION], float("nan"))})
