"""Export a wamlab checkpoint to other tools' layouts (``wamlab export``).

``export_lerobot(run_or_checkpoint, out)`` writes LeRobot's ``pretrained_model/`` files into
``out``:

* ``config.json``: the policy's wamlab config (``PolicyConfig.to_dict()``) plus ``"type"``,
  ``"wamlab_<policy name>"``;
* ``model.safetensors``: the weights that ``wamlab eval`` runs (the EMA weights when the
  checkpoint has them and ``use_ema``), under the policy's ``state_dict`` names, with
  safetensors' ``{"format": "pt"}`` metadata.

**Weights only.** wamlab's policies are not LeRobot policy classes: LeRobot's
``PreTrainedPolicy.from_pretrained`` cannot load these files (the ``type`` is not one it
registers), and the normalization stats and processors are not exported. The files are for
moving the weights into code that rebuilds the architecture, e.g.
``make_policy(cfg.pop("type")[len("wamlab_"):], cfg).load_state_dict(load_file(...))``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

from safetensors.torch import load_file, save

from wamlab.checkpoint import EMA_FILE, load_checkpoint
from wamlab.errors import CheckpointError, ConfigError
from wamlab.evaluate import _checkpoint_dir
from wamlab.io import atomic_write, dumps_json, load_json
from wamlab.policy import policy_class

__all__ = ["LEROBOT_CONFIG", "LEROBOT_TYPE_PREFIX", "LEROBOT_WEIGHTS", "LeRobotExport", "export_lerobot",
           "read_lerobot_export"]

LEROBOT_CONFIG = "config.json"
LEROBOT_WEIGHTS = "model.safetensors"
LEROBOT_TYPE_PREFIX = "wamlab_"


class LeRobotExport(NamedTuple):
    """What :func:`export_lerobot` wrote: the folder, the checkpoint it came from, the policy
    name, whether the weights are the EMA ones, and the number of tensors."""

    out: Path
    checkpoint: Path
    policy: str
    ema: bool
    tensors: int


def _policy_record(ckpt: Path) -> tuple[str, dict[str, Any]]:
    config = load_json(ckpt / "config.json")
    rec = config.get("policy") if isinstance(config, Mapping) else None
    if not isinstance(rec, Mapping) or not isinstance(rec.get("name"), str) or not isinstance(rec.get("config"), Mapping):
        raise CheckpointError(f"{ckpt / 'config.json'}: no 'policy' record {{'name', 'config'}} "
                              "(not a checkpoint written by wamlab train)")
    return rec["name"], dict(rec["config"])


def _weights(ckpt: Path, use_ema: bool) -> tuple[dict[str, Any], bool]:
    """The checkpoint's weights (its EMA weights, cast to the model's dtypes, when asked for
    and saved) and whether they are the EMA ones."""
    weights, _, _ = load_checkpoint(ckpt)
    ema_path = ckpt / EMA_FILE
    if not (use_ema and ema_path.is_file()):
        return weights, False
    try:
        ema = load_file(os.fspath(ema_path))
    except Exception as exc:  # safetensors raises its own types
        raise CheckpointError(f"{ema_path}: cannot be read: {exc}") from None
    return {k: (ema[k].to(v.dtype) if k in ema else v) for k, v in weights.items()}, True


def export_lerobot(run_or_checkpoint: str | os.PathLike, out: str | os.PathLike, *,
                   use_ema: bool = True) -> LeRobotExport:
    """Write ``config.json`` and ``model.safetensors`` (LeRobot's ``pretrained_model/``
    layout, weights only: see the module docstring) into ``out``.

    ``run_or_checkpoint`` is a checkpoint folder or a ``wamlab train`` run folder (its best
    checkpoint when it has one, else its newest, as ``wamlab eval`` picks). ``out`` may exist
    only if it is empty or holds an earlier export (those two files); the files are written
    atomically.
    """
    ckpt = _checkpoint_dir(run_or_checkpoint)
    name, config = _policy_record(ckpt)
    try:
        policy_class(name).config_class.from_dict(config)  # the config is one wamlab can rebuild
    except ConfigError as exc:
        raise CheckpointError(f"{ckpt / 'config.json'}: 'policy' config: {exc}") from None
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"export OUT {out}: is a file, not a folder")
    if out.is_dir():
        others = sorted(p.name for p in out.iterdir() if p.name not in (LEROBOT_CONFIG, LEROBOT_WEIGHTS))
        if others:
            raise ConfigError(f"export OUT {out}: holds other files ({', '.join(others[:3])}"
                              f"{', ...' if len(others) > 3 else ''}); give an empty or new folder")
    weights, from_ema = _weights(ckpt, use_ema)
    payload = save({k: v.detach().cpu().contiguous() for k, v in weights.items()}, metadata={"format": "pt"})
    lerobot_config = {"type": f"{LEROBOT_TYPE_PREFIX}{name}", **config}
    with atomic_write(out / LEROBOT_WEIGHTS) as f:
        f.write(payload)
    with atomic_write(out / LEROBOT_CONFIG, "w") as f:
        f.write(dumps_json(lerobot_config, str(out / LEROBOT_CONFIG)))
    return LeRobotExport(out, ckpt, name, from_ema, len(weights))


def read_lerobot_export(folder: str | os.PathLike) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """``(policy name, policy config dict, weights)`` of an :func:`export_lerobot` folder."""
    folder = Path(folder)
    config = dict(load_json(folder / LEROBOT_CONFIG))
    kind = config.pop("type", None)
    if not isinstance(kind, str) or not kind.startswith(LEROBOT_TYPE_PREFIX):
        raise CheckpointError(f"{folder / LEROBOT_CONFIG}: 'type' is {kind!r}, not a wamlab export "
                              f"('{LEROBOT_TYPE_PREFIX}<policy>')")
    return kind[len(LEROBOT_TYPE_PREFIX):], config, load_file(os.fspath(folder / LEROBOT_WEIGHTS))
