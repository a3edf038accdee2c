"""Being-M0.7 study (notebook ``06_being_latent_wam``): Table 1 on G1 loco-manipulation.

Pipeline (every artifact through :mod:`wamlab.cache`, so a second run reuses it):

1. **Data** (:func:`collect_data`): scripted-expert robot episodes of the long-horizon
   loco-manipulation tasks (``MovePick``, ``PickMovePlace``) for post-training, a few more
   at the evaluation seeds as a held-out test set, and human-embodiment episodes
   (``CollectConfig(embodiment="human")``: video + motion, no actions) of
   ``MovePick``, ``PickMovePlace``, ``MovePickMovePlace`` at other seeds.
2. **Streams** (:func:`corpus`, §3.2 ``D = D_VM u D_V u D_M``): paired video-motion (the
   robot trajectories' video + motion and the first human episodes), video-only (human
   episodes with their motion hidden, as egocentric video without body capture) and
   motion-only (human episodes with their video hidden, as mocap). The visual latents are
   the frozen ``semantic`` encoder's tokens (weak at cpu scale, used anyway as the paper's
   frozen DINO stand-in), computed once per dataset and cached.
3. **Pretraining** (§3.4) of the prior on the mixture (``full``) and, for the ablation, on
   the robot trajectories' video-motion only (``robot_only``: no human, no motion-only data).
4. **Post-training** (§3.4) of prior + action expert on the robot episodes:
   ``being`` (from ``full``), ``being_no_human`` (from ``robot_only``),
   ``being_no_pretrain`` (from scratch); and the single-expert flow DiT of the harness
   (``flow_dit``, GR00T-like) on the same episodes for the same number of steps.
   Independent trainings run in two processes (one torch thread each).
5. **Closed loop** (:func:`evaluate_all`): ``wamlab.evaluate.evaluate`` on held-out seeds,
   SR and task progress per (method, task), resumable per cell (:func:`wamlab.cache.cached_json`).
6. **Predicted future motion vs ground truth** (:func:`motion_prediction`) on held-out
   windows, and **cached-prior timing** (:func:`query_latency`).

Paper's Table 1 (real G1, 5 trials per cell): GR00T-N1.6 2/15, Psi0 3/15, Being-M0.7 7/15.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset

from wamlab import keys
from wamlab.cache import cached, cached_dataset, cached_json, manifest, policy_module
from wamlab.data import WamDataset
from wamlab.data.collect import CollectConfig
from wamlab.data.normalize import Normalizer
from wamlab.data.windows import WindowDataset
from wamlab.encoders.registry import build_encoder, effective_preset, get_encoder
from wamlab.evaluate import evaluate, load_for_eval
from wamlab.models.being import data as bd
from wamlab.models.being.inference import measure_latency
from wamlab.models.being.prepare import dataset_episodes
from wamlab.parallel import run_jobs
from wamlab.policy import make_config, make_policy
from wamlab.prepare import frame_features
from wamlab.sim.motion import decode_head_position, decode_local_ee
from wamlab.train import TrainConfig, load_policy, train

__all__ = [
    "PAPER_TABLE1",
    "BeingStudyConfig",
    "build_frozen_encoder",
    "collect_data",
    "corpus",
    "evaluate_all",
    "load_episodes",
    "motion_prediction",
    "query_latency",
    "rollout_with_rerun",
    "table1",
    "train_all",
]


def _code() -> tuple[str, ...]:
    """Cache roots of the trained policies and their evaluations: this study (it defines the
    builds) and the two models it reaches by name through the policy registry."""
    return (__name__, policy_module("being"), policy_module("flow_dit"))


PAPER_TABLE1 = {  # Being-M0.7 Table 1 (real Unitree G1; successes / trials)
    "GR00T-N1.6": {"Mirror (Near)": "1/5", "Mirror (Far)": "0/5", "Fish": "1/5", "Overall": "2/15"},
    "Psi0": {"Mirror (Near)": "0/5", "Mirror (Far)": "1/5", "Fish": "2/5", "Overall": "3/15"},
    "Being-M0.7": {"Mirror (Near)": "3/5", "Mirror (Far)": "1/5", "Fish": "3/5", "Overall": "7/15"},
}

METHODS = ("flow_dit", "being_no_pretrain", "being_no_human", "being")
METHOD_LABELS = {
    "flow_dit": "flow DiT (GR00T-like, harness)",
    "being_no_pretrain": "Being w/o pretraining",
    "being_no_human": "Being w/o human & motion-only data",
    "being": "Being-M0.7 (ours, cpu)",
}


@dataclasses.dataclass(frozen=True)
class BeingStudyConfig:
    """Budgets of the study (``make(quick)`` gives the CI / full settings)."""

    quick: bool = False
    seed: int = 0
    preset: str = "cpu"
    tasks: tuple[str, ...] = ("MovePick", "PickMovePlace")
    human_tasks: tuple[str, ...] = ("MovePick", "PickMovePlace", "MovePickMovePlace")
    robot_episodes: int = 10
    test_episodes: int = 2
    human_paired: int = 6
    human_video: int = 3
    human_motion: int = 3
    human_seed: int = 500
    eval_seed: int = 1000
    pretrain_steps: int = 400
    posttrain_steps: int = 300
    batch_size: int = 16
    pretrain_lr: float = 5e-4
    posttrain_lr: float = 3e-4
    warmup_steps: int = 30
    weight_decay: float = 0.05
    eval_episodes: int = 5
    eval_max_steps: tuple[int, ...] = (160, 240)
    workers: int = 2
    window_stride: int = 1

    @classmethod
    def make(cls, quick: bool = False, seed: int = 0, **overrides: Any) -> BeingStudyConfig:
        if quick:
            base = dict(robot_episodes=1, test_episodes=1, human_paired=1, human_video=1, human_motion=1,
                        pretrain_steps=3, posttrain_steps=3, batch_size=4, eval_episodes=1,
                        eval_max_steps=(12, 12), tasks=("MovePick", "PickMovePlace"),
                        human_tasks=("MovePick",), window_stride=4, warmup_steps=1, workers=1)
        else:
            base = {}
        base.update(overrides)
        return cls(quick=quick, seed=seed, **base)

    def policy_overrides(self) -> dict[str, Any]:
        """Being config overrides: CPU, and the token width of the frozen encoder actually
        used (``wamlab figures --quick`` swaps in the tiny ``test`` encoder preset)."""
        pc = make_config("being", self.preset)
        return {"device": "cpu", "latent_dim": encoder_dim(pc.encoder, pc.encoder_preset)}


_ENCODER_DIM: dict[tuple[str, str], int] = {}


def build_frozen_encoder(cfg: BeingStudyConfig) -> None:
    """The explicit build of the frozen encoder the study's Being policies load (trained and
    cached once if missing; their constructors never train it)."""
    pc = make_config("being", cfg.preset)
    build_encoder(pc.encoder, pc.encoder_preset, progress=False)


def encoder_dim(encoder: str, preset: str) -> int:
    """Token width of the frozen encoder ``get_encoder(encoder, preset)`` returns here."""
    key = (encoder, effective_preset(preset))
    if key not in _ENCODER_DIM:
        enc = get_encoder(encoder, preset, train_if_missing=True)  # the study's explicit build
        with torch.no_grad():
            _ENCODER_DIM[key] = int(enc(torch.zeros(1, 3, 64, 64)).shape[-1])
    return _ENCODER_DIM[key]


# ----------------------------------------------------------------------------------
# data


def _collect_cfgs(cfg: BeingStudyConfig) -> dict[str, Any]:
    out = {}
    for t in cfg.tasks:
        out[f"robot/{t}"] = CollectConfig(task=t, episodes=cfg.robot_episodes, seed=cfg.seed)
        out[f"test/{t}"] = CollectConfig(task=t, episodes=cfg.test_episodes, seed=cfg.eval_seed)
    n_h = cfg.human_paired + cfg.human_video + cfg.human_motion
    for t in cfg.human_tasks:
        out[f"human/{t}"] = CollectConfig(task=t, episodes=n_h, embodiment="human",
                                          seed=cfg.human_seed + cfg.seed)
    return out


def _collect_one(cc: CollectConfig) -> str:
    return str(cached_dataset(cc, progress=False))


def collect_data(cfg: BeingStudyConfig) -> dict[str, Path]:
    """Dataset folders: ``robot/<task>``, ``test/<task>``, ``human/<task>`` (cached)."""
    items = list(_collect_cfgs(cfg).items())
    paths = run_jobs([(_collect_one, (c,)) for _, c in items], workers=cfg.workers)
    return {name: Path(p) for (name, _), p in zip(items, paths)}


def load_episodes(path: str | os.PathLike, *, encoder: str = "semantic", encoder_preset: str = "cpu",
                  pool: int = 2, source: str = "") -> list[bd.Episode]:
    """A dataset's episodes with the frozen encoder's latents, pooled to ``pool`` (the
    tokens of every frame are cached once per (dataset, encoder) by
    :func:`wamlab.prepare.frame_features`, shared with ``wamlab train being``)."""
    tokens = frame_features(path, encoder, "head", preset=effective_preset(encoder_preset), progress=False)
    return dataset_episodes(WamDataset(path), tokens, pool, source=source)


_CORPUS: dict[Any, dict[str, list[bd.Episode]]] = {}


def corpus(cfg: BeingStudyConfig, paths: dict[str, Path]) -> dict[str, list[bd.Episode]]:
    """Streams: ``robot`` (with actions), ``human_vm``, ``human_v``, ``human_m``, ``test``.

    Memoised per process (the episodes are read-only)."""
    key = (cfg, tuple(sorted((k, str(v)) for k, v in paths.items())))
    if key not in _CORPUS:
        _CORPUS[key] = _corpus(cfg, paths)
    return _CORPUS[key]


def _corpus(cfg: BeingStudyConfig, paths: dict[str, Path]) -> dict[str, list[bd.Episode]]:
    pc = make_config("being", cfg.preset, **cfg.policy_overrides())
    kw = dict(encoder=pc.encoder, encoder_preset=pc.encoder_preset, pool=pc.visual_pool)
    out: dict[str, list[bd.Episode]] = {"robot": [], "test": [], "human_vm": [], "human_v": [], "human_m": []}
    for name, p in sorted(paths.items()):
        kind = name.split("/")[0]
        eps = load_episodes(p, source=name, **kw)
        if kind in ("robot", "test"):
            out[kind] += eps
        else:
            a, b = cfg.human_paired, cfg.human_paired + cfg.human_video
            out["human_vm"] += eps[:a]
            out["human_v"] += [e.without(motion=True) for e in eps[a:b]]
            out["human_m"] += [e.without(video=True) for e in eps[b:]]
    return out


def windows(episodes: Sequence[bd.Episode], pc, *, with_query: bool, stride: int = 1) -> bd.BeingWindows:
    """:class:`~wamlab.models.being.data.BeingWindows` for a Being config."""
    offsets = tuple(range(0, pc.refresh_every, pc.n_action_steps)) if with_query else (0,)
    eps = list(episodes) if with_query else [dataclasses.replace(e, action=None) for e in episodes]
    return bd.BeingWindows(eps, context=pc.context, future=pc.future, decimation=pc.decimation,
                           horizon=pc.chunk_size, query_offsets=offsets, progress_horizon=pc.progress_horizon,
                           latent_shape=(pc.tokens_per_frame, pc.latent_dim), state_dim=pc.state_dim,
                           action_dim=pc.action_dim, stride=stride,
                           query_pool=None if pc.query_grid == pc.visual_pool else pc.query_grid)


def compute_stats(streams: dict[str, list[bd.Episode]], pc, max_windows: int = 3000) -> dict[str, Any]:
    """Standardisation stats: latents (per channel), window motion, state and action."""
    lat = np.concatenate([e.latents.reshape(-1, e.latents.shape[-1]) for s in ("robot", "human_vm", "human_v")
                          for e in streams[s] if e.latents is not None])
    mo_eps = [e for s in ("robot", "human_vm", "human_m") for e in streams[s] if e.keypoints is not None]
    w = windows(mo_eps, pc, with_query=False)
    idx = np.linspace(0, len(w) - 1, min(len(w), max_windows)).astype(int)
    mot = np.concatenate([w[int(i)][bd.WINDOW_MOTION].numpy() for i in idx])
    state = np.concatenate([e.state for e in streams["robot"]])
    action = np.concatenate([e.action for e in streams["robot"]])
    return {"latent_mean": lat.mean(0).tolist(), "latent_std": lat.std(0).tolist(),
            "motion_mean": mot.mean(0).tolist(), "motion_std": mot.std(0).tolist(),
            "state": {"mean": state.mean(0).tolist(), "std": state.std(0).tolist()},
            "action": {"q01": np.quantile(action, 0.01, axis=0).tolist(),
                       "q99": np.quantile(action, 0.99, axis=0).tolist()}}


def normalizer(stats: dict[str, Any]):
    """State z-score and action quantile normalisation, outside the model (DESIGN.md)."""
    return Normalizer({keys.OBS_STATE: stats["state"], keys.ACTION: stats["action"]},
                      {keys.OBS_STATE: "zscore", keys.ACTION: "quantile"})


# ----------------------------------------------------------------------------------
# training jobs (each a cached artifact; run in worker processes)


def _train_cfg(cfg: BeingStudyConfig, steps: int, lr: float, work: Path):
    return TrainConfig(steps=steps, batch_size=cfg.batch_size, lr=lr, weight_decay=cfg.weight_decay,
                       warmup_steps=min(cfg.warmup_steps, max(0, steps - 1)), grad_clip=1.0,
                       seed=cfg.seed, out_dir=str(work), progress=False, log_every=max(1, min(25, steps)))


def _job_key(cfg: BeingStudyConfig, job: str) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    for k in ("quick", "workers", "eval_episodes", "eval_max_steps"):
        d.pop(k)
    return {"job": job, "study": d, "policy": cfg.policy_overrides()}


def _run_job(cfg: BeingStudyConfig, job: str, paths: dict[str, str]) -> str:
    """Build one training artifact; returns its path."""
    return str(_train_job(cfg, job, {k: Path(v) for k, v in paths.items()}))


def _train_job(cfg: BeingStudyConfig, job: str, paths: dict[str, Path]) -> Path:
    torch.manual_seed(cfg.seed)

    def build(work: Path) -> dict[str, Any]:
        streams = corpus(cfg, paths)
        pc0 = make_policy("being", preset=cfg.preset, **cfg.policy_overrides()).config
        stats = compute_stats(streams, pc0)
        norm = normalizer(stats)
        if job == "flow_dit":
            return _train_flow_dit(cfg, paths, norm, work)
        stage = "pretrain" if job.startswith("pretrain") else "posttrain"
        pol = make_policy("being", preset=cfg.preset, stage=stage, **cfg.policy_overrides())
        pol.set_stats(stats["latent_mean"], stats["latent_std"], stats["motion_mean"], stats["motion_std"])
        c = pol.config
        if stage == "pretrain":
            names = ("robot", "human_vm", "human_v", "human_m") if job == "pretrain_full" else ("robot",)
            data = ConcatDataset([windows(streams[n], c, with_query=False, stride=cfg.window_stride)
                                  for n in names if streams[n]])
            steps, lr = cfg.pretrain_steps, cfg.pretrain_lr
        else:
            init = {"being": "pretrain_full", "being_no_human": "pretrain_robot_only"}.get(job)
            if init is not None:
                prior_path = _train_job(cfg, init, paths)
                pre, _ = load_policy(prior_path, device="cpu")
                pol.load_state_dict(pre.state_dict())
            data = windows(streams["robot"], c, with_query=True, stride=cfg.window_stride)
            steps, lr = cfg.posttrain_steps, cfg.posttrain_lr
        res = train(pol, data, _train_cfg(cfg, steps, lr, work), normalizer=norm)
        return {"metrics": res.metrics, "steps": res.step, "wall_s": res.wall_s, "samples": len(data)}

    return cached(f"being/train/{job}", _job_key(cfg, job), build, code=_code())


def _train_flow_dit(cfg: BeingStudyConfig, paths: dict[str, Path], norm, work: Path) -> dict[str, Any]:
    ref = make_policy("being", preset=cfg.preset, **cfg.policy_overrides()).config
    pol = make_policy("flow_dit", preset="cpu", text_encoder="auto", device="cpu", state_dim=ref.state_dim,
                      action_dim=ref.action_dim, chunk_size=ref.chunk_size, n_action_steps=ref.n_action_steps)
    c = pol.config
    sets = [WindowDataset(WamDataset(paths[f"robot/{t}"]), context=1, horizon=c.chunk_size,
                          keys=[keys.OBS_STATE, keys.image_key("head")]) for t in cfg.tasks]
    data = ConcatDataset(sets)
    res = train(pol, data, _train_cfg(cfg, cfg.posttrain_steps, cfg.posttrain_lr, work), normalizer=norm)
    return {"metrics": res.metrics, "steps": res.step, "wall_s": res.wall_s, "samples": len(data)}


def train_all(cfg: BeingStudyConfig, paths: dict[str, Path]) -> dict[str, Path]:
    """Every checkpoint of the study (two rounds of parallel jobs; cached)."""
    rounds = [("pretrain_full", "pretrain_robot_only"), ("being", "being_no_human", "being_no_pretrain", "flow_dit")]
    sp = {k: str(v) for k, v in paths.items()}
    out: dict[str, Path] = {}
    for jobs in rounds:
        built = run_jobs([(_run_job, (cfg, j, sp)) for j in jobs], workers=cfg.workers)
        out.update({j: Path(p) for j, p in zip(jobs, built)})
    return out


def train_metrics(ckpts: dict[str, Path]) -> dict[str, Any]:
    """The training summary stored with each artifact (final window means, wall time)."""
    return {k: manifest(p).get("result") for k, p in ckpts.items()}


# ----------------------------------------------------------------------------------
# closed loop


def evaluate_all(cfg: BeingStudyConfig, ckpts: dict[str, Path], methods: Sequence[str] = METHODS,
                 log=print) -> list[dict[str, Any]]:
    """SR / TP per (method, task) on ``eval_episodes`` held-out seeds (cached per cell)."""
    rows = []
    for m in methods:
        for t, max_steps in zip(cfg.tasks, cfg.eval_max_steps):
            conf = {"ckpt": str(ckpts[m]), "task": t, "episodes": cfg.eval_episodes, "seed": cfg.eval_seed,
                    "max_steps": max_steps}

            def compute(m=m, t=t, max_steps=max_steps) -> dict[str, Any]:
                t0 = time.perf_counter()
                build_frozen_encoder(cfg)
                r = evaluate(str(ckpts[m]), t, episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                             workers=min(cfg.workers, cfg.eval_episodes), max_steps=max_steps, progress=False,
                             device="cpu")
                return {"method": m, "task": t, "trials": r.n, "successes": int(sum(e.success for e in r.episodes)),
                        "sr": r.success_rate, "tp": r.task_progress, "subtask_success": r.subtask_success,
                        "mean_steps": r.mean_steps, "latency_ms": r.latency_ms, "max_steps": max_steps,
                        "wall_s": time.perf_counter() - t0}

            row = cached_json("being/eval", conf, compute, code=_code())
            log(f"{m:>18} {t:>14}: {row['successes']}/{row['trials']} success, TP {row['tp']:.2f} "
                f"({row['wall_s']:.0f} s)")
            rows.append(row)
    return rows


def table1(rows: Sequence[dict[str, Any]], tasks: Sequence[str]) -> list[dict[str, Any]]:
    """Table-1-style rows: successes/trials per task and overall, mean TP."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = {r["task"]: r for r in rows if r["method"] == m}
        s = sum(rs[t]["successes"] for t in tasks)
        n = sum(rs[t]["trials"] for t in tasks)
        row = {"method": METHOD_LABELS.get(m, m)}
        for t in tasks:
            row[t] = f"{rs[t]['successes']}/{rs[t]['trials']}"
            row[f"{t} TP"] = round(rs[t]["tp"], 3)
        row["Overall"] = f"{s}/{n}"
        row["Overall SR"] = s / n if n else float("nan")
        row["mean TP"] = float(np.mean([rs[t]["tp"] for t in tasks]))
        out.append(row)
    return out


