"""Tests for wamlab.encoders.registry (caching, freezing, resume, real-weight hooks) and the
frame corpus of wamlab.encoders.frames."""

import json

import numpy as np
import pytest
import torch
from torch import nn

from wamlab.encoders import frames, registry
from wamlab.encoders import semantic as S
from wamlab.encoders.frames import FrameCorpus, FrameCorpusConfig, collect_frames
from wamlab.sim.assets import cache_dir

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh wamlab cache dir (sharing the decimated G1 meshes of the real one)."""
    real_meshes = cache_dir() / "meshes"
    root = tmp_path / "wamlab-cache"
    root.mkdir()
    if real_meshes.is_dir():
        (root / "meshes").symlink_to(real_meshes, target_is_directory=True)
    monkeypatch.setenv("WAMLAB_CACHE", str(root))
    return root


def _corpus(n: int = 12, size: int = 32, seed: int = 0) -> FrameCorpus:
    """A synthetic corpus: images with discs, depth = a tilted plane per frame."""
    g = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    images = np.zeros((n, size, size, 3), np.uint8)
    depth = np.zeros((n, size, size), np.float32)
    for i in range(n):
        images[i] = g.integers(0, 255, 3)
        cx, cy, r = g.uniform(0, size), g.uniform(0, size), g.uniform(4, 10)
        images[i][(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = g.integers(0, 255, 3)
        depth[i] = g.uniform(0.5, 1.5) + g.uniform(-0.3, 0.3) * (xx / size - 0.5)
    return FrameCorpus.from_arrays(images, depth)


def _forward(name, enc, x):
    return enc.encode(x) if name == "reconstruction" else enc(x)


# ----------------------------------------------------------------------------- frame corpus

TINY = FrameCorpusConfig(tasks=("PutInBowl",), seeds=(0,), cameras=("head", "wrist_left"),
                         image_size=32, max_steps=4, stride=2, depth=True)  # fmt: skip


def test_frame_corpus_is_deterministic_for_a_seed_and_cached(cache, monkeypatch):
    a = collect_frames(TINY, cache=False)
    b = collect_frames(TINY, cache=False)
    assert len(a) == 2 * 2  # steps 2 and 4, two cameras
    assert a.images.shape == (4, 32, 32, 3) and a.images.dtype == np.uint8
    assert a.depth.shape == (4, 32, 32) and a.K.shape == (4, 3, 3)
    assert a.cameras == ("head", "wrist_left") and a.camera.tolist() == [0, 1, 0, 1]
    assert a.step.tolist() == [2, 2, 4, 4] and a.seed.tolist() == [0, 0, 0, 0]
    for name in ("images", "depth", "K", "camera", "step"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.key == b.key == frames.corpus_key(TINY)
    # cached: the second call reads the .npz and collects nothing
    c = collect_frames(TINY)
    path = frames.corpus_path(TINY)
    assert path.is_file() and path.parent == cache / "encoders" / "frames"
    monkeypatch.setattr(frames, "_collect", lambda *a, **k: pytest.fail("collected again"))
    d = collect_frames(TINY)
    for name in ("images", "depth", "K", "camera", "task", "seed", "step"):
        assert np.array_equal(getattr(c, name), getattr(d, name)), name
    assert np.array_equal(d.images, a.images) and d.key == a.key


def test_frame_corpus_key_follows_the_config():
    other = FrameCorpusConfig(**{**TINY.__dict__, "seeds": (1,)})
    assert frames.corpus_key(other) != frames.corpus_key(TINY)
    assert frames.corpus_key(FrameCorpusConfig(**TINY.__dict__)) == frames.corpus_key(TINY)


def test_split_by_seed_and_from_arrays():
    c = _corpus()
    c.seed[:4] = 7
    rest, held = c.split_by_seed([7])
    assert len(held) == 4 and len(rest) == 8 and (held.seed == 7).all()
    assert held.depth.shape == (4, 32, 32)
    assert _corpus().key == _corpus().key != _corpus(seed=1).key


# ----------------------------------------------------------------------------- registry


@pytest.mark.parametrize("name", ["semantic", "reconstruction", "geometry"])
def test_explicit_build_trains_once_then_loads_frozen_from_cache(cache, monkeypatch, name):
    corpus = _corpus()
    enc = registry.get_encoder(name, "test", corpus=corpus, train_if_missing=True, progress=False)
    assert not enc.training
    assert all(not p.requires_grad for p in enc.parameters())
    x = torch.from_numpy(corpus.images[:2]).permute(0, 3, 1, 2)
    out = _forward(name, enc, x)
    assert not out.requires_grad and out.grad_fn is None
    path = registry.checkpoint_path(name, "test", corpus=corpus)
    assert (path / "model.safetensors").is_file() and path.is_relative_to(cache)
    extra = json.loads((path / "extra.json").read_text())
    assert extra["steps"] == registry.encoder_config(name, "test").steps and extra["wall_s"] > 0
    assert extra["history"] and "loss" in extra["final_train"]
    # second call: loaded from the cache, never trained
    monkeypatch.setattr(registry, "train_encoder", lambda *a, **k: pytest.fail("trained again"))
    again = registry.get_encoder(name, "test", corpus=corpus)
    assert again is not enc and not again.training
    assert registry.build_encoder(name, "test", corpus=corpus, progress=False) == path
    torch.testing.assert_close(_forward(name, again, x), out, atol=0, rtol=0)


def test_cache_key_follows_config_corpus_and_preset():
    corpus = _corpus()
    key = registry.cache_key("semantic", "test", corpus=corpus)
    assert key == registry.cache_key("semantic", "test", corpus=_corpus())
    assert key != registry.cache_key("semantic", "test", {"embed_dim": 16}, corpus)
    assert key != registry.cache_key("semantic", "test", {"steps": 5}, corpus)
    assert key != registry.cache_key("semantic", "test", corpus=_corpus(seed=1))
    assert key != registry.cache_key("semantic", "cpu", corpus=corpus)
    assert key != registry.cache_key("geometry", "test", corpus=corpus)
    assert registry.cache_key("semantic", "cpu") != registry.cache_key(
        "semantic", "cpu", {"lr": 1e-4}
    )
    with pytest.raises(ValueError, match="unknown config fields"):
        registry.cache_key("semantic", "test", {"no_such_field": 1})
    with pytest.raises(ValueError, match="unknown encoder"):
        registry.get_encoder("nope")


def test_a_missing_encoder_is_never_trained_on_request_and_the_error_names_the_build(
    cache, monkeypatch
):
    from wamlab.errors import WamlabError

    monkeypatch.setattr(registry, "train_encoder", lambda *a, **k: pytest.fail("trained"))
    with pytest.raises(registry.EncoderNotTrainedError) as err:
        registry.get_encoder("geometry", "test")
    assert isinstance(err.value, WamlabError) and isinstance(err.value, FileNotFoundError)
    message = str(err.value)
    assert "\n" not in message
    assert "`wamlab encoders build geometry --preset test`" in message
    assert registry.build_command("geometry", "test") in message
    assert "build_encoder('geometry', 'test')" in message
    assert not (cache / "encoders").exists()


@pytest.mark.parametrize("name", ["semantic", "reconstruction", "geometry"])
def test_interrupted_training_resumes_to_the_same_weights(cache, monkeypatch, tmp_path, name):
    corpus = _corpus()
    kw = dict(steps=6, corpus=corpus, progress=False, checkpoint_every=2)
    objective_cls = registry.ENCODERS[name].objective_cls
    original = objective_cls.forward
    calls = []

    def interrupted(self, batch):
        calls.append(len(calls))
        if len(calls) == 4:  # during step 4, after the checkpoint of step 2
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(objective_cls, "forward", interrupted)
    with pytest.raises(KeyboardInterrupt):
        registry.train_encoder(name, "test", **kw)
    path = registry.checkpoint_path(name, "test", {"steps": 6}, corpus)
    run = path.with_name(path.name + ".partial")
    assert (run / "checkpoints" / "step_00000002" / "training_state.pt").is_file() and not path.exists()
    assert registry.encoder_info(name, "test", {"steps": 6}, corpus)["partial"] is True
    monkeypatch.setattr(objective_cls, "forward", original)
    resumed = registry.train_encoder(name, "test", **kw)
    assert resumed.info["resumed_from"] == 2 and not run.exists()
    assert [h["step"] for h in resumed.info["history"]] == [6]  # log_every 10: one row
    assert resumed.info["wall_s"] > 0 and "loss" in resumed.info["final_train"]
    # an uninterrupted run in another cache gives the same weights, bit for bit
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "other"))
    straight = registry.train_encoder(name, "test", **kw)
    assert straight.info["resumed_from"] == 0
    a, b = resumed.encoder.state_dict(), straight.encoder.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # resume=False discards an interrupted run and starts over
    monkeypatch.setattr(objective_cls, "forward", interrupted)
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        registry.train_encoder(name, "test", force=True, **kw)
    monkeypatch.setattr(objective_cls, "forward", original)
    fresh = registry.train_encoder(name, "test", force=True, resume=False, **kw)
    assert fresh.info["resumed_from"] == 0
    c = fresh.encoder.state_dict()
    assert all(torch.equal(b[k], c[k]) for k in b)


class _FakeVGGT(nn.Module):
    num_registers, embed_dim = 16, 8

    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(3, 8)

    def forward(self, images):
        x = images.float().mean(dim=(-1, -2))
        return self.proj(x)[..., None, :].expand(*x.shape[:-1], 16, 8)


def test_real_weights_hook_loaders_env_and_wamlab_checkpoints(cache, monkeypatch, tmp_path):
    monkeypatch.setitem(registry._LOADERS, "geometry", list(registry._LOADERS["geometry"]))
    weights = tmp_path / "vggt-omega.pt"
    weights.write_bytes(b"not really")
    seen = []

    def loader(path, device):
        seen.append(path)
        return _FakeVGGT() if path.suffix == ".pt" else None

    registry.register_weights_loader("geometry", loader)
    enc = registry.get_encoder("geometry", weights=weights, train_if_missing=False)
    assert isinstance(enc, _FakeVGGT) and not enc.training
    assert all(not p.requires_grad for p in enc.parameters())
    assert enc(torch.zeros(2, 3, 64, 64)).shape == (2, 16, 8)
    monkeypatch.setenv("WAMLAB_GEOMETRY_WEIGHTS", str(weights))
    assert isinstance(registry.get_encoder("geometry", train_if_missing=False), _FakeVGGT)
    monkeypatch.delenv("WAMLAB_GEOMETRY_WEIGHTS")
    assert len(seen) == 2
    with pytest.raises(FileNotFoundError, match="never downloads"):
        registry.get_encoder("geometry", weights=tmp_path / "missing")
    other = tmp_path / "weights.bin"
    other.write_bytes(b"")
    with pytest.raises(ValueError, match="register_weights_loader"):
        registry.get_encoder("geometry", weights=other)
    # a wamlab checkpoint folder works as weights too
    trained = registry.train_encoder("geometry", "test", corpus=_corpus(), progress=False)
    loaded = registry.get_encoder("geometry", weights=trained.path)
    x = torch.zeros(1, 3, 32, 32)
    torch.testing.assert_close(loaded(x), trained.encoder(x))


@pytest.mark.slow  # importing transformers takes ~10 s on the shared CPU
def test_hf_dinov2_folder_loads_through_the_semantic_hook(tmp_path):
    transformers = pytest.importorskip("transformers")
    cfg = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                    intermediate_size=64, patch_size=14, image_size=56)  # fmt: skip
    transformers.Dinov2Model(cfg).save_pretrained(tmp_path / "dinov2-tiny")
    enc = registry.get_encoder("semantic", weights=tmp_path / "dinov2-tiny")
    assert isinstance(enc, S.HFDinoV2Encoder) and not enc.training
    tokens = enc(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))
    assert tokens.shape == (2, 1 + 16 * 16, 32) and enc.num_tokens == 257


def test_cli_info_and_train(cache, capsys, monkeypatch):
    assert registry.main(["info", "semantic", "--preset", "test"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "semantic" and info["trained"] is False and info["key"] in info["path"]
    calls = []
    monkeypatch.setattr(registry, "train_encoder", lambda name, preset, **kw: calls.append((name, preset, kw))
                        or registry.TrainResult(nn.Identity(), cache / "x", {"steps": 1}))  # fmt: skip
    assert registry.main(["train", "all", "--preset", "test", "--steps", "2", "--no-resume"]) == 0
    assert [c[:2] for c in calls] == [(n, "test") for n in registry.ENCODERS]
    assert calls[0][2]["steps"] == 2 and calls[0][2]["resume"] is False


def test_an_explicit_build_inside_inference_mode_still_trains(cache):
    import torch

    with torch.inference_mode():
        enc = registry.get_encoder("geometry", "test", corpus=_corpus(), train_if_missing=True,
                                   progress=False)
    assert not any(p.requires_grad for p in enc.parameters())


def test_training_on_a_cache_miss_leaves_the_callers_rng_alone(cache):
    import random

    import numpy as np
    import torch

    corpus = _corpus()
    torch.manual_seed(123)
    np.random.seed(5)  # noqa: NPY002 - the legacy global stream is the one under test
    random.seed(7)
    registry.get_encoder("reconstruction", "test", corpus=corpus, train_if_missing=True, progress=False)
    after_miss = (torch.rand(3), np.random.rand(), random.random())  # noqa: NPY002
    torch.manual_seed(123)
    np.random.seed(5)  # noqa: NPY002 - the legacy global stream is the one under test
    random.seed(7)
    expected = (torch.rand(3), np.random.rand(), random.random())  # noqa: NPY002
    assert torch.equal(after_miss[0], expected[0]) and after_miss[1:] == expected[1:]


# ----------------------------------------------------------------------------- pinned encoders


@pytest.fixture
def pins(monkeypatch):
    """No pinned encoders during the test (the process's are restored after it)."""
    monkeypatch.setattr(registry, "_PINNED", {})


def _preset_encoder_folders(cache):
    """The semantic "test" encoder trained once on a synthetic corpus, copied into the folder of
    the preset's own key (what the current code builds) and into the folder of an older key whose
    weights differ (what a policy trained under older code read)."""
    import shutil

    from safetensors.torch import load_file, save_file

    built = registry.build_encoder("semantic", "test", corpus=_corpus(), progress=False)
    current = registry.checkpoint_path("semantic", "test")
    shutil.copytree(built, current)
    older = current.parent / "test-0123456789abcdef"
    shutil.copytree(built, older)
    weights = load_file(str(older / "model.safetensors"))
    save_file({k: v + 0.5 if v.is_floating_point() else v for k, v in weights.items()}, str(older / "model.safetensors"))
    return current, older


def test_a_checkpoint_runs_with_the_encoder_it_was_trained_on(cache, pins):
    from wamlab import checkpoint
    from wamlab.policy import make_policy

    current, older = _preset_encoder_folders(cache)
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    now = registry.get_encoder("semantic", "test")(x)
    assert registry.encoder_record([("semantic", "test")]) == {"semantic/test": current.name}
    flomo = make_policy("flomo", preset="test", device="cpu")
    assert flomo.frozen_encoders() == (("reconstruction", "test"),)
    assert checkpoint._frozen_encoders(flomo) == {}  # no reconstruction encoder in this cache
    assert checkpoint._frozen_encoders(make_policy("bc", preset="cpu", device="cpu")) == {}
    # a policy checkpoint whose training read the older encoder
    policy = make_policy("bc", preset="cpu", device="cpu")
    ckpt = checkpoint.save_checkpoint(cache / "run" / "step_00000001", policy.state_dict(),
                                      {"policy": checkpoint._policy_record(policy)},
                                      {"step": 1, "frozen_encoders": {"semantic/test": older.name}})
    checkpoint.load_policy(ckpt)
    then = registry.get_encoder("semantic", "test")(x)
    assert not torch.allclose(then, now)
    # what is computed from the encoder, and what a checkpoint trained here records, name the pinned one
    assert registry.encoder_identity("semantic", "test")["key"] == "0123456789abcdef"
    assert registry.encoder_record([("semantic", "test")]) == {"semantic/test": older.name}
    torch.testing.assert_close(then, registry.load_encoder_checkpoint(older, "cpu")(x))
    # another checkpoint of the same process on the current encoder is refused, in one line
    other = checkpoint.save_checkpoint(cache / "run" / "step_00000002", policy.state_dict(),
                                       {"policy": checkpoint._policy_record(policy)},
                                       {"step": 2, "frozen_encoders": {"semantic/test": current.name}})
    with pytest.raises(ValueError, match="separate processes") as err:
        checkpoint.load_policy(other)
    assert "\n" not in str(err.value) and str(other) in str(err.value)


def test_a_checkpoint_whose_encoder_is_gone_names_it(cache, pins):
    from wamlab import checkpoint
    from wamlab.policy import make_policy

    policy = make_policy("bc", preset="cpu", device="cpu")
    ckpt = checkpoint.save_checkpoint(cache / "run" / "step_00000001", policy.state_dict(),
                                      {"policy": checkpoint._policy_record(policy)},
                                      {"step": 1, "frozen_encoders": {"semantic/test": "test-fedcba9876543210"}})
    with pytest.raises(registry.EncoderNotTrainedError, match="test-fedcba9876543210") as err:
        checkpoint.load_policy(ckpt)
    assert str(ckpt) in str(err.value) and registry.checkpoint_path("semantic", "test").name in str(err.value)
