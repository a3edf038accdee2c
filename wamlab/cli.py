"""The ``wamlab`` command.

Subcommands are added as they are implemented (each issue adds its own); ``wamlab
--help`` lists exactly what exists. Errors from wamlab print as one line naming the
file, key or argument at fault; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wamlab.errors import ConfigError, DatasetError
from wamlab.seeds import COLLECT_SEED, HELD_OUT_SEED

if TYPE_CHECKING:
    from wamlab.policy import Policy
    from wamlab.train import TrainConfig, TrainResult

Handler = Callable[[argparse.Namespace], int]


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like Ctrl-C's KeyboardInterrupt, so that
    ``finally`` blocks and ``atexit`` handlers stop viewer servers and release locks."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum: int, frame) -> None:
    raise Terminated(signum)


def _install_signal_handlers() -> dict[int, object]:
    """SIGTERM and SIGHUP handled like SIGINT (main thread only); returns the old handlers."""
    import signal
    import threading

    old: dict[int, object] = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is None:
            continue
        with contextlib.suppress(ValueError, OSError):
            old[sig] = signal.signal(sig, _raise_terminated)
    return old


def _restore_signal_handlers(old: dict[int, object]) -> None:
    import signal

    for sig, handler in old.items():
        with contextlib.suppress(ValueError, OSError, TypeError):
            signal.signal(sig, handler)


# ----------------------------------------------------------------------------------
# names: "did you mean" suggestions, ``wamlab list``


def nearest_names(word: str, choices: Sequence[str], n: int = 3) -> list[str]:
    """Up to ``n`` of ``choices`` closest to ``word`` (:func:`difflib.get_close_matches`,
    case-insensitive; an empty list when none is reasonably close)."""
    import difflib

    by_lower: dict[str, str] = {}
    for choice in choices:
        by_lower.setdefault(choice.lower(), choice)
    return [by_lower[c] for c in difflib.get_close_matches(word.lower(), list(by_lower), n=n, cutoff=0.6)]


def summarise_choices(word: str, choices: Sequence[str], what: str, listing: str | None = None) -> str:
    """One short clause for an unknown ``word``: the nearest of ``choices`` and how many there are,
    e.g. ``did you mean 'lr'? (one of 31 train fields; `wamlab list ...` lists them)``."""
    close = nearest_names(word, choices)
    where = f"; {listing} lists them" if listing else ""
    if close:
        return f"did you mean {' or '.join(repr(c) for c in close)}? (one of {len(choices)} {what}{where})"
    if len(choices) <= 4:
        return f"{what}: {', '.join(choices) or 'none'}"
    return f"none of the {len(choices)} {what} is close ({', '.join(choices[:3])}, ...{where})"


def check_task_name(name: str) -> None:
    """A ConfigError with the nearest task names when ``name`` is not a registered task."""
    from wamlab.sim.tasks import TASKS, task_names

    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; "
                          + summarise_choices(name, task_names(), "tasks", "`wamlab list tasks`"))


def check_policy_name(name: str) -> None:
    """A ConfigError with the nearest policy names when ``name`` is not a known policy."""
    from wamlab.policy import policy_class, policy_names

    try:
        policy_class(name)
    except ConfigError:
        raise ConfigError(f"unknown policy {name!r}; "
                          + summarise_choices(name, policy_names(), "policies", "`wamlab list policies`")
                          ) from None


def _doc_summary(module_doc: str | None, name: str, limit: int = 96) -> str:
    """The first sentence of a model module's docstring, without its registration note."""
    import re

    paragraph = (module_doc or "").strip().split("\n\n")[0]
    text = " ".join(paragraph.split())
    text = re.sub(r',?\s*\(?registered(?: as)?\s*(?:``)?"?' + re.escape(name) + r'"?(?:``)?\)?', "", text)
    sentence = re.split(r"\.\s+(?=[A-Z])", text, maxsplit=1)[0].rstrip(".").replace("``", "")
    return sentence if len(sentence) <= limit else sentence[: limit - 3].rstrip() + "..."


