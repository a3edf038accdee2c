"""FLOMO §4.4 / Fig. 4: inverse-dynamics scaling -- actions from ground-truth future flow vs RGB.

FLOMO is repurposed as an inverse-dynamics probe (``FlomoConfig.id_probe``): the
*ground-truth* future enters the sequence clean -- the cumulative scene-flow latents
(``"flow"``) or the future RGB latents (``"video"``), both from the same frozen encoder
at the same window offsets -- beside the current observation prefix, and only the
action chunk is denoised. "Because the future is supplied identically in both
conditions, this gap is a property of the representation."

Each probe is trained on a fraction of the training windows of a robot dataset whose
appearance is randomised (textures, lighting, object colours: the ``APPEARANCE`` axes);
§4.4 uses ``{1%, 10%, 100%}``, :meth:`StudyConfig.full` adds 3 % and 30 % (evenly spaced on
the log axis of Fig. 4). The held-out episodes are one split, the same for every fraction
and seed (:func:`~wamlab.studies.attention_share.split_episodes`). Subsets are nested (the
1 % windows are among the 10 % ones) and drawn per seed; a subset smaller than a batch is
repeated (:class:`Repeat`).

Every run trains to the training loop's held-out plateau (:func:`wamlab.train.train`: a
held-out evaluation every ``eval_every`` steps, a stop after ``patience`` evaluations
without a ``min_delta`` relative improvement, ``max_steps`` the cap). The held-out loss is
the paper's error: the flow-matching loss of the action head on the held-out windows
(§4.1, "measures the flow-matching loss for the action prediction head on a held-out
dataset"), each window scored on ``draws`` noise draws fixed by the run's seed, so that
every evaluation of a run is scored on the same draws and the flow and video probes of a
seed on the same ones; the **minimum** over the evaluations of a run is reported (§4.4,
"reporting the minimum held-out action error"), with the stop step, best step and whether
the run converged (``converged`` False: it reached the cap still improving).

:func:`summarise` gives, per (signal, fraction), the mean over seeds with its 95 %
Student-t interval (:func:`~wamlab.metrics.seed_interval`), the flow-vs-video
gap per fraction paired by seed, and the log-log fit of Fig. 4: per seed, the least-squares
slope of log error on log training windows over the fractions (:func:`loglog_fit`); the slope
reported is the mean over seeds with its Student-t interval over seeds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from wamlab.errors import ConfigError
from wamlab.metrics import SEED_INTERVAL, seed_interval
from wamlab.models.flomo.config import FlomoConfig
from wamlab.models.flomo.data import LatentWindows, Repeat
from wamlab.models.flomo.model import FlomoPolicy
from wamlab.parallel import run_jobs
from wamlab.studies.attention_share import split_episodes
from wamlab.studies.flomo_pipeline import (
    DataConfig,
    Source,
    action_normalizer,
    latent_shape,
    latent_windows,
    train_policy,
)

__all__ = ["CONDITIONS", "FULL_FRACTIONS", "PAPER", "PAPER_FRACTIONS", "Repeat", "StudyConfig", "full_config",
           "heldout_action_error", "loglog_fit", "paired_by_seed", "quick_config", "run", "run_on_windows",
           "seed_slopes", "subset", "summarise", "window_counts"]

PAPER = {"flow_1pct": 0.058, "video_1pct": 0.074, "gap_1pct": 1 - 0.058 / 0.074, "gap_above_10pct": (0.01, 0.02)}
#: §4.4: "training each on {1%, 10%, 100%}" of the robot data
PAPER_FRACTIONS = (0.01, 0.1, 1.0)
#: the paper's three fractions and the two halfway between them on a log axis
FULL_FRACTIONS = (0.01, 0.03, 0.1, 0.3, 1.0)
CONDITIONS = ("flow", "video")


def subset(n: int, fraction: float, seed: int) -> list[int]:
    """Nested subsets: the first ``ceil(fraction * n)`` entries of a seeded permutation."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    return sorted(int(i) for i in perm[: max(1, math.ceil(fraction * n))])


