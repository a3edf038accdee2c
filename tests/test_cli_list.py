"""The ``wamlab`` command's discovery and convenience features: ``list``, "did you mean" errors,
held-out eval seeds, ``--no-progress``, ``--tensorboard``, ``export lerobot``, ``encoders
build`` and the Rerun recording of ``eval``."""

import argparse
from pathlib import Path

import pytest
import torch

from wamlab import cli
from wamlab.seeds import HELD_OUT_SEED

DATA = Path(__file__).resolve().parents[1] / "data_samples" / "PutInBowl-robot"
SHORT_TASK = "Pick"
TRAIN_SET = ["--set", "batch_size=4", "log_every=1", "eval_every=1", "device=cpu"]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _defaults(*argv: str) -> argparse.Namespace:
    return cli.build_parser().parse_args(list(argv))


# ----------------------------------------------------------------------------- seeds


def test_eval_default_seeds_are_disjoint_from_collect_default_seeds():
    from wamlab.data.collect import _MAX_ATTEMPTS_PER_EPISODE

    collect_seed = _defaults("collect", "PushToMark", "--episodes", "1", "--out", "x").seed
    eval_seed = _defaults("eval", "expert", "--task", "PushToMark", "--episodes", "1").seed
    assert eval_seed == HELD_OUT_SEED
    limit = 10_000
    # a plain collection of N episodes uses seeds collect_seed .. collect_seed + N - 1; a probed one
    # (--only-success, segmented) at most 10 N + 10 attempts: both end below the first eval seed
    assert collect_seed + limit - 1 < eval_seed
    assert collect_seed + _MAX_ATTEMPTS_PER_EPISODE * (limit - 1) + 10 <= eval_seed
    for n_collect in (1, 10, 1000, limit):
        for n_eval in (1, 50, limit):
            collected = range(collect_seed, collect_seed + n_collect)
            evaluated = range(eval_seed, eval_seed + n_eval)
            assert not set(collected) & set(evaluated)


def test_the_studies_evaluate_from_the_shared_held_out_seed():
    from wamlab.studies import probes, sensitivity
    from wamlab.studies.benchmark.config import BenchmarkConfig

    assert BenchmarkConfig().eval_seed == HELD_OUT_SEED
    assert probes.ProbeStudy.__dataclass_fields__["eval_seed"].default == HELD_OUT_SEED
    assert sensitivity.EVAL_SEED == HELD_OUT_SEED


