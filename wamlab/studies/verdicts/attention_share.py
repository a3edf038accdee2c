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

from wamlab.studies.attention_share import PAPER
from wamlab.studies.findings import DISAGREES, Claim, holds, ordering, reproduced

__all__ = ["FLAT_TOLERANCE", "PAPER_MOTION_LATE", "PAPER_MOTION_OVER_VIDEO", "PAPER_MOTION_RISE", "PAPER_RANKING",
           "PAPER_RATIO_EVERY_DATASET", "PAPER_VIDEO_DEEPEST", "PAPER_VIDEO_LOWEST_AT", "PARITY", "ROWS_FILE",
           "SHARE_COLUMNS", "SUMMARY_FILE", "AttentionShareNumbers", "claims", "load"]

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

ROWS_FILE = "attention_share_rows.csv"
SUMMARY_FILE = "summary.json"
#: the paper's name of each modality -> the column of its share over the three modalities
SHARE_COLUMNS = {"image": "share_image", "motion": "share_flow", "video": "share_video"}


@dataclass(frozen=True, eq=False)
class AttentionShareNumbers:
    """What the notebook saved: one row per seed and layer, and the run's summary."""

    rows: pd.DataFrame
    summary: dict[str, Any]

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
    return AttentionShareNumbers(rows=rows, summary=summary)


def claims(numbers: AttentionShareNumbers) -> list[Claim]:
    """The measured-vs-paper claims of FLOMO §4.5 / Fig. 5 on ``numbers`` (see the module docstring)."""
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