@torch.no_grad()
def heldout_action_error(policy: FlomoPolicy, batch: dict[str, Any], *, draws: int = 4, seed: int = 1234) -> float:
    """Mean action flow-matching loss on ``batch`` over ``draws`` fixed (tau, eps) draws."""
    g = torch.Generator().manual_seed(seed)
    errs = []
    for _ in range(draws):
        _, errors, _ = policy.losses(batch, generator=g)
        errs.append(errors["action"].mean())
    return float(torch.stack(errs).mean())


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Settings of the study (validated on construction; errors name the field).
    :meth:`quick` is the CI-sized run of every code path, :meth:`full` the scale at which
    §4.4's question can be answered.

    Attributes:
        data: the robot datasets (appearance randomised), :class:`~wamlab.studies.flomo_pipeline.DataConfig`.
        fractions: shares of the training windows the probes train on, ascending, in (0, 1].
        conditions: the ground-truth futures the probes read: ``"flow"`` and / or ``"video"``.
        seeds: one probe per (condition, fraction, seed); the seed draws the nested subset,
            the initial weights, the data order and the held-out noise draws.
        max_steps: the step cap of every run (it stops earlier on a held-out plateau).
        eval_every, patience, min_delta: the held-out evaluation of :func:`wamlab.train.train`
            (every ``eval_every`` steps; a stop after ``patience`` evaluations without a
            ``min_delta`` relative improvement).
        batch_size, lr: the optimizer (AdamW, cosine decay over ``max_steps``).
        held_out: the share of the episodes held out (one split for every fraction and seed).
        split_seed: draws the held-out episodes.
        draws: noise draws per held-out window in every evaluation.
        min_windows: the least training windows the smallest fraction must hold (checked on
            the data by :func:`run_on_windows`: "1 % of the data means at least about 20
            training windows").
        workers: processes that collect the datasets and train the probes, one run each at a
            time (:func:`wamlab.parallel.run_jobs`; the data do not depend on it).
        preset, overrides: the FLOMO config preset and ``(field, value)`` changes to it.
    """

    data: DataConfig
    fractions: tuple[float, ...] = FULL_FRACTIONS
    conditions: tuple[str, ...] = CONDITIONS
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    max_steps: int = 4000
    eval_every: int = 100
    patience: int = 5
    min_delta: float = 0.01
    batch_size: int = 16
    lr: float = 1e-3
    held_out: float = 0.1
    split_seed: int = 0
    draws: int = 2
    min_windows: int = 20
    workers: int = 1
    preset: str = "cpu"
    overrides: tuple[tuple[str, Any], ...] = (("text_encoder", None),)

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"StudyConfig.{name} {why}, got {getattr(self, name)!r}")

        if not isinstance(self.data, DataConfig) or not self.data.sources:
            raise bad("data", "must be a DataConfig with at least one source")
        for name in ("fractions", "conditions", "seeds", "overrides"):
            if not isinstance(getattr(self, name), tuple):
                raise bad(name, "must be a tuple")
        fractions = self.fractions
        if (not fractions or not all(isinstance(f, int | float) and not isinstance(f, bool) and 0 < f <= 1
                                     for f in fractions)
                or any(a >= b for a, b in zip(fractions, fractions[1:]))):
            raise bad("fractions", "must be increasing numbers in (0, 1]")
        if not self.conditions or len(set(self.conditions)) != len(self.conditions) or not set(
                self.conditions) <= set(CONDITIONS):
            raise bad("conditions", f"must be distinct names among {list(CONDITIONS)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or not all(
                _is_int(s) and s >= 0 for s in self.seeds):
            raise bad("seeds", "must be distinct ints >= 0")
        for name, least in (("max_steps", 1), ("eval_every", 1), ("patience", 1), ("batch_size", 1),
                            ("split_seed", 0), ("draws", 1), ("min_windows", 1), ("workers", 1)):
            if not _is_int(getattr(self, name)) or getattr(self, name) < least:
                raise bad(name, f"must be an int >= {least}")
        if self.eval_every > self.max_steps:
            raise bad("eval_every", f"must be at most max_steps={self.max_steps}")
        if not isinstance(self.min_delta, int | float) or not 0 <= self.min_delta < 1:
            raise bad("min_delta", "must be a number in [0, 1) (relative)")
        if not isinstance(self.lr, int | float) or not self.lr > 0:
            raise bad("lr", "must be a positive number")
        if not isinstance(self.held_out, int | float) or not 0 < self.held_out < 1:
            raise bad("held_out", "must be a number in (0, 1)")
        if not isinstance(self.preset, str) or not self.preset:
            raise bad("preset", "must be a FlomoConfig preset name")

    @classmethod
    def quick(cls) -> StudyConfig:
        """CI size: two robot episodes (one held out), 10 % and 100 % of the other's windows,
        one seed, an evaluation every 2 steps, a plateau after 2 without improvement, a cap of
        8 steps, one noise draw."""
        data = DataConfig(sources=(Source("robot", "PutInBowl", 2),))
        return cls(data=data, fractions=(0.1, 1.0), seeds=(0,), max_steps=8, eval_every=2, patience=2,
                   batch_size=8, held_out=0.5, draws=1, min_windows=1)

    @classmethod
    def full(cls) -> StudyConfig:
        """The study at a scale where §4.4's question can be answered.

        * **Data**: 320 ``PutInBowl`` and 160 ``PushToMark`` robot episodes (appearance
          randomised), 10 % of the episodes held out. At five to seven flow windows per
          episode (one every 16 frames of episodes of about 65-85 frames) that is 2,100-3,000
          training windows, so that 1 % of them is at least ``min_windows = 20`` windows
          (checked on the data, :func:`window_counts`), and 240-340 held-out windows, each
          scored on 2 noise draws per evaluation.
        * **Fractions**: 1, 3, 10, 30 and 100 % (§4.4's three and the two halfway between them
          on Fig. 4's log axis), nested per seed.
        * **Seeds**: 5 per (signal, fraction), paired across the two signals (the same subset,
          initial weights, data order and held-out draws).
        * **Training**: a 4,000-step cap (the policy benchmark's) with the benchmark's held-out
          plateau stop (an evaluation every 100 steps, a stop after 5 without a 1 %
          improvement), batch 16, lr 1e-3 with a cosine decay over the cap.

        Cost on the 2-core machine: a probe step at batch 16 takes about 0.05 s on one torch
        thread and an evaluation of the held-out set about 0.5 s, so a run to the cap about
        4 min; the 50 runs go two at a time (``workers = 2``), the small fractions stopping on
        a plateau after some hundreds of steps. The measured wall time of a cold run is in the
        README.
        """
        data = DataConfig(sources=(Source("robot", "PutInBowl", 320), Source("robot", "PushToMark", 160)))
        return cls(data=data, workers=2)


def full_config() -> StudyConfig:
    """:meth:`StudyConfig.full`."""
    return StudyConfig.full()


def quick_config() -> StudyConfig:
    """:meth:`StudyConfig.quick`."""
    return StudyConfig.quick()


def window_counts(cfg: StudyConfig, n_train: int) -> dict[float, int]:
    """The training windows of every fraction of ``n_train`` (:func:`subset`'s sizes); a
    one-line ConfigError naming ``StudyConfig.data`` when the smallest fraction holds fewer
    than ``cfg.min_windows``."""
    counts = {f: max(1, math.ceil(f * n_train)) for f in cfg.fractions}
    smallest = cfg.fractions[0]
    if counts[smallest] < cfg.min_windows:
        raise ConfigError(f"StudyConfig.data: {100 * smallest:g} % of its {n_train} training windows is "
                          f"{counts[smallest]}, fewer than min_windows={cfg.min_windows}; collect more episodes")
    return counts


def run(cfg: StudyConfig, *, progress: bool = False) -> list[dict[str, Any]]:
    """Collect and encode ``cfg.data`` (cached) and train every probe: :func:`run_on_windows`."""
    windows, _ = latent_windows(cfg.data, workers=cfg.workers, progress=progress)
    return run_on_windows(cfg, windows, progress=progress)


def run_on_windows(cfg: StudyConfig, windows: LatentWindows, *, progress: bool = False) -> list[dict[str, Any]]:
    """One row per (condition, fraction, seed), each run trained to its held-out plateau
    (cached; ``cfg.workers`` runs at a time, :func:`wamlab.parallel.run_jobs`): the minimum
    held-out error (``min_error``) and the last one, the stop step, best step, step cap, stop
    reason and convergence verdict, the learning curve (``curve``: ``{"step", "train_loss",
    "val_loss"}``), window counts and timings."""
    train_idx, test_idx = split_episodes(windows, cfg.held_out, seed=cfg.split_seed)
    counts = window_counts(cfg, len(train_idx))
    test = windows.subset(test_idx)
    probes = _Probes(train=windows.subset(train_idx),
                     held_out=Repeat(test, cfg.draws * len(test)),  # every window `draws` times, own noise
                     normalizer=action_normalizer(windows),  # stats over all episodes, as a LeRobot stats.json
                     configs={cond: FlomoConfig.from_preset(cfg.preset, id_probe=cond, lambda_action=1.0,
                                                            device="cpu", flow_frames=cfg.data.flow_frames,
                                                            cameras=cfg.data.cameras, **latent_shape(windows),
                                                            **dict(cfg.overrides))
                              for cond in cfg.conditions})
    runs = [(cond, frac, seed) for cond in cfg.conditions for frac in cfg.fractions for seed in cfg.seeds]
    bar = tqdm(total=len(runs), desc="probes", unit="run", disable=not progress or cfg.workers <= 1)
    records = run_jobs([(_train_probe, (cfg, *run, progress and cfg.workers <= 1)) for run in runs],
                       workers=cfg.workers, shared=probes, done=lambda i, rec: bar.update())
    bar.close()
    rows = []
    for (cond, frac, seed), rec in zip(runs, records):
        training = rec["training"]
        curve = training["curve"]
        rows.append({"condition": cond, "fraction": frac, "seed": seed, "n_train_windows": counts[frac],
                     "n_test_windows": len(test_idx), "step_cap": training["max_steps"],
                     "stop_step": training["stop_step"], "best_step": training["best_step"],
                     "stop_reason": training["stop_reason"], "converged": training["converged"],
                     "min_error": training["best_val_loss"], "final_error": curve[-1]["val_loss"],
                     "train_wall_s": rec["wall_s"], "samples_per_s": rec["samples_per_s"], "curve": curve})
    return rows


@dataclasses.dataclass(frozen=True)
class _Probes:
    """What every probe run shares: the training windows, the held-out set, the action
    normalizer and the FLOMO config of each condition (sent once to each worker)."""

    train: LatentWindows
    held_out: Repeat
    normalizer: Any
    configs: dict[str, FlomoConfig]


def _train_probe(probes: _Probes, cfg: StudyConfig, cond: str, frac: float, seed: int,
                 progress: bool) -> dict[str, Any]:
    """One probe trained to its plateau (cached): :func:`~wamlab.studies.flomo_pipeline.train_policy`'s record."""
    idx = subset(len(probes.train), frac, seed)
    data = Repeat(probes.train.subset(idx), cfg.batch_size)
    key = {"data": cfg.data, "held_out": cfg.held_out, "split_seed": cfg.split_seed,
           "draws": cfg.draws, "fraction": frac, "subset_seed": seed, "n": len(idx)}
    _, rec = train_policy(probes.configs[cond], data, steps=cfg.max_steps, seed=seed, data_key=key, lr=cfg.lr,
                          batch_size=cfg.batch_size, normalizer=probes.normalizer, tag=f"id_{cond}",
                          progress=progress, val_windows=probes.held_out, eval_every=cfg.eval_every,
                          patience=cfg.patience, min_delta=cfg.min_delta)
    return rec


def loglog_fit(n_windows: Sequence[float], errors: Sequence[float]) -> tuple[float, float]:
    """``(slope, intercept)`` of the least-squares line of ``log(error)`` on ``log(n_windows)``
    (natural logs): error ~ exp(intercept) * n ** slope, the straight line of Fig. 4."""
    x, y = np.log(np.asarray(n_windows, np.float64)), np.log(np.asarray(errors, np.float64))
    if x.size < 2 or np.unique(x).size < 2:
        raise ValueError(f"loglog_fit: needs two distinct window counts or more, got {list(n_windows)}")
    slope, intercept = np.polyfit(x, y, 1)
    return float(slope), float(intercept)


def paired_by_seed(rows: Sequence[Mapping[str, Any]], a: Mapping[str, Any], b: Mapping[str, Any],
                   value: str = "min_error") -> dict[Any, tuple[float, float]]:
    """``{seed: (value of a, value of b)}`` over the seeds that have a row matching both
    selections (``a`` / ``b``: field -> value, e.g. ``{"condition": "flow", "fraction": 0.01}``)."""
    def pick(sel: Mapping[str, Any]) -> dict[Any, float]:
        return {r["seed"]: float(r[value]) for r in rows
                if all(r.get(k) == v for k, v in sel.items()) and r.get(value) is not None}

    first, second = pick(a), pick(b)
    return {s: (first[s], second[s]) for s in sorted(first) if s in second}


def seed_slopes(rows: Sequence[Mapping[str, Any]], condition: str) -> dict[Any, float]:
    """Per seed, the :func:`loglog_fit` slope of ``condition``'s minimum held-out error on its
    training windows over the fractions (seeds with fewer than two fractions are left out)."""
    out = {}
    for seed in sorted({r["seed"] for r in rows if r["condition"] == condition}):
        mine = sorted(((r["n_train_windows"], r["min_error"]) for r in rows
                       if r["condition"] == condition and r["seed"] == seed), key=lambda p: p[0])
        if len({n for n, _ in mine}) >= 2:
            out[seed] = loglog_fit([n for n, _ in mine], [e for _, e in mine])[0]
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The numbers of Fig. 4 from the runs' rows.

    * ``per_condition[cond][fraction]``: the minimum error's mean over seeds, ``std`` (ddof 0),
      ``n`` and the 95 % Student-t interval ``lo`` / ``hi`` (:func:`seed_interval`);
    * ``gap[fraction]``: the two means, ``relative_gap = 1 - flow / video`` of the means,
      ``flow_better``; with seeds, ``paired``: the per-seed gap ``1 - flow_s / video_s`` with its
      interval over the seeds that have both runs;
    * ``fit[cond]`` (rows with seeds and window counts): the per-seed log-log ``slopes`` and
      their mean ``slope`` with its interval; ``fit["video_minus_flow"]``: the slope
      difference paired by seed (negative: video's error falls faster, the gap narrows);
    * ``interval``: the interval's level and method, ``paper``: :data:`PAPER`.
    """
    out: dict[str, Any] = {"per_condition": {}, "gap": {}, "interval": dict(SEED_INTERVAL), "paper": PAPER}
    fracs = sorted({r["fraction"] for r in rows})
    conds = sorted({r["condition"] for r in rows})
    for cond in conds:
        out["per_condition"][cond] = {}
        for f in fracs:
            vals = [r["min_error"] for r in rows if r["condition"] == cond and r["fraction"] == f]
            out["per_condition"][cond][str(f)] = seed_interval(vals)
    pc = out["per_condition"]
    seeded = all("seed" in r for r in rows)
    if "flow" in pc and "video" in pc:
        for f in fracs:
            fl, vi = pc["flow"][str(f)]["mean"], pc["video"][str(f)]["mean"]
            gap: dict[str, Any] = {"flow": fl, "video": vi, "relative_gap": 1 - fl / vi, "flow_better": bool(fl < vi)}
            pairs = paired_by_seed(rows, {"condition": "flow", "fraction": f},
                                   {"condition": "video", "fraction": f}) if seeded else {}
            if pairs:
                gap["paired"] = seed_interval([1 - flow / video for flow, video in pairs.values()])
            out["gap"][str(f)] = gap
    if seeded and all("n_train_windows" in r for r in rows) and len(fracs) >= 2:
        fit: dict[str, Any] = {}
        for cond in conds:
            slopes = seed_slopes(rows, cond)
            if slopes:
                fit[cond] = {"slope": seed_interval(list(slopes.values())),
                             "slopes": {str(s): v for s, v in slopes.items()}}
        if "flow" in fit and "video" in fit:
            flow, video = seed_slopes(rows, "flow"), seed_slopes(rows, "video")
            both = [s for s in flow if s in video]
            if both:
                fit["video_minus_flow"] = seed_interval([video[s] - flow[s] for s in both])
        out["fit"] = fit
    return out
