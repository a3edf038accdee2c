"""FLOMO §4.5 / Fig. 5: where does action prediction attend? Share of attention by layer.

For **FLOMO w/ Video** (scene flow + future video + action targets), the share of the
*action queries'* self-attention probability mass that falls on each token group --
image (the clean observation prefix), motion (scene-flow tokens), video (future RGB
tokens) and the action tokens themselves -- per layer, averaged over attention heads,
held-out windows and the ``N = 10`` denoising steps of a planning cycle; a band over
training seeds. The paper reports shares over the three input modalities (image /
video / motion): :func:`renormalise` drops the action group and rescales, and the
layer-averaged motion / video ratio is the paper's "~3x".

For one attention call with probabilities ``P [B, H, N, M]`` (rows sum to 1 over the M
keys), action query set ``A`` and key groups ``G_g``::

    share_g = mean_{b, h, i in A} sum_{j in G_g} P[b, h, i, j]

so the shares of one layer sum to 1 over the groups (:func:`shares_from_probs`).

Pipeline (cached): collect robot and human episodes with tracks
(:mod:`wamlab.studies.flomo_pipeline`), encode their flow windows, hold out robot episodes,
train FLOMO w/ Video in two stages (§3.6) per seed, each stage to its held-out plateau
(:func:`~wamlab.studies.flomo_pipeline.train_two_stage`; fine-tuning starts from
mid-training's best checkpoint) with a checkpoint kept every ``save_every`` steps, and
capture attention with :func:`wamlab.nn.attention.capture_attention` during sampling:

* at the **tested** checkpoint (fine-tuning's lowest held-out loss), per seed and layer: the
  band over seeds is the mean with its 95 % Student-t interval (:func:`layer_bands`);
* at every **kept** checkpoint of both stages and at the initial weights: the layer-averaged
  shares per modality, how the shares evolve over training (the paper shows the trained
  model only).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from wamlab import keys
from wamlab.errors import ConfigError
from wamlab.metrics import SEED_INTERVAL, seed_interval
from wamlab.models.flomo.config import FlomoConfig
from wamlab.models.flomo.data import LatentWindows, Repeat
from wamlab.models.flomo.model import GROUPS, FlomoPolicy
from wamlab.nn.attention import capture_attention
from wamlab.parallel import run_jobs
from wamlab.studies.flomo_pipeline import (
    DataConfig,
    Source,
    action_normalizer,
    latent_shape,
    latent_windows,
    load_trained,
    train_two_stage,
)

__all__ = ["MODALITIES", "PAPER", "StudyConfig", "action_attention_shares", "full_config", "layer_bands",
           "quick_config", "renormalise", "run", "run_on_windows", "shares_from_probs", "split_episodes",
           "summarise"]

MODALITIES = ("image", "flow", "video")  # the paper's three input modalities (flow = "motion")
#: FLOMO §4.5 / Fig. 5 (1,000 held-out robot samples, a 30-layer Wan 2.2 5B DiT): averaged over
#: layers action queries attend to motion ~3x more than to video; motion reaches ~55 % at the
#: late-middle layers; video falls to ~10 % at the deepest layers
PAPER = {"ratio_motion_over_video": 3.0, "motion_late_middle": 0.55, "video_deepest": 0.10}


def shares_from_probs(probs: Tensor, groups: Tensor, queries: Tensor, n_groups: int = len(GROUPS)) -> Tensor:
    """Attention share per key group: ``[n_groups]`` (see the module docstring).

    Args:
        probs: ``[B, H, N, M]`` attention probabilities of one call.
        groups: ``[M]`` group index of every key.
        queries: ``[N]`` bool, the query rows to average over (action tokens).
    """
    if probs.ndim != 4:
        raise ValueError(f"probs must be [B, H, N, M], got {tuple(probs.shape)}")
    onehot = torch.nn.functional.one_hot(groups.long(), n_groups).to(probs.dtype)  # [M, G]
    per_group = probs[:, :, queries] @ onehot  # [B, H, |A|, G]
    return per_group.mean(dim=(0, 1, 2))


@torch.no_grad()
def action_attention_shares(policy: FlomoPolicy, batch: dict[str, Any], *, seed: int = 0) -> np.ndarray:
    """``[n_layers, len(GROUPS)]``: action-query attention shares per self-attention layer,
    averaged over heads, the batch and every denoising step of one planning cycle."""
    groups = policy.net.token_groups()
    queries = groups == GROUPS.index("action")
    g = torch.Generator().manual_seed(seed)
    with capture_attention(policy.net, include=lambda n: n.endswith(".attn")) as rec:
        policy.sample(batch, generator=g)
    layers = rec.by_layer()
    out = []
    for name in [f"blocks.{i}.attn" for i in range(len(policy.net.blocks))]:
        calls = layers[name]
        out.append(torch.stack([shares_from_probs(p, groups, queries) for p in calls]).mean(0))
    return torch.stack(out).double().numpy()


def renormalise(shares: np.ndarray, keep: Sequence[str] = MODALITIES) -> np.ndarray:
    """Shares over ``keep`` groups only (rescaled to sum 1 per layer): ``[L, len(keep)]``."""
    idx = [GROUPS.index(k) for k in keep]
    sub = shares[..., idx]
    return sub / sub.sum(-1, keepdims=True)


def split_episodes(windows, held_out: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Robot windows split by episode: (train indices incl. all human windows, held-out robot)."""
    robot = [i for i, e in enumerate(windows.strings[keys.EMBODIMENT]) if e == "robot"]
    eps = sorted({(windows.strings[keys.SOURCE][i], int(windows.tensors[keys.EPISODE_INDEX][i])) for i in robot})
    rng = np.random.default_rng(seed)
    n_hold = max(1, int(round(held_out * len(eps))))
    hold = {eps[j] for j in rng.permutation(len(eps))[:n_hold]}
    test = [i for i in robot if (windows.strings[keys.SOURCE][i], int(windows.tensors[keys.EPISODE_INDEX][i])) in hold]
    train = [i for i in range(len(windows)) if i not in set(test)]
    return train, test


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Settings of the study (validated on construction; errors name the field).
    :meth:`quick` is the CI-sized run of every code path, :meth:`full` the scale at which
    §4.5's question can be answered.

    Attributes:
        data: the robot and human datasets, :class:`~wamlab.studies.flomo_pipeline.DataConfig`.
        seeds: one FLOMO w/ Video per seed (initial weights, data order, held-out draws).
        preset, overrides: the FLOMO config preset and ``(field, value)`` changes to it.
        mid_steps, ft_steps: the step caps of mid-training and fine-tuning (§3.6); each stage
            stops earlier on its held-out plateau.
        lr_mid, lr_ft: their learning rates (cosine decay over the cap).
        batch_size: samples per step.
        mid_weights: the sources' sampling weights in mid-training (App. B.3).
        held_out: the share of the robot episodes held out (the held-out loss and the shares).
        split_seed: draws the held-out episodes.
        eval_windows: held-out windows the attention shares are measured on (the first ones).
        eval_every, patience, min_delta: the held-out evaluation of :func:`wamlab.train.train`
            (every ``eval_every`` steps; a stop after ``patience`` evaluations without a
            ``min_delta`` relative improvement).
        save_every: steps between the checkpoints kept in each stage (all kept): the points
            of the shares over training (0: only the last).
        draws: noise draws per held-out window in every evaluation.
        workers: processes that collect the datasets and train the seeds, one seed each at a time
            (:func:`wamlab.parallel.run_jobs`; the data do not depend on it).
    """

    data: DataConfig
    seeds: tuple[int, ...] = (0, 1, 2)
    preset: str = "cpu"
    overrides: tuple[tuple[str, Any], ...] = ()
    mid_steps: int = 4000
    ft_steps: int = 2000
    lr_mid: float = 1e-3
    lr_ft: float = 5e-4
    batch_size: int = 16
    mid_weights: tuple[tuple[str, float], ...] = (("robot", 0.4), ("human", 0.6))
    held_out: float = 0.2
    split_seed: int = 0
    eval_windows: int = 128
    eval_every: int = 100
    patience: int = 5
    min_delta: float = 0.01
    save_every: int = 250
    draws: int = 1
    workers: int = 1

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"StudyConfig.{name} {why}, got {getattr(self, name)!r}")

        if not isinstance(self.data, DataConfig) or not self.data.sources:
            raise bad("data", "must be a DataConfig with at least one source")
        if not any(s.embodiment == "robot" for s in self.data.sources):
            raise bad("data", "needs a robot source (the held-out windows are robot windows)")
        if not isinstance(self.seeds, tuple) or not self.seeds or len(set(self.seeds)) != len(self.seeds) or not all(
                _is_int(s) and s >= 0 for s in self.seeds):
            raise bad("seeds", "must be a tuple of distinct ints >= 0")
        for name, least in (("mid_steps", 1), ("ft_steps", 0), ("batch_size", 1), ("split_seed", 0),
                            ("eval_windows", 1), ("eval_every", 1), ("patience", 1), ("save_every", 0),
                            ("draws", 1), ("workers", 1)):
            if not _is_int(getattr(self, name)) or getattr(self, name) < least:
                raise bad(name, f"must be an int >= {least}")
        if self.eval_every > self.mid_steps:
            raise bad("eval_every", f"must be at most mid_steps={self.mid_steps}")
        for name in ("lr_mid", "lr_ft"):
            if not isinstance(getattr(self, name), int | float) or not getattr(self, name) > 0:
                raise bad(name, "must be a positive number")
        if not isinstance(self.min_delta, int | float) or not 0 <= self.min_delta < 1:
            raise bad("min_delta", "must be a number in [0, 1) (relative)")
        if not isinstance(self.held_out, int | float) or not 0 < self.held_out < 1:
            raise bad("held_out", "must be a number in (0, 1)")
        weights = dict(self.mid_weights) if isinstance(self.mid_weights, tuple) else {}
        names = {s.name for s in self.data.sources}
        if not weights or not set(weights) <= names or not all(isinstance(w, int | float) and w >= 0
                                                               for w in weights.values()):
            raise bad("mid_weights", f"must be ((source, weight >= 0), ...) over the sources {sorted(names)}")
        if not isinstance(self.overrides, tuple):
            raise bad("overrides", "must be a tuple of (field, value) pairs")

    @classmethod
    def quick(cls) -> StudyConfig:
        """CI size: two robot episodes (one held out) and one human episode, two seeds, caps of
        6 + 4 steps with an evaluation every 2 steps, a plateau after 2 without improvement,
        a checkpoint kept every 2 steps, shares on 4 held-out windows."""
        data = DataConfig(sources=(Source("robot", "PutInBowl", 2), Source("human", "PutInBowl", 1, "human")))
        return cls(data=data, seeds=(0, 1), mid_steps=6, ft_steps=4, batch_size=8, eval_windows=4,
                   held_out=0.5, eval_every=2, patience=2, save_every=2)

    @classmethod
    def full(cls) -> StudyConfig:
        """The study at a scale where §4.5's question can be answered.

        * **Data**: 60 robot and 40 human ``PutInBowl`` episodes (appearance randomised), 20 %
          of the robot episodes held out: at five to seven flow windows per episode about
          240-340 robot and 200 human training windows and 60-85 held-out robot windows.
        * **Seeds**: 3 (the per-layer band is the 95 % Student-t interval over them).
        * **Training**: both stages of §3.6 to their held-out plateau (an evaluation every
          100 steps on every held-out window, a stop after 5 without a 1 % improvement, the
          policy benchmark's settings) under caps of 4,000 mid-training and 2,000 fine-tuning
          steps at batch 16; fine-tuning starts from mid-training's best checkpoint, the tested
          checkpoint is fine-tuning's best. A checkpoint every 250 steps is kept in both
          stages: the shares over training.
        * **Shares**: on up to 128 held-out robot windows (all of them here), the N = 10
          denoising steps of a planning cycle, at the tested checkpoint and at every kept one.

        Cost on the 2-core machine: a training step of FLOMO w/ Video at batch 16 takes about
        0.1 s on one torch thread and an evaluation of the held-out set about 0.2 s, so a seed
        at both caps about 12 min; the seeds train two at a time (``workers = 2``), less as the
        stages stop on a plateau; the shares about 5 s per checkpoint (at most 26 per seed).
        The measured wall time of a cold run is in the README.
        """
        data = DataConfig(sources=(Source("robot", "PutInBowl", 60), Source("human", "PutInBowl", 40, "human")))
        return cls(data=data, workers=2)


def full_config() -> StudyConfig:
    """:meth:`StudyConfig.full`."""
    return StudyConfig.full()


def quick_config() -> StudyConfig:
    """:meth:`StudyConfig.quick`."""
    return StudyConfig.quick()


def run(cfg: StudyConfig, *, progress: bool = False) -> dict[str, Any]:
    """Collect and encode ``cfg.data`` (cached), train and measure: :func:`run_on_windows`."""
    windows, _ = latent_windows(cfg.data, workers=cfg.workers, progress=progress)
    return run_on_windows(cfg, windows, progress=progress)


def _layer_average(shares: np.ndarray) -> dict[str, float]:
    """The layer means of one checkpoint's shares ``[L, GROUPS]``: over the three modalities
    (``share_<modality>``) and the raw share of the action tokens (``raw_action``)."""
    mod = renormalise(shares).mean(axis=0)
    out = {f"share_{g}": float(mod[i]) for i, g in enumerate(MODALITIES)}
    out["raw_action"] = float(shares[:, GROUPS.index("action")].mean())
    return out


def _training_rows(seed: int, records: dict[str, Any]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Per stage of one seed: its training record (stop step, best step, cap, stop reason,
    converged, best held-out loss, wall time) and its learning curve rows."""
    rows, curves = [], []
    for stage in ("mid", "ft"):
        if stage not in records:
            continue
        training = records[stage]["training"]
        rows.append({"seed": seed, "stage": stage, "step_cap": training["max_steps"],
                     "stop_step": training["stop_step"], "best_step": training["best_step"],
                     "stop_reason": training["stop_reason"], "converged": training["converged"],
                     "best_val_loss": training["best_val_loss"], "train_wall_s": records[stage]["wall_s"],
                     "samples_per_s": records[stage]["samples_per_s"]})
        curves += [{"seed": seed, "stage": stage, **point} for point in training["curve"]]
    return rows, curves


def run_on_windows(cfg: StudyConfig, windows: LatentWindows, *, progress: bool = False) -> dict[str, Any]:
    """Train FLOMO w/ Video per seed (both stages to their held-out plateau, cached) and
    measure the action queries' attention shares on the held-out windows.

    Returns ``shares`` ``[seeds, layers, GROUPS]`` at the tested checkpoint (fine-tuning's
    best), ``trajectory`` (per seed, stage and kept checkpoint, with the initial weights as
    stage 1's step 0 and stage 1's best checkpoint as stage 2's: the layer-averaged shares,
    :func:`_layer_average`; ``step`` counts stage 2 on from the stage-1 checkpoint it starts
    from), ``training`` and ``curves`` (:func:`_training_rows`),
    the run records, window counts and the FLOMO config."""
    train_idx, test_idx = split_episodes(windows, cfg.held_out, seed=cfg.split_seed)
    train_w, test_w = windows.subset(train_idx), windows.subset(test_idx)
    held_out = Repeat(test_w, cfg.draws * len(test_w))
    norm = action_normalizer(windows)  # dataset stats over all episodes, as a LeRobot stats.json
    test_batch = norm.normalize(windows.batch(test_idx[: cfg.eval_windows]))
    config = FlomoConfig.from_preset(cfg.preset, variant="flomo_video", device="cpu",
                                     flow_frames=cfg.data.flow_frames, cameras=cfg.data.cameras, **latent_shape(windows),
                                     **dict(cfg.overrides))
    data_key = {"data": cfg.data, "train": len(train_idx), "held_out": cfg.held_out, "split_seed": cfg.split_seed,
                "draws": cfg.draws}
    two_stage = _TwoStage(train=train_w, held_out=held_out, normalizer=norm, config=config, data_key=data_key)
    bar = tqdm(total=len(cfg.seeds), desc="seeds", unit="seed", disable=not progress or cfg.workers <= 1)
    seed_records = run_jobs([(_train_seed, (cfg, seed, progress and cfg.workers <= 1)) for seed in cfg.seeds],
                            workers=cfg.workers, shared=two_stage, done=lambda i, rec: bar.update())
    bar.close()
    per_seed, records, trajectory, training, curves = [], [], [], [], []
    for seed, rec in zip(cfg.seeds, seed_records):
        policy = load_trained(rec["ft" if "ft" in rec else "mid"]["path"])  # the tested checkpoint
        per_seed.append(action_attention_shares(policy, test_batch, seed=seed))
        records.append(rec)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)  # the initial weights of the seed's stage 1 (train_policy)
            points = [("mid", 0, 0, FlomoPolicy(config).eval())]
        offset = 0
        for stage in ("mid", "ft"):
            if stage not in rec:
                continue
            if stage == "ft":  # stage 2 starts from stage 1's best checkpoint: its step 0
                offset = rec["mid"]["training"]["best_step"]
                points.append(("ft", 0, offset, load_trained(rec["mid"]["path"])))
            run_dir = Path(rec[stage]["run_dir"])
            points += [(stage, k["step"], offset + k["step"], load_trained(run_dir / k["checkpoint"]))
                       for k in rec[stage]["kept"]]
        for stage, stage_step, step, model in points:
            trajectory.append({"seed": seed, "stage": stage, "stage_step": stage_step, "step": step,
                               **_layer_average(action_attention_shares(model, test_batch, seed=seed))})
        stage_rows, stage_curves = _training_rows(seed, rec)
        training += stage_rows
        curves += stage_curves
    shares = np.stack(per_seed)  # [S, L, G]
    return {"shares": shares, "records": records, "trajectory": trajectory, "training": training,
            "curves": curves, "n_train": len(train_idx), "n_test": len(test_batch[keys.TASK]),
            "n_held_out": len(test_idx), "config": config}


