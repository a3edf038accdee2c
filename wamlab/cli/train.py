"""``wamlab train`` and ``wamlab eval``: the two handlers. What ``wamlab train`` does is
:func:`wamlab.train_entry.train_cli` (also called from code, and importable from here and
as ``wamlab.cli.train_cli``), with its ``--set`` parsing (:func:`~wamlab.train_entry.parse_overrides`).

The imports of wamlab's training stack are inside the functions, so that ``wamlab --help``
and the other subcommands start without the training stack.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from wamlab.cli.common import _output_lock, _randomize, check_policy_name, check_task_name
from wamlab.train_entry import parse_overrides, train_cli  # noqa: F401 - the CLI's names for them


def _cmd_train(args: argparse.Namespace) -> int:
    from wamlab.bounds import check_out_outside  # lazy: keeps `import wamlab.cli` light

    check_policy_name(args.model)
    out = args.out if args.out is not None else str(Path("runs") / f"{args.model}-{args.preset}")
    if Path(args.data).is_dir():
        check_out_outside(out, {"--data": args.data})
    with _output_lock(out, "wamlab train"):
        train_cli(args.model, args.data, preset=args.preset, steps=args.steps, out_dir=out,
                  overrides=args.set, progress=not args.no_progress, tensorboard=args.tensorboard)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    check_task_name(args.task)
    # lazy: torch and the simulator are not needed for `wamlab --help`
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
        print(f"{args.live}: the viewer stays up until Ctrl-C (--exit to quit after the episodes)")
        while True:
            time.sleep(3600)
    return 1 if failed_all else 0
