"""Regenerate every figure: execute the study notebooks (``wamlab figures``).

Each notebook in ``notebooks/`` is executed with papermill, receiving the parameters
``QUICK`` (small budgets), ``SEED`` and ``FIGURE_DIR``. The executed copy and
everything the notebook saves through :mod:`wamlab.viz.save` land in
``figures/<notebook stem>/`` (``figures/_quick/<stem>/`` with ``--quick``, so a smoke
run never overwrites the committed figures). A summary ``figures/index.json`` records what ran, how
long it took, and which of the expected studies (``EXPECTED_STUDIES``) have no
notebook yet — those are reported as missing, never faked.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

from wamlab.io import save_json

# Study notebooks the project is committed to (stem prefix -> what it reproduces).
EXPECTED_STUDIES: dict[str, str] = {
    "00_tour": "foundations: flow matching with the shared core (DESIGN.md contracts)",
    "01_attention_share": "FLOMO Fig. 5: action-query attention share by layer",
    "02_ridge_probes": "LaST 1.0 Table III/IV: ridge probes of predicted latent geometry",
    "03_inverse_dynamics_scaling": "FLOMO Fig. 4: inverse-dynamics data scaling, flow vs RGB",
    "04_alpha_k_sensitivity": "MIMO Fig. 7 / Tables I, III: alpha/k sensitivity heatmap",
    "05_gating_transitions": "RISE Fig. 7 / Table I: gating-weight traces and transitions",
    "06_being_latent_wam": "Being-M0.7 Table 1: latent WAM, cached-prior inference",
}


@dataclass
class NotebookResult:
    name: str
    status: str  # "ok" | "failed"
    wall_s: float
    output: str
    error: str | None = None
    files: list[str] = field(default_factory=list)


def discover(notebooks_dir: Path, only: list[str] | None = None) -> list[Path]:
    """Notebooks to run, in name order; ``only`` filters by stem or stem prefix."""
    if not notebooks_dir.is_dir():
        raise FileNotFoundError(f"notebook folder {notebooks_dir} does not exist")
    found = sorted(p for p in notebooks_dir.glob("*.ipynb") if not p.name.startswith("."))
    if only:
        unknown = [o for o in only if not any(p.stem.startswith(o) for p in found)]
        if unknown:
            raise ValueError(
                f"--only {' '.join(unknown)}: no notebook in {notebooks_dir} matches "
                f"(have: {', '.join(p.stem for p in found) or 'none'})"
            )
        found = [p for p in found if any(p.stem.startswith(o) for o in only)]
    return found


def missing_studies(notebooks: list[Path]) -> dict[str, str]:
    stems = [p.stem for p in notebooks]
    return {k: v for k, v in EXPECTED_STUDIES.items() if not any(s.startswith(k) for s in stems)}


def execute_notebook(
    path: Path, figures_dir: Path, *, quick: bool, seed: int, timeout_s: int | None
) -> NotebookResult:
    """Execute one notebook with papermill into ``figures/<stem>/<stem>.ipynb``."""
    import papermill

    out_dir = (figures_dir / path.stem).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    output = out_dir / f"{path.stem}.ipynb"
    partial = out_dir / f".{path.stem}.partial.ipynb"
    start = time.perf_counter()
    params = {"QUICK": bool(quick), "SEED": int(seed), "FIGURE_DIR": str(out_dir)}
    try:
        papermill.execute_notebook(
            str(path),
            str(partial),
            parameters=params,
            kernel_name="python3",
            cwd=str(path.parent.resolve()),
            progress_bar=True,
            execution_timeout=timeout_s,
        )
    except Exception as exc:  # noqa: BLE001 - reported with notebook and cell
        cell = getattr(exc, "exec_count", None) or getattr(exc, "cell_index", None)
        ename = getattr(exc, "ename", type(exc).__name__)
        evalue = getattr(exc, "evalue", str(exc))
        where = f"cell {cell}" if cell is not None else "execution"
        return NotebookResult(
            path.stem, "failed", time.perf_counter() - start, str(partial),
            error=f"{path}: {where}: {ename}: {str(evalue)[:500]}",
        )
    os.replace(partial, output)
    files = sorted(str(p.relative_to(figures_dir.resolve())) for p in out_dir.iterdir() if p.is_file())
    return NotebookResult(path.stem, "ok", time.perf_counter() - start, str(output), files=files)


def run(
    *,
    quick: bool = False,
    only: list[str] | None = None,
    jobs: int = 1,
    seed: int = 0,
    notebooks_dir: str | os.PathLike = "notebooks",
    figures_dir: str | os.PathLike = "figures",
    timeout_s: int | None = None,
) -> int:
    """Execute the notebooks; return a process exit code (non-zero if any failed)."""
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    nb_dir, fig_dir = Path(notebooks_dir), Path(figures_dir)
    if quick:  # quick runs never overwrite the committed full-budget figures
        fig_dir = fig_dir / "_quick"
    notebooks = discover(nb_dir, only)
    missing = missing_studies(discover(nb_dir))
    fig_dir.mkdir(parents=True, exist_ok=True)
    print(f"wamlab figures: {len(notebooks)} notebook(s) in {nb_dir}/ "
          f"({'quick' if quick else 'full'} budgets, seed {seed})")
    results: list[NotebookResult] = []
    if jobs == 1 or len(notebooks) <= 1:
        for nb in notebooks:
            print(f"--> {nb.name}")
            res = execute_notebook(nb, fig_dir, quick=quick, seed=seed, timeout_s=timeout_s)
            print(f"    {res.status} in {res.wall_s:.1f} s" + (f": {res.error}" if res.error else ""))
            results.append(res)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [
                pool.submit(execute_notebook, nb, fig_dir, quick=quick, seed=seed, timeout_s=timeout_s)
                for nb in notebooks
            ]
            for fut in futures:
                res = fut.result()
                print(f"--> {res.name}: {res.status} in {res.wall_s:.1f} s"
                      + (f": {res.error}" if res.error else ""))
                results.append(res)
    summary = {
        "quick": quick,
        "seed": seed,
        "notebooks": [asdict(r) for r in results],
        "missing_studies": missing,
    }
    if only is None:  # a partial run does not overwrite the full summary
        save_json(fig_dir / "index.json", summary)
    if missing:
        print(f"\nNot yet produced ({len(missing)} expected studies have no notebook yet):")
        for stem, what in missing.items():
            print(f"  - {stem}: {what}")
    failed = [r for r in results if r.status != "ok"]
    if failed:
        print(f"\n{len(failed)} notebook(s) failed:")
        for r in failed:
            print(f"  - {r.error}")
        return 1
    print(f"\n{len(results)} notebook(s) executed; figures in {fig_dir}/")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(run())

__all__ = ["EXPECTED_STUDIES", "run", "discover", "missing_studies", "execute_notebook"]
