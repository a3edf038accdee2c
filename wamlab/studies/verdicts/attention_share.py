"""Verdicts of notebook 01 (FLOMO §4.5 / Fig. 5): where do the action queries attend?

The notebook saves, per seed and layer, the share of the action queries' attention that goes
to image, motion (scene-flow) and video tokens, renormalised over those three modalities
(``attention_share_rows.csv``, written by ``save_numbers`` from
:func:`wamlab.studies.attention_share.summarise`), and its run facts (``summary.json``).
:func:`claims` tests FLOMO's reading of Fig. 5 on those numbers:

* averaged over layers, actions attend to motion about three times more than to video, on
  every robot dataset (here: on every seed);
* the layer-averaged shares rank motion first and video last;
* the motion share is the largest one in the late layers and rises there from the input layer;
* the video share is the lowest at the deepest layer and falls with depth, and is the lowest
  share at every layer.

A summary that names its ``interval`` (``summary["interval"]``, written by
:func:`~wamlab.studies.attention_share.summarise`) is read through the spread over seeds: each
comparison of shares is made seed by seed and its verdict reads the 95 % Student-t interval
over seeds (:func:`wamlab.metrics.seed_interval`) -- a difference of shares
whose interval includes 0, a rise whose interval includes the flat tolerance, or a motion /
video ratio whose interval includes the paper-side threshold (half the paper's ratio above
parity, or parity itself) is :data:`~wamlab.studies.findings.WITHIN_NOISE`. With one seed there
is no spread and the point values decide. A summary without an ``interval`` entry is read on
its seed means. When the run saved its training records (``attention_share_training.csv``:
one row per seed and stage), a last claim counts the stages that reached their step cap
still improving ("not converged").

The paper's numbers come from FLOMO §4.5 ("Where and when does action prediction
use motion?") and the caption of its Fig. 5 (../shared/papers/flomo_scene-flow-wam.md); the
numeric ones are typed once, in :data:`wamlab.studies.attention_share.PAPER`.
The paper's "late-middle layers" of its 30-layer DiT (App. A.1) are read here as the later
half of our trunk (layers ``n_layers // 2`` to the last).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from wamlab.metrics import seed_interval
from wamlab.studies.attention_share import PAPER
from wamlab.studies.findings import (
    AGREES,
    DISAGREES,
    PARTLY,
    WITHIN_NOISE,
    Claim,
    all_of,
    holds,
    interval_above,
    interval_below,
    interval_text,
    ordering,
    reproduced,
)

__all__ = ["FLAT_TOLERANCE", "PAPER_MOTION_LATE", "PAPER_MOTION_OVER_VIDEO", "PAPER_MOTION_RISE", "PAPER_RANKING",
           "PAPER_RATIO_EVERY_DATASET", "PAPER_VIDEO_DEEPEST", "PAPER_VIDEO_LOWEST_AT", "PARITY", "RATIO_SHARE",
           "ROWS_FILE", "SHARE_COLUMNS", "SUMMARY_FILE", "TRAINING_FILE", "AttentionShareNumbers", "claims", "load",
           "ratio_verdict", "run_context"]

# The paper's claims (measured on 1,000 held-out robot samples, §4.5, of a 30-layer Wan 2.2 5B
# DiT, App. A.1).
#: §4.5 and the Fig. 5 caption: "averaged over layers, action queries attend to motion roughly 3x
#: more than to video"
PAPER_MOTION_OVER_VIDEO = PAPER["ratio_motion_over_video"]
#: §4.5: "this ordering is consistent across both robot teleoperation datasets we evaluate"
PAPER_RATIO_EVERY_DATASET = "~3x on both robot datasets"
#: Fig. 5, best first: §4.5 has motion dominate and video "remaining the lowest across all layers";
#: image between them is the figure's layer average
PAPER_RANKING = ("motion", "image", "video")
#: §4.5: attention to motion reaches "~55%" at the late-middle layers
PAPER_MOTION_LATE = PAPER["motion_late_middle"]
#: §4.5: "beginning from an approximately uniform distribution at the input layer, action queries
#: progressively reallocate attention toward motion tokens ... reaching ~55%"
PAPER_MOTION_RISE = "rises from ~uniform to ~0.55"
#: §4.5: attention to video declines "to ~10% at the deepest layers"
PAPER_VIDEO_DEEPEST = PAPER["video_deepest"]
#: Fig. 5 caption: "attention to video stays lowest throughout"
PAPER_VIDEO_LOWEST_AT = "all layers"

# Our thresholds for reading the paper's claims on our numbers.
#: a motion / video ratio at or below parity means motion was not preferred at all
PARITY = 1.0
#: a change of a share smaller than this counts as flat
FLAT_TOLERANCE = 0.02
#: the layer-averaged ratio agrees from this share of the paper's ratio above parity
#: (:func:`~wamlab.studies.findings.reproduced`'s default): 2x for the paper's ~3x
RATIO_SHARE = 0.5

ROWS_FILE = "attention_share_rows.csv"
SUMMARY_FILE = "summary.json"
TRAINING_FILE = "attention_share_training.csv"
#: the paper's name of each modality -> the column of its share over the three modalities
SHARE_COLUMNS = {"image": "share_image", "motion": "share_flow", "video": "share_video"}


@dataclass(frozen=True, eq=False)
class AttentionShareNumbers:
    """What the notebook saved: one row per seed and layer, the run's summary and, when saved,
    its training records (one row per seed and stage: ``stop_step``, ``best_step``,
    ``step_cap``, ``stop_reason``, ``converged``)."""

    rows: pd.DataFrame
    summary: dict[str, Any]
    training: pd.DataFrame | None = None

    @property
    def intervals(self) -> bool:
        """Whether the summary names its interval over seeds (the claims then read it)."""
        return "interval" in self.summary

    @property
    def n_layers(self) -> int:
        return int(self.rows.layer.max()) + 1

    @property
    def n_seeds(self) -> int:
        return int(self.rows.seed.nunique())


def load(figure_dir: str | os.PathLike) -> AttentionShareNumbers:
    """The numbers the notebook saved in ``figure_dir``."""
    folder = Path(figure_dir)
    rows = pd.read_csv(folder / ROWS_FILE)
    summary = json.loads((folder / SUMMARY_FILE).read_text())
    training = pd.read_csv(folder / TRAINING_FILE) if (folder / TRAINING_FILE).is_file() else None
    return AttentionShareNumbers(rows=rows, summary=summary, training=training)


def ratio_verdict(iv: dict[str, Any]) -> str:
    """The layer-averaged motion / video ratio against the paper's ~3x
    (:func:`~wamlab.studies.findings.reproduced` with ``floor`` parity) read off its interval
    over seeds: ``agrees`` when the whole interval reaches the mark (parity plus
    :data:`RATIO_SHARE` of the paper's gain over it), below the mark ``partly`` when it lies
    above parity and ``disagrees`` when it lies below; an interval that includes the mark or
    parity is within noise. One seed: its value decides."""
    if iv["lo"] is None:
        return reproduced(iv["mean"], PAPER_MOTION_OVER_VIDEO, floor=PARITY, fraction=RATIO_SHARE)
    mark = PARITY + RATIO_SHARE * (PAPER_MOTION_OVER_VIDEO - PARITY)
    lo, hi = iv["lo"], iv["hi"]
    if lo >= mark:
        return AGREES
    if hi >= mark:
        return WITHIN_NOISE
    if lo > PARITY:
        return PARTLY
    return DISAGREES if hi < PARITY else WITHIN_NOISE


def _paired_ordering(per_seed: pd.DataFrame, paper_order: list[str]) -> str:
    """Do the per-seed shares (columns named as ``paper_order``) rank as ``paper_order``? Each pair
    compared seed by seed (:func:`above` of the difference): ``disagrees`` when a share lies
    below one the paper ranks after it, ``agrees`` when every share lies above the next,
    ``partly`` when only the paper's first lies above all the others, else within noise."""
    def side(a: str, b: str) -> str:
        return interval_above(seed_interval((per_seed[a] - per_seed[b]).tolist()))

    pairs = {(a, b): side(a, b) for i, a in enumerate(paper_order) for b in paper_order[i + 1:]}
    if DISAGREES in pairs.values():
        return DISAGREES
    if all(pairs[(a, b)] == AGREES for a, b in zip(paper_order, paper_order[1:])):
        return AGREES
    if all(pairs[(paper_order[0], b)] == AGREES for b in paper_order[1:]):
        return PARTLY
    return WITHIN_NOISE


def _convergence_claim(training: pd.DataFrame) -> Claim:
    """Stages that reached their step cap while the held-out loss was still improving."""
    open_stages = training[training.converged.astype(str).str.lower() == "false"]
    unknown = int(training.converged.isna().sum())
    names = "; ".join(f"seed {int(r.seed)} {r.stage}" for r in open_stages.itertuples())
    ours = f"{len(open_stages)}/{len(training)} stages not converged" + (f" ({names})" if names else "")
    if unknown:
        ours += f"; {unknown} without a verdict"
    return Claim("FLOMO w/ Video trained to convergence: training stages that reached their step cap still "
                 "improving (not converged)", ours, "a trained model (fine-tuned, App. A.2)",
                 holds(open_stages.empty and not unknown), "FLOMO §4.5, App. A.2")


def claims(numbers: AttentionShareNumbers) -> list[Claim]:
    """The measured-vs-paper claims of FLOMO §4.5 / Fig. 5 on ``numbers`` (see the module
    docstring): read through the intervals over seeds when the summary names them, and with
    the convergence claim when the training records were saved."""
    found = _interval_claims(numbers) if numbers.intervals else _mean_claims(numbers)
    if numbers.training is not None:
        found.append(_convergence_claim(numbers.training))
    return found


def _mean_claims(numbers: AttentionShareNumbers) -> list[Claim]:
    """The claims on the seed means (a summary without an interval)."""
    rows, n_layers, n_seeds = numbers.rows, numbers.n_layers, numbers.n_seeds
    motion, video = SHARE_COLUMNS["motion"], SHARE_COLUMNS["video"]

    # the modality shares averaged over seeds and layers, and over seeds and the late layers
    first_late_layer = n_layers // 2
    late_rows = rows[rows.layer >= first_late_layer]
    layer_average = {name: float(rows[column].mean()) for name, column in SHARE_COLUMNS.items()}
    late_average = {name: float(late_rows[column].mean()) for name, column in SHARE_COLUMNS.items()}
    late_layers = f"layers {first_late_layer}-{n_layers - 1} of {n_layers}"

    # the shares of each layer averaged over seeds: [layer, modality column]
    per_layer = rows.groupby("layer")[list(SHARE_COLUMNS.values())].mean()
    first_layer, last_layer = per_layer.iloc[0], per_layer.iloc[-1]

    # per seed, the layer-averaged motion / video ratio (seeds that gave video no attention are left out)
    per_seed = rows.groupby("seed")[[motion, video]].mean()
    seed_ratios = (per_seed[motion] / per_seed[video].where(per_seed[video] > 0)).dropna()
    seeds_motion_above_video = int((per_seed[motion] > per_seed[video]).sum())
    if len(seed_ratios):
        mean_ratio = float(seed_ratios.mean())
        mean_ratio_verdict = reproduced(mean_ratio, PAPER_MOTION_OVER_VIDEO, floor=PARITY)
        per_seed_text = (", ".join(f"{ratio:.2f}" for ratio in seed_ratios)
                         + f" ({seeds_motion_above_video}/{n_seeds} above {PARITY:g})")
        weakest_seed_verdict = reproduced(float(seed_ratios.min()), PAPER_MOTION_OVER_VIDEO, floor=PARITY)
    else:
        mean_ratio, mean_ratio_verdict = "n/a", DISAGREES
        per_seed_text, weakest_seed_verdict = "n/a", DISAGREES

    ranking = " > ".join(f"{name} {layer_average[name]:.2f}"
                         for name in sorted(layer_average, key=layer_average.get, reverse=True))
    largest_late = max(late_average, key=late_average.get)
    motion_rise = late_average["motion"] - float(first_layer[motion])

    last_video = last_layer[video]
    video_lowest_last = last_video < min(last_layer[SHARE_COLUMNS["image"]], last_layer[motion])
    video_falls = last_video < first_layer[video] - FLAT_TOLERANCE
    layers_video_lowest = int((per_layer.idxmin(axis=1) == video).sum())

    return [
        Claim("motion / video share, averaged over layers (mean over seeds)", mean_ratio, PAPER_MOTION_OVER_VIDEO,
              mean_ratio_verdict, "FLOMO §4.5, Fig. 5", unit="x", fmt=".2f"),
        Claim("per seed: motion / video share over layers (verdict on the weakest seed)", per_seed_text,
              PAPER_RATIO_EVERY_DATASET, weakest_seed_verdict, "FLOMO §4.5"),
        Claim("ranking of the layer-averaged shares", ranking, " > ".join(PAPER_RANKING),
              ordering(layer_average, list(PAPER_RANKING), lower_is_better=False), "FLOMO Fig. 5"),
        Claim(f"motion share at the late layers ({late_layers}); verdict: is it the largest share there?",
              late_average["motion"], PAPER_MOTION_LATE, holds(largest_late == "motion"),
              "FLOMO §4.5 (~55 % at the late-middle layers)", fmt=".2f"),
        Claim(f"motion share, late layers minus first layer (rises through the trunk? under {FLAT_TOLERANCE} "
              "counts as flat)", motion_rise, PAPER_MOTION_RISE, holds(motion_rise > FLAT_TOLERANCE), "FLOMO §4.5",
              fmt="+.3f"),
        Claim(f"video share at the deepest layer ({n_layers - 1}); verdict: lowest of the three, and below layer 0 "
              f"by > {FLAT_TOLERANCE}?", float(last_video), PAPER_VIDEO_DEEPEST,
              holds(video_lowest_last and video_falls, partly=video_lowest_last != video_falls), "FLOMO §4.5",
              fmt=".2f"),
        Claim("layers at which video is the lowest of the three shares (seed mean)",
              f"{layers_video_lowest}/{n_layers}", PAPER_VIDEO_LOWEST_AT,
              holds(layers_video_lowest == n_layers, partly=0 < layers_video_lowest < n_layers), "FLOMO Fig. 5"),
    ]


def _interval_claims(numbers: AttentionShareNumbers) -> list[Claim]:
    """The claims read through the 95 % intervals over seeds (module docstring)."""
    rows, n_layers, n_seeds = numbers.rows, numbers.n_layers, numbers.n_seeds
    columns = list(SHARE_COLUMNS.values())
    by_name = {column: name for name, column in SHARE_COLUMNS.items()}
    first_late_layer = n_layers // 2
    late_layers = f"layers {first_late_layer}-{n_layers - 1} of {n_layers}"
    # per seed: the shares averaged over layers, over the late layers, and at the first / last layer
    per_seed = rows.groupby("seed")[columns].mean().rename(columns=by_name)
    late = rows[rows.layer >= first_late_layer].groupby("seed")[columns].mean().rename(columns=by_name)
    first = rows[rows.layer == 0].set_index("seed")[columns].rename(columns=by_name)
    last = rows[rows.layer == n_layers - 1].set_index("seed")[columns].rename(columns=by_name)

    def iv(values) -> dict[str, Any]:
        return seed_interval(list(values))

    seeds_text = f"over {n_seeds} seed{'s' if n_seeds != 1 else ''}"
    # the ratio per seed (seeds that gave video no attention are left out)
    ratios = (per_seed["motion"] / per_seed["video"].where(per_seed["video"] > 0)).dropna()
    seeds_motion_above_video = int((per_seed["motion"] > per_seed["video"]).sum())
    mark = PARITY + RATIO_SHARE * (PAPER_MOTION_OVER_VIDEO - PARITY)
    if len(ratios):
        ratio_iv = iv(ratios)
        ratio_text, ratio_v = f"{interval_text(ratio_iv, '.2f', unit='x')} {seeds_text}", ratio_verdict(ratio_iv)
        per_seed_text = (", ".join(f"{ratio:.2f}" for ratio in ratios)
                         + f" ({seeds_motion_above_video}/{n_seeds} above {PARITY:g})")
        weakest_v = reproduced(float(ratios.min()), PAPER_MOTION_OVER_VIDEO, floor=PARITY, fraction=RATIO_SHARE)
    else:
        ratio_text, ratio_v, per_seed_text, weakest_v = "n/a", DISAGREES, "n/a", DISAGREES

    layer_average = per_seed.mean()
    ranking = " > ".join(f"{name} {layer_average[name]:.2f}" for name in layer_average.sort_values(
        ascending=False).index)
    ranking_v = (ordering(layer_average.to_dict(), list(PAPER_RANKING), lower_is_better=False) if n_seeds < 2
                 else _paired_ordering(per_seed, list(PAPER_RANKING)))

    late_motion = iv(late["motion"])
    # the largest share: above each other one (a share it lies wholly below makes it not the largest)
    late_parts = [interval_above(iv(late["motion"] - late[other])) for other in ("image", "video")]
    late_largest_v = (DISAGREES if DISAGREES in late_parts else AGREES if set(late_parts) == {AGREES}
                      else WITHIN_NOISE)
    rise = iv(late["motion"] - first["motion"])

    last_video = iv(last["video"])
    lowest_last = interval_below(iv(last["video"] - last[["image", "motion"]].min(axis=1)))
    falls = interval_below(iv(last["video"] - first["video"]), -FLAT_TOLERANCE)

    per_layer_v = []
    for layer in range(n_layers):
        here = rows[rows.layer == layer].set_index("seed")[columns].rename(columns=by_name)
        per_layer_v.append(interval_below(iv(here["video"] - here[["image", "motion"]].min(axis=1))))
    lowest = sum(v == AGREES for v in per_layer_v)
    noisy = sum(v == WITHIN_NOISE for v in per_layer_v)

    return [
        Claim(f"motion / video share, averaged over layers (mean {seeds_text}, 95 % interval; within noise when it "
              f"includes {mark:g}x, half the paper's ratio above parity, or parity)", ratio_text,
              PAPER_MOTION_OVER_VIDEO, ratio_v, "FLOMO §4.5, Fig. 5", unit="x", fmt=".2f"),
        Claim("per seed: motion / video share over layers (verdict on the weakest seed)", per_seed_text,
              PAPER_RATIO_EVERY_DATASET, weakest_v, "FLOMO §4.5"),
        Claim("ranking of the layer-averaged shares (each pair compared seed by seed; within noise when the 95 % "
              "interval of a difference includes 0)", ranking, " > ".join(PAPER_RANKING), ranking_v,
              "FLOMO Fig. 5"),
        Claim(f"motion share at the late layers ({late_layers}); verdict: is it the largest share there (motion "
              "minus each other share, seed by seed)?", interval_text(late_motion, ".2f"), PAPER_MOTION_LATE,
              late_largest_v, "FLOMO §4.5 (~55 % at the late-middle layers)", fmt=".2f"),
        Claim(f"motion share, late layers minus first layer (rises through the trunk? agrees when the 95 % "
              f"interval lies above {FLAT_TOLERANCE}, within noise when it includes it)",
              interval_text(rise, "+.3f"), PAPER_MOTION_RISE, interval_above(rise, FLAT_TOLERANCE), "FLOMO §4.5",
              fmt="+.3f"),
        Claim(f"video share at the deepest layer ({n_layers - 1}); verdict: lowest of the three, and below layer 0 "
              f"by > {FLAT_TOLERANCE}? (seed by seed)", interval_text(last_video, ".2f"), PAPER_VIDEO_DEEPEST,
              all_of([lowest_last, falls]), "FLOMO §4.5", fmt=".2f"),
        Claim("layers at which video is the lowest of the three shares (video minus the lower other share, seed "
              "by seed)", f"{lowest}/{n_layers}" + (f", within noise at {noisy}" if noisy else ""),
              PAPER_VIDEO_LOWEST_AT, all_of(per_layer_v), "FLOMO Fig. 5"),
    ]


def run_context(numbers: AttentionShareNumbers) -> dict[str, Any]:
    """The run's facts printed under the table: seeds, layers, the training budget (the step
    caps and batch of the summary's ``training``; with the training records, the stop steps
    of each stage and the stages not converged), window counts, the interval and the mode."""
    summary = numbers.summary
    context: dict[str, Any] = {"seeds": summary.get("seeds", numbers.n_seeds), "layers": numbers.n_layers}
    budget = summary.get("training")
    if budget:
        context["steps"] = (f"caps {budget['mid_steps']} mid-training + {budget['ft_steps']} fine-tuning at batch "
                            f"{budget['batch_size']}, a plateau stop after {budget['patience']} evaluations "
                            f"(every {budget['eval_every']} steps) without improvement")
    training = numbers.training
    if training is not None:
        for stage, name in (("mid", "mid-training"), ("ft", "fine-tuning")):
            stops = training[training.stage == stage].stop_step
            if len(stops):
                context[f"{name} stop steps"] = ", ".join(str(int(v)) for v in stops)
        open_stages = int((training.converged.astype(str).str.lower() == "false").sum())
        context["not converged"] = f"{open_stages}/{len(training)} stages"
    context["training windows"] = summary.get("n_train_windows")
    if "n_held_out_windows" in summary:
        context["held-out robot windows"] = summary["n_held_out_windows"]
        context["windows the shares are measured on"] = summary.get("n_test_windows")
    else:
        context["held-out robot windows"] = summary.get("n_test_windows")
    if numbers.intervals:
        context["interval"] = f"{100 * summary['interval']['level']:g} % {summary['interval']['method']}"
    context["quick"] = summary.get("quick")
    return context
