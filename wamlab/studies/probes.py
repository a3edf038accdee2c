"""LaST 1.0 ridge probes (Table III), success by latent target (Fig. 3a), ablations
(Table IV, Fig. 3c/e/f) and generalization (Table VI) on wamlab's tabletop task.

Protocol (LaST 1.0 §IV-B.1, scaled to a 2-core CPU):

1. **Data**: scripted-expert episodes of one task (default ``PushToMark``) from
   :func:`wamlab.cache.cached_dataset`; the first ``train_episodes`` train the policies,
   the last ``probe_episodes`` are **held out**: no policy ever sees them, and the probes
   are fit and scored on them only.
2. **Policies**: one LaST policy (:mod:`wamlab.models.last`) per variant -- latent target
   ``geometry_registers`` / ``geometry_pooled`` / ``reconstruction`` / ``semantic`` /
   ``none`` and the ablations of :data:`ABLATIONS` -- trained by :func:`wamlab.train.train`
   through :func:`wamlab.cache.cached` (a second run reuses the checkpoints), same seed,
   data order and steps for all.
3. **Timestep-aligned probes**: for every window ``t`` of the held-out episodes the frozen
   policy samples its future latents (K = 4 Euler steps, fixed noise, latent branch kept);
   the predicted latent of future frame ``f`` (both arms, flattened) is paired with the
   relative position ``r_{t+delta_f} = p_obj - p_ee`` at that frame, from the recorded
   privileged state (``observation.environment_state``): the object is the task object
   that moves most in the episode, the end effector the palm that comes closest to it.
   One linear ridge probe (scikit-learn ``RidgeCV``, alpha chosen by its efficient
   leave-one-out CV inside the training folds, features standardised in-fold) maps
   latents to ``r`` for all ``f``; it is scored by ``GroupKFold`` **over held-out
   episodes** (no episode is in both the fit and the score of a fold). Reported: the mean
   3-D Euclidean error in cm over samples and future steps, and per step.
   References in the same table: the probe of the *true* target latents (the encoder
   on the real future frames: what the target holds), the probe of the action tokens'
   final hidden states at the matched horizon step (defined for every variant, also the
   no-latent one), and a constant predictor (the training folds' mean ``r``).
4. **Success**: closed-loop rollouts (:func:`wamlab.evaluate.evaluate`) on seeds never
   used for data; success rate (SR) and task progress beside the probe error.
5. **Generalization**: the main policy under extra randomization axes of the sim
   (``object``, ``background``, ``distractors``) -- see :data:`OOD_AXES`.

Every cell (training, probe, evaluation) is cached, so an interrupted sweep resumes.
Paper numbers are in :data:`PAPER` (labelled as the paper's; never used in computation).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.cache import cached, cached_dataset, cached_json, manifest, policy_module
from wamlab.data.collect import CollectConfig
from wamlab.data.normalize import Normalizer
from wamlab.data.reader import WamDataset
from wamlab.data.windows import WindowDataset, collate
from wamlab.evaluate import evaluate
from wamlab.models.last.config import LaSTConfig
from wamlab.models.last.targets import LatentTable, LatentWindows, cached_latents, target_shape
from wamlab.policy import make_policy
from wamlab.seeds import HELD_OUT_SEED
from wamlab.sim.tasks import get_task
from wamlab.train import TrainConfig, load_policy, train

__all__ = [
    "ABLATIONS",
    "CORE",
    "OOD_AXES",
    "PAPER",
    "PAPER_OOD_NAME",
    "ProbeStudy",
    "ablation_rows",
    "core_rows",
    "dataset",
    "generalization_rows",
    "json_records",
    "oracle_probe",
    "policy_config",
    "probe_arrays",
    "probe_variant",
    "relative_positions",
    "ridge_probe",
    "split_episodes",
    "success",
    "train_variant",
]


CORE = ("geometry_registers", "geometry_pooled", "reconstruction", "semantic", "none")
"""Latent targets of Table III / Fig. 3a (wamlab stand-ins, see wamlab.models.last.targets)."""

ABLATIONS: dict[str, dict[str, Any]] = {
    "lambda_0.5": {"lambda_lat": 0.5},
    "lambda_1.0": {"lambda_lat": 1.0},
    "F_1": {"num_future_frames": 1},
    "F_2": {"num_future_frames": 2},
    "F_8": {"num_future_frames": 8},
    "coupled": {"mask": "coupled"},
    "rope_3d": {"rope": "3d"},
    "rope_2d": {"rope": "2d"},
    "rope_1d": {"rope": "1d"},
    "dense": {"ffn": "dense"},
}
"""One change each on top of the default (geometry registers, lambda 0.1, F 4, decoupled,
4D-RoPE, MoE); lambda = 0 is the ``none`` row of :data:`CORE` (with the decoupled mask a
zero-weight latent branch cannot change the actions)."""

OOD_AXES: dict[str, tuple[str, ...]] = {
    "original": (),
    "object": ("object",),
    "background": ("background",),
    "distractors": ("distractors",),
}
"""Extra randomization axes on top of the task's own (``position``) for Table VI. The paper's
"background" OOD scatters distractors (``distractors`` here); wamlab's ``background`` axis
changes textures and lighting. Position OOD needs placements outside the training range,
which the sim's ``position`` axis (already on in training) cannot give."""