def _list_tasks() -> None:
    from wamlab.sim.tasks import get_task, task_names

    names = task_names()
    width = max(len(n) for n in names)
    print(f"{'task':<{width}}  subtasks  max steps  description")
    for name in names:
        spec = get_task(name)
        what = spec.description if spec.segment_of is None else f"[segment of {spec.segment_of}] {spec.description}"
        print(f"{name:<{width}}  {len(spec.subtasks):>8}  {spec.max_steps:>9}  {what}")
    print(f"{len(names)} tasks; every task runs with --embodiment robot (default) or human "
          "(video + motion, scripted expert only)")


def _list_policies() -> None:
    from wamlab.policy import policy_class, policy_names

    names = policy_names()
    width = max(len(n) for n in names)
    print(f"{'policy':<{width}}  presets           description")
    for name in names:
        cls = policy_class(name)
        presets = ", ".join(cls.config_class.PRESETS) or "-"
        print(f"{name:<{width}}  {presets:<16}  {_doc_summary(sys.modules[cls.__module__].__doc__, name)}")
    print(f"{len(names)} policies; train one with `wamlab train NAME --data DIR --preset P`")


def _list_presets(policies: Sequence[str]) -> None:
    import dataclasses

    from wamlab.policy import policy_class, policy_names

    for name in policies:
        check_policy_name(name)
    names = list(policies) or policy_names()
    for name in names:
        cc = policy_class(name).config_class
        print(f"{name} ({cc.__name__}):")
        for preset, values in cc.PRESETS.items():
            shown = ", ".join(f"{k}={v!r}" for k, v in values.items())
            if not policies and len(shown) > 100:
                shown = shown[:97].rstrip() + "..."
            print(f"  {preset:<6} {shown or '(the config defaults)'}")
        if not cc.PRESETS:
            print(f"  (no presets: the defaults of its {len(dataclasses.fields(cc))} fields)")
    if not policies:
        print("`wamlab list presets POLICY` shows every value of that policy's presets")


def _cmd_list(args: argparse.Namespace) -> int:
    if args.what != "presets" and args.names:
        raise ConfigError(f"list {args.what}: takes no names (only `list presets POLICY...` does)")
    if args.what == "tasks":
        _list_tasks()
    elif args.what == "policies":
        _list_policies()
    else:
        _list_presets(args.names)
    return 0


