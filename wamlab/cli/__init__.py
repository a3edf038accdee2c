"""The ``wamlab`` command.

Subcommands are added as they are implemented (each issue adds its own); ``wamlab
--help`` lists exactly what exists. Errors from wamlab print as one line naming the
file, key or argument at fault; ``--debug`` shows the traceback.

This module builds the parser and runs it (:func:`main`); the handlers live by theme in
:mod:`wamlab.cli.train` (``train``, ``eval``), :mod:`wamlab.cli.data` (``collect``, ``view``,
``view-episode``) and :mod:`wamlab.cli.tools` (``info``, ``list``, ``export``, ``encoders``,
``figures``, ``compare-figures``, ``bench``), with their shared checks in
:mod:`wamlab.cli.common`. Every handler imports what it runs on inside its body, so that
``wamlab --help`` starts without torch or the simulator.

What a subcommand does that code also calls lives outside this package, so that code (and
a cached build, :mod:`wamlab.codekey`) does not import every handler: ``wamlab train`` is
:func:`wamlab.train_entry.train_cli` (also ``wamlab.cli.train_cli``), ``wamlab eval`` is
:func:`wamlab.evaluate.eval_cli`.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable, Sequence

# the names marked F401 are the handlers' helpers, importable as ``wamlab.cli.NAME`` too
from wamlab.cli.common import (
    _as_wamlab_error,  # noqa: F401
    _at_least,  # noqa: F401
    _output_lock,  # noqa: F401
    _randomize,  # noqa: F401
    check_policy_name,
    check_task_name,
    nearest_names,
    summarise_choices,
)
from wamlab.cli.data import (
    _cmd_collect,
    _cmd_view,
    _cmd_view_episode,
    _collect,  # noqa: F401
)
from wamlab.cli.tools import (
    _cmd_bench,
    _cmd_compare_figures,
    _cmd_encoders_build,
    _cmd_export,
    _cmd_figures,
    _cmd_info,
    _cmd_list,
    _doc_summary,  # noqa: F401
    _list_policies,  # noqa: F401
    _list_presets,  # noqa: F401
    _list_tasks,  # noqa: F401
)
from wamlab.cli.train import (
    _cmd_eval,
    _cmd_train,
    parse_overrides,
    train_cli,
)
from wamlab.errors import ConfigError, DatasetError, WamlabError  # noqa: F401
from wamlab.seeds import COLLECT_SEED, HELD_OUT_SEED

__all__ = [
    "Handler",
    "Terminated",
    "build_parser",
    "check_policy_name",
    "check_task_name",
    "main",
    "nearest_names",
    "parse_overrides",
    "summarise_choices",
    "train_cli",
]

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
    # lazy: only main() needs them; keeps `import wamlab.cli` light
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
    import signal  # lazy: only main() needs it; keeps `import wamlab.cli` light

    for sig, handler in old.items():
        with contextlib.suppress(ValueError, OSError, TypeError):
            signal.signal(sig, handler)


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
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a papermill parameter of the --only notebooks (VALUE read as JSON, else a "
                        "string; repeatable), e.g. --only 08 --param 'TASKS=[\"PushToMark\"]'")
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

    # lazy: only the parser needs the suite names; keeps `import wamlab.cli` light (inspect)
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
    where = f"wamlab {command}" if command else "wamlab"
    if isinstance(exc, OSError) and not isinstance(exc, WamlabError):
        # lazy: only an error needs it; keeps `import wamlab.cli` light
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
        import signal  # lazy: keeps `import wamlab.cli` light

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

