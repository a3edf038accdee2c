"""``wamlab collect``, ``view`` and ``view-episode``: recording scripted-expert datasets and
looking at tasks and recorded episodes."""

from __future__ import annotations

import argparse
import time

from wamlab.cli.common import _as_wamlab_error, _at_least, _output_lock, _randomize, check_task_name
from wamlab.errors import ViewerError


def _cmd_collect(args: argparse.Namespace) -> int:
    check_task_name(args.task)
    with _output_lock(args.out, "wamlab collect"):
        return _collect(args)


def _collect(args: argparse.Namespace) -> int:
    # lazy: the recorder (simulator, torch, pyarrow) is not needed for `wamlab --help`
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



def _cmd_view(args: argparse.Namespace) -> int:
    from wamlab.sim import view  # lazy: mujoco and meshcat are not needed for `wamlab --help`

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
        print("meshcat: the server stays up until Ctrl-C (--exit to quit after the episodes)", flush=True)
        while True:
            time.sleep(3600)
    return 0 if all(r.error is None for r in results) else 1



def _cmd_view_episode(args: argparse.Namespace) -> int:
    # lazy: the dataset reader and rerun-sdk are not needed for `wamlab --help`
    from wamlab.viz.episode import view_episode
    from wamlab.viz.rerun_log import close_live

    out = view_episode(args.dir, args.episode, save=args.save, serve=args.serve)
    if out["viewer"] is None:
        return 0
    proc = out["viewer"][0]
    print("rerun: the viewer stays up until Ctrl-C", flush=True)
    try:
        while proc.poll() is None:
            time.sleep(1.0)
    finally:  # Ctrl-C / SIGTERM: the recording is flushed and closed while the viewer still answers
        close_live(out.get("recording"), proc)
    raise ViewerError(f"the rerun viewer exited by itself (code {proc.returncode})")