def _cmd_encoders_build(args: argparse.Namespace) -> int:
    import time

    from wamlab.encoders import registry

    names = list(registry.ENCODERS)
    todo = names if args.name == "all" else [args.name]
    if args.name != "all" and args.name not in registry.ENCODERS:
        raise ConfigError(f"unknown encoder {args.name!r}; "
                          + summarise_choices(args.name, names + ["all"], "encoders"))
    presets = list(registry.CORPUS_PRESETS)
    if args.preset not in presets:
        raise ConfigError(f"--preset {args.preset!r}: not an encoder preset; "
                          + summarise_choices(args.preset, presets, "presets"))
    from wamlab.cache import is_stale

    for name in todo:
        preset = _as_wamlab_error(registry.effective_preset, args.preset)
        model_file = registry.checkpoint_path(name, preset) / "model.safetensors"
        cached = model_file.is_file() and not is_stale(model_file)
        t0 = time.perf_counter()
        path = _as_wamlab_error(registry.build_encoder, name, args.preset, progress=not args.no_progress)
        if path is None:
            print(f"wamlab encoders build: {name}: user weights replace the stand-in "
                  f"(${registry.ENV_WEIGHTS[name]}); nothing to build")
            continue
        how = "already built" if cached else f"built in {time.perf_counter() - t0:.1f} s"
        print(f"wamlab encoders build: {name} (preset {preset}) -> {path} ({how})")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from wamlab.export import LEROBOT_CONFIG, LEROBOT_WEIGHTS, export_lerobot

    res = export_lerobot(args.run, args.out, use_ema=not args.no_ema)
    print(f"wamlab export: {res.policy} weights of {res.checkpoint}{' (EMA)' if res.ema else ''} -> "
          f"{res.out}/ ({LEROBOT_CONFIG}, {LEROBOT_WEIGHTS}: {res.tensors} tensors; weights only, not "
          "loadable by LeRobot's policy classes)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from wamlab import info

    for key, value in info.environment_report().items():
        print(f"{key:>16}: {value}")
    return 0


def _as_wamlab_error(fn: Callable[..., int], *a, **kw) -> int:
    """Run ``fn``; its builtin ValueError / FileNotFoundError (bad arguments, in modules that
    predate ``wamlab.errors``) become a :class:`~wamlab.errors.ConfigError`."""
    from wamlab.errors import ConfigError, WamlabError

    try:
        return fn(*a, **kw)
    except WamlabError:
        raise
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigError(str(exc)) from exc


def _cmd_figures(args: argparse.Namespace) -> int:
    from wamlab import figures

    return _as_wamlab_error(
        figures.run,
        quick=args.quick,
        only=args.only,
        jobs=args.jobs,
        seed=args.seed,
        notebooks_dir=args.notebooks,
        figures_dir=args.out,
        timeout_s=args.timeout,
        fresh=args.fresh,
        progress=not args.no_progress,
    )


def _cmd_compare_figures(args: argparse.Namespace) -> int:
    from pathlib import Path

    from wamlab import figures
    for d in (args.a, args.b):
        if not Path(d).is_dir():
            raise ConfigError(f"compare-figures: {d} is not a folder")
    numbers = figures.compare_numbers(args.a, args.b, rtol=args.rtol)
    files = [] if args.numbers_only else figures.compare_files(args.a, args.b)
    for line in numbers:
        print(f"number  {line}")
    for line in files:
        print(f"file    {line}")
    print(f"{len(numbers)} number(s) and {len(files)} figure file(s) differ "
          f"(timing fields and timing plots ignored)")
    return 1 if numbers or files else 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from wamlab import bench

    return bench.run(args.suite, out_dir=args.out, quick=args.quick, progress=not args.no_progress)


def _at_least(args: argparse.Namespace, minimum: int, *names: str) -> None:
    """A ConfigError naming the first of ``names`` (argparse dests) set below ``minimum``."""
    for name in names:
        value = getattr(args, name, None)
        if value is not None and value < minimum:
            raise ConfigError(f"--{name.replace('_', '-')} {value}: must be >= {minimum}")


def _cmd_view(args: argparse.Namespace) -> int:
    from wamlab.sim import view

    check_task_name(args.task)
    _at_least(args, 1, "max_steps", "episodes")
    _at_least(args, 0, "seed")

    results = _as_wamlab_error(
        view.view_task,
        args.task,
        embodiment=args.embodiment,
        seed=args.seed,
        episodes=args.episodes,
        realtime=args.realtime,
        open_browser=not args.no_browser,
        record=args.record,
        max_steps=args.max_steps,
    )
    if args.record is None and not args.exit:
        import time

        print("meshcat: the server stays up until Ctrl-C (--exit to quit after the episodes)", flush=True)
        while True:
            time.sleep(3600)
    return 0 if all(r.error is None for r in results) else 1


def _output_lock(out, what: str):
    """The output's :class:`~wamlab.lock.OutputLock`, taken before the heavy imports so that a
    second run on the same folder is refused at once (the library takes it again, re-entrant);
    nothing when ``out`` is a file (the command reports that itself)."""
    import os
    from pathlib import Path

    from wamlab.lock import OutputLock

    if out is None or (Path(out).exists() and not Path(out).is_dir()) or os.environ.get("RANK", "0") != "0":
        return contextlib.nullcontext()
    return OutputLock(out, what=what)


# ----------------------------------------------------------------------------------
# ``wamlab train``: the imports of wamlab's training stack are inside the functions, so
# that ``wamlab --help`` and the other subcommands start without torch


def _parse_value(text: str) -> Any:
    import json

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
    import dataclasses

    from wamlab.bounds import check_device, check_out_outside, path_errors
    from wamlab.policy import policy_class
    from wamlab.train import TrainConfig, run_folder_lock, tensorboard_writer_class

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
    from wamlab import prepare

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


def _cmd_train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from wamlab.bounds import check_out_outside

    check_policy_name(args.model)
    out = args.out if args.out is not None else str(Path("runs") / f"{args.model}-{args.preset}")
    if Path(args.data).is_dir():
        check_out_outside(out, {"--data": args.data})
    with _output_lock(out, "wamlab train"):
        train_cli(args.model, args.data, preset=args.preset, steps=args.steps, out_dir=out,
                  overrides=args.set, progress=not args.no_progress, tensorboard=args.tensorboard)
    return 0


def _randomize(values: Sequence[str] | None) -> str | None:
    """The ``--randomize`` occurrences as one comma-separated list (each may itself be a
    comma-separated list): None when the flag was not given, ``"none"`` when every
    occurrence is ``none`` (or empty); ``none`` next to an axis is an error."""
    if values is None:
        return None
    axes, none = [], False
    for value in values:
        parts = [a.strip() for a in value.split(",") if a.strip()]
        if not parts or [a.lower() for a in parts] == ["none"]:
            none = True
        elif any(a.lower() == "none" for a in parts):
            raise ConfigError(f"--randomize {value!r}: 'none' cannot be combined with axes")
        else:
            axes += parts
    if none and axes:
        raise ConfigError(f"--randomize: 'none' cannot be combined with axes {axes}")
    return ",".join(dict.fromkeys(axes)) if axes else "none"


def _cmd_collect(args: argparse.Namespace) -> int:
    check_task_name(args.task)
    with _output_lock(args.out, "wamlab collect"):
        return _collect(args)


def _collect(args: argparse.Namespace) -> int:
    from wamlab.data.collect import CollectConfig, collect, dataset_size

    axes = None
    randomize = _randomize(args.randomize)
    if randomize is not None:
        axes = () if randomize == "none" else tuple(randomize.split(","))
    cfg = CollectConfig(
        task=args.task, episodes=args.episodes, embodiment=args.embodiment, segmented=args.segmented,
        randomize=axes, seed=args.seed, image_size=args.image_size, depth=args.depth,
        tracks=args.tracks, track_grid=args.track_grid, only_success=args.only_success,
        action_mode=args.action_mode, max_steps=args.max_steps,
    )
    res = collect(cfg, args.out, workers=args.workers, progress=not args.no_progress,
                  keep_staging=args.keep_staging)
    what = "already complete" if res.skipped else f"{res.wall_s:.1f} s, {res.frames_per_s:.1f} frames/s"
    print(f"{res.root}: {res.episodes} episodes ({res.successes} successful), {res.frames} frames, "
          f"{dataset_size(res.root) / 1e6:.1f} MB ({what})")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    check_task_name(args.task)
    from wamlab.evaluate import eval_cli

    res = eval_cli(args.ckpt, args.task, episodes=args.episodes, workers=args.workers, seed=args.seed, live=args.live,
             out=args.out, embodiment=args.embodiment, randomize=_randomize(args.randomize),
             max_steps=args.max_steps, image_size=args.image_size, rerun_save=args.rerun_save, device=args.device,
             progress=not args.no_progress, normalizer="identity" if args.no_normalization else None)
    errors = [e for e in res.episodes if e.error]
    failed_all = bool(res.episodes) and len(errors) == len(res.episodes)
    if failed_all:
        print(f"wamlab eval: every episode ({len(errors)}) ended with an error, e.g. episode "
              f"{errors[0].index}: {errors[0].error}", file=sys.stderr)
    if args.live is not None and not args.exit:
        import time

        print(f"{args.live}: the viewer stays up until Ctrl-C (--exit to quit after the episodes)")
        while True:
            time.sleep(3600)
    return 1 if failed_all else 0


def _cmd_view_episode(args: argparse.Namespace) -> int:
    from wamlab.viz.episode import stop_viewer, view_episode

    out = view_episode(args.dir, args.episode, save=args.save, serve=args.serve)
    if out["viewer"] is not None:
        import time

        proc = out["viewer"][0]
        print("rerun: the viewer stays up until Ctrl-C", flush=True)
        try:
            while proc.poll() is None:
                time.sleep(1.0)
        finally:
            rec = out.get("recording")
            if rec is not None:  # close the gRPC sink while the viewer still answers: no ERROR lines
                with contextlib.suppress(Exception):
                    rec.disconnect()
            stop_viewer(proc)
    return 0


def _alias_view_episode(argv: Sequence[str]) -> list[str]:
    """``wamlab view episode DIR ...`` is ``wamlab view-episode DIR ...`` (no task is named
    "episode"; ``wamlab view TASK`` is unchanged)."""
    argv = list(argv)
    for i, a in enumerate(argv):
        if not a.startswith("-"):
            if a == "view" and argv[i + 1:i + 2] == ["episode"]:
                return argv[:i] + ["view-episode"] + argv[i + 2:]
            break
    return argv


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wamlab",
        description="wamlab: a research workbench for world-action models "
        "(flow-matching robot policies that predict the future).",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("info", help="versions, devices and rendering backend")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser(
        "list",
        help="list the tasks, policies or policy presets wamlab knows",
        description="tasks: every registered task with its subtask count, step limit and description; "
        "policies: every policy with its presets and a one-line description; presets [POLICY...]: "
        "each policy's presets and the config values they set.",
    )
    p.add_argument("what", choices=["tasks", "policies", "presets"], help="what to list")
    p.add_argument("names", nargs="*", metavar="POLICY", help="presets: only these policies (every value)")
    p.set_defaults(func=_cmd_list)

    p = sub.add_parser(
        "export",
        help="export a checkpoint's weights to LeRobot's pretrained_model/ layout",
        description="Write config.json (the policy's wamlab config plus \"type\": \"wamlab_<policy>\") and "
        "model.safetensors (the weights wamlab eval runs: EMA when saved) into OUT, LeRobot's "
        "pretrained_model/ layout. Weights only: LeRobot's policy classes cannot load them, and the "
        "normalization stats are not exported (see wamlab.export).",
    )
    p.add_argument("format", choices=["lerobot"], help="target layout")
    p.add_argument("run", metavar="RUN_DIR", help="train output folder (its best checkpoint) or checkpoint dir")
    p.add_argument("out", metavar="OUT", help="folder for config.json and model.safetensors")
    p.add_argument("--no-ema", action="store_true", help="the raw weights even when EMA weights were saved")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser(
        "encoders",
        help="build the frozen visual encoders the models load",
        description="The frozen encoders (semantic, reconstruction, geometry) are trained here on "
        "simulator frames and cached; models only load them (a missing one is an "
        "EncoderNotTrainedError naming the build command).",
    )
    enc = p.add_subparsers(dest="encoders_command", metavar="ACTION", required=True)
    q = enc.add_parser("build", help="train and cache an encoder unless it is already built",
                       description="Train and cache encoder NAME of PRESET "
                       "(wamlab.encoders.registry.build_encoder); a cached one is kept.")
    q.add_argument("name", metavar="NAME", help="semantic, reconstruction, geometry, or all")
    q.add_argument("--preset", default="cpu", help="encoder preset: test, cpu or paper (default cpu)")
    q.add_argument("--no-progress", action="store_true", help="no progress bars")
    q.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
    q.set_defaults(func=_cmd_encoders_build)

    p = sub.add_parser(
        "figures",
        help="regenerate every figure by executing the notebooks in notebooks/",
        description="Execute every study notebook (papermill), writing the executed copy "
        "and its figures/numbers to figures/<notebook>/. Reports which expected studies "
        "have no notebook yet; never fabricates a figure.",
    )
    p.add_argument("--quick", action="store_true", help="small budgets (CI / smoke run)")
    p.add_argument("--only", nargs="+", action="extend", metavar="NAME",
                   help="run only these notebooks (stem or prefix; repeatable)")
    p.add_argument("--jobs", type=int, default=1, help="notebooks executed in parallel")
    p.add_argument("--seed", type=int, default=0, help="seed passed to every notebook")
    p.add_argument("--notebooks", default="notebooks", help="folder of notebooks (default: notebooks)")
    p.add_argument("--out", default="figures", help="output folder (default: figures)")
    p.add_argument("--timeout", type=int, default=None, help="per-cell timeout in seconds")
    p.add_argument("--fresh", action="store_true",
                   help="rebuild cached datasets, encoders and checkpoints instead of reusing them")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (papermill's, and tqdm's inside the notebooks)")
    p.set_defaults(func=_cmd_figures)

    p = sub.add_parser(
        "compare-figures",
        help="compare two figure folders: numbers (timings ignored) and figure bytes",
        description="Exit 0 when two runs of `wamlab figures` (e.g. figures/ and a copy made "
        "before a re-run) agree on every number in their JSON/CSV files, timing fields "
        "ignored, and on the bytes of every PNG/HTML figure that is not a timing plot.",
    )
    p.add_argument("a", help="first figures folder")
    p.add_argument("b", help="second figures folder")
    p.add_argument("--rtol", type=float, default=0.0, help="relative tolerance for numbers (default exact)")
    p.add_argument("--numbers-only", action="store_true", help="compare only the JSON/CSV numbers")
    p.set_defaults(func=_cmd_compare_figures)

    from wamlab import bench

    p = sub.add_parser("bench", help="benchmarks: print and save JSON")
    p.add_argument("suite", choices=sorted(bench._SUITE_MODULES) + ["all"], help="which benchmark")
    p.add_argument("--out", default="figures/bench", help="folder for the JSON (default: figures/bench)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser(
        "view",
        help="watch a scripted expert solve a task in meshcat",
        description="Stream scripted-expert episodes of TASK to meshcat (server on 127.0.0.1; "
        "the URL is printed), with markers on the current subtask's targets. With --record, "
        "no server: write meshcat's static HTML (final frame + an animation) instead.",
    )
    p.add_argument("task", help="task name (see wamlab.sim.tasks.task_names())")
    p.add_argument("--embodiment", choices=["robot", "human"], default="robot")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 each)")
    p.add_argument("--episodes", type=int, default=1, help="number of episodes")
    p.add_argument("--realtime", action="store_true", help="pace the stream at the control rate")
    p.add_argument("--no-browser", action="store_true", help="print the URL, do not open a browser")
    p.add_argument("--record", metavar="OUT.html", default=None,
                   help="write a static HTML (no live server) instead of serving")
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the task's)")
    p.add_argument("--exit", action="store_true", help="live mode: exit after the episodes")
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser(
        "train",
        help="train a policy on a dataset (checkpoints, metrics, resume)",
        description="Train MODEL (any of wamlab.policy.policy_names()) on the LeRobot-v3 dataset in DIR "
        "through wamlab.train, holding out val_fraction of the episodes. The model's prepare hook "
        "(wamlab.prepare) takes its sizes and cameras from the data and builds what it trains on "
        "(frozen-encoder features, latent targets, scene-flow windows), cached for the next run; "
        "an existing run in --out is resumed.",
    )
    p.add_argument("model", help="policy name (see wamlab.policy.policy_names())")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (LeRobot v3 layout)")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu", help="model size preset (default: cpu)")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps (default: TrainConfig.steps)")
    p.add_argument("--out", default=None, metavar="DIR", help="run folder (default: runs/MODEL-PRESET)")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="override config fields: policy.FIELD=V, train.FIELD=V, or a bare FIELD=V "
                   "(repeatable; a later value of the same field wins)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (training, feature builds)")
    p.add_argument("--tensorboard", action="store_true",
                   help="also log train loss, lr and held-out loss to OUT/tensorboard/ (needs tensorboard)")
    p.set_defaults(func=_cmd_train)
    p = sub.add_parser(
        "collect",
        help="record scripted-expert episodes into a LeRobot v3 dataset",
        description="Run TASK's scripted expert for N episodes (episode i: seed S+i) and write "
        "images of the three cameras, state, actions, motion, privileged poses, subtask labels "
        "(optionally depth and head-camera point tracks) to a LeRobot v3 dataset in DIR. "
        "Resumable: rerunning the same command finishes an interrupted run (see "
        "wamlab.data.collect).",
    )
    p.add_argument("task", help="task name (see wamlab.sim.tasks.task_names())")
    p.add_argument("--episodes", type=int, required=True, metavar="N", help="episodes to record")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder")
    p.add_argument("--embodiment", choices=["robot", "human"], default="robot",
                   help="human: video + motion, action zero-filled with action_available False")
    p.add_argument("--segmented", action="store_true",
                   help="each episode records one subtask from its start state (RISE), cycling")
    p.add_argument("--randomize", action="append", default=None, metavar="AXES",
                   help="comma-separated axes (object,background,position,camera,distractors) or "
                   "'none' (default: the task's; repeatable, the axes add up)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes (the bytes do not depend on it; at most the CPU cores)")
    p.add_argument("--seed", type=int, default=COLLECT_SEED, metavar="S",
                   help=f"seed of episode 0 (default {COLLECT_SEED}; `wamlab eval` defaults to the "
                   f"held-out seeds from {HELD_OUT_SEED})")
    p.add_argument("--image-size", type=int, default=64, help="square image size (default 64)")
    p.add_argument("--depth", action="store_true", help="also record the cameras' depth")
    p.add_argument("--tracks", action="store_true",
                   help="head-camera point tracks + visibility (query grid re-sampled every 16 frames)")
    p.add_argument("--track-grid", type=int, default=32, metavar="G", help="G x G query points (default 32)")
    p.add_argument("--only-success", action="store_true",
                   help="keep only successful episodes (episode i = the i-th successful seed)")
    p.add_argument("--action-mode", choices=["joint", "ee"], default="joint", help="robot action space")
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the task's)")
    p.add_argument("--keep-staging", action="store_true",
                   help="keep the staging area after finalizing (allows extending with more episodes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser(
        "view-episode",
        help="log a dataset episode to Rerun (also: wamlab view episode DIR)",
        description="Log episode i of the dataset in DIR to Rerun on a time line: images, depth, "
        "point tracks and scene flow (Points3D / Arrows3D), motion, actions and subtask labels. "
        "To an .rrd file (--save; default ./<DIR name>_episode<i>.rrd) and/or a live viewer on "
        "127.0.0.1 (--serve). Also spelled `wamlab view episode DIR --episode i`.",
    )
    p.add_argument("dir", metavar="DIR", help="dataset folder (LeRobot v3 layout)")
    p.add_argument("--episode", type=int, default=0, metavar="I", help="episode index (default 0)")
    p.add_argument("--save", default=None, metavar="FILE.rrd", help="write a Rerun recording")
    p.add_argument("--serve", action="store_true",
                   help="serve a live web viewer on 127.0.0.1 (until Ctrl-C)")
    p.set_defaults(func=_cmd_view_episode)

    p = sub.add_parser(
        "eval",
        help="closed-loop evaluation of a checkpoint (or the scripted expert): SR, TP, latency",
        description="Roll out the policy of CKPT (a train output folder or a checkpoint dir; "
        "'expert' = the task's scripted expert) in the simulator for N episodes (episode i: seed S+i) "
        "and report success rate, task progress (FLOMO), per-subtask success (MIMO Table I) and the "
        "select_action latency (MIMO Table III). See wamlab.evaluate.",
    )
    p.add_argument("ckpt", metavar="CKPT", help="train output folder, checkpoint dir, or 'expert'")
    p.add_argument("--task", required=True, help="task name (see wamlab.sim.tasks.task_names())")
    p.add_argument("--episodes", type=int, required=True, metavar="N", help="number of rollouts")
    p.add_argument("--workers", type=int, default=1, metavar="W",
                   help="processes (results do not depend on it; at most the CPU cores)")
    p.add_argument("--seed", type=int, default=HELD_OUT_SEED, metavar="S",
                   help=f"seed of episode 0 (default {HELD_OUT_SEED}: held-out seeds, disjoint from the "
                   f"seeds `wamlab collect` records from {COLLECT_SEED})")
    p.add_argument("--live", choices=["meshcat", "rerun"], default=None, help="live view (needs --workers 1)")
    p.add_argument("--out", default=None, metavar="FILE.json", help="save the results as JSON")
    p.add_argument("--embodiment", choices=["robot", "human"], default="robot", help="human: expert only")
    p.add_argument("--randomize", action="append", default=None, metavar="AXES",
                   help="comma-separated axes or 'none' (default: the task's; repeatable, the axes add up)")
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the task's)")
    p.add_argument("--image-size", type=int, default=None,
                   help="rendered image size (default: the checkpoint's training images, else 64); "
                   "a size other than the checkpoint's is refused")
    p.add_argument("--rerun-save", default=None, metavar="FILE.rrd", help="also log the rollouts to a file")
    p.add_argument("--device", default=None, help="policy device (default: CUDA when available)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--exit", action="store_true", help="with --live: exit after the episodes")
    p.add_argument("--no-normalization", action="store_true",
                   help="the checkpoint was trained without normalization stats: raw inputs and actions")
    p.set_defaults(func=_cmd_eval)
    for p in sub.choices.values():  # --debug also after the subcommand
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show tracebacks on errors")
    return parser


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (KeyError's quotes dropped)."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        text = exc.args[0]
    else:
        text = str(exc)
    text = " | ".join(line.strip() for line in text.strip().splitlines() if line.strip())
    return text or type(exc).__name__


def _report_error(command: str | None, exc: BaseException) -> None:
    from wamlab.errors import WamlabError

    where = f"wamlab {command}" if command else "wamlab"
    if isinstance(exc, OSError) and not isinstance(exc, WamlabError):
        from wamlab.bounds import describe_os_error

        print(f"{where}: error: {describe_os_error(exc)}", file=sys.stderr)
    elif isinstance(exc, WamlabError | ValueError | OSError | KeyError):
        print(f"{where}: error: {_one_line(exc)}", file=sys.stderr)
    else:  # not an input problem: probably a bug, say so
        print(f"{where}: error: {type(exc).__name__}: {_one_line(exc)} "
              "(unexpected; rerun with --debug for the traceback)", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``wamlab`` command; returns the exit status.

    0 on success; 2 for a usage error (argparse) or an error wamlab reports
    (:class:`wamlab.errors.WamlabError`, and the builtin errors wamlab raises), printed
    as one line ``wamlab COMMAND: error: ...`` on stderr without a traceback;
    ``--debug`` (before or after the subcommand) re-raises to show the traceback;
    130 on Ctrl-C; 128 + the signal's number on SIGTERM / SIGHUP, which are handled like
    Ctrl-C (viewer servers are stopped, output locks released) rather than killing the
    process on the spot.
    """
    parser = build_parser()
    args = parser.parse_args(_alias_view_episode(sys.argv[1:] if argv is None else argv))
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    old_handlers = _install_signal_handlers()
    try:
        return int(args.func(args) or 0)
    except Terminated as exc:
        import signal

        print(f"wamlab: stopped by {signal.Signals(exc.signum).name}", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("wamlab: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - every error becomes one line (--debug: traceback)
        if args.debug:
            raise
        _report_error(args.command, exc)
        return 2
    finally:
        _restore_signal_handlers(old_handlers)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