def test_eval_says_which_seeds_it_used(capsys):
    rc = cli.main(["eval", "expert", "--task", SHORT_TASK, "--episodes", "2", "--max-steps", "2", "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert f"seeds {HELD_OUT_SEED}..{HELD_OUT_SEED + 1} (held out" in out
    rc = cli.main(["eval", "expert", "--task", SHORT_TASK, "--episodes", "1", "--max-steps", "2", "--no-progress",
                   "--seed", "0"])
    assert rc == 0
    assert "may be seeds `wamlab collect` recorded" in capsys.readouterr().out


# ----------------------------------------------------------------------------- list, did you mean


def test_list_tasks_policies_and_presets(capsys):
    from wamlab.policy import policy_class, policy_names
    from wamlab.sim.tasks import get_task, task_names

    assert cli.main(["list", "tasks"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for name in task_names():
        (row,) = [line for line in lines if line.split()[:1] == [name]]
        assert int(row.split()[1]) == len(get_task(name).subtasks)
    # the library's policies (other test modules register test doubles of their own)
    shipped = [n for n in policy_names() if policy_class(n).__module__.startswith("wamlab.")]
    assert len(shipped) == 10
    assert cli.main(["list", "policies"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for name in shipped:
        (row,) = [line for line in lines if line.split()[:1] == [name]]
        assert "cpu" in row and len(row.split("  ")[-1].strip()) > 10  # presets and a description
        assert "registered" not in row and "see the module docstring" not in row
    assert cli.main(["list", "presets"]) == 0
    out = capsys.readouterr().out
    assert all(f"{name} (" in out for name in shipped)
    assert cli.main(["list", "presets", "bc"]) == 0
    out = capsys.readouterr().out
    for preset, values in policy_class("bc").config_class.PRESETS.items():
        assert f"  {preset} " in out and all(f"{k}=" in out for k in values)
    assert cli.main(["list", "presets", "bcc"]) == 2
    assert "did you mean 'bc'" in capsys.readouterr().err


def test_unknown_task_and_policy_names_suggest_the_nearest(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["collect", "PushToMak", "--episodes", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'PushToMark'?" in err and "wamlab list tasks" in err and not out.exists()
    assert cli.main(["eval", "expert", "--task", "pick", "--episodes", "1"]) == 2
    assert "did you mean 'Pick'" in capsys.readouterr().err
    assert cli.main(["train", "flomoo", "--data", str(DATA)]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'flomo'?" in err and "wamlab list policies" in err
    assert cli.main(["view", "CloseCabnet", "--record", str(tmp_path / "x.html")]) == 2
    assert "did you mean 'CloseCabinet'?" in capsys.readouterr().err


def test_an_unknown_set_field_is_one_short_line(capsys, tmp_path):
    assert cli.main(["train", "bc", "--data", str(DATA), "--out", str(tmp_path / "r"), "--set", "hiden_dim=3"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and len(err) < 200, err
    assert "did you mean 'hidden_dim'" in err and "policy and train fields" in err
    from wamlab.cli import parse_overrides

    with pytest.raises(ValueError, match=r"none of the 40 train fields is close \(f0, f1, f10, \.\.\.\)$"):
        parse_overrides(["train.zzz=1"], {}, {f"f{i}": 0 for i in range(40)})


# ----------------------------------------------------------------------------- --no-progress


def test_every_long_command_has_no_progress():
    subs = _subparsers()
    for name in ("train", "collect", "eval", "figures", "bench"):
        assert "--no-progress" in subs[name]._option_string_actions, name
    encoders = next(a for a in subs["encoders"]._actions if isinstance(a, argparse._SubParsersAction))
    assert "--no-progress" in encoders.choices["build"]._option_string_actions


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A fresh wamlab cache (sharing the decimated G1 meshes) and a folder for runs."""
    from wamlab.sim.assets import cache_dir

    root = tmp_path_factory.mktemp("wamlab-cache")
    if (cache_dir() / "meshes").is_dir():
        (root / "meshes").symlink_to(cache_dir() / "meshes", target_is_directory=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WAMLAB_CACHE", str(root))
        mp.setenv("WAMLAB_ENCODER_PRESET", "test")
        for var in ("WAMLAB_CACHE_EVENTS", "WAMLAB_FRESH", "WAMLAB_FRESH_SINCE"):
            mp.delenv(var, raising=False)
        yield tmp_path_factory.mktemp("runs")
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tensorboard_run(lab):
    """``wamlab train bc`` for 3 steps with --tensorboard and --no-progress (its stderr too)."""
    out = lab / "bc-tb"
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli.main(["train", "bc", "--data", str(DATA), "--steps", "3", "--out", str(out), "--no-progress",
                       "--tensorboard", *TRAIN_SET])
    assert rc == 0, err.getvalue()
    return out, err.getvalue()


def test_train_no_progress_shows_no_bars(tensorboard_run):
    _, err = tensorboard_run
    assert "it/s" not in err and "train bc" not in err and "\r" not in err, err


# ----------------------------------------------------------------------------- tensorboard


def test_tensorboard_curves_read_back(tensorboard_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, _ = tensorboard_run
    events = list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert {"train/loss", "train/lr", "held_out/loss"} <= set(acc.Tags()["scalars"])
    import json

    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [e.step for e in acc.Scalars("train/loss")] == [r["step"] for r in rows] == [1, 2, 3]
    assert [e.value for e in acc.Scalars("train/loss")] == pytest.approx([r["loss"] for r in rows], rel=1e-6)
    assert [e.value for e in acc.Scalars("held_out/loss")] == pytest.approx([r["val_loss"] for r in rows], rel=1e-6)
    assert all(e.value > 0 for e in acc.Scalars("train/lr"))


def test_tensorboard_missing_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    import sys

    from wamlab.runlog import tensorboard_writer_class
    from wamlab.train import TrainConfig

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import raises ImportError
    with pytest.raises(ValueError, match=r"pip install 'tensorboard"):
        tensorboard_writer_class()
    rc = cli.main(["train", "bc", "--data", str(DATA), "--steps", "1", "--out", str(tmp_path / "r"),
                   "--tensorboard", *TRAIN_SET])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "pip install 'tensorboard" in err
    assert not (tmp_path / "r" / "checkpoints").exists()
    with pytest.raises(ValueError, match="needs an out_dir"):
        TrainConfig(tensorboard=True)


# ----------------------------------------------------------------------------- export


def test_export_lerobot_round_trips_the_weights(tensorboard_run, tmp_path, capsys):
    from wamlab.checkpoint import load_policy
    from wamlab.export import read_lerobot_export
    from wamlab.policy import make_policy

    run, _ = tensorboard_run
    out = tmp_path / "pretrained_model"
    assert cli.main(["export", "lerobot", str(run), str(out)]) == 0
    assert "weights only" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors"]
    import json

    assert json.loads((out / "config.json").read_text())["type"] == "wamlab_bc"
    name, config, weights = read_lerobot_export(out)
    policy, _ = load_policy(run)
    expected = policy.state_dict()
    assert name == "bc" and set(weights) == set(expected)
    assert all(torch.equal(weights[k], expected[k]) for k in expected)
    rebuilt = make_policy(name, config)
    rebuilt.load_state_dict(weights)
    assert rebuilt.config == policy.config.replace(device=rebuilt.config.device)
    assert cli.main(["export", "lerobot", str(run), str(out)]) == 0  # an earlier export is replaced
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    assert cli.main(["export", "lerobot", str(run), str(tmp_path / "busy")]) == 2
    assert "holds other files" in capsys.readouterr().err


# ----------------------------------------------------------------------------- encoders build


def test_encoders_build_calls_the_registry_and_the_error_names_it(monkeypatch, tmp_path, capsys):
    from wamlab.encoders import registry

    calls = []

    def fake_build(name, preset="cpu", **kw):
        calls.append((name, preset, kw.get("progress")))
        return tmp_path / name

    monkeypatch.delenv("WAMLAB_ENCODER_PRESET", raising=False)
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(registry, "build_encoder", fake_build)
    assert cli.main(["encoders", "build", "geometry", "--preset", "test", "--no-progress"]) == 0
    assert calls == [("geometry", "test", False)]
    assert f"geometry (preset test) -> {tmp_path / 'geometry'}" in capsys.readouterr().out
    assert cli.main(["encoders", "build", "all"]) == 0
    assert [c[0] for c in calls[1:]] == list(registry.ENCODERS)
    assert cli.main(["encoders", "build", "geometri"]) == 2
    assert "did you mean 'geometry'?" in capsys.readouterr().err
    assert registry.build_command("semantic", "cpu") == "wamlab encoders build semantic --preset cpu"
    with pytest.raises(registry.EncoderNotTrainedError, match="`wamlab encoders build semantic --preset test`"):
        registry.get_encoder("semantic", "test")


# ----------------------------------------------------------------------------- rerun


def test_eval_rerun_save_records_the_3d_scene(tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "eval.rrd"
    rc = cli.main(["eval", "expert", "--task", SHORT_TASK, "--episodes", "1", "--max-steps", "3", "--no-progress",
                   "--rerun-save", str(rrd)])
    assert rc == 0
    entities: dict[str, set[str]] = {}
    for chunk in RrdReader(str(rrd)).stream():
        entities.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    root = "/episode_000/scene"
    pelvis = entities[f"{root}/bodies/g1_pelvis"]
    assert {"Transform3D:translation", "Transform3D:quaternion"} <= pelvis
    bodies = [e for e, cols in entities.items()
              if e.startswith(f"{root}/bodies/") and "Transform3D:translation" in cols]
    assert len(bodies) > 10
    assert "Pinhole:image_from_camera" in entities[f"{root}/cameras/head"]
    assert {"Scalars:scalars", "SeriesLines:names"} <= entities["/episode_000/action"]
    assert RrdReader(str(rrd)).blueprints()