@dataclasses.dataclass(frozen=True)
class _TwoStage:
    """What every seed's two-stage training shares (sent once to each worker)."""

    train: LatentWindows
    held_out: Repeat
    normalizer: Any
    config: FlomoConfig
    data_key: dict[str, Any]


def _train_seed(shared: _TwoStage, cfg: StudyConfig, seed: int, progress: bool) -> dict[str, Any]:
    """One seed of FLOMO w/ Video, both stages to their plateau (cached): the stages' records."""
    _, rec = train_two_stage(shared.config, shared.train, mid_steps=cfg.mid_steps, ft_steps=cfg.ft_steps, seed=seed,
                             data_key=shared.data_key, mid_weights=dict(cfg.mid_weights), ft_weights={"robot": 1.0},
                             normalizer=shared.normalizer, lr_mid=cfg.lr_mid, lr_ft=cfg.lr_ft,
                             batch_size=cfg.batch_size, progress=progress, val_windows=shared.held_out,
                             eval_every=cfg.eval_every, patience=cfg.patience, min_delta=cfg.min_delta,
                             save_every=cfg.save_every)
    return rec


def layer_bands(shares: np.ndarray) -> dict[str, np.ndarray]:
    """Per layer and modality, over seeds: ``mean``, ``lo``, ``hi`` ``[L, MODALITIES]`` of the
    shares renormalised over the three modalities (the 95 % Student-t interval,
    :func:`~wamlab.metrics.seed_interval`; NaN bounds with one seed)."""
    mod = renormalise(np.asarray(shares))  # [S, L, 3]
    out = {k: np.full(mod.shape[1:], np.nan) for k in ("mean", "lo", "hi")}
    for layer in range(mod.shape[1]):
        for i in range(mod.shape[2]):
            iv = seed_interval(mod[:, layer, i])
            out["mean"][layer, i] = iv["mean"]
            if iv["lo"] is not None:
                out["lo"][layer, i], out["hi"][layer, i] = iv["lo"], iv["hi"]
    return out


