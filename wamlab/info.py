"""Environment report for ``wamlab info`` and for benchmark JSON headers."""

from __future__ import annotations

import os
import platform

import wamlab


def environment_report() -> dict[str, str]:
    # lazy: torch is not needed for `wamlab --help`, which imports this module through wamlab.bench
    import numpy
    import torch

    report = {
        "wamlab": wamlab.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": str(os.cpu_count()),
        "torch": torch.__version__,
        "torch_threads": str(torch.get_num_threads()),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none",
        "numpy": numpy.__version__,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", ""),
    }
    try:
        import mujoco  # lazy: not needed for `wamlab --help` either; a failed import is reported

        report["mujoco"] = mujoco.__version__
    except ImportError as exc:  # pragma: no cover - mujoco is a hard dependency
        report["mujoco"] = f"not importable ({exc})"
    return report
