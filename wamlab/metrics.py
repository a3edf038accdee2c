"""Closed-loop metrics and their records: SR, TP, per-subtask success, Wilson intervals,
the per-episode :class:`EpisodeRecord`, the :class:`EvalResult` of an evaluation and its
markdown table (:func:`format_table`).

* **SR**, success rate: the fraction of episodes in which every subtask was done;
* **TP**, task progress (FLOMO §4.1): per episode the fraction of the *ordered* subtasks
  completed before failure, averaged over episodes; an episode that fails at subtask
  ``k`` of ``S`` (1-based: subtasks ``1..k-1`` done) scores ``(k - 1) / S``, a success 1
  (:func:`task_progress`);
* the **per-subtask success table** (MIMO Table I, LaST Table V): for each subtask ``k``
  the fraction of episodes in which it was completed (:func:`subtask_success`);
* every rate carries its trial count and a Wilson 95% interval (:func:`wilson_interval`;
  :func:`within_noise` compares two).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wamlab.errors import ConfigError
from wamlab.io import load_json, save_json

__all__ = ["SEED_INTERVAL", "seed_interval", "EpisodeRecord", "EvalResult", "format_table", "subtask_success", "task_progress",
           "wilson_interval", "within_noise"]


def task_progress(subtasks_done: Sequence[bool]) -> float:
    """Task progress TP of one episode (FLOMO §4.1): completed ordered subtasks / S.

    Only the ordered prefix counts (subtasks completed *before failure*): an episode that
    fails at subtask ``k`` of ``S`` (``k`` 1-based, ``done = [True] * (k-1) + [False] *
    (S-k+1)``) scores ``(k - 1) / S``; a success (all done) scores 1.
    """
    done = [bool(x) for x in subtasks_done]
    if not done:
        raise ValueError("task_progress: the task has no subtasks")
    k = 0
    while k < len(done) and done[k]:
        k += 1
    return k / len(done)


def subtask_success(episodes_done: Sequence[Sequence[bool]]) -> list[float]:
    """Per-subtask success: for each subtask, the fraction of episodes that completed it."""
    rows = [[bool(x) for x in d] for d in episodes_done]
    if not rows:
        return []
    n = len(rows[0])
    if any(len(r) != n for r in rows):
        raise ValueError(f"subtask_success: episodes have different numbers of subtasks: "
                         f"{sorted({len(r) for r in rows})}")
    return [sum(r[k] for r in rows) / len(rows) for k in range(n)]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval ``(lo, hi)`` of a success rate of ``successes`` out of ``n`` trials.

    The bounds are the two solutions ``p`` of ``|k/n - p| = z * sqrt(p (1 - p) / n)``
    (``z = 1.96``: 95 %), in closed form ``(p_hat + z^2/2n -+ z sqrt(p_hat (1 - p_hat)/n +
    z^2/4n^2)) / (1 + z^2/n)``. Unlike the normal approximation it stays inside [0, 1]
    and is not empty at 0 or n successes (0 of 10: ``(0, 0.2775)``).
    """
    for name, v in (("successes", successes), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ConfigError(f"wilson_interval: {name} must be an int, got {v!r}")
    if n < 1 or not 0 <= successes <= n:
        raise ConfigError(f"wilson_interval: need n >= 1 and 0 <= successes <= n, got successes={successes}, n={n}")
    if not (isinstance(z, int | float) and not isinstance(z, bool) and z > 0 and np.isfinite(z)):
        raise ConfigError(f"wilson_interval: z must be a positive finite number, got {z!r}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z * np.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, float(center - half))
    hi = 1.0 if successes == n else min(1.0, float(center + half))
    return lo, hi


def within_noise(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether two intervals ``(lo, hi)`` overlap (closed intervals; touching counts).

    A comparison of two rates whose intervals overlap is reported as "within noise", never
    as a difference; a rate against a fixed threshold ``t`` is the interval ``(t, t)``.
    """
    (alo, ahi), (blo, bhi) = (tuple(map(float, x)) for x in (a, b))
    for lo, hi in ((alo, ahi), (blo, bhi)):
        if not lo <= hi:
            raise ConfigError(f"within_noise: an interval needs lo <= hi, got ({lo}, {hi})")
    return alo <= bhi and blo <= ahi


@dataclasses.dataclass
class EpisodeRecord:
    """One rollout. ``latency_*`` are over this episode's ``select_action`` calls (ms)."""

    index: int
    seed: int
    success: bool
    progress: float
    steps: int
    subtasks_done: list[bool]
    subtask_done_steps: list[int | None]
    error: str | None = None
    instruction: str = ""
    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    action_digest: str = ""  # BLAKE2b of the executed actions (float64 bytes), for reproducibility checks
    latency_calls: int = 0
    latency_sum_ms: float = 0.0
    latency_min_ms: float | None = None
    latency_max_ms: float | None = None
    wall_s: float = 0.0

    def outcome(self) -> dict[str, Any]:
        """The deterministic part (everything but timing)."""
        d = dataclasses.asdict(self)
        for k in ("latency_sum_ms", "latency_min_ms", "latency_max_ms", "wall_s"):
            d.pop(k)
        return d


def _num(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


@dataclasses.dataclass
class EvalResult:
    """Outcome of :func:`evaluate`: per-episode records plus what produced them."""

    policy: str
    task: str
    episodes: list[EpisodeRecord]
    subtask_kinds: list[str]
    subtask_names: list[str]
    seed: int = 0
    embodiment: str = "robot"
    randomize: list[str] = dataclasses.field(default_factory=list)
    max_steps: int | None = None
    image_size: int = 64
    action_mode: str | None = None
    workers: int = 1
    num_parameters: int | None = None
    checkpoint: str | None = None
    policy_config: dict[str, Any] | None = None
    wall_s: float = 0.0

    # -- metrics
    @property
    def n(self) -> int:
        return len(self.episodes)

    @property
    def success_rate(self) -> float:
        return sum(e.success for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def success_interval(self) -> tuple[float, float]:
        """Wilson 95 % interval of :attr:`success_rate` (:func:`wilson_interval`); NaNs for no episodes."""
        if not self.n:
            return float("nan"), float("nan")
        return wilson_interval(sum(bool(e.success) for e in self.episodes), self.n)

    @property
    def task_progress(self) -> float:
        return sum(e.progress for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def subtask_success(self) -> list[float]:
        return subtask_success([e.subtasks_done for e in self.episodes])

    @property
    def mean_steps(self) -> float:
        return sum(e.steps for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def latency_ms(self) -> dict[str, float | int | None]:
        """``{"min", "avg", "max", "calls"}`` over every ``select_action`` call (ms)."""
        calls = sum(e.latency_calls for e in self.episodes)
        if not calls:
            return {"min": None, "avg": None, "max": None, "calls": 0}
        mins = [e.latency_min_ms for e in self.episodes if e.latency_min_ms is not None]
        maxs = [e.latency_max_ms for e in self.episodes if e.latency_max_ms is not None]
        return {"min": min(mins), "avg": sum(e.latency_sum_ms for e in self.episodes) / calls,
                "max": max(maxs), "calls": calls}

    def within(self, max_steps: int) -> EvalResult:
        """This evaluation as it would have ended with a step limit of ``max_steps`` (at most
        the limit it ran under).

        A rollout's first ``max_steps`` steps do not depend on its limit: the limit only
        truncates the episode (``WamlabEnv.step``), nothing before it reads it. So one set
        of rollouts at a long limit answers every shorter one: an episode that ended by
        step ``max_steps`` keeps its record; a longer one becomes a failure at
        ``max_steps`` with the subtasks done by then (progress as ``World.progress``: their
        fraction) and no error (an error after the limit never happened). What cannot be
        cut -- the action digest, the latency totals and wall time -- is kept from the full
        episode, so only the outcome fields (success, progress, steps, subtasks) are
        comparable with a rollout run at the shorter limit.
        """
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ConfigError(f"EvalResult.within: max_steps must be a positive int, got {max_steps!r}")
        if self.max_steps is not None and max_steps > self.max_steps:
            raise ConfigError(f"EvalResult.within: max_steps {max_steps} is beyond the limit of this evaluation "
                              f"({self.max_steps})")
        episodes = []
        for e in self.episodes:
            if e.steps <= max_steps:
                episodes.append(e)
                continue
            done_steps = [s if s is not None and s <= max_steps else None for s in e.subtask_done_steps]
            done = [s is not None for s in done_steps]
            episodes.append(dataclasses.replace(e, success=False, steps=max_steps, subtasks_done=done,
                                                subtask_done_steps=done_steps, error=None,
                                                progress=sum(done) / max(1, len(done))))
        return dataclasses.replace(self, episodes=episodes, max_steps=max_steps)

    def subtask_labels(self, kinds: bool = True) -> list[str]:
        """Column names ``S1 pick``, ``S2 place``, ... (``kinds=False``: ``S1``, ``S2``, ...)."""
        return [f"S{i + 1} {k}" if kinds else f"S{i + 1}" for i, k in enumerate(self.subtask_kinds)]

    # -- tables
    def to_rows(self, per_episode: bool = False, *, kinds: bool = True) -> list[dict[str, Any]]:
        """Table rows: one summary row (default) or one row per episode.

        Summary columns: policy, task, episodes, SR, TP, one per subtask (its success
        fraction; named ``S<k> <kind>``, or ``S<k>`` with ``kinds=False``, which adds a
        ``subtasks`` column listing the kinds: for tables of several tasks), steps
        (mean), latency_min/avg/max_ms, params.
        """
        labels = self.subtask_labels(kinds)
        if per_episode:
            rows = []
            for e in self.episodes:
                row = {"policy": self.policy, "task": self.task, "episode": e.index, "seed": e.seed,
                       "success": e.success, "TP": e.progress}
                row.update({lab: bool(d) for lab, d in zip(labels, e.subtasks_done)})
                row.update({"steps": e.steps, "error": e.error or "",
                            "latency_avg_ms": e.latency_sum_ms / e.latency_calls if e.latency_calls else None,
                            "latency_max_ms": e.latency_max_ms})
                rows.append(row)
            return rows
        lat = self.latency_ms
        row = {"policy": self.policy, "task": self.task, "episodes": self.n,
               "SR": self.success_rate, "TP": self.task_progress}
        if not kinds:
            row["subtasks"] = ", ".join(self.subtask_kinds)
        row.update(dict(zip(labels, self.subtask_success)))
        row.update({"steps": self.mean_steps, "latency_min_ms": lat["min"], "latency_avg_ms": lat["avg"],
                    "latency_max_ms": lat["max"], "params": self.num_parameters})
        return [row]

    def summary(self) -> str:
        """A few human-readable lines (SR, TP, per-subtask success, latency, parameters)."""
        lat = self.latency_ms
        wins = sum(e.success for e in self.episodes)
        errors = [e for e in self.episodes if e.error]
        lines = [
            f"{self.policy} on {self.task} ({self.embodiment}, randomize {','.join(self.randomize) or 'none'}): "
            f"{self.n} episode{'s' if self.n != 1 else ''}, seeds {self.seed}..{self.seed + self.n - 1}",
            f"  SR {self.success_rate:.3f} ({wins}/{self.n})   TP {self.task_progress:.3f}   "
            f"steps {self.mean_steps:.1f}",
        ]
        for lab, name, s in zip(self.subtask_labels(), self.subtask_names, self.subtask_success):
            lines.append(f"  {lab:<20} {s:.3f}   {name}")
        lines.append(f"  latency select_action: min {_num(lat['min'])} / avg {_num(lat['avg'])} / "
                     f"max {_num(lat['max'])} ms over {lat['calls']} calls;   params "
                     + (f"{self.num_parameters:,}" if self.num_parameters is not None else "-"))
        if errors:
            lines.append(f"  {len(errors)} episode(s) ended with an error, e.g. episode {errors[0].index}: "
                         f"{errors[0].error}")
        lines.append(f"  wall {self.wall_s:.1f} s ({self.workers} worker{'s' if self.workers != 1 else ''})")
        return "\n".join(lines)

    # -- JSON
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        lat = self.latency_ms
        d["metrics"] = {"success_rate": self.success_rate, "success_interval": list(self.success_interval),
                        "task_progress": self.task_progress,
                        "subtask_success": dict(zip(self.subtask_labels(), self.subtask_success)),
                        "mean_steps": self.mean_steps, "latency_ms": lat}
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EvalResult:
        d = {k: v for k, v in data.items() if k != "metrics"}
        d["episodes"] = [EpisodeRecord(**e) for e in d.get("episodes", [])]
        return cls(**d)

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as JSON, atomically (:func:`wamlab.io.save_json`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_json(path, self.to_dict())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EvalResult:
        return cls.from_dict(load_json(path))


def format_table(results: Sequence[EvalResult] | EvalResult, *, digits: int = 2) -> str:
    """Markdown table of the summary rows of several results (union of their columns).

    Results of one task get ``S<k> <kind>`` subtask columns; of several tasks ``S1``,
    ``S2``, ... and a ``subtasks`` column with each task's kinds.
    """
    if isinstance(results, EvalResult):
        results = [results]
    kinds = len({tuple(r.subtask_kinds) for r in results}) <= 1
    rows = [r for res in results for r in res.to_rows(kinds=kinds)]
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    # subtask columns (of every task) between TP and steps
    head = [c for c in cols if c in ("policy", "task", "episodes", "SR", "TP", "subtasks")]
    subs = [c for c in cols if c[:1] == "S" and c[1:2].isdigit()]
    cols = head + subs + [c for c in cols if c not in head and c not in subs]

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return str(v)
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        if isinstance(v, int) and v >= 10000:
            return f"{v:,}"
        return str(v)

    out = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    out += ["| " + " | ".join(cell(r.get(c)) if c in r else "" for c in cols) + " |" for r in rows]
    return "\n".join(out)


SEED_INTERVAL = {"level": 0.95, "method": "student-t over seeds"}
"""The interval of a mean over training seeds: a two-sided 95 % Student-t interval,
``mean +- t(0.975, n - 1) * s / sqrt(n)`` with ``s`` the sample standard deviation (ddof 1)."""


def seed_interval(values: Sequence[float], level: float = SEED_INTERVAL["level"]) -> dict[str, Any]:
    """The mean of ``values`` (one per seed) with its two-sided Student-t interval at ``level``.

    Returns ``{"mean", "std", "n", "lo", "hi"}``: ``std`` is the seeds' spread (ddof 0, as the
    study tables print it), ``lo`` / ``hi`` the interval of the mean (sample standard
    deviation, ddof 1); with fewer than two values there is no spread to read and ``lo`` /
    ``hi`` are None. Identical values give an interval of zero width."""
    from scipy import stats  # lazy: scipy only for the t quantile

    vals = np.asarray([float(v) for v in values], dtype=np.float64)
    if vals.size == 0:
        raise ValueError("seed_interval: no values")
    if not np.isfinite(vals).all():
        raise ValueError(f"seed_interval: values must be finite, got {vals.tolist()}")
    if not 0 < level < 1:
        raise ValueError(f"seed_interval: level must be in (0, 1), got {level}")
    mean = float(vals.mean())
    out: dict[str, Any] = {"mean": mean, "std": float(vals.std()), "n": int(vals.size), "lo": None, "hi": None}
    if vals.size >= 2:
        half = float(stats.t.ppf(0.5 + level / 2, vals.size - 1)) * float(vals.std(ddof=1)) / math.sqrt(vals.size)
        out["lo"], out["hi"] = mean - half, mean + half
    return out
