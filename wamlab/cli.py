"""The ``wamlab`` command.

Subcommands are added as they are implemented (each issue adds its own); ``wamlab
--help`` lists exactly what exists. Errors from wamlab print as one line naming the
file, key or argument at fault; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

Handler = Callable[[argparse.Namespace], int]


def _cmd_info(args: argparse.Namespace) -> int:
    from wamlab import info

    for key, value in info.environment_report().items():
        print(f"{key:>16}: {value}")
    return 0


def _cmd_figures(args: argparse.Namespace) -> int:
    from wamlab import figures

    return figures.run(
        quick=args.quick,
        only=args.only,
        jobs=args.jobs,
        seed=args.seed,
        notebooks_dir=args.notebooks,
        figures_dir=args.out,
        timeout_s=args.timeout,
    )


def _cmd_bench(args: argparse.Namespace) -> int:
    from wamlab import bench

    return bench.run(args.suite, out_dir=args.out, quick=args.quick)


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
        "figures",
        help="regenerate every figure by executing the notebooks in notebooks/",
        description="Execute every study notebook (papermill), writing the executed copy "
        "and its figures/numbers to figures/<notebook>/. Reports which expected studies "
        "have no notebook yet; never fabricates a figure.",
    )
    p.add_argument("--quick", action="store_true", help="small budgets (CI / smoke run)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these notebooks (stem or prefix)")
    p.add_argument("--jobs", type=int, default=1, help="notebooks executed in parallel")
    p.add_argument("--seed", type=int, default=0, help="seed passed to every notebook")
    p.add_argument("--notebooks", default="notebooks", help="folder of notebooks (default: notebooks)")
    p.add_argument("--out", default="figures", help="output folder (default: figures)")
    p.add_argument("--timeout", type=int, default=None, help="per-cell timeout in seconds")
    p.set_defaults(func=_cmd_figures)

    from wamlab import bench

    p = sub.add_parser("bench", help="benchmarks: print and save JSON")
    p.add_argument("suite", choices=sorted(bench.SUITES) + ["all"], help="which benchmark")
    p.add_argument("--out", default="figures/bench", help="folder for the JSON (default: figures/bench)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("wamlab: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as exc:
        if args.debug:
            raise
        print(f"wamlab {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