PAPER_OOD_NAME = {"original": "original", "object": "object", "distractors": "background"}
"""Our Table VI condition -> the paper's name for it (its "background" OOD is our
``distractors``; our texture/lighting ``background`` axis has no paper counterpart)."""

PAPER: dict[str, Any] = {
    "table_iii_error_cm": {"geometry_registers": 0.23, "geometry_pooled": 0.29,
                           "reconstruction": 1.88, "semantic": 2.69, "uni3d_pointcloud": 0.77},
    "fig3a_sr": {"geometry_registers": 92.0, "geometry_pooled": 89.6, "reconstruction": 85.4,
                 "semantic": 83.6, "none": 81.8, "uni3d_pointcloud": 87.8},
    "table_iv_lambda_sr": {"0": 81.8, "0.1": 92.0, "0.5": 89.2, "1.0": 87.8},
    "table_iv_F_sr": {"1": 88.2, "2": 89.8, "4": 92.0, "8": 90.4},
    "fig3c_mask_sr": {"decoupled": 92.0, "coupled": 89.2},
    "fig3e_rope_sr": {"4d": 92.0, "3d": 88.8, "2d": 86.2, "1d": 84.4},
    "fig3f_ffn_sr": {"moe": 92.0, "dense": 89.2},
    "table_vi_sr": {"original": 70.0, "object": 55.0, "background": 70.0, "position": 50.0},
    "source": "LaST 1.0, Tables III, IV, VI and Fig. 3 (RLBench / real Put Object in Bag)",
}

_PAPER_ROW = {  # variant -> (paper probe error, paper SR)
    "geometry_registers": ("geometry_registers", "geometry_registers"),
    "geometry_pooled": ("geometry_pooled", "geometry_pooled"),
    "reconstruction": ("reconstruction", "reconstruction"),
    "semantic": ("semantic", "semantic"),
    "none": (None, "none"),
}