# ----------------------------------------------------------------------------------
# predicted future vs ground truth


@torch.no_grad()
def motion_prediction(cfg: BeingStudyConfig, ckpts: dict[str, Path], test: Sequence[bd.Episode],
                      methods: Sequence[str] = ("being_no_pretrain", "being_no_human", "being"),
                      n_windows: int = 48, examples: int = 3) -> dict[str, Any]:
    """Prior rollouts from held-out context windows vs the true future.

    Errors over the future frames (metres): head position ``g`` (ADE and final), local
    hands (mean over frames and both hands) and the cosine similarity of the predicted
    future visual latents to the true ones; the reference ``constant`` repeats the last
    context frame (no motion, same view). Returns the numbers and a few example windows.
    """
    out: dict[str, Any] = {"metrics": {}, "examples": []}
    first = load_policy(ckpts[methods[0]], device="cpu")[0]
    c = first.config
    w = windows(test, c, with_query=False)
    idx = np.linspace(0, len(w) - 1, min(n_windows, len(w))).astype(int)
    samples = [w[int(i)] for i in idx]
    keep = [s for s in samples if not bool(s[bd.WINDOW_PAD].any())] or samples
    K = c.context
    z = torch.stack([s[bd.WINDOW_LATENTS] for s in keep])
    m = torch.stack([s[bd.WINDOW_MOTION] for s in keep]).double().numpy()
    tasks = [s[keys.TASK] for s in keep]
    g_true, ee_true = decode_head_position(m), decode_local_ee(m)

    def metrics(m_pred: np.ndarray, z_pred: torch.Tensor) -> dict[str, float]:
        g, ee = decode_head_position(m_pred), decode_local_ee(m_pred)
        dg = np.linalg.norm(g[:, K:] - g_true[:, K:], axis=-1)
        dh = np.linalg.norm(ee[:, K:, :2] - ee_true[:, K:, :2], axis=-1)
        cos = torch.nn.functional.cosine_similarity(z_pred[:, K:].float(), z[:, K:].float(), dim=-1)
        return {"head_ade_m": float(dg.mean()), "head_fde_m": float(dg[:, -1].mean()),
                "hands_err_m": float(dh.mean()), "latent_cos": float(cos.mean())}

    const = np.concatenate([m[:, :K], np.repeat(m[:, K - 1:K], m.shape[1] - K, axis=1)], axis=1)
    const[:, K:, 0:2] = 0.0  # no planar motion, no turning
    const[:, K:, 3] = 0.0
    z_const = torch.cat([z[:, :K], z[:, K - 1:K].expand(-1, z.shape[1] - K, -1, -1)], dim=1)
    out["metrics"]["constant"] = metrics(const, z_const)
    preds = {}
    for meth in methods:
        pol = load_policy(ckpts[meth], device="cpu")[0]
        g = torch.Generator().manual_seed(cfg.seed)
        cache = pol.prior_rollout(z[:, :K], torch.from_numpy(m[:, :K]).float(), tasks, generator=g)
        mp = cache.motion.double().numpy()
        zp = cache.latents * pol.latent_std + pol.latent_mean
        out["metrics"][meth] = metrics(mp, zp)
        preds[meth] = mp
    order = np.argsort(-np.linalg.norm(g_true[:, -1] - g_true[:, K - 1], axis=-1))[:examples]
    for i in order:
        ex = {"task": tasks[i], "true_g": g_true[i].tolist(), "true_hands": ee_true[i, :, :2].tolist()}
        for meth, mp in preds.items():
            ex[f"{meth}_g"] = decode_head_position(mp[i]).tolist()
            ex[f"{meth}_hands"] = decode_local_ee(mp[i])[:, :2].tolist()
        out["examples"].append(ex)
    out["windows"] = len(keep)
    out["context"] = K
    return out


