"""The metric files of a training run (:func:`wamlab.train.train` writes them, rank 0 only):
``metrics.jsonl`` and ``metrics.csv`` (:class:`MetricsLog`) and, with ``tensorboard``, the
same rows as TensorBoard scalars under ``tensorboard/`` (:class:`TensorBoardLog`)."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from wamlab.errors import ConfigError
from wamlab.io import atomic_write

__all__ = ["METRICS_CSV", "METRICS_JSONL", "TENSORBOARD_DIR", "TENSORBOARD_INSTALL", "MetricsLog", "TensorBoardLog",
           "tensorboard_writer_class"]

METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"



class MetricsLog:
    """Append rows to metrics.jsonl / metrics.csv (rank 0).

    Rows are appended and flushed as they come (a crash loses at most a partial last
    line). The CSV header is the union of the keys seen: when a new key appears the CSV
    is rewritten atomically. On resume both files are rewritten (atomically) without
    the rows logged after the checkpoint's step.
    """

    def __init__(self, out_dir: Path, resume_step: int | None) -> None:
        self.jsonl, self.csv = out_dir / METRICS_JSONL, out_dir / METRICS_CSV
        self.rows: list[dict[str, Any]] = []
        self.fields: list[str] = []
        if resume_step is not None and self.jsonl.is_file():
            for line in self.jsonl.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a partial last line from a crash
                if row.get("step", 0) <= resume_step:
                    self.rows.append(row)
        for row in self.rows:
            self._add_fields(row)
        self._rewrite()

    def _add_fields(self, row: Mapping[str, Any]) -> bool:
        new = [k for k in row if k not in self.fields]
        self.fields += new
        return bool(new)

    def _rewrite(self) -> None:
        with atomic_write(self.jsonl, "w") as f:
            for row in self.rows:
                f.write(json.dumps(row) + "\n")
        self._rewrite_csv()

    def _rewrite_csv(self) -> None:
        with atomic_write(self.csv, "w") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, lineterminator="\n")
            w.writeheader()
            w.writerows(self.rows)

    def write(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        with open(self.jsonl, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        if self._add_fields(row):
            self._rewrite_csv()
        else:
            with open(self.csv, "a", encoding="utf-8", newline="") as f:
                csv.DictWriter(f, fieldnames=self.fields, lineterminator="\n").writerow(row)


TENSORBOARD_DIR = "tensorboard"
TENSORBOARD_INSTALL = "pip install 'tensorboard>=2.17,<3'"
_TENSORBOARD_TAGS = {"loss": "train/loss", "lr": "train/lr", "val_loss": "held_out/loss",
                     "train_loss": "held_out/train_loss"}


def tensorboard_writer_class() -> type:
    """``torch.utils.tensorboard.SummaryWriter``; a one-line ConfigError saying how to install
    ``tensorboard`` when it is not importable."""
    try:
        # lazy: tensorboard is optional (--tensorboard)
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise ConfigError(f"TrainConfig.tensorboard (--tensorboard) needs the tensorboard package, which is "
                          f"not importable ({exc}); install it with `{TENSORBOARD_INSTALL}`") from None
    return SummaryWriter


class TensorBoardLog:
    """Metric rows as TensorBoard scalars under ``<out_dir>/tensorboard/`` (rank 0)."""

    def __init__(self, out_dir: Path, resume_step: int | None) -> None:
        writer_class = tensorboard_writer_class()
        # purge_step: events of an earlier call past the resumed checkpoint are discarded
        self.writer = writer_class(log_dir=os.fspath(out_dir / TENSORBOARD_DIR),
                                   purge_step=None if resume_step is None else resume_step + 1)

    def write(self, row: Mapping[str, Any]) -> None:
        step = int(row["step"])
        for key, value in row.items():
            if key in ("step", "epoch") or not isinstance(value, int | float) or isinstance(value, bool):
                continue
            self.writer.add_scalar(_TENSORBOARD_TAGS.get(key, f"train/{key}"), float(value), step)

    def close(self) -> None:
        self.writer.close()