@dataclass(frozen=True)
class ProbeStudy:
    """Settings of the whole study (the cache keys include them)."""

    task: str = "PushToMark"
    train_episodes: int = 36
    probe_episodes: int = 12
    seed: int = 0
    preset: str = "cpu"
    policy_overrides: tuple[tuple[str, Any], ...] = ()
    steps: int = 400
    batch_size: int = 16
    lr: float = 3e-4
    warmup_steps: int = 40
    eval_episodes: int = 8
    eval_max_steps: int = 120
    eval_seed: int = HELD_OUT_SEED
    probe_batch: int = 64
    probe_stride: int = 3
    workers: int = 2

    def __post_init__(self) -> None:
        for f in ("train_episodes", "probe_episodes", "steps", "batch_size", "eval_episodes",
                  "eval_max_steps", "probe_batch", "probe_stride", "workers"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ProbeStudy.{f} must be an int >= 1, got {v!r}")
        if self.probe_episodes < 2:
            raise ValueError(f"ProbeStudy.probe_episodes must be >= 2 (the probe is scored by "
                             f"GroupKFold over held-out episodes), got {self.probe_episodes}")

    @classmethod
    def quick(cls, seed: int = 0) -> ProbeStudy:
        """Tiny settings that exercise every code path (CI, ``QUICK=1``)."""
        return cls(train_episodes=3, probe_episodes=2, seed=seed, steps=4, batch_size=4,
                   warmup_steps=0, eval_episodes=1, eval_max_steps=8, probe_batch=32, workers=1,
                   policy_overrides=(("n_layers", 1), ("dim", 32), ("n_heads", 1), ("patch_hidden", 8)))

    def training_identity(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("eval_episodes", "eval_max_steps", "eval_seed", "probe_batch", "probe_stride", "workers"):
            d.pop(k)
        return d


# ----------------------------------------------------------------------------------
# data


_DATASETS: dict[tuple[str, int, int], Path] = {}


def dataset(study: ProbeStudy, progress: bool = False) -> Path:
    """The collected episodes (train + held-out), through the artifact cache.

    Resolved once per process: every later cell of the same run uses that folder even if
    the sim / data sources change meanwhile (which would change the cache key).
    """
    ident = (study.task, study.train_episodes + study.probe_episodes, study.seed)
    if ident not in _DATASETS or not _DATASETS[ident].is_dir():
        cfg = CollectConfig(task=study.task, episodes=ident[1], seed=study.seed)
        _DATASETS[ident] = cached_dataset(cfg, workers=study.workers, progress=progress)
    return _DATASETS[ident]


def split_episodes(study: ProbeStudy) -> tuple[list[int], list[int]]:
    """(policy-training episodes, held-out probe episodes): disjoint, by episode index."""
    n = study.train_episodes
    return list(range(n)), list(range(n, n + study.probe_episodes))


def relative_positions(env_state: np.ndarray, names: Sequence[str]) -> tuple[np.ndarray, str, str]:
    """``r_t = p_obj - p_ee`` ``[T, 3]`` (metres) of one episode, and the names used.

    The object is the task object (any ``<name>.x`` column other than the palms and the
    base) that moves most over the episode; the end effector is the palm that comes
    closest to it.
    """
    cols = {n: i for i, n in enumerate(names)}
    objects = [n[:-2] for n in names if n.endswith(".x") and not n.startswith(("left_palm", "right_palm", "base"))]
    if not objects:
        raise ValueError("relative_positions: the environment state names no object")

    def pos(obj: str) -> np.ndarray:
        return env_state[:, [cols[f"{obj}.x"], cols[f"{obj}.y"], cols[f"{obj}.z"]]].astype(np.float64)

    moved = [float(np.linalg.norm(pos(o) - pos(o)[:1], axis=1).max()) for o in objects]
    obj = objects[int(np.argmax(moved))]
    p_obj = pos(obj)
    dists = {s: float(np.linalg.norm(pos(s) - p_obj, axis=1).min()) for s in ("left_palm", "right_palm")}
    ee = min(dists, key=dists.get)
    return p_obj - pos(ee), obj, ee


# ----------------------------------------------------------------------------------
# policies


def policy_config(study: ProbeStudy, root: Path, latent_target: str, **changes: Any):
    """The LaST config of a variant: preset + overrides + sizes from data and target."""
    ds = WamDataset(root)
    feats = ds.features
    values: dict[str, Any] = {"action_dim": int(np.prod(feats[keys.ACTION].shape)),
                              "state_dim": int(np.prod(feats[keys.OBS_STATE].shape)),
                              "latent_target": latent_target, "device": "cpu"}
    values.update(dict(study.policy_overrides))
    values.update(changes)
    if latent_target != "none":
        r, d = target_shape(latent_target)
        values["latent_tokens"], values["latent_token_dim"] = r, d
        base = LaSTConfig.PRESETS[study.preset].get("latent_group", 1)
        group = int(values.get("latent_group", base))
        values["latent_group"] = group if r % group == 0 else 1
    return LaSTConfig.from_preset(study.preset, **values)


def _variant(name: str) -> tuple[str, dict[str, Any]]:
    if name in CORE:
        return name, {}
    if name in ABLATIONS:
        return "geometry_registers", dict(ABLATIONS[name])
    raise ValueError(f"unknown variant {name!r}: one of {list(CORE) + list(ABLATIONS)}")


def _latent_table(study: ProbeStudy, root: Path, target: str):
    ds = WamDataset(root)
    train_eps, _ = split_episodes(study)
    return LatentTable(cached_latents(root, target), ds, train_eps)


def train_variant(study: ProbeStudy, name: str, progress: bool = False) -> Path:
    """Train (or load from the cache) variant ``name``; returns its run folder."""
    root = dataset(study)
    target, changes = _variant(name)
    cfg = policy_config(study, root, target, **changes)
    key = {"study": study.training_identity(), "policy": cfg.to_dict(), "dataset": str(root)}

    def build(work: Path) -> dict[str, Any]:
        torch.manual_seed(study.seed)
        ds = WamDataset(root)
        train_eps, _ = split_episodes(study)
        policy = make_policy("last", cfg)
        obs_keys = [k for k in policy.input_keys() if k != keys.TASK]
        data: Any = WindowDataset(ds, horizon=cfg.chunk_size, keys=obs_keys, episodes=train_eps)
        if cfg.has_latent:
            data = LatentWindows(data, _latent_table(study, root, target), cfg.future_offsets)
        normalizer = Normalizer(ds.stats, {keys.OBS_STATE: "quantile", keys.ACTION: "quantile"})
        tc = TrainConfig(steps=study.steps, batch_size=study.batch_size, lr=study.lr,
                         warmup_steps=min(study.warmup_steps, study.steps - 1), seed=study.seed,
                         out_dir=str(work), progress=progress, log_every=max(1, study.steps // 20),
                         device="cpu")
        res = train(policy, data, tc, normalizer=normalizer, collate_fn=collate)
        return {"metrics": res.metrics, "loop_s": res.loop_s, "params": policy.num_parameters(),
                "history": res.history}

    return cached("last/policies", key, build, code=[__name__, policy_module("last")])


def _load(run: Path):
    policy, norm = load_policy(run, device="cpu")
    return policy, (Normalizer.from_state_dict(norm) if norm is not None else None)


# ----------------------------------------------------------------------------------
# probes


def probe_arrays(study: ProbeStudy, name: str, run: Path | None = None) -> dict[str, np.ndarray]:
    """Features and targets of the held-out episodes for variant ``name``.

    Returns ``latent [n, F, P]`` (predicted latents; absent for ``none``), ``action [n, F, D]``
    (final action-token states at horizon step ``delta_f``), ``r [n, F, 3]`` metres,
    ``valid [n, F]`` and ``episode [n]``, for every ``probe_stride``-th frame of the held-out
    episodes (the true-target probe is :func:`oracle_probe`).
    """
    root = dataset(study)
    run = run or train_variant(study, name)
    policy, norm = _load(run)
    c = policy.config
    offsets = np.asarray(c.future_offsets)
    ds = WamDataset(root)
    _, probe_eps = split_episodes(study)
    obs_keys = [k for k in policy.input_keys() if k != keys.TASK]
    windows = WindowDataset(ds, horizon=c.chunk_size, keys=obs_keys, episodes=probe_eps)
    out, samples = _probe_targets(study, ds, offsets)
    gen = torch.Generator().manual_seed(study.seed)
    lat, act = [], []
    for start in range(0, len(samples), study.probe_batch):
        batch = collate([windows[i] for i in samples[start:start + study.probe_batch]])
        if norm is not None:
            batch = norm.normalize(batch)
        res = policy.sample(batch, generator=gen, keep_latent=True)
        act.append(res["action_hidden"][:, offsets - 1].numpy())
        if "latent" in res:
            z = res["latent"]  # [B, arms, F, R, D]
            lat.append(z.permute(0, 2, 1, 3, 4).flatten(2).numpy())
    out["action"] = np.concatenate(act)
    if lat:
        out["latent"] = np.concatenate(lat)
    return out


def _probe_targets(study: ProbeStudy, ds: Any, offsets: np.ndarray) -> tuple[dict[str, np.ndarray], list[int]]:
    """``r``, ``valid``, ``episode`` of the probe windows (every ``probe_stride``-th frame of the
    held-out episodes) and their indices in a WindowDataset over those episodes."""
    _, probe_eps = split_episodes(study)
    names = ds.features[keys.OBS_ENV_STATE].names
    r_all, valid_all, ep_all, samples = [], [], [], []
    start = 0
    for ep in probe_eps:
        env = ds.episode(ep, [keys.OBS_ENV_STATE])[keys.OBS_ENV_STATE]
        r, _, _ = relative_positions(env, names)
        T = len(r)
        ts = np.arange(0, T, study.probe_stride)
        idx = ts[:, None] + offsets[None]
        valid_all.append(idx < T)
        r_all.append(r[np.clip(idx, 0, T - 1)])
        ep_all.append(np.full(len(ts), ep))
        samples += (start + ts).tolist()
        start += T
    return ({"r": np.concatenate(r_all).astype(np.float32), "valid": np.concatenate(valid_all),
             "episode": np.concatenate(ep_all)}, samples)


def oracle_probe(study: ProbeStudy, target: str, offsets: Sequence[int]) -> dict[str, Any]:
    """Probe of the *true* target latents at the probe windows (cached per target and F)."""
    root = dataset(study)
    offs = np.asarray(offsets)

    def compute() -> dict[str, Any]:
        ds = WamDataset(root)
        out, samples = _probe_targets(study, ds, offs)
        table = _latent_table(study, root, target)
        _, probe_eps = split_episodes(study)
        starts = np.cumsum([0] + [ds.episode_length(e) for e in probe_eps])
        feats = []
        for i in samples:
            j = int(np.searchsorted(starts, i, side="right")) - 1
            z, _ = table.window(probe_eps[j], i - starts[j], offs)  # [F, arms, R, D]
            feats.append(z.reshape(len(offs), -1))
        return ridge_probe(np.stack(feats), out["r"], out["valid"], out["episode"])

    cfg = {"dataset": str(root), "target": target, "offsets": [int(o) for o in offs],
           "study": study.training_identity(), "stride": study.probe_stride}
    return cached_json("last/oracle_probes", cfg, compute, code=["wamlab.studies.probes"])


def ridge_probe(x: np.ndarray, r: np.ndarray, valid: np.ndarray, episode: np.ndarray,
                *, n_splits: int = 4, alphas: Sequence[float] | None = None) -> dict[str, Any]:
    """Timestep-aligned linear probe, scored on held-out episodes only.

    Args:
        x: features ``[n, F, P]`` (sample i's feature for future step f).
        r: targets ``[n, F, 3]`` in metres; ``valid [n, F]``; ``episode [n]`` (the groups).
        n_splits: GroupKFold folds (at most the number of episodes).

    Returns ``{"error_cm", "per_step_cm" [F], "mean_baseline_cm", "alphas" [folds],
    "n_samples", "n_episodes"}``: mean Euclidean error (cm) of the out-of-fold
    predictions; the baseline predicts each training fold's mean ``r``.
    """
    # lazy: scikit-learn (~1.5 s to import) only for the ridge probe
    from sklearn.linear_model import RidgeCV
    from sklearn.model_selection import GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    n, nf = valid.shape
    rows, steps = np.nonzero(valid)
    X = x[rows, steps].reshape(len(rows), -1).astype(np.float64)
    Y = r[rows, steps].astype(np.float64)
    groups = episode[rows]
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        raise ValueError("ridge_probe: need at least 2 held-out episodes")
    alphas = np.logspace(-2, 6, 17) if alphas is None else np.asarray(alphas, dtype=np.float64)
    pred = np.zeros_like(Y)
    base = np.zeros_like(Y)
    chosen = []
    for tr, te in GroupKFold(n_splits=min(n_splits, n_groups)).split(X, Y, groups):
        assert not set(groups[tr]) & set(groups[te])
        model = make_pipeline(StandardScaler(), RidgeCV(alphas=alphas))
        model.fit(X[tr], Y[tr])
        pred[te] = model.predict(X[te])
        base[te] = Y[tr].mean(axis=0)
        chosen.append(float(model[-1].alpha_))
    err = np.linalg.norm(pred - Y, axis=1) * 100.0
    err_b = np.linalg.norm(base - Y, axis=1) * 100.0
    per_step = [float(err[steps == f].mean()) if np.any(steps == f) else float("nan") for f in range(nf)]
    return {"error_cm": float(err.mean()), "per_step_cm": per_step, "mean_baseline_cm": float(err_b.mean()),
            "alphas": chosen, "n_samples": int(len(rows)), "n_episodes": int(n_groups)}


def probe_variant(study: ProbeStudy, name: str) -> dict[str, Any]:
    """Probe errors of one variant (cached): predicted latents, true targets, action tokens."""
    run = train_variant(study, name)

    def compute() -> dict[str, Any]:
        a = probe_arrays(study, name, run)
        out: dict[str, Any] = {"variant": name}
        for feat in ("latent", "action"):
            if feat in a:
                out[feat] = ridge_probe(a[feat], a["r"], a["valid"], a["episode"])
        return out

    cfg = {"run": str(run), "study": study.training_identity(), "stride": study.probe_stride}
    res = cached_json("last/probes", cfg, compute, code=["wamlab.studies.probes"])
    target, changes = _variant(name)
    if target != "none":
        offsets = LaSTConfig.from_preset(study.preset, **dict(study.policy_overrides), **changes).future_offsets
        res["oracle"] = oracle_probe(study, target, offsets)
    return res


# ----------------------------------------------------------------------------------
# closed loop


def success(study: ProbeStudy, name: str, extra_axes: Sequence[str] = ()) -> dict[str, Any]:
    """Closed-loop SR / TP / latency of variant ``name`` (cached per cell)."""
    run = train_variant(study, name)
    axes = tuple(dict.fromkeys(tuple(get_task(study.task).randomize) + tuple(extra_axes)))
    cfg = {"run": str(run), "task": study.task, "episodes": study.eval_episodes, "seed": study.eval_seed,
           "max_steps": study.eval_max_steps, "randomize": list(axes)}

    def compute() -> dict[str, Any]:
        torch.set_num_threads(1)
        res = evaluate(str(run), study.task, episodes=study.eval_episodes, seed=study.eval_seed,
                       max_steps=study.eval_max_steps, randomize=axes, workers=min(study.workers, study.eval_episodes),
                       progress=False, device="cpu")
        return {"sr": res.success_rate, "tp": res.task_progress, "mean_steps": res.mean_steps,
                "latency_ms": res.latency_ms, "episodes": res.n, "randomize": list(axes)}

    return cached_json("last/eval", cfg, compute, code=[__name__, policy_module("last")])


# ----------------------------------------------------------------------------------
# tables


def _row(study: ProbeStudy, name: str, with_success: bool) -> dict[str, Any]:
    run = train_variant(study, name)
    info = manifest(run).get("result", {})
    p = probe_variant(study, name)
    row: dict[str, Any] = {
        "variant": name,
        "probe_latent_cm": p.get("latent", {}).get("error_cm", float("nan")),
        "probe_target_cm": p.get("oracle", {}).get("error_cm", float("nan")),
        "probe_action_cm": p["action"]["error_cm"],
        "probe_mean_baseline_cm": p["action"]["mean_baseline_cm"],
        "per_step_latent_cm": p.get("latent", {}).get("per_step_cm"),
        "final_action_loss": info.get("metrics", {}).get("action"),
        "final_latent_loss": info.get("metrics", {}).get("latent"),
        "train_s": info.get("loop_s"),
        "params": info.get("params"),
    }
    if with_success:
        s = success(study, name)
        row.update({"sr": s["sr"], "tp": s["tp"], "mean_steps": s["mean_steps"],
                    "latency_avg_ms": s["latency_ms"].get("avg"), "eval_episodes": s["episodes"]})
    return row


def core_rows(study: ProbeStudy, variants: Iterable[str] = CORE, with_success: bool = True) -> list[dict[str, Any]]:
    """Table III / Fig. 3a: one row per latent target, with the paper's numbers beside."""
    rows = []
    for name in variants:
        row = _row(study, name, with_success)
        perr, psr = _PAPER_ROW.get(name, (None, None))
        row["paper_probe_cm"] = PAPER["table_iii_error_cm"].get(perr) if perr else None
        row["paper_sr_pct"] = PAPER["fig3a_sr"].get(psr) if psr else None
        rows.append(row)
    return rows


_ABLATION_PAPER = {
    "lambda_0.5": ("table_iv_lambda_sr", "0.5"), "lambda_1.0": ("table_iv_lambda_sr", "1.0"),
    "F_1": ("table_iv_F_sr", "1"), "F_2": ("table_iv_F_sr", "2"), "F_8": ("table_iv_F_sr", "8"),
    "coupled": ("fig3c_mask_sr", "coupled"), "rope_3d": ("fig3e_rope_sr", "3d"),
    "rope_2d": ("fig3e_rope_sr", "2d"), "rope_1d": ("fig3e_rope_sr", "1d"), "dense": ("fig3f_ffn_sr", "dense"),
}


def ablation_rows(study: ProbeStudy, names: Iterable[str], with_success: bool = True) -> list[dict[str, Any]]:
    """Table IV / Fig. 3c,e,f: one row per ablation (the default is the registers row)."""
    rows = []
    for name in names:
        row = _row(study, name, with_success)
        table, key = _ABLATION_PAPER[name]
        row["changes"] = json.dumps(ABLATIONS[name])
        row["paper_sr_pct"] = PAPER[table][key]
        rows.append(row)
    return rows


def generalization_rows(study: ProbeStudy, name: str = "geometry_registers",
                        conditions: Mapping[str, Sequence[str]] | None = None) -> list[dict[str, Any]]:
    """Table VI analogue: SR of ``name`` under extra randomization axes."""
    rows = []
    for cond, axes in (conditions or OOD_AXES).items():
        s = success(study, name, axes)
        rows.append({"variant": name, "condition": cond, "randomize": "+".join(s["randomize"]),
                     "sr": s["sr"], "tp": s["tp"],
                     "paper_sr_pct": PAPER["table_vi_sr"].get(PAPER_OOD_NAME.get(cond, ""))})
    base = next((r["sr"] for r in rows if r["condition"] == "original"), None)
    for r in rows:
        r["drop_pct"] = (100.0 * (base - r["sr"]) / base) if base else float("nan")
    return rows


def finite(x: Any) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def json_records(rows: Any) -> Any:
    """Rows (a DataFrame, list of dicts, or nested values) with NaN / inf floats as None, numpy
    scalars as Python numbers: what :func:`wamlab.viz.save.save_numbers` can store."""
    if hasattr(rows, "to_dict") and callable(rows.to_dict) and not isinstance(rows, Mapping):
        rows = rows.to_dict("records")
    if isinstance(rows, Mapping):
        return {str(k): json_records(v) for k, v in rows.items()}
    if isinstance(rows, list | tuple):
        return [json_records(v) for v in rows]
    if hasattr(rows, "item") and callable(rows.item) and not isinstance(rows, str):
        rows = rows.item()
    if isinstance(rows, float) and not math.isfinite(rows):
        return None
    return rows