def summarise(shares: np.ndarray) -> dict[str, Any]:
    """Per-layer rows, the layer-averaged motion/video ratio (per seed, mean and its 95 %
    interval over seeds), the per-layer band of every modality (:func:`layer_bands`) and the
    interval's level and method."""
    mod = renormalise(shares)  # [S, L, 3]
    rows = []
    for s in range(shares.shape[0]):
        for layer in range(shares.shape[1]):
            row = {"seed": s, "layer": layer}
            row.update({f"raw_{g}": float(shares[s, layer, i]) for i, g in enumerate(GROUPS)})
            row.update({f"share_{g}": float(mod[s, layer, i]) for i, g in enumerate(MODALITIES)})
            rows.append(row)
    avg = mod.mean(axis=1)  # [S, 3] layer-averaged
    ratio = avg[:, 1] / avg[:, 2]
    late = mod[:, shares.shape[1] // 2:].mean(axis=1)
    bands = layer_bands(shares)
    per_layer = [{"layer": layer, "modality": g, "mean": float(bands["mean"][layer, i]),
                  "lo": None if np.isnan(bands["lo"][layer, i]) else float(bands["lo"][layer, i]),
                  "hi": None if np.isnan(bands["hi"][layer, i]) else float(bands["hi"][layer, i])}
                 for layer in range(shares.shape[1]) for i, g in enumerate(MODALITIES)]
    return {
        "rows": rows,
        "ratio_motion_over_video_per_seed": ratio.tolist(),
        "ratio_motion_over_video_mean": float(ratio.mean()),
        "ratio_motion_over_video": seed_interval(ratio),
        "layer_avg_share": {g: float(avg[:, i].mean()) for i, g in enumerate(MODALITIES)},
        "late_layers_share": {g: float(late[:, i].mean()) for i, g in enumerate(MODALITIES)},
        "motion_gt_video_late_all_seeds": bool((late[:, 1] > late[:, 2]).all()),
        "per_layer": per_layer,
        "interval": dict(SEED_INTERVAL),
        "paper": dict(PAPER),
    }
