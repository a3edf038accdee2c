"""Reliability (issue 21): one run per output folder, bit flips caught, bounded inputs,
deterministic checkpoints, leftovers cleaned, errors that name their culprit.

The slow cases (concurrent CLI runs, kill -9, SIGTERM to viewers) are in
``scripts/reliability_check.py`` (``make kill-check``).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from wamlab import keys
from wamlab.bounds import check_device, check_out_outside, path_errors
from wamlab.cli import main
from wamlab.errors import ConfigError, CorruptFileError, OutputBusyError, WamlabError
from wamlab.lock import LOCK_NAME, OutputLock, holder

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data_samples" / "PutInBowl-robot"

sys.path.insert(0, str(ROOT / "tests" / "data"))
from conftest import write_dataset  # noqa: E402


def _hold_lock_in_subprocess(folder: Path, *, what: str = "holder") -> subprocess.Popen:
    """A separate process that takes the folder's OutputLock and sleeps holding it."""
    code = textwrap.dedent(f"""
        import sys, time
        from wamlab.lock import OutputLock
        lock = OutputLock({str(folder)!r}, command="wamlab {what} (test holder)").acquire()
        print("locked", flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


# ---------------------------------------------------------------------------- the lock


def test_lock_refuses_a_second_holder_naming_pid_and_command(tmp_path):
    proc = _hold_lock_in_subprocess(tmp_path / "out")
    try:
        t0 = time.monotonic()
        with pytest.raises(OutputBusyError) as info:
            OutputLock(tmp_path / "out", what="wamlab collect").acquire()
        assert time.monotonic() - t0 < 2.0  # refused at once, not after a wait
        msg = str(info.value)
        assert f"PID {proc.pid}" in msg and "wamlab holder (test holder)" in msg and "\n" not in msg
        assert isinstance(info.value, WamlabError)
    finally:
        proc.kill()
        proc.wait()


def test_stale_lock_of_a_dead_pid_is_taken_over_and_removed_on_release(tmp_path):
    proc = _hold_lock_in_subprocess(tmp_path / "out")
    proc.kill()  # kill -9: the kernel drops its flock, the record stays
    proc.wait()
    assert holder(tmp_path / "out" / LOCK_NAME)["pid"] == proc.pid
    with OutputLock(tmp_path / "out") as lock:
        assert lock.took_over["pid"] == proc.pid
        assert holder(tmp_path / "out" / LOCK_NAME)["pid"] == os.getpid()
    assert not (tmp_path / "out" / LOCK_NAME).exists()


def test_lock_is_reentrant_in_one_process(tmp_path):
    with OutputLock(tmp_path / "o"), OutputLock(tmp_path / "o"):
        assert (tmp_path / "o" / LOCK_NAME).exists()
    assert not (tmp_path / "o" / LOCK_NAME).exists()


def test_concurrent_collect_refused_while_the_folder_is_locked(tmp_path):
    from wamlab.data.collect import CollectConfig, collect

    out = tmp_path / "ds"
    proc = _hold_lock_in_subprocess(out, what="collect PutInBowl --seed 0")
    try:
        cfg = CollectConfig(task="PutInBowl", episodes=1, seed=100, image_size=16, max_steps=3)
        with pytest.raises(OutputBusyError, match=f"PID {proc.pid}"):
            collect(cfg, out, progress=False)
        assert os.listdir(out) == [LOCK_NAME]  # nothing of the second run was written
    finally:
        proc.kill()
        proc.wait()


def test_concurrent_train_refused_while_the_run_folder_is_locked(tmp_path, capsys):
    out = tmp_path / "run"
    proc = _hold_lock_in_subprocess(out, what="train bc")
    try:
        rc = main(["train", "bc", "--data", str(SAMPLE), "--steps", "1", "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and f"PID {proc.pid}" in err and "wamlab train bc (test holder)" in err
        assert not (out / "checkpoints").exists() and not (out / "metrics.jsonl").exists()
    finally:
        proc.kill()
        proc.wait()


def test_train_api_locks_its_out_dir(tmp_path):
    from wamlab.train import TrainConfig, train

    proc = _hold_lock_in_subprocess(tmp_path / "run")
    try:
        with pytest.raises(OutputBusyError):
            train(_TinyPolicy.make(), _tiny_data(), TrainConfig(steps=1, batch_size=2, out_dir=str(tmp_path / "run"),
                                                                progress=False))
    finally:
        proc.kill()
        proc.wait()


def test_eval_out_file_and_figures_folder_are_locked(tmp_path, capsys):
    from wamlab import figures

    proc = _hold_lock_in_subprocess(tmp_path / "figs")
    try:
        with pytest.raises(OutputBusyError):
            (tmp_path / "nb").mkdir()
            figures.run(notebooks_dir=tmp_path / "nb", figures_dir=tmp_path / "figs")
    finally:
        proc.kill()
        proc.wait()
    from wamlab.lock import lock_path_for

    lock_file = lock_path_for(tmp_path / "res.json", is_file=True)
    code = (f"from wamlab.lock import OutputLock\nimport time\n"
            f"OutputLock({str(tmp_path / 'res.json')!r}, is_file=True).acquire()\nprint('locked', flush=True)\n"
            "time.sleep(60)")
    holder_proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder_proc.stdout.readline().strip() == "locked"
        assert lock_file.exists()
        rc = main(["eval", "expert", "--task", "Pick", "--episodes", "1", "--max-steps", "2",
                   "--out", str(tmp_path / "res.json"), "--no-progress"])
        assert rc == 2 and f"PID {holder_proc.pid}" in capsys.readouterr().err
        assert not (tmp_path / "res.json").exists()
    finally:
        holder_proc.kill()
        holder_proc.wait()


# ---------------------------------------------------------------------------- bit flips


def _flip_bit_in_column(path: Path, column: str, row_group: int = 0) -> None:
    """Flip one bit in the middle of ``column``'s data in ``row_group`` of a parquet file."""
    md = pq.ParquetFile(path).metadata
    names = [md.schema.column(i).path for i in range(md.num_columns)]
    index = next(i for i, n in enumerate(names) if n == column or n.startswith(column + ".list"))
    cc = md.row_group(row_group).column(index)
    offset = cc.data_page_offset + cc.total_compressed_size // 2 + 8
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def test_bit_flip_in_a_numeric_column_is_a_dataset_file_error(tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.errors import DatasetFileError

    write_dataset(tmp_path / "ds", lengths=(40, 40, 40))
    WamDataset(tmp_path / "ds").check()
    data = tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet"
    _flip_bit_in_column(data, keys.ACTION, row_group=1)
    with pytest.raises(DatasetFileError) as info:
        WamDataset(tmp_path / "ds").check()
    e = info.value
    assert e.file == str(data) and e.episode == 1 and e.feature == keys.ACTION
    ds = WamDataset(tmp_path / "ds")
    ds.episode(0, [keys.ACTION])  # other episodes still read
    with pytest.raises(DatasetFileError) as info:
        ds.episode(1, [keys.ACTION])
    assert info.value.episode == 1 and info.value.feature == keys.ACTION


def test_bit_flip_in_a_column_no_feature_reads_is_caught_by_check(tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.errors import DatasetFileError

    write_dataset(tmp_path / "ds", lengths=(30, 30))
    data = tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet"
    _flip_bit_in_column(data, "observation.extra64", row_group=0)
    ds = WamDataset(tmp_path / "ds")
    ds.episode(0, [keys.ACTION])  # training that reads other columns never sees it ...
    with pytest.raises(DatasetFileError) as info:  # ... check() does
        ds.check()
    assert info.value.feature == "observation.extra64" and info.value.episode == 0


def test_written_parquet_files_carry_page_checksums(tmp_path):
    write_dataset(tmp_path / "ds", lengths=(4,))
    for p in (tmp_path / "ds").rglob("*.parquet"):
        pq.ParquetFile(p, page_checksum_verification=True).read()


# ---------------------------------------------------------------------------- bounds


def test_device_strings_are_validated():
    assert check_device("cpu") == "cpu" and check_device(None) is None and check_device("auto") == "auto"
    for bad in ("bogus", "cuda:x", "", "tpu"):
        with pytest.raises(ConfigError, match="--device"):
            check_device(bad)
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    with pytest.raises(ConfigError, match="cuda:7" if n == 0 else "CUDA device"):
        check_device(f"cuda:{max(n, 7)}")


def test_cli_device_errors_are_one_line_config_errors(capsys):
    rc = main(["eval", "expert", "--task", "Pick", "--episodes", "1", "--device", "cuda:7"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--device 'cuda:7'" in err and "unexpected" not in err and "\n" not in err
    rc = main(["train", "bc", "--data", str(SAMPLE), "--out", "/tmp/nowhere", "--set", "device=cuda:7"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "cuda:7" in err and "unexpected" not in err


def test_workers_capped_at_the_cores_with_a_note(capsys):
    from wamlab.bounds import cpu_cores
    from wamlab.data.collect import cap_workers

    notes = []
    assert cap_workers(1000, 50, log=notes.append) == min(50, cpu_cores())
    assert len(notes) == 1 and "--workers 1000 lowered" in notes[0]
    assert cap_workers(1, 50, log=notes.append) == 1 and len(notes) == 1


def test_chunk_size_bounded_by_episode_lengths(tmp_path, capsys):
    rc = main(["train", "bc", "--data", str(SAMPLE), "--steps", "1", "--out", str(tmp_path / "r"),
               "--set", "chunk_size=100000"])
    err = capsys.readouterr().err
    assert rc == 2 and "chunk_size=100000" in err and "longest episode" in err
    assert not (tmp_path / "r").exists()  # an empty run folder is not left behind


def test_out_inside_data_refused(tmp_path):
    with pytest.raises(ConfigError, match="inside --data"):
        check_out_outside(SAMPLE / "runs", {"--data": SAMPLE})
    with pytest.raises(ConfigError, match="is --data"):
        check_out_outside(SAMPLE, {"--data": SAMPLE})
    check_out_outside(tmp_path / "run", {"--data": SAMPLE})


def test_train_out_equal_to_data_refused(capsys):
    rc = main(["train", "bc", "--data", str(SAMPLE), "--steps", "1", "--out", str(SAMPLE)])
    assert rc == 2 and "--data" in capsys.readouterr().err
    assert not (SAMPLE / "checkpoints").exists() and not (SAMPLE / LOCK_NAME).exists()


def test_file_given_as_data_is_named_as_a_file(capsys):
    rc = main(["train", "bc", "--data", str(SAMPLE / "meta" / "info.json"), "--out", "/tmp/x"])
    err = capsys.readouterr().err
    assert rc == 2 and "is a file, not a dataset folder" in err


def test_os_errors_on_paths_are_wrapped(tmp_path, capsys):
    long_name = tmp_path / ("x" * 300)
    with pytest.raises(ConfigError, match="too long"):
        with path_errors("--out"):
            long_name.mkdir()
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        with path_errors("--out"):
            (tmp_path / "f").mkdir()
    rc = main(["collect", "Pick", "--episodes", "1", "--out", str(long_name)])
    err = capsys.readouterr().err
    assert rc == 2 and "too long" in err and "Errno" not in err and len(err) < 400


def test_view_max_steps_must_be_positive(capsys):
    rc = main(["view", "Pick", "--max-steps", "-1", "--record", "/tmp/x.html"])
    err = capsys.readouterr().err
    assert rc == 2 and "--max-steps -1: must be >= 1" in err


def test_eval_exits_nonzero_when_every_episode_errored(monkeypatch, capsys):
    from wamlab import evaluate as ev

    real = ev.evaluate

    def all_failing(*a, **kw):
        res = real(*a, **kw)
        for e in res.episodes:
            e.error = "the policy produced a non-finite action at step 0"
        return res

    monkeypatch.setattr(ev, "evaluate", all_failing)
    rc = main(["eval", "expert", "--task", "Pick", "--episodes", "1", "--max-steps", "2", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "every episode (1) ended with an error" in err


# ---------------------------------------------------------------------------- checkpoints


class _TinyPolicy:
    @staticmethod
    def make():
        from wamlab.policy import make_policy

        torch.manual_seed(0)
        return make_policy("bc", chunk_size=4, n_action_steps=2, action_dim=3, state_dim=5, image_size=16,
                           vision_width=4, vision_out_dim=8, num_keypoints=4, state_hidden=8, hidden_dim=16,
                           device="cpu")


def _tiny_data(n: int = 8):
    g = torch.Generator().manual_seed(0)
    return [{keys.OBS_STATE: torch.randn(5, generator=g), keys.image_key("head"): torch.rand(3, 16, 16, generator=g),
             keys.ACTION: torch.randn(4, 3, generator=g), keys.pad_key(keys.ACTION): torch.zeros(4, dtype=torch.bool),
             keys.TASK: "t"} for _ in range(n)]


def test_checkpoint_weights_file_is_byte_reproducible_and_keeps_no_paths(tmp_path):
    from wamlab.checkpoint import load_checkpoint
    from wamlab.train import TrainConfig, train

    digests = []
    for run in ("a", "b"):
        cfg = TrainConfig(steps=2, batch_size=2, out_dir=str(tmp_path / run), progress=False, seed=0)
        res = train(_TinyPolicy.make(), _tiny_data(), cfg)
        blob = (res.checkpoint / "model.safetensors").read_bytes()
        assert str(tmp_path).encode() not in blob and b"samples_per_s" not in blob
        digests.append(hashlib.sha256(blob).hexdigest())
        extra = json.loads((res.checkpoint / "extra.json").read_text())
        assert list(extra) == sorted(extra)
        _, config, extra2 = load_checkpoint(res.checkpoint)
        assert config["train"]["out_dir"] == str(tmp_path / run) and extra2 == extra
    assert digests[0] == digests[1]


def test_single_file_checkpoint_metadata_sorted(tmp_path):
    from wamlab.checkpoint import load_checkpoint, save_checkpoint

    blobs = set()
    for i in range(4):
        p = save_checkpoint(tmp_path / f"m{i}.safetensors", {"w": torch.ones(2)}, {"b": 1, "a": 2}, {"z": 0, "y": 1})
        blobs.add(p.read_bytes())
        assert load_checkpoint(p)[1:] == ({"b": 1, "a": 2}, {"z": 0, "y": 1})
    assert len(blobs) == 1


def test_checkpoints_with_header_metadata_still_load(tmp_path):
    """A checkpoint folder in the earlier layout (config and extra also in the header)."""
    from safetensors.torch import save

    from wamlab.checkpoint import load_checkpoint

    ck = tmp_path / "old"
    ck.mkdir()
    (ck / "model.safetensors").write_bytes(save({"w": torch.ones(2)}, metadata={
        "wamlab.config": json.dumps({"k": 1}), "wamlab.extra": json.dumps({"step": 3})}))
    (ck / "config.json").write_text(json.dumps({"k": 1}))
    (ck / "extra.json").write_text(json.dumps({"step": 3}))
    w, config, extra = load_checkpoint(ck)
    assert torch.equal(w["w"], torch.ones(2)) and config == {"k": 1} and extra == {"step": 3}
    assert load_checkpoint(ck / "model.safetensors")[1] == {"k": 1}


def test_leftover_checkpoint_tmpdir_removed_on_next_run(tmp_path):
    from wamlab.train import TrainConfig, train

    ck = tmp_path / "run" / "checkpoints"
    (ck / ".step_00000002.0123abcd.tmpdir").mkdir(parents=True)
    (ck / ".step_00000002.0123abcd.tmpdir" / "model.safetensors").write_bytes(b"half")
    train(_TinyPolicy.make(), _tiny_data(), TrainConfig(steps=2, batch_size=2, out_dir=str(tmp_path / "run"),
                                                        progress=False))
    assert not [p for p in ck.iterdir() if p.name.startswith(".")]
    assert not (tmp_path / "run" / LOCK_NAME).exists()


def test_unknown_field_in_config_json_names_the_file(tmp_path):
    from wamlab.train import TrainConfig, load_policy, train

    res = train(_TinyPolicy.make(), _tiny_data(), TrainConfig(steps=1, batch_size=2, out_dir=str(tmp_path / "r"),
                                                              progress=False))
    cfg_path = res.checkpoint / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["policy"]["config"]["no_such_field"] = 1
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(CorruptFileError, match="config.json") as info:
        load_policy(res.checkpoint)
    assert "no_such_field" in str(info.value)


def test_inf_loss_names_the_dataset(tmp_path):
    from wamlab.errors import TrainingError
    from wamlab.train import TrainConfig, train

    class Rooted(list):
        root = Path("/data/broken-dataset")

    data = Rooted(_tiny_data())
    for sample in data:
        sample[keys.ACTION] = torch.full((4, 3), 3e38)  # finite, but its square is not
    with pytest.raises(TrainingError, match="/data/broken-dataset"):
        train(_TinyPolicy.make(), data, TrainConfig(steps=4, batch_size=8, progress=False))


def test_nan_in_stats_json_names_the_file(tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.errors import StatsError

    write_dataset(tmp_path / "ds", lengths=(4, 4))
    stats_path = tmp_path / "ds" / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    stats[keys.ACTION]["mean"][0] = None  # NaN is stored as null
    stats_path.write_text(json.dumps(stats))
    with pytest.raises(StatsError) as info:
        WamDataset(tmp_path / "ds")
    assert info.value.file == str(stats_path) and info.value.feature == keys.ACTION


def test_out_of_range_names_the_dataset(tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.errors import OutOfRangeError

    write_dataset(tmp_path / "ds", lengths=(4,))
    with pytest.raises(OutOfRangeError, match=str(tmp_path / "ds")):
        WamDataset(tmp_path / "ds").episode(5)


def test_resume_advice_never_says_delete(tmp_path):
    src = (ROOT / "wamlab" / "data" / "collect.py").read_text()
    assert "delete {root}" not in src and "delete the" not in src.lower()


def test_stats_of_the_shipped_samples_pass_the_finiteness_check():
    from wamlab.data import WamDataset
    from wamlab.data.samples import SAMPLES, sample_path

    for name in SAMPLES:
        WamDataset(sample_path(name))
