"""Hardening, issue 12 item 3: safe loading.

Checkpoints are safetensors + JSON, the one ``torch.load`` passes ``weights_only=True``
(a malicious pickle in a training checkpoint is refused, not run), configs are data and
never evaluated code, and a dataset from elsewhere cannot make wamlab read or write
outside its folder.
"""

from __future__ import annotations

import ast
import json
import pickle
import shutil
from pathlib import Path

import pytest
import torch

from wamlab.errors import CheckpointError, ConfigError, CorruptFileError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data_samples" / "PutInBowl-robot"


def _sources() -> list[Path]:
    return sorted(p for p in (ROOT / "wamlab").rglob("*.py"))


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name):  # a bare call: eval(...), exec(...)
                yield node, "", f.id
            elif isinstance(f, ast.Attribute):  # module.function(...) (owner None: obj.attr.f())
                yield node, f.value.id if isinstance(f.value, ast.Name) else None, f.attr


def test_no_unsafe_deserialisation_or_code_evaluation_in_the_library():
    """Every torch.load has weights_only=True; no pickle/marshal/shelve loads, eval/exec,
    yaml.load, numpy pickles; checked on the syntax tree of every module (models included)."""
    problems = []
    for path in _sources():
        rel = path.relative_to(ROOT)
        tree = ast.parse(path.read_text(), filename=str(rel))
        for node, owner, name in _calls(tree):
            where = f"{rel}:{node.lineno}"
            kw = {k.arg: k.value for k in node.keywords}
            if owner == "torch" and name == "load":
                v = kw.get("weights_only")
                if not (isinstance(v, ast.Constant) and v.value is True):
                    problems.append(f"{where}: torch.load without weights_only=True")
            if owner in ("pickle", "marshal", "shelve", "dill", "cloudpickle", "joblib") and name in (
                    "load", "loads", "open", "Unpickler"):
                problems.append(f"{where}: {owner}.{name}")
            if owner == "" and name in ("eval", "exec", "compile", "__import__"):
                problems.append(f"{where}: {name}()")
            if owner == "yaml" and name in ("load", "unsafe_load", "full_load"):
                problems.append(f"{where}: yaml.{name} (use yaml.safe_load)")
            if owner == "np" and name == "load":
                v = kw.get("allow_pickle")
                if v is not None and not (isinstance(v, ast.Constant) and v.value is False):
                    problems.append(f"{where}: np.load(allow_pickle=...)")
            if owner == "pd" and name == "read_pickle":
                problems.append(f"{where}: pd.read_pickle")
    assert not problems, "\n".join(problems)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch /tmp/wamlab_hardening_pwned",))


def _train_tiny(out: Path):
    from wamlab.policy import make_policy
    from wamlab.train import TrainConfig, train

    torch.manual_seed(0)
    policy = make_policy("bc", chunk_size=2, n_action_steps=1, action_dim=2, state_dim=3, cameras=(),
                         hidden_dim=8, state_hidden=8, device="cpu")
    data = [{"observation.state": torch.randn(3), "action": torch.randn(2, 2)} for _ in range(8)]
    train(policy, data, TrainConfig(steps=2, batch_size=4, out_dir=str(out), progress=False, save_every=1))
    return policy, data


def test_a_malicious_training_state_is_refused_not_run(tmp_path):
    from wamlab.train import TrainConfig, latest_checkpoint, train

    flag = Path("/tmp/wamlab_hardening_pwned")
    flag.unlink(missing_ok=True)
    policy, data = _train_tiny(tmp_path / "run")
    ckpt = latest_checkpoint(tmp_path / "run")
    state_file = ckpt / "training_state.pt"
    state_file.write_bytes(pickle.dumps({"optimizer": _Evil(), "step": 2}))  # what torch.load would run
    with pytest.raises(CorruptFileError, match="training_state.pt"):
        train(policy, data, TrainConfig(steps=4, batch_size=4, out_dir=str(tmp_path / "run"), progress=False))
    assert not flag.exists(), "the pickle in training_state.pt was executed"
    state_file.write_bytes(b"\x80\x04not a pickle at all")
    with pytest.raises(CorruptFileError, match="training_state.pt"):
        train(policy, data, TrainConfig(steps=4, batch_size=4, out_dir=str(tmp_path / "run"), progress=False))


def test_checkpoint_configs_are_data(tmp_path):
    from wamlab.train import latest_checkpoint, load_policy

    _train_tiny(tmp_path / "run")
    ckpt = latest_checkpoint(tmp_path / "run")
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["policy"]["config"]["hidden_dim"] = "__import__('os').system('touch /tmp/wamlab_hardening_pwned')"
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match="hidden_dim"):
        load_policy(ckpt)
    assert not Path("/tmp/wamlab_hardening_pwned").exists()
    cfg["policy"] = ["not", "a", "record"]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError):
        load_policy(ckpt)
    (ckpt / "model.safetensors").write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(CorruptFileError, match="model.safetensors"):
        load_policy(ckpt)


def test_train_overrides_are_data_not_code(tmp_path, capsys):
    from wamlab import cli

    rc = cli.main(["train", "bc", "--data", str(SAMPLE), "--out", str(tmp_path / "r"), "--set",
                   "hidden_dim=__import__('os').getpid()"])
    assert rc == 2 and "hidden_dim" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_dataset_templates_cannot_escape_the_folder(tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.errors import UnsafePathError

    root = tmp_path / "ds"
    shutil.copytree(SAMPLE, root)
    info = json.loads((root / "meta/info.json").read_text())
    for bad in ("../{chunk_index}/x.parquet", "/etc/{file_index}", "data/../../../x.parquet",
                "~/{chunk_index}.parquet", "data\\..\\x.parquet", "{chunk_index.__class__}.parquet",
                "data/{chunk_index!r}.parquet", "C:/x/{chunk_index}.parquet"):
        (root / "meta/info.json").write_text(json.dumps({**info, "data_path": bad}))
        with pytest.raises((UnsafePathError, CorruptFileError, ValueError)) as e:
            WamDataset(root).check()
        assert "data_path" in str(e.value) or "outside" in str(e.value), bad
    (root / "meta/info.json").write_text(json.dumps({**info, "video_path": "../../v/{video_key}.mp4"}))
    with pytest.raises(UnsafePathError, match="video_path"):
        WamDataset(root)
    # meta/episodes pointing elsewhere through a symlink
    (root / "meta/info.json").write_text(json.dumps(info))
    elsewhere = tmp_path / "elsewhere"
    shutil.move(root / "meta" / "episodes", elsewhere)
    (root / "meta" / "episodes").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(UnsafePathError):
        WamDataset(root)


def test_wamlab_never_writes_into_a_dataset_it_reads(tmp_path):
    from wamlab.data import WamDataset
    from wamlab.data.windows import WindowDataset

    root = tmp_path / "ds"
    shutil.copytree(SAMPLE, root)
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    ds = WamDataset(root).check()
    w = WindowDataset(ds, horizon=4, keys=["observation.state"])
    _ = [w[i] for i in range(0, len(w), 17)]
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == before
