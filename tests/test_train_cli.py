"""``wamlab train NAME --data DIR`` for every policy (wamlab.prepare: prepare hooks, their
cached artifacts, the held-out split), evaluation of what it trains, and the repeatable
flags of the ``wamlab`` command.

Everything runs on ``data_samples/PutInBowl-robot`` (2 episodes, depth, point tracks) in
a fresh cache with the tiny ``test`` frozen encoders (``WAMLAB_ENCODER_PRESET=test``).
"""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from wamlab import cache, cli, keys
from wamlab.cli import train_cli
from wamlab.policy import make_policy, policy_class, policy_names
from wamlab.prepare import PrepareRequest, feature_key, frame_features, prepare_data, split_episodes
from wamlab.sim.assets import cache_dir
from wamlab.train import latest_checkpoint

SAMPLES = Path(__file__).resolve().parents[1] / "data_samples"
DATA = SAMPLES / "PutInBowl-robot"
TASK = "PutInBowl"

# policy -> (preset, overrides): the smallest preset each has; RISE with its frozen encoder
RUNS = {
    "bc": ("cpu", []), "act": ("cpu", []), "diffusion": ("cpu", []), "flow_dit": ("cpu", []),
    "bet": ("cpu", []), "mimo": ("cpu", []),
    "being": ("test", []), "flomo": ("test", []), "last": ("test", []), "rise": ("test", ["vision=semantic"]),
}
COMMON = ["batch_size=4", "progress=false", "log_every=1", "eval_every=1", "device=cpu"]
# the cache artifacts (kinds) each policy's prepare hook uses
ARTIFACTS = {name: set() for name in RUNS} | {
    "being": {"features/semantic", "being/stats"},
    "flomo": {"features/reconstruction", "flomo/flow_latents"},
    "last": {"features/geometry"},
    "rise": {"features/semantic"},
}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A fresh wamlab cache (sharing the decimated G1 meshes), the test encoders, one torch
    thread; ``lab.run(name)`` trains ``name`` once per module (2 steps) and gives its folder."""
    root = tmp_path_factory.mktemp("wamlab-cache")
    if (cache_dir() / "meshes").is_dir():
        (root / "meshes").symlink_to(cache_dir() / "meshes", target_is_directory=True)
    runs = tmp_path_factory.mktemp("runs")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WAMLAB_CACHE", str(root))
        mp.setenv("WAMLAB_ENCODER_PRESET", "test")
        for var in ("WAMLAB_CACHE_EVENTS", "WAMLAB_FRESH", "WAMLAB_FRESH_SINCE", "WAMLAB_SEMANTIC_WEIGHTS",
                    "WAMLAB_RECONSTRUCTION_WEIGHTS", "WAMLAB_GEOMETRY_WEIGHTS"):
            mp.delenv(var, raising=False)
        done: dict[str, tuple] = {}

        def run(name: str, **kw):
            if name not in done:
                preset, extra = RUNS[name]
                cache.STATS.reset()
                res = train_cli(name, DATA, preset=preset, steps=2, out_dir=runs / name, overrides=COMMON + extra)
                done[name] = (runs / name, res, list(cache.STATS.misses), list(cache.STATS.hits))
            return done[name]

        yield SimpleNamespace(root=root, runs=runs, run=run)
    torch.set_num_threads(threads)


def _kinds(labels):
    return {label.rsplit("/", 1)[0] for label in labels}


def _request(name, preset="test", overrides=None, train=(0,), val=(1,)):
    return PrepareRequest(policy_class=policy_class(name), root=DATA, dataset=_dataset(), preset=preset,
                          overrides=dict(overrides or {}), train_episodes=tuple(train), val_episodes=tuple(val),
                          build_policy=lambda cfg: make_policy(name, cfg), progress=False)


def _dataset():
    from wamlab.data import WamDataset

    return WamDataset(DATA)


def test_every_policy_has_a_run():
    # the library's policies (other test modules register test doubles of their own)
    shipped = {n for n in policy_names() if policy_class(n).__module__.startswith("wamlab.")}
    assert set(RUNS) == shipped


@pytest.mark.parametrize("name", list(RUNS))
def test_train_cli_then_eval_and_the_prepare_cache_is_reused(lab, name):
    from wamlab.evaluate import evaluate

    out, res, misses, hits = lab.run(name)
    assert res.step == 2 and latest_checkpoint(out) is not None
    assert res.best_step is not None  # the held-out episode was evaluated
    assert _kinds(misses + hits) == ARTIFACTS[name]
    config = json.loads((latest_checkpoint(out) / "config.json").read_text())["policy"]["config"]
    assert config["action_dim"] == 16 and config["cameras"]
    r = evaluate(out, TASK, episodes=1, max_steps=4, progress=False, device="cpu")
    assert r.n == 1 and r.episodes[0].error is None and r.episodes[0].steps == 4
    # a second run of the same command: the run is complete, every prepared artifact is reused
    cache.STATS.reset()
    preset, extra = RUNS[name]
    again = train_cli(name, DATA, preset=preset, steps=2, out_dir=out, overrides=COMMON + extra)
    assert again.step == 2 and again.start_step == 2
    assert cache.STATS.misses == [] and _kinds(cache.STATS.hits) == ARTIFACTS[name]


def test_models_take_their_fields_from_the_data_and_their_artifacts(lab):
    cfg = {n: json.loads((latest_checkpoint(lab.run(n)[0]) / "config.json").read_text())["policy"]["config"]
           for n in ("bc", "flomo", "being", "last", "rise")}
    assert cfg["bc"]["state_dim"] == 35
    assert cfg["flomo"]["state_dim"] == 0  # FLOMO reads no state, whatever the data records
    # the test encoders' sizes, and the preset actually used is recorded for evaluation
    from wamlab.encoders.registry import get_encoder

    sem = get_encoder("semantic", "test")
    recon = get_encoder("reconstruction", "test")
    z = recon.encode(torch.zeros(1, 3, 64, 64))
    assert cfg["being"]["latent_dim"] == sem.embed_dim and cfg["being"]["encoder_preset"] == "test"
    assert (cfg["flomo"]["latent_channels"], cfg["flomo"]["latent_size"]) == (z.shape[1], z.shape[2])
    assert cfg["rise"]["encoder_preset"] == "test"
    reg = get_encoder("geometry", "test")(torch.zeros(1, 3, 64, 64))
    assert (cfg["last"]["latent_tokens"], cfg["last"]["latent_token_dim"]) == tuple(reg.shape[1:])
    assert cfg["last"]["latent_tokens"] % cfg["last"]["latent_group"] == 0


def test_wamlab_eval_of_being_and_flomo_runs(lab, capsys):
    for name in ("being", "flomo"):
        out = lab.run(name)[0]
        rc = cli.main(["eval", str(out), "--task", TASK, "--episodes", "1", "--max-steps", "3", "--no-progress",
                       "--device", "cpu", "--out", str(out / "eval.json")])
        assert rc == 0, capsys.readouterr().err
        rec = json.loads((out / "eval.json").read_text())
        assert rec["policy"] == name and len(rec["episodes"]) == 1


def test_frozen_features_are_computed_once_per_dataset_and_encoder(lab):
    """Being's latents and RISE's tokens are one artifact; the features are the encoder's
    output on each frame (a slow per-frame reference)."""
    from wamlab.data import WamDataset
    from wamlab.encoders.registry import get_encoder

    lab.run("being")  # has built the semantic features of the head camera
    cache.STATS.reset()
    prepare_data(_request("rise", overrides={"vision": "semantic"}))
    prepare_data(_request("being"))
    assert not _kinds(cache.STATS.misses) & {"features/semantic"}
    sem = [label for label in cache.STATS.hits if label.startswith("features/semantic/")]
    assert len(sem) == 2 and len(set(sem)) == 1
    feats = frame_features(DATA, "semantic", "head", preset="test", progress=False)
    ds = WamDataset(DATA)
    assert feats.shape[0] == ds.num_frames
    enc = get_encoder("semantic", "test")
    frames = ds.frames([0, 40, ds.num_frames - 1], [keys.image_key("head")])[keys.image_key("head")]
    for row, img in zip([0, 40, ds.num_frames - 1], frames):
        want = enc(torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None])[0]
        torch.testing.assert_close(torch.from_numpy(np.array(feats[row])), want, atol=1e-5, rtol=1e-5)
    patches = frame_features(DATA, "geometry", "wrist_left", preset="test", output="patches", progress=False)
    geo = get_encoder("geometry", "test")
    img = ds.frames([7], [keys.image_key("wrist_left")])[keys.image_key("wrist_left")][0]
    x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].float() / 255
    x = torch.nn.functional.interpolate(x, size=(geo.image_size,) * 2, mode="bilinear", antialias=True)
    torch.testing.assert_close(torch.from_numpy(np.array(patches[7])), geo.encode_tokens(x)[1][0],
                               atol=1e-5, rtol=1e-5)


def test_feature_builds_resume_and_are_keyed_by_dataset_content(lab, tmp_path, monkeypatch):
    import shutil

    import wamlab.prepare as P

    ds = _dataset()
    batches = [[min(64, n - i) for i in range(0, n, 64)] for n in ds.episode_lengths.tolist()]
    calls = []
    real = P.encoder_output

    def failing(*a, **kw):
        calls.append(a[3].shape[0])
        if len(calls) == len(batches[0]) + 1:  # killed while encoding episode 1
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(P, "encoder_output", failing)
    with pytest.raises(KeyboardInterrupt):
        frame_features(DATA, "reconstruction", "wrist_right", preset="test", progress=False)
    calls.clear()
    monkeypatch.setattr(P, "encoder_output", lambda *a, **kw: calls.append(a[3].shape[0]) or real(*a, **kw))
    feats = frame_features(DATA, "reconstruction", "wrist_right", preset="test", progress=False)
    assert calls == batches[1]  # only episode 1 was encoded again
    monkeypatch.setattr(P, "encoder_output", real)
    copy = tmp_path / "copy"
    shutil.copytree(DATA, copy)
    cache.STATS.reset()
    np.testing.assert_array_equal(frame_features(copy, "reconstruction", "wrist_right", preset="test",
                                                 progress=False), feats)
    assert cache.STATS.misses == []  # a copy elsewhere is the same dataset
    with open(copy / "meta" / "collection.json", "a") as f:
        f.write(" ")
    assert P.dataset_fingerprint(copy) != P.dataset_fingerprint(DATA)


def test_being_windows_hold_the_pooled_latents_of_their_frames(lab):
    from wamlab.encoders.registry import get_encoder
    from wamlab.models.being import data as bd

    prep = prepare_data(_request("being"))
    c = prep.policy.config
    ds = _dataset()
    enc = get_encoder(c.encoder, c.encoder_preset)
    head = ds.episode(0, [keys.image_key("head")])[keys.image_key("head")]
    want_all = bd.encode_frames(enc, head, c.visual_pool)  # the study's path, frame by frame
    want_query = bd.encode_frames(enc, head, c.query_grid)  # the expert's current frame, on its own grid
    for i in (0, len(prep.train) // 2, len(prep.train) - 1):
        e, r, k = (int(v) for v in prep.train.index[i])
        idx = np.clip(r + c.decimation * (np.arange(c.window) - (c.context - 1)), 0, len(head) - 1)
        s = prep.train[i]
        torch.testing.assert_close(s[bd.WINDOW_LATENTS], want_all[idx], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(s[bd.QUERY_LATENT], want_query[min(r + k, len(head) - 1)], atol=1e-5, rtol=1e-5)
    assert {int(e) for e, _, _ in prep.val.index} == {0}  # the held-out dataset is episode 1's, renumbered
    # the standardisation stats come from the training episode's latents
    lat = want_all.reshape(-1, want_all.shape[-1])
    torch.testing.assert_close(prep.policy.latent_mean, lat.mean(0), atol=1e-4, rtol=1e-4)


def test_rise_trains_on_cached_tokens_equal_to_its_encoder_path(lab):
    from wamlab.data.windows import collate

    prep = prepare_data(_request("rise", overrides={"vision": "semantic"}))
    fk = feature_key("semantic", "head")
    batch = collate([prep.train[i] for i in (0, 17, 40)])
    assert fk in batch and keys.image_key("head") in batch
    pol = prep.policy.eval()
    with torch.no_grad():
        cached_tokens = pol.backbone.image_tokens(batch)
        encoded = pol.backbone.image_tokens({k: v for k, v in batch.items() if k != fk})
    torch.testing.assert_close(cached_tokens, encoded, atol=1e-5, rtol=1e-5)


def test_rise_constructor_never_trains_its_encoder(tmp_path, monkeypatch):
    from wamlab.encoders.registry import EncoderNotTrainedError

    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path))
    with pytest.raises(EncoderNotTrainedError, match="wamlab train rise"):
        make_policy("rise", preset="test", vision="semantic", device="cpu")
    assert not (tmp_path / "encoders").exists()


def test_flomo_windows_equal_the_study_pipelines(lab):
    """The hook's windows vs FLOMO's study path (raw windows -> tokenizer -> encoder)."""
    from wamlab.encoders.registry import get_encoder
    from wamlab.models.flomo.config import FUTURE_FLOW_LATENT, FUTURE_VIDEO_LATENT, obs_latent_key
    from wamlab.models.flomo.data import build_latent_windows, raw_flow_windows
    from wamlab.models.flomo.tokenize import FlowTokenizer

    prep = prepare_data(_request("flomo"))
    c = prep.policy.config
    raw_all = raw_flow_windows(DATA, flow_frames=c.flow_frames, horizon=c.chunk_size, window=c.flow_window)
    enc = get_encoder("reconstruction", "test")
    tok = FlowTokenizer.from_flows([r["flow"] for r in raw_all], masks=[r["flow_valid"] for r in raw_all],
                                   encoder=enc)  # the range of the whole dataset
    raw = [r for r in raw_all if r[keys.EPISODE_INDEX] == 0]
    ref = build_latent_windows([("ref", raw)], tok)
    assert len(prep.train) == len(ref) == math.ceil(_dataset().episode_length(0) / c.flow_window)
    for k in (obs_latent_key("head"), FUTURE_FLOW_LATENT, FUTURE_VIDEO_LATENT, keys.ACTION,
              keys.pad_key(keys.ACTION)):
        torch.testing.assert_close(prep.train.tensors[k], ref.tensors[k], atol=1e-5, rtol=1e-5)


def test_flomo_needs_point_tracks(lab):
    from wamlab.data.errors import FeatureError

    with pytest.raises(FeatureError, match="--tracks"):
        train_cli("flomo", SAMPLES / "PushToMark-robot", preset="test", steps=1, out_dir=lab.runs / "no-tracks",
                  overrides=COMMON)


def test_last_targets_equal_precompute_latents(lab, tmp_path):
    from wamlab.models.last.prepare import target_table
    from wamlab.models.last.targets import precompute_latents

    arms = ("wrist_left", "wrist_right")
    for kind in ("geometry_registers", "geometry_pooled", "reconstruction", "semantic"):
        got = target_table(DATA, kind, arms, preset="test", progress=False)
        want = np.load(precompute_latents(DATA, kind, arms, tmp_path / kind, preset="test"))
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_last_without_state_trains_and_evaluates(lab):
    from wamlab.evaluate import evaluate

    out = lab.runs / "last-no-state"
    res = train_cli("last", DATA, preset="test", steps=1, out_dir=out, overrides=COMMON + ["use_state=false"])
    assert res.step == 1
    cfg = json.loads((latest_checkpoint(out) / "config.json").read_text())["policy"]["config"]
    assert cfg["use_state"] is False and cfg["state_dim"] == 0
    assert evaluate(out, TASK, episodes=1, max_steps=2, progress=False, device="cpu").episodes[0].error is None


def test_split_episodes():
    assert split_episodes(1, 0.1, 0) == ((0,), ())
    assert split_episodes(5, 0.0, 0) == ((0, 1, 2, 3, 4), ())
    for n, frac, n_val in ((2, 0.1, 1), (10, 0.1, 1), (50, 0.1, 5), (3, 0.9, 2), (20, 0.25, 5)):
        train, val = split_episodes(n, frac, 3)
        assert len(val) == n_val and sorted(train + val) == list(range(n))
        assert split_episodes(n, frac, 3) == (train, val)  # a function of the seed
    assert len({split_episodes(50, 0.1, s)[1] for s in range(5)}) > 1
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(4, 1.0, 0)


# ----------------------------------------------------------------------------- repeatable flags


def test_set_is_repeatable_and_every_value_reaches_the_run(lab, tmp_path):
    args = cli.build_parser().parse_args(["train", "bc", "--data", "x", "--set", "a=1", "--set", "b=2", "c=3"])
    assert args.set == ["a=1", "b=2", "c=3"]
    out = tmp_path / "bc"
    rc = cli.main(["train", "bc", "--data", str(DATA), "--out", str(out), "--steps", "1", "--set", "batch_size=4",
                   "--set", "progress=false", "hidden_dim=48", "--set", "device=cpu"])
    assert rc == 0
    config = json.loads((latest_checkpoint(out) / "config.json").read_text())
    assert config["policy"]["config"]["hidden_dim"] == 48
    assert config["train"]["batch_size"] == 4 and config["train"]["progress"] is False


def test_only_and_randomize_are_repeatable(tmp_path, capsys):
    p = cli.build_parser()
    assert p.parse_args(["figures", "--only", "01", "--only", "02", "03"]).only == ["01", "02", "03"]
    assert p.parse_args(["figures"]).only is None
    r = p.parse_args(["eval", "expert", "--task", "T", "--episodes", "1", "--randomize", "object",
                      "--randomize", "background,position"]).randomize
    assert cli._randomize(r) == "object,background,position"
    assert cli._randomize(None) is None and cli._randomize(["none"]) == "none" and cli._randomize(["none", ""]) == "none"
    for bad in (["none", "object"], ["object,none"]):
        with pytest.raises(ValueError, match="none"):
            cli._randomize(bad)
    out = tmp_path / "ev.json"
    assert cli.main(["eval", "expert", "--task", "PushToMark", "--episodes", "1", "--max-steps", "2", "--no-progress",
                     "--randomize", "object", "--randomize", "position", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["randomize"] == ["object", "position"]
    data = tmp_path / "ds"
    assert cli.main(["collect", "PushToMark", "--episodes", "1", "--max-steps", "2", "--out", str(data),
                     "--no-progress", "--randomize", "object", "--randomize", "position"]) == 0
    settings = json.loads((data / "meta" / "collection.json").read_text())["settings"]
    assert settings["randomize"] == ["object", "position"]
    assert cli.main(["collect", "PushToMark", "--episodes", "1", "--out", str(tmp_path / "x"), "--randomize",
                     "none", "--randomize", "object"]) == 2
    assert "none" in capsys.readouterr().err
