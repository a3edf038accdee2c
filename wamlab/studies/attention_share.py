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
(:mod:`wamlab.studies.flomo_pipeline`), encode their flow windows, train FLOMO w/ Video
in two stages (§3.6) per seed, hold out episodes, capture attention with
:func:`wamlab.nn.attention.capture_attention` during sampling.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from wamlab import keys
from wamlab.models.flomo.config import FlomoConfig
from wamlab.models.flomo.model import GROUPS, FlomoPolicy
from wamlab.nn.attention import capture_attention
from wamlab.studies.flomo_pipeline import (
    DataConfig,
    Source,
    action_normalizer,
    latent_shape,
    latent_windows,
    train_two_stage,
)

__all__ = ["PAPER", "StudyConfig", "action_attention_shares", "quick_config", "renormalise", "run", "shares_from_probs",
           "split_episodes", "summarise"]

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


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    data: DataConfig
    seeds: tuple[int, ...] = (0, 1, 2)
    preset: str = "cpu"
    overrides: tuple[tuple[str, Any], ...] = ()
    mid_steps: int = 150
    ft_steps: int = 75
    batch_size: int = 16
    mid_weights: tuple[tuple[str, float], ...] = (("robot", 0.4), ("human", 0.6))
    held_out: float = 0.2
    eval_windows: int = 24


def full_config() -> StudyConfig:
    data = DataConfig(sources=(Source("robot", "PutInBowl", 24), Source("human", "PutInBowl", 16, "human")))
    return StudyConfig(data=data)


def quick_config() -> StudyConfig:
    data = DataConfig(sources=(Source("robot", "PutInBowl", 2), Source("human", "PutInBowl", 1, "human")))
    return StudyConfig(data=data, seeds=(0, 1), mid_steps=6, ft_steps=4, batch_size=8, eval_windows=4,
                       held_out=0.5)


def run(cfg: StudyConfig, *, progress: bool = False) -> dict[str, Any]:
    """Train FLOMO w/ Video per seed and measure the shares; returns rows and arrays."""
    windows, _ = latent_windows(cfg.data, progress=progress)
    train_idx, test_idx = split_episodes(windows, cfg.held_out)
    train_w = windows.subset(train_idx)
    norm = action_normalizer(windows)  # dataset stats over all episodes, as a LeRobot stats.json
    test_batch = norm.normalize(windows.batch(test_idx[: cfg.eval_windows]))
    config = FlomoConfig.from_preset(cfg.preset, variant="flomo_video", device="cpu",
                                     flow_frames=cfg.data.flow_frames, cameras=cfg.data.cameras, **latent_shape(windows),
                                     **dict(cfg.overrides))
    data_key = {"data": cfg.data, "train": len(train_idx), "held_out": cfg.held_out}
    per_seed, records = [], []
    for seed in cfg.seeds:
        policy, rec = train_two_stage(config, train_w, mid_steps=cfg.mid_steps, ft_steps=cfg.ft_steps, seed=seed,
                                      data_key=data_key, mid_weights=dict(cfg.mid_weights),
                                      ft_weights={"robot": 1.0}, normalizer=norm, batch_size=cfg.batch_size,
                                      progress=progress)
        per_seed.append(action_attention_shares(policy, test_batch, seed=seed))
        records.append(rec)
    shares = np.stack(per_seed)  # [S, L, G]
    return {"shares": shares, "records": records, "n_train": len(train_idx), "n_test": len(test_batch[keys.TASK]),
            "config": config}


def summarise(shares: np.ndarray) -> dict[str, Any]:
    """Per-layer rows and the layer-averaged motion/video ratio (per seed and mean)."""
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
    return {
        "rows": rows,
        "ratio_motion_over_video_per_seed": ratio.tolist(),
        "ratio_motion_over_video_mean": float(ratio.mean()),
        "layer_avg_share": {g: float(avg[:, i].mean()) for i, g in enumerate(MODALITIES)},
        "late_layers_share": {g: float(late[:, i].mean()) for i, g in enumerate(MODALITIES)},
        "motion_gt_video_late_all_seeds": bool((late[:, 1] > late[:, 2]).all()),
        "paper": dict(PAPER),
    }
