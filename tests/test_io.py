"""Tests for wamlab.io (atomic writes, JSON) and the checkpoint file format of wamlab.checkpoint."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import pytest
import torch

from wamlab.checkpoint import load_checkpoint, save_checkpoint
from wamlab.io import (
    CheckpointNotFoundError,
    CorruptFileError,
    atomic_write,
    load_json,
    save_json,
)


def _listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def _state() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    w = torch.randn(4, 3, generator=g)
    return {
        "w": w,
        "tied": w,  # shares storage with "w"
        "view": torch.randn(6, 6, generator=g)[:, 1],  # non-contiguous
        "half": torch.randn(5, generator=g).to(torch.bfloat16),
        "ids": torch.arange(7, dtype=torch.int64),
        "flags": torch.tensor([True, False]),
        "empty": torch.zeros(0, 3),
        "scalar": torch.tensor(2.5, dtype=torch.float64),
    }


def _assert_state_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k


# ---------------------------------------------------------------- atomic_write


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    target = tmp_path / "sub" / "f.bin"
    with atomic_write(target) as f:
        f.write(b"one")
    with atomic_write(target) as f:
        f.write(b"two")
    assert target.read_bytes() == b"two"
    with atomic_write(tmp_path / "t.txt", "w") as f:
        f.write("héllo\n")
    assert (tmp_path / "t.txt").read_text(encoding="utf-8") == "héllo\n"
    assert _listing(tmp_path / "sub") == ["f.bin"]


def test_exception_mid_write_keeps_old_file(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"), atomic_write(target) as f:
        f.write(b"partial new content")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert _listing(tmp_path) == ["f.bin"]
    # and with no existing file, nothing is created
    with pytest.raises(KeyboardInterrupt), atomic_write(tmp_path / "new.bin") as f:
        f.write(b"x")
        raise KeyboardInterrupt
    assert _listing(tmp_path) == ["f.bin"]


def test_atomic_write_validates(tmp_path):
    with pytest.raises(ValueError, match="mode"), atomic_write(tmp_path / "f", "ab"):
        pass
    with pytest.raises(IsADirectoryError), atomic_write(tmp_path, "wb"):
        pass


# ---------------------------------------------------------------- JSON


@dataclasses.dataclass
class _Cfg:
    width: int = 8
    name: str = "cpu"


def test_json_round_trip_and_conversions(tmp_path):
    path = tmp_path / "a.json"
    save_json(path, {"a": [1, 2.5, None], "b": {"c": "d"}})
    assert load_json(path) == {"a": [1, 2.5, None], "b": {"c": "d"}}
    save_json(path, {"cfg": _Cfg(), "p": Path("x/y"), "t": torch.tensor([1.0, 2.0]), "s": {3, 1}})
    assert load_json(path) == {
        "cfg": {"width": 8, "name": "cpu"},
        "p": "x/y",
        "t": [1.0, 2.0],
        "s": [1, 3],
    }


def test_json_unserialisable_leaves_old_file(tmp_path):
    path = tmp_path / "a.json"
    save_json(path, {"ok": 1})
    with pytest.raises(ValueError, match="JSON"):
        save_json(path, {"bad": object()})
    with pytest.raises(ValueError, match="JSON"):
        save_json(path, {"nan": float("nan")})
    assert load_json(path) == {"ok": 1}
    assert _listing(tmp_path) == ["a.json"]
    save_json(path, {"nan": float("inf")}, allow_nan=True)
    assert load_json(path) == {"nan": float("inf")}


def test_json_errors_name_the_path(tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_json(missing)
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": 1', encoding="utf-8")
    with pytest.raises(CorruptFileError, match="bad.json") as info:
        load_json(bad)
    assert isinstance(info.value, ValueError)


# ---------------------------------------------------------------- checkpoints


def test_checkpoint_directory_round_trip_exact(tmp_path):
    ckpt = tmp_path / "run" / "ckpt"
    state = _state()
    config = {"preset": "cpu", "width": 32, "layers": [1, 2]}
    extra = {"step": 10, "stats": {"mean": [0.0, 1.0]}}
    opt = io.BytesIO()
    torch.save({"lr": 1e-3}, opt)
    out = save_checkpoint(ckpt, state, config, extra, extra_files={"optimizer.pt": opt.getvalue()})
    assert out == ckpt
    assert _listing(ckpt) == ["config.json", "extra.json", "model.safetensors", "optimizer.pt"]
    assert json.loads((ckpt / "config.json").read_text()) == config
    loaded, cfg, ext = load_checkpoint(ckpt)
    _assert_state_equal(loaded, {k: v.contiguous() for k, v in state.items()})
    assert cfg == config and ext == extra
    assert torch.load(ckpt / "optimizer.pt") == {"lr": 1e-3}
    # model.safetensors given alone: its config and extra come from the JSON files beside it
    loaded2, cfg2, ext2 = load_checkpoint(ckpt / "model.safetensors")
    _assert_state_equal(loaded2, loaded)
    assert cfg2 == config and ext2 == extra


def test_checkpoint_single_file_round_trip_and_no_extra(tmp_path):
    path = tmp_path / "m.safetensors"
    state = {"a": torch.randn(3, 2)}
    save_checkpoint(path, state, {"k": 1})
    loaded, cfg, ext = load_checkpoint(path)
    _assert_state_equal(loaded, state)
    assert cfg == {"k": 1} and ext == {}
    assert _listing(tmp_path) == ["m.safetensors"]


def test_checkpoint_directory_replacement(tmp_path):
    ckpt = tmp_path / "ckpt"
    save_checkpoint(
        ckpt, {"a": torch.zeros(2)}, {"v": 1}, {"step": 1}, extra_files={"optimizer.pt": b"old"}
    )
    save_checkpoint(ckpt, {"a": torch.ones(2)}, {"v": 2})
    state, cfg, extra = load_checkpoint(ckpt)
    assert torch.equal(state["a"], torch.ones(2)) and cfg == {"v": 2} and extra == {}
    assert _listing(ckpt) == ["config.json", "model.safetensors"]  # stale files gone
    assert _listing(tmp_path) == ["ckpt"]  # no temp / old dirs left behind


def test_failed_checkpoint_keeps_old_one(tmp_path):
    ckpt = tmp_path / "ckpt"
    save_checkpoint(ckpt, {"a": torch.zeros(2)}, {"v": 1})
    with pytest.raises(ValueError, match="config"):
        save_checkpoint(ckpt, {"a": torch.ones(2)}, {"v": object()})
    with pytest.raises(ValueError, match="state_dict"):
        save_checkpoint(ckpt, {"a": [1, 2]}, {"v": 2})
    with pytest.raises(ValueError, match="extra_files"):
        save_checkpoint(ckpt, {"a": torch.ones(2)}, {"v": 2}, extra_files={"../x": b""})
    state, cfg, _ = load_checkpoint(ckpt)
    assert torch.equal(state["a"], torch.zeros(2)) and cfg == {"v": 1}
    assert _listing(tmp_path) == ["ckpt"]


def test_refuses_to_replace_unrelated_directory(tmp_path):
    folder = tmp_path / "runs"
    folder.mkdir()
    (folder / "precious.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="runs"):
        save_checkpoint(folder, {"a": torch.zeros(1)}, {})
    assert (folder / "precious.txt").read_text() == "keep"


def test_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        load_checkpoint(tmp_path / "nope")
    ckpt = tmp_path / "ckpt"
    save_checkpoint(ckpt, {"a": torch.zeros(2)}, {"v": 1})
    (ckpt / "config.json").unlink()
    with pytest.raises(CheckpointNotFoundError, match="config.json"):
        load_checkpoint(ckpt)

    save_checkpoint(ckpt, {"a": torch.zeros(64)}, {"v": 1})
    model = ckpt / "model.safetensors"
    model.write_bytes(model.read_bytes()[:-16])  # truncated
    with pytest.raises(CorruptFileError, match="model.safetensors") as info:
        load_checkpoint(ckpt)
    assert isinstance(info.value, ValueError)
    model.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="model.safetensors"):
        load_checkpoint(ckpt)

    save_checkpoint(ckpt, {"a": torch.zeros(2)}, {"v": 1})
    (ckpt / "config.json").write_text("{not json")
    with pytest.raises(CorruptFileError, match="config.json"):
        load_checkpoint(ckpt)
