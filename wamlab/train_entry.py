"""``wamlab train NAME --data DIR`` as a function: :func:`train_cli`, shared by the command and
by the studies that train through it (``wamlab.studies.benchmark``), with its ``--set``
parsing (:func:`parse_overrides`).

It lives outside :mod:`wamlab.cli` so that a cached training depends on the code that
trains (this module, :mod:`wamlab.prepare`, :mod:`wamlab.train`, the policy, the data) and
not on the command's other subcommands (:mod:`wamlab.codekey`: importing ``wamlab.cli.X``
runs ``wamlab/cli/__init__.py``, which imports every handler). The imports of wamlab's
training stack are inside the functions (marked ``# lazy:``), so that ``wamlab --help``
(which imports this module through :mod:`wamlab.cli.train`) starts without it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wamlab.errors import ConfigError, DatasetError
from wamlab.suggest import summarise_choices

if TYPE_CHECKING:
    from wamlab.policy import Policy
    from wamlab.train import TrainConfig, TrainResult

__all__ = ["parse_overrides", "train_cli"]


def _parse_value(text: str) -> Any:
    import json  # lazy: keeps `import wamlab.cli` light (this module is part of it)

    if text.lower() in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _coerce(value: Any, current: Any, field: str) -> Any:
    """Turn a --set value into the type of the field it replaces (tuples from lists / "a,b")."""
    if isinstance(current, tuple):
        if isinstance(value, str):
            return tuple(v for v in value.split(",") if v)
        if isinstance(value, list):
            return tuple(value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, bool) and isinstance(value, str):
        raise ConfigError(f"--set {field}: expected true/false, got {value!r}")
    return value


def parse_overrides(items: Sequence[str], policy_fields: Mapping[str, Any], train_fields: Mapping[str, Any],
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``["lr=3e-4", "policy.hidden_dim=512", "train.seed=1"]`` -> (policy changes, train changes).

    A bare key goes to the policy config if it has that field, else to the train config
    (``device`` goes to both); values are JSON (``none`` = None) or plain strings.
    """
    pol: dict[str, Any] = {}
    trn: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        value = _parse_value(text.strip())
        scope, _, name = key.rpartition(".")
        if scope not in ("", "policy", "train"):
            raise ConfigError(f"--set {key}: prefix must be 'policy.' or 'train.'")
        targets = []
        if scope in ("", "policy") and name in policy_fields:
            targets.append((pol, policy_fields))
        if (scope == "train" or (scope == "" and (not targets or name == "device"))) and name in train_fields:
            targets.append((trn, train_fields))
        if not targets:
            scoped = {"policy": (policy_fields, "policy fields"), "train": (train_fields, "train fields")}
            fields, what = scoped.get(scope, ({**policy_fields, **train_fields}, "policy and train fields"))
            raise ConfigError(f"--set {key}: no such field; " + summarise_choices(name, sorted(fields), what))
        for out, fields in targets:
            out[name] = _coerce(value, fields[name], key)
    return pol, trn


class _DatasetNotFound(DatasetError, FileNotFoundError):
    """The ``--data`` folder does not exist (raised before ``wamlab.data`` is imported)."""


def _data_module() -> Any:
    try:
        # lazy: `wamlab --help` needs no dataset code, and a missing one is reported as such
        from wamlab.data import normalize, reader, windows

        windows.WindowDataset  # noqa: B018 - fail here if it is not there yet
    except (ImportError, AttributeError) as exc:
        raise RuntimeError(
            f"the dataset module is not available: cannot import wamlab.data.windows.WindowDataset ({exc}); "
            "`wamlab train` reads datasets through it"
        ) from None
    return reader, windows, normalize


