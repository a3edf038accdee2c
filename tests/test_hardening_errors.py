"""Hardening: one error hierarchy, and a CLI that prints it as one line (issue 12, item 1).

Also fuzzes the CLI arguments (item 5): whatever the arguments, ``wamlab --debug ...``
either succeeds, stops with argparse's usage error (exit 2), or raises a WamlabError.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wamlab import cli, errors
from wamlab.checkpoint import load_checkpoint
from wamlab.data import errors as data_errors
from wamlab.io import CheckpointNotFoundError, CorruptFileError, load_json

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data_samples" / "PutInBowl-robot"


# ---------------------------------------------------------------------------- hierarchy


@pytest.mark.parametrize("cls, builtin", [
    (errors.DatasetError, ValueError),
    (errors.CheckpointError, ValueError),
    (errors.CheckpointNotFoundError, FileNotFoundError),
    (errors.CorruptFileError, ValueError),
    (errors.ConfigError, ValueError),
    (errors.SimError, ValueError),
    (errors.SimStateError, RuntimeError),
    (errors.PolicyInputError, ValueError),
    (errors.MissingKeyError, KeyError),
    (errors.ViewerError, RuntimeError),
    (data_errors.DatasetFileNotFoundError, FileNotFoundError),
    (data_errors.OutOfRangeError, IndexError),
    (data_errors.MissingStatsError, KeyError),
])
def test_every_error_is_a_wamlab_error_and_its_old_builtin(cls, builtin):
    assert issubclass(cls, errors.WamlabError) and issubclass(cls, builtin)


def test_one_dataset_error_class_and_messages_read_as_text():
    assert data_errors.DatasetError is errors.DatasetError
    assert CheckpointNotFoundError is errors.CheckpointNotFoundError
    e = errors.MissingKeyError("bc: batch has no key 'action'")
    assert str(e) == "bc: batch has no key 'action'"  # no KeyError quotes
    d = data_errors.FeatureError("NaN", file="/d/x.parquet", episode=3, feature="action", frame=7)
    assert str(d) == "/d/x.parquet: episode 3: feature 'action': frame 7: NaN"
    import pickle

    back = pickle.loads(pickle.dumps(d))
    assert type(back) is data_errors.FeatureError and str(back) == str(d)


def test_io_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointNotFoundError, match="nope"):
        load_checkpoint(tmp_path / "nope")
    (tmp_path / "bad.json").write_text('{"a": ')
    with pytest.raises(CorruptFileError, match="bad.json"):
        load_json(tmp_path / "bad.json")
    (tmp_path / "big.json").write_text("1" * 10000)  # int too long for Python's str -> int limit
    with pytest.raises(CorruptFileError, match="big.json"):
        load_json(tmp_path / "big.json")
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(CorruptFileError, match="deep.json"):
        load_json(tmp_path / "deep.json")
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "model.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage")
    (ck / "config.json").write_text("{}")
    with pytest.raises(CorruptFileError, match="model.safetensors"):
        load_checkpoint(ck)


# ---------------------------------------------------------------------------- CLI: one line, exit 2


def _one_line_error(capsys, argv, *must):
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"wamlab {argv[0]}: error: "), err
    for m in must:
        assert m in lines[0], lines[0]
    return lines[0]


def test_cli_errors_are_one_line_naming_what_is_wrong(tmp_path, capsys):
    missing = str(tmp_path / "missing")
    _one_line_error(capsys, ["train", "bc", "--data", missing], missing)
    _one_line_error(capsys, ["train", "nosuchpolicy", "--data", str(SAMPLE)], "nosuchpolicy")
    _one_line_error(capsys, ["train", "bc", "--data", str(SAMPLE), "--set", "hidden_dimm=3"], "hidden_dimm")
    _one_line_error(capsys, ["train", "bc", "--data", str(SAMPLE), "--steps", "0"], "steps")
    _one_line_error(capsys, ["eval", missing, "--task", "PutInBowl", "--episodes", "1"], missing)
    _one_line_error(capsys, ["eval", "expert", "--task", "NoSuchTask", "--episodes", "1"], "NoSuchTask")
    _one_line_error(capsys, ["collect", "NoSuchTask", "--episodes", "1", "--out", missing], "NoSuchTask")
    _one_line_error(capsys, ["collect", "PutInBowl", "--episodes", "0", "--out", missing], "episodes")
    _one_line_error(capsys, ["view-episode", missing], missing)
    _one_line_error(capsys, ["view-episode", str(SAMPLE), "--episode", "7"], "--episode 7")
    _one_line_error(capsys, ["figures", "--notebooks", missing, "--out", str(tmp_path / "f")], missing)
    _one_line_error(capsys, ["figures", "--notebooks", str(tmp_path), "--jobs", "0"], "--jobs")


def test_collect_refuses_a_foreign_output_folder(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("do not touch")
    _one_line_error(capsys, ["collect", "PutInBowl", "--episodes", "1", "--out", str(mine)], "thesis.tex")
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]
    foreign = tmp_path / "foreign"
    import shutil

    shutil.copytree(SAMPLE, foreign)
    (foreign / "meta" / "collection.json").unlink()  # a LeRobot dataset wamlab did not collect
    _one_line_error(capsys, ["collect", "PutInBowl", "--episodes", "1", "--out", str(foreign)],
                    "did not collect")


def test_debug_shows_the_traceback_before_or_after_the_subcommand(tmp_path):
    for argv in (["--debug", "train", "bc", "--data", str(tmp_path / "x")],
                 ["train", "bc", "--data", str(tmp_path / "x"), "--debug"]):
        with pytest.raises(errors.DatasetError, match="dataset folder not found"):
            cli.main(argv)


def test_cli_error_from_a_subprocess_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "wamlab.cli", "view-episode", str(tmp_path / "nope")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr


# ---------------------------------------------------------------------------- CLI fuzzing

_text = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
_bad_int = st.integers(-10**6, 0)


def _paths(tmp: Path):
    garbage = tmp / "garbage"
    if not garbage.exists():
        (garbage / "meta").mkdir(parents=True)
        (garbage / "meta" / "info.json").write_text('{"codebase_version": "v3.0", "fps": -1}')
        (tmp / "afile.txt").write_text("x")
        (tmp / "empty").mkdir()
    return st.sampled_from([str(tmp / "missing"), str(garbage), str(tmp / "afile.txt"),
                            str(tmp / "empty")])


def _argv(tmp: Path):
    paths = _paths(tmp)
    task = st.one_of(st.sampled_from(["PutInBowl", "move_pick", "NoSuchTask"]), _text)
    train = st.tuples(st.just("train"), st.sampled_from(["bc", "act", "nosuch"]), st.just("--data"),
                      st.one_of(paths, st.just(str(SAMPLE)))).flatmap(
        lambda t: st.tuples(st.just(list(t)), st.one_of(
            st.tuples(st.just("--steps"), _bad_int.map(str)),
            st.tuples(st.just("--set"), st.sampled_from(["lr=-1", "batch_size=0", "nofield=1", "seed=x",
                                                         "policy.chunk_size=0", "train.steps=-3", "x"])),
        ).map(list)).map(lambda ab: ab[0] + ab[1]))
    collect = st.tuples(st.just("collect"), task, st.just("--episodes"), _bad_int.map(str), st.just("--out"),
                        paths, st.sampled_from([[], ["--image-size", "3"], ["--randomize", "nope"]])
                        ).map(lambda t: [*t[:6], *t[6]])
    collect2 = st.tuples(st.just("collect"), task, st.just("--episodes"), st.just("1"), st.just("--out"),
                         paths, st.sampled_from([["--image-size", "3"], ["--randomize", "nope"],
                                                 ["--max-steps", "0"], ["--track-grid", "0", "--tracks"]])
                         ).map(lambda t: [*t[:6], *t[6]])
    ev = st.tuples(st.just("eval"), st.one_of(paths, st.just("expert")), st.just("--task"), task,
                   st.just("--episodes"), _bad_int.map(str)).map(list)
    ev2 = st.tuples(st.just("eval"), paths, st.just("--task"), st.just("PutInBowl"),
                    st.just("--episodes"), st.just("1")).map(list)
    view_ep = st.tuples(st.just("view-episode"), st.one_of(paths, st.just(str(SAMPLE))), st.just("--episode"),
                        st.one_of(st.integers(-10**9, -1), st.integers(2, 10**12)).map(str),
                        st.just("--save"), st.just(str(tmp / "x.rrd"))).map(list)
    figs = st.tuples(st.just("figures"), st.just("--notebooks"), paths, st.just("--out"),
                     st.just(str(tmp / "figs")), st.sampled_from([["--jobs", "0"], ["--only", "zz"], []])
                     ).map(lambda t: [*t[:5], *t[5]])
    view = st.tuples(st.just("view"), task, st.just("--episodes"), _bad_int.map(str)).map(list)
    names = set(cli.build_parser()._subparsers._group_actions[0].choices)  # noqa: SLF001
    junk = st.lists(_text, min_size=1, max_size=5).filter(lambda a: a[0] not in names and not a[0].startswith("-"))
    return st.one_of(train, collect, collect2, ev, ev2, view_ep, figs, view, junk)


_TMP = None


def _tmp() -> Path:
    global _TMP
    if _TMP is None:
        import atexit
        import shutil
        import tempfile

        _TMP = Path(tempfile.mkdtemp(prefix="wamlab_cli_fuzz_"))
        atexit.register(shutil.rmtree, _TMP, True)
    return _TMP


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_cli_arguments_give_a_result_or_a_wamlab_error(data, capsys):
    argv = data.draw(_argv(_tmp()))
    try:
        rc = cli.main(["--debug", *argv])
    except SystemExit as exc:  # argparse: usage error (2) or --help (0)
        assert exc.code in (0, 2), argv
    except errors.WamlabError:
        pass
    else:
        assert rc in (0, 1), argv
    capsys.readouterr()