def query_latency(ckpt: str | os.PathLike, reps: int = 20) -> dict[str, float]:
    """Cached-prior query vs recompute on a trained checkpoint (same process, 1 thread)."""
    torch.set_num_threads(1)
    policy = load_policy(ckpt, device="cpu")[0]
    build_encoder(policy.config.encoder, policy.config.encoder_preset, progress=False)  # loaded on first use
    return measure_latency(policy, reps=reps)


def rollout_with_rerun(cfg: BeingStudyConfig, ckpt: str | os.PathLike, task: str, rrd: str | os.PathLike,
                       max_steps: int | None = None) -> dict[str, Any]:
    """One closed-loop episode logged to a Rerun ``.rrd``; refresh / query timings of the runtime."""
    build_frozen_encoder(cfg)
    pol, norm, _ = load_for_eval(ckpt, device="cpu")
    r = evaluate(pol, task, episodes=1, seed=cfg.eval_seed, normalizer=norm, workers=1, progress=False,
                 rerun_save=rrd, max_steps=max_steps)
    rt = pol.runtime
    return {"task": task, "success": bool(r.episodes[0].success), "progress": r.episodes[0].progress,
            "steps": r.episodes[0].steps, "refreshes": len(rt.refresh_ms), "queries": len(rt.query_ms),
            "refresh_ms_mean": float(np.mean(rt.refresh_ms)) if rt.refresh_ms else None,
            "query_ms_mean": float(np.mean(rt.query_ms)) if rt.query_ms else None,
            "refresh_steps": list(rt.refresh_steps), "rrd": str(rrd)}
