"""``wamlab info``, ``list``, ``export``, ``encoders build``, ``figures``, ``compare-figures``
and ``bench``: the handlers of the inspection and tooling subcommands."""

from __future__ import annotations

import argparse
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from wamlab.cli.common import _as_wamlab_error, check_policy_name, summarise_choices
from wamlab.errors import ConfigError


def _doc_summary(module_doc: str | None, name: str, limit: int = 96) -> str:
    """The first sentence of a model module's docstring, without its registration note."""
    paragraph = (module_doc or "").strip().split("\n\n")[0]
    text = " ".join(paragraph.split())
    text = re.sub(r',?\s*\(?registered(?: as)?\s*(?:``)?"?' + re.escape(name) + r'"?(?:``)?\)?', "", text)
    sentence = re.split(r"\.\s+(?=[A-Z])", text, maxsplit=1)[0].rstrip(".").replace("``", "")
    return sentence if len(sentence) <= limit else sentence[: limit - 3].rstrip() + "..."


def _list_tasks() -> None:
    # lazy: mujoco is not needed for `wamlab --help`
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
    # lazy: torch is not needed for `wamlab --help`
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
    import dataclasses  # lazy: keeps `import wamlab.cli` light

    # lazy: torch is not needed for `wamlab --help`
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
    from wamlab.encoders import registry  # lazy: torch is not needed for `wamlab --help`

    names = list(registry.ENCODERS)
    todo = names if args.name == "all" else [args.name]
    if args.name != "all" and args.name not in registry.ENCODERS:
        raise ConfigError(f"unknown encoder {args.name!r}; "
                          + summarise_choices(args.name, names + ["all"], "encoders"))
    presets = list(registry.CORPUS_PRESETS)
    if args.preset not in presets:
        raise ConfigError(f"--preset {args.preset!r}: not an encoder preset; "
                          + summarise_choices(args.preset, presets, "presets"))
    from wamlab.cache import is_stale  # lazy: torch is not needed for `wamlab --help`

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
    # lazy: torch and safetensors are not needed for `wamlab --help`
    from wamlab.export import LEROBOT_CONFIG, LEROBOT_WEIGHTS, export_lerobot

    res = export_lerobot(args.run, args.out, use_ema=not args.no_ema)
    print(f"wamlab export: {res.policy} weights of {res.checkpoint}{' (EMA)' if res.ema else ''} -> "
          f"{res.out}/ ({LEROBOT_CONFIG}, {LEROBOT_WEIGHTS}: {res.tensors} tensors; weights only, not "
          "loadable by LeRobot's policy classes)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from wamlab import info  # lazy: keeps `import wamlab.cli` light (platform; torch in the report)

    for key, value in info.environment_report().items():
        print(f"{key:>16}: {value}")
    return 0



def _cmd_figures(args: argparse.Namespace) -> int:
    from wamlab import figures  # lazy: torch (wamlab.io) is not needed for `wamlab --help`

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
        params=figures.parse_params(args.param),
    )


def _cmd_compare_figures(args: argparse.Namespace) -> int:
    from wamlab import figures  # lazy: torch (wamlab.io) is not needed for `wamlab --help`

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
    from wamlab import bench  # lazy: keeps `import wamlab.cli` light (inspect); see build_parser

    return bench.run(args.suite, out_dir=args.out, quick=args.quick, progress=not args.no_progress)