def train_cli(model: str, data: str | os.PathLike, *, preset: str = "cpu", steps: int | None = None,
              out_dir: str | os.PathLike | None = None, overrides: Sequence[str] = (), progress: bool = True,
              tensorboard: bool = False) -> TrainResult:
    """What ``wamlab train MODEL --data DIR`` does, for every policy.

    1. The ``--set`` overrides are split into policy and train fields
       (:func:`parse_overrides`); the train config is ``wamlab.train.TrainConfig`` with the train fields,
       ``steps`` and ``out_dir`` (default ``runs/<model>-<preset>``; an existing run there
       is resumed).
    2. The dataset's episodes are split into training and held-out episodes
       (``wamlab.prepare.split_episodes``: ``val_fraction`` of them, at least one when
       ``val_fraction > 0`` and there are two or more, drawn from ``seed``).
    3. The policy's prepare hook (``wamlab.prepare.prepare_data``: its ``prepare_data``
       classmethod, else ``wamlab.prepare.default_prepare``) builds the config (the preset,
       the fields the model takes from the data and from its cached artifacts, then the
       overrides), the policy (initial weights drawn from the run's seed, so that two runs
       of the same command, or a run killed before its first checkpoint and restarted, are
       the same run), the training and held-out datasets, the normalizer (saved with every
       checkpoint) and the collate function; what it derives from the data (frozen-encoder
       features, latent targets, statistics) is cached by ``wamlab.cache`` and reused by the
       next run.
    4. :func:`wamlab.train.train` runs on the training dataset with the held-out one as
       ``val_dataset``.

    ``progress=False`` (``--no-progress``) turns off every progress bar of the run (the
    prepare hook's builds and the training loop); ``tensorboard=True`` (``--tensorboard``)
    also writes the curves to ``<out>/tensorboard/`` (``TrainConfig.tensorboard``).
    """
    # lazy: keeps `import wamlab.cli` light
    import dataclasses

    from wamlab.bounds import check_device, check_out_outside, path_errors

    # lazy: the training stack (torch) is not needed for `wamlab --help`
    from wamlab.policy import policy_class
    from wamlab.runlog import tensorboard_writer_class
    from wamlab.train import TrainConfig, run_folder_lock

    data = Path(data)
    if not data.exists():
        raise _DatasetNotFound("dataset folder not found", file=data)
    if not data.is_dir():
        raise DatasetError("is a file, not a dataset folder (--data takes the folder that holds "
                           "meta/info.json)", file=data)
    cls = policy_class(model)
    base = cls.config_class.from_preset(preset)
    pol_over, trn_over = parse_overrides(
        overrides, {f.name: getattr(base, f.name) for f in dataclasses.fields(base)},
        {f.name: getattr(TrainConfig(), f.name) for f in dataclasses.fields(TrainConfig)},
    )
    for over in (pol_over, trn_over):
        if "device" in over:
            check_device(over["device"], "--set device")
    reader, _windows, _normalize = _data_module()
    from wamlab import prepare  # lazy: the training stack is not needed for `wamlab --help`

    out = Path(out_dir) if out_dir is not None else Path("runs") / f"{model}-{preset}"
    check_out_outside(out, {"--data": data})
    tc = {"out_dir": os.fspath(out), **trn_over}
    if steps is not None:
        tc["steps"] = steps
    if not progress:
        tc["progress"] = False
    if tensorboard:
        tc["tensorboard"] = True
    config = TrainConfig(**tc)
    if config.tensorboard:
        tensorboard_writer_class()  # not installed: say so before the data is prepared
    with path_errors(""), run_folder_lock(out, main=_main_rank()):
        return _train_cli_locked(model, data, preset, cls, pol_over, config, out, reader, prepare)


def _main_rank() -> bool:
    """Whether this process is rank 0 of a ``torchrun`` launch (or not launched by it)."""
    try:
        return int(os.environ.get("RANK", "0")) == 0
    except ValueError:
        return True


def _train_cli_locked(model: str, data: Path, preset: str, cls: Any, pol_over: dict[str, Any],
                      config: TrainConfig, out: Path, reader: Any, prepare: Any) -> TrainResult:
    # lazy: the training stack (numpy, torch) is not needed for `wamlab --help`
    import numpy as np

    from wamlab import train as training
    from wamlab.policy import make_policy
    from wamlab.rng import mix_seed, seed_all

    ds = reader.WamDataset(data)
    chunk = pol_over.get("chunk_size")
    if isinstance(chunk, int) and not isinstance(chunk, bool) and ds.num_episodes:
        longest = int(np.max(ds.episode_lengths))
        if chunk > longest:
            raise ConfigError(f"--set chunk_size={chunk}: longer than the longest episode of {data} "
                              f"({longest} frames); at most {longest}")
    data_record = {"root": os.fspath(data), "image_hw": {
        k: [int(s.shape[0]), int(s.shape[1])] for k, s in ds.features.items() if s.is_image or s.is_video}}
    train_eps, val_eps = prepare.split_episodes(ds.num_episodes, config.val_fraction, config.seed)

    def build_policy(cfg: Any) -> Policy:
        seed_all(mix_seed(config.seed, 0xC0FFEE))
        return make_policy(model, cfg)

    request = prepare.PrepareRequest(policy_class=cls, root=data, dataset=ds, preset=preset, overrides=pol_over,
                                     train_episodes=train_eps, val_episodes=val_eps, build_policy=build_policy,
                                     progress=config.progress)
    prep = prepare.prepare_data(request)
    policy, cfg = prep.policy, prep.policy.config
    if len(prep.train) == 0:
        raise DatasetError("the dataset has no training windows", file=data)
    held = f"{len(prep.val)} held-out windows of {len(val_eps)} episode(s)" if prep.val is not None else "none held out"
    print(f"wamlab train: {model} ({preset}, {policy.num_parameters():,} parameters) on {data} "
          f"({len(prep.train)} windows of {len(train_eps)} episode(s), {held}; cameras {list(cfg.cameras)}, "
          f"state {cfg.state_dim}, action {cfg.action_dim}) -> {out}")
    result = training.train(policy, prep.train, config, normalizer=prep.normalizer, collate_fn=prep.collate_fn,
                   val_dataset=prep.val, data_record=data_record)
    loss = result.metrics.get("loss")
    print(f"wamlab train: step {result.step}/{config.steps}"
          + (f", loss {loss:.4g}" if loss is not None else "")
          + (f", checkpoint {result.checkpoint}" if result.checkpoint else ""))
    return result
