"""Regenerate every figure: execute the study notebooks (``wamlab figures``).

Each notebook in ``notebooks/`` is executed with papermill, receiving the parameters
``QUICK`` (small budgets), ``SEED`` and ``FIGURE_DIR``, on the kernel it names (``wamlab``,
which ``make venv`` installs into the venv; :func:`notebook_kernel` falls back to the
interpreter running ``wamlab figures`` and says so when it is not installed). The executed copy and
everything the notebook saves through :mod:`wamlab.viz.save` land in
``figures/<notebook stem>/`` (``figures/_quick/<stem>/`` with ``--quick``, so a smoke
run never overwrites the committed figures). A summary ``figures/index.json`` records what ran, how
long it took, and which of the expected studies (``EXPECTED_STUDIES``) have no
notebook yet — those are reported as missing, never faked.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from wamlab.cache import EVENTS_ENV, collected_stats
from wamlab.errors import ConfigError
from wamlab.io import atomic_write, load_json, save_json
from wamlab.lock import OutputLock
from wamlab.studies.findings import FINDING_MD

# Study notebooks the project is committed to (stem prefix -> what it reproduces).
EXPECTED_STUDIES: dict[str, str] = {
    "00_tour": "foundations: flow matching with the shared core (DESIGN.md contracts)",
    "01_attention_share": "FLOMO Fig. 5: action-query attention share by layer",
    "02_ridge_probes": "LaST 1.0 Table III/IV: ridge probes of predicted latent geometry",
    "03_inverse_dynamics_scaling": "FLOMO Fig. 4: inverse-dynamics data scaling, flow vs RGB",
    "04_alpha_k_sensitivity": "MIMO Fig. 7 / Tables I, III: alpha/k sensitivity heatmap",
    "05_gating_transitions": "RISE Fig. 7 / Table I: gating-weight traces and transitions",
    "06_being_latent_wam": "Being-M0.7 Table 1: latent WAM, cached-prior inference",
    "07_flomo_ood": "FLOMO Tables 1 and 5: in-distribution and OOD success",
    "08_policy_benchmark": "competence benchmark: all ten policies on one task ladder, with Wilson intervals",
}


# Gallery captions of figures whose notebook saves them without a caption (their recorded one is a
# panel title or a legend fragment): what each shows, for which embodiment, model and task. Figures
# drawn by library plotting functions carry their captions themselves (wamlab.viz.save.set_caption)
# and have no entry here; an entry goes once its notebook passes save_figure(..., caption=...).
GALLERY_CAPTIONS: dict[str, dict[str, str]] = {
    "00_tour": {
        "samples_and_trajectories": (
            "Flow-matching toy trained with the shared core (wamlab.nn.flow: a velocity MLP, uniform "
            "training time, no shift), one panel per 2-D distribution (eight_gaussians, two_moons, "
            "checkerboard): held-out data (grey), 300 samples generated with N = 16 Euler steps from "
            "tau = 1 to 0 (red) and the paths of every sixth sample (blue)."),
        "sampling_sweep": (
            "Flow-matching toy: sliced 2-Wasserstein distance to held-out data against the number of "
            "Euler steps N, one panel per training-time schedule (uniform or Beta(1.5, 1)), one colour "
            "per 2-D distribution and one line style per timestep shift (solid: 1, dashed: 3); grey "
            "lines: each distribution's finite-sample floor (the distance between two data samples)."),
        "world_cameras": (
            "The simulated kitchen of the PutInBowl task with the robot embodiment (Unitree G1), seed 0 "
            "after 20 scripted-expert steps: the overview camera and the robot's head, left-wrist and "
            "right-wrist cameras."),
    },
    "01_attention_share": {
        "attention_share_by_layer": (
            "FLOMO w/ Video (cpu preset), trained on robot and human PutInBowl episodes (mid-training, "
            "then fine-tuning), on held-out windows of the robot (Unitree G1): the share of the action "
            "queries' attention by layer over the image / video / motion tokens (left; the paper's "
            "Fig. 5 groups) and over all key groups, the action tokens included (right); bands: min..max "
            "over the seeds. The interactive version draws each seed."),
        "scene_flow_tokens": (
            "FLOMO w/ Video on one held-out PutInBowl window of the robot (Unitree G1): the head view at "
            "t = 0 and the cumulative scene flow as RGB at three future frames, ground truth (top), after "
            "the flow tokenizer's encode -> decode (middle) and predicted by the trained model (bottom); "
            "R, G, B = the flow along the head camera's x, y, z (colour key under the head view), "
            "clipped to the tokenizer's range."),
    },
    "02_ridge_probes": {
        "probe_error_and_success": (
            "LaST 1.0 (cpu preset) on PushToMark with the robot (Unitree G1), per latent target: error of "
            "a ridge probe from the predicted future latents (and from the true target latents) to the "
            "end-effector-to-object position on held-out demonstrations (left; dashed: predicting the "
            "mean), the paper's Table III (RLBench, middle), and closed-loop success rate against probe "
            "error (right)."),
        "probe_table_interactive": (
            "Interactive: LaST 1.0 on PushToMark (robot, Unitree G1), probe error per latent target "
            "(ours: predicted and true latents; the paper's Table III) and success rate per variant "
            "(ours; the paper's Fig. 3a)."),
        "probe_error_per_step": (
            "LaST 1.0 on PushToMark (robot, Unitree G1): probe error of the predicted latents at each "
            "future step (offset delta_f, frames at 20 Hz), per latent target, on held-out "
            "demonstrations."),
        "probe_error_vs_open_loop": (
            "LaST 1.0 on PushToMark (robot, Unitree G1), per variant: probe error of the predicted "
            "latents ('none': of the action tokens) against the open-loop action MSE on held-out "
            "episodes (normalised actions)."),
        "ablations": (
            "LaST 1.0 ablations on PushToMark (robot, Unitree G1): probe error of the predicted latents "
            "per ablation (left) and closed-loop success rate of the ablations with rollouts, ours "
            "beside the paper's Table IV / Fig. 3 (right)."),
    },
    "03_inverse_dynamics_scaling": {
        "id_scaling": (
            "The FLOMO network as an inverse-dynamics probe on robot (Unitree G1) PutInBowl and "
            "PushToMark episodes with randomised appearance: the minimum held-out action error "
            "(flow-matching loss) from the ground-truth future scene flow (motion) or future RGB (video) "
            "against the share of robot training windows (1 / 10 / 100 %; mean +- std over seeds, left), "
            "and the held-out curves of the first seed (right)."),
    },
    "04_alpha_k_sensitivity": {
        "encoder_scaling": (
            "MIMO's ECM-Net encoder beside softmax-attention, Fastformer and SwiftFormer encoders "
            "(model only, random inputs): forward time against sequence length N, log-log (x, dashed: "
            "the token-mixing step alone), with the fitted exponents b in the legend (targets: ECM <= "
            "1.15, softmax ~ 2); a timing on the shared 2-core CPU, different on every run."),
        "table1_heldout_l1": (
            "MIMO Table I methods (BeT, DP, ACT, ECM-Net only, MRF-Net only, MIMO) on the robot's "
            "(Unitree G1) BoxStowing, BoxTransport and ObjectSorting tasks, offline: the held-out action "
            "L1 (normalised) of each, trained at the same CPU budget; lower is better."),
    },
    "06_being_latent_wam": {
        "table1_bars": (
            "Being-M0.7 Table 1 analogue on the robot's (Unitree G1) MovePick and PickMovePlace tasks, "
            "held-out seeds: closed-loop success rate (left) and task progress (right) of the flow-DiT "
            "baseline (GR00T-like), Being without pretraining, Being without the human and motion-only "
            "data, and Being-M0.7 (cpu preset)."),
        "motion_prediction_paths": (
            "Being-M0.7's prior (cpu preset) on three held-out robot (Unitree G1) windows, one per panel "
            "(titled by the instruction): the predicted future head path g(m) seen from above against "
            "the ground truth (black; grey: context frames), for Being without pretraining, without the "
            "human and motion-only data, and the full model."),
        "motion_prediction_hands": (
            "Interactive: the predicted local hand positions (forward axis, head frame) of Being-M0.7's "
            "prior variants against the ground truth over the prior's frames (5 Hz), on the first "
            "held-out robot (Unitree G1) window."),
        "cached_prior_timing": (
            "Being-M0.7 (cpu preset) inference cost per call on the shared 2-core CPU, one thread: an "
            "action-expert query with the cached prior, one with the prior recomputed, and a prior "
            "refresh alone (log scale); dashed: the paper's 10 ms (RTX 4090). A timing, different on "
            "every run."),
    },
    "07_flomo_ood": {
        "ood_success": (
            "FLOMO Tables 1 and 5 analogue, closed loop on the robot (Unitree G1): success rate (left) "
            "and task progress (right) of BC, Joint Video-Action, FLOMO w/ Video, FLOMO and FLOMO "
            "without human video, in distribution (PutInBowl with the apple) and on three axes seen only "
            "in the human video (unseen object: the cup; unseen motion primitive: CloseCabinet; unseen "
            "task: PushToMark)."),
    },
}

KERNEL = "wamlab"
"""The kernel every notebook names in its kernelspec."""
KERNEL_INSTALL = ('`make venv`, or `python -m ipykernel install --sys-prefix --name wamlab '
                  '--display-name "wamlab (.venv)"` with the venv\'s python')
"""How the ``wamlab`` kernel is installed (the Makefile's ``venv`` target does it)."""


@dataclass
class NotebookResult:
    name: str
    status: str  # "ok" | "failed"
    wall_s: float
    output: str
    error: str | None = None
    files: list[str] = field(default_factory=list)
    cache: dict[str, float] = field(default_factory=dict)  # hits / built / build_s, all processes
    kernel: str = ""  # the Jupyter kernel it ran on

    def cache_line(self) -> str:
        if not self.cache:
            return ""
        return (f"cache {int(self.cache['hits'])} hit(s), {int(self.cache['built'])} built"
                f" ({self.cache['build_s']:.0f} s building)")


def discover(notebooks_dir: Path, only: list[str] | None = None) -> list[Path]:
    """Notebooks to run, in name order; ``only`` filters by stem or stem prefix."""
    if not notebooks_dir.is_dir():
        raise ConfigError(f"notebook folder {notebooks_dir} does not exist")
    found = sorted(p for p in notebooks_dir.glob("*.ipynb") if not p.name.startswith("."))
    if only:
        unknown = [o for o in only if not any(p.stem.startswith(o) for p in found)]
        if unknown:
            raise ConfigError(
                f"--only {' '.join(unknown)}: no notebook in {notebooks_dir} matches "
                f"(have: {', '.join(p.stem for p in found) or 'none'})"
            )
        found = [p for p in found if any(p.stem.startswith(o) for o in only)]
    return found


def missing_studies(notebooks: list[Path]) -> dict[str, str]:
    stems = [p.stem for p in notebooks]
    return {k: v for k, v in EXPECTED_STUDIES.items() if not any(s.startswith(k) for s in stems)}


def notebook_kernel(path: str | os.PathLike) -> tuple[str, str | None]:
    """``(kernel name, note)``: the kernel to execute the notebook ``path`` on.

    The kernel its kernelspec names (``wamlab`` for the project's notebooks) when Jupyter
    finds it installed, with ``note`` None. Otherwise ipykernel's native ``python3`` kernel,
    which jupyter_client starts with the interpreter running this function (the venv's under
    ``make figures``), and a ``note`` that says so and how to install the named one.
    """
    # lazy: nbformat and jupyter_client only when notebooks run (not for compare-figures)
    import nbformat
    from jupyter_client.kernelspec import NATIVE_KERNEL_NAME, KernelSpecManager

    path = Path(path)
    nb = nbformat.read(str(path), as_version=4)
    wanted = (nb.metadata.get("kernelspec") or {}).get("name") or NATIVE_KERNEL_NAME
    if wanted in KernelSpecManager().find_kernel_specs():
        return wanted, None
    how = f" ({KERNEL_INSTALL})" if wanted == KERNEL else ""
    return NATIVE_KERNEL_NAME, (f"{path.name}: its kernel {wanted!r} is not installed{how}; running it on "
                                f"{NATIVE_KERNEL_NAME!r}, i.e. {sys.executable}")


def execute_notebook(
    path: Path, figures_dir: Path, *, quick: bool, seed: int, timeout_s: int | None, progress: bool = True,
    params: dict[str, Any] | None = None,
) -> NotebookResult:
    """Execute one notebook with papermill into ``figures/<stem>/<stem>.ipynb`` (``progress``:
    papermill's per-cell bar), on :func:`notebook_kernel`'s kernel; ``params``: more papermill
    parameters beside ``QUICK``, ``SEED`` and ``FIGURE_DIR`` (:func:`parse_params`)."""
    import papermill  # lazy: papermill only when notebooks run

    kernel, _ = notebook_kernel(path)
    out_dir = (figures_dir / path.stem).resolve()
    previous = _set_aside(out_dir)
    output = out_dir / f"{path.stem}.ipynb"
    partial = out_dir / f".{path.stem}.partial.ipynb"
    start = time.perf_counter()
    params = {**(params or {}), "QUICK": bool(quick), "SEED": int(seed), "FIGURE_DIR": str(out_dir)}
    with _cache_events() as stats:
        res = _execute(papermill, path, partial, params, timeout_s, start, progress, kernel)
    res.cache, res.kernel = stats, kernel
    if res.status != "ok":
        failed = _restore(out_dir, previous)
        res.output = str(failed / partial.name)
        return res
    _stabilise(partial, path.parent)
    os.replace(partial, output)
    if previous is not None:
        shutil.rmtree(previous)
    res.output = str(output)
    res.files = sorted(str(p.relative_to(figures_dir.resolve())) for p in out_dir.iterdir() if p.is_file())
    return res


def _set_aside(out_dir: Path) -> Path | None:
    """Move a notebook's previous outputs to ``.<name>.previous`` beside ``out_dir`` and give
    the run an empty ``out_dir``, so that a figure the notebook no longer makes does not stay
    behind; returns the folder set aside (None: there were no outputs). A ``.previous`` folder
    left by a run that was killed holds the last complete outputs: it is put back first."""
    previous = out_dir.with_name(f".{out_dir.name}.previous")
    if previous.is_dir():
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(previous, out_dir)
    had = out_dir.is_dir() and any(out_dir.iterdir())
    if had:
        os.replace(out_dir, previous)
    elif out_dir.exists():
        out_dir.rmdir()
    out_dir.mkdir(parents=True)
    return previous if had else None


def _restore(out_dir: Path, previous: Path | None) -> Path:
    """After a failed run: its outputs go to ``.<name>.failed`` beside ``out_dir`` (returned:
    the partial executed notebook shows where it stopped) and the previous outputs come back."""
    failed = out_dir.with_name(f".{out_dir.name}.failed")
    if failed.exists():
        shutil.rmtree(failed)
    os.replace(out_dir, failed)
    if previous is not None:
        os.replace(previous, out_dir)
    return failed


RESERVED_PARAMS = ("QUICK", "SEED", "FIGURE_DIR")


def parse_params(items: Sequence[str]) -> dict[str, Any]:
    """``["NAME=VALUE", ...]`` (``wamlab figures --param``) as papermill parameters: VALUE is
    read as JSON (numbers, true/false/null, lists, strings in quotes), else kept as a string.
    ``QUICK``, ``SEED`` and ``FIGURE_DIR`` have their own options and are refused."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.isidentifier():
            raise ConfigError(f"--param must be NAME=VALUE with NAME a Python identifier, got {item!r}")
        if name in RESERVED_PARAMS:
            raise ConfigError(f"--param {name}: set by wamlab figures itself (use --quick / --seed / --out)")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+>")
_LINK = re.compile(r"(\]\()([^)\s]+)(\))")


def rebase_links(markdown: str, source_dir: str | os.PathLike, copy_dir: str | os.PathLike) -> str:
    """``markdown`` of a notebook in ``source_dir`` with its relative link targets rewritten for
    a copy of it in ``copy_dir`` (URLs, absolute paths and ``#anchors`` are left as they are)."""
    src, dst = Path(source_dir).resolve(), Path(copy_dir).resolve()

    def fix(m: re.Match) -> str:
        target = m.group(2)
        path, sep, anchor = target.partition("#")
        if not path or path.startswith("/") or re.match(r"[A-Za-z][\w+.-]*:", path):
            return m.group(0)
        new = Path(os.path.relpath(src / path, dst)).as_posix()
        if path.endswith("/"):
            new = new.rstrip("/") + "/"
        return f"{m.group(1)}{new}{sep}{anchor}{m.group(3)}"

    return _LINK.sub(fix, markdown)


def _stabilise(nb_path: Path, source_dir: Path | None = None) -> None:
    """Make an executed notebook depend only on what it computed: papermill gives the injected
    parameters cell a random id, and reprs print object addresses (`<IFrame at 0x7f...>`).
    With ``source_dir`` (the folder of the notebook that ran) its markdown's relative links are
    rebased to the copy's folder, so they still lead where they did (:func:`rebase_links`)."""
    import nbformat  # lazy: nbformat only when notebooks are read

    nb = nbformat.read(str(nb_path), as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "markdown" and source_dir is not None:
            cell.source = rebase_links(cell.source, source_dir, nb_path.parent)
        if "injected-parameters" in cell.get("metadata", {}).get("tags", []):
            cell["id"] = "injected-parameters"
        for out in cell.get("outputs", []):
            text = out.get("data", {}).get("text/plain")
            if isinstance(text, str):
                out["data"]["text/plain"] = _ADDRESS.sub(" at 0x...>", text)
    nbformat.write(nb, str(nb_path))


@contextlib.contextmanager
def _cache_events():
    """Point ``$WAMLAB_CACHE_EVENTS`` at a fresh file while a notebook runs (its kernel and the
    kernel's worker processes inherit it); yields a dict filled with the totals afterwards."""
    totals: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="wamlab-cache-events-") as tmp:
        events = Path(tmp) / "events.jsonl"
        old = os.environ.get(EVENTS_ENV)
        os.environ[EVENTS_ENV] = str(events)
        try:
            yield totals
        finally:
            if old is None:
                os.environ.pop(EVENTS_ENV, None)
            else:
                os.environ[EVENTS_ENV] = old
            st = collected_stats(events)
            totals.update(hits=len(st.hits), built=len(st.misses), build_s=round(st.build_s, 1))


def _execute(papermill, path: Path, partial: Path, params: dict, timeout_s: int | None,
             start: float, progress: bool = True, kernel: str = KERNEL) -> NotebookResult:
    try:
        papermill.execute_notebook(
            str(path),
            str(partial),
            parameters=params,
            kernel_name=kernel,
            cwd=str(path.parent.resolve()),
            progress_bar=progress,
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
    return NotebookResult(path.stem, "ok", time.perf_counter() - start, str(partial))


def _set_environment(quick: bool, fresh: bool, progress: bool = True) -> dict[str, str | None]:
    """Environment the notebook kernels inherit; returns the previous values."""
    changes: dict[str, str | None] = {}
    if not progress:  # tqdm >= 4.66 takes its `disable` default from $TQDM_DISABLE when imported
        changes["TQDM_DISABLE"] = "1"
    if quick:  # quick runs (and CI) use the tiny test-preset encoders instead of training cpu ones
        changes["WAMLAB_ENCODER_PRESET"] = os.environ.get("WAMLAB_ENCODER_PRESET") or "test"
    if fresh:  # artifacts built before this moment are rebuilt, those built during the run reused
        changes["WAMLAB_FRESH_SINCE"] = repr(time.time())
    old = {k: os.environ.get(k) for k in changes}
    os.environ.update({k: v for k, v in changes.items() if v is not None})
    return old


def _restore_environment(old: dict[str, str | None]) -> None:
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def run(
    *,
    quick: bool = False,
    only: list[str] | None = None,
    jobs: int = 1,
    seed: int = 0,
    notebooks_dir: str | os.PathLike = "notebooks",
    figures_dir: str | os.PathLike = "figures",
    timeout_s: int | None = None,
    fresh: bool = False,
    progress: bool = True,
    params: dict[str, Any] | None = None,
) -> int:
    """Execute the notebooks; return a process exit code (non-zero if any failed).

    ``params``: more papermill parameters (:func:`parse_params`); they are notebook-specific,
    so ``only`` must name the notebooks they are for.

    ``progress=False`` turns off papermill's cell bars and, through ``$TQDM_DISABLE``, the
    tqdm bars inside the notebook kernels.

    ``fresh`` rebuilds every cached artifact (datasets, encoders, checkpoints) once in this
    run instead of reusing older ones. Quick runs write to ``<figures_dir>/_quick/`` and use
    the ``test`` encoder preset (``WAMLAB_ENCODER_PRESET``). A full run (re)writes the
    gallery ``<figures_dir>/README.md`` from every executed notebook present.
    """
    if params and not only:
        raise ConfigError("--param: parameters belong to particular notebooks; name them with --only")
    old_env = _set_environment(quick, fresh, progress)
    try:
        return _run(quick=quick, only=only, jobs=jobs, seed=seed, notebooks_dir=notebooks_dir,
                    figures_dir=figures_dir, timeout_s=timeout_s, fresh=fresh, progress=progress,
                    params=params or {})
    finally:
        _restore_environment(old_env)


def _run(*, quick, only, jobs, seed, notebooks_dir, figures_dir, timeout_s, fresh, progress=True, params=None) -> int:
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    nb_dir, fig_dir = Path(notebooks_dir), Path(figures_dir)
    if quick:  # quick runs never overwrite the committed full-budget figures
        fig_dir = fig_dir / "_quick"
    notebooks = discover(nb_dir, only)
    missing = missing_studies(discover(nb_dir))
    with OutputLock(fig_dir, what="wamlab figures"):
        return _run_locked(notebooks, missing, quick=quick, only=only, jobs=jobs, seed=seed, nb_dir=nb_dir,
                           fig_dir=fig_dir, timeout_s=timeout_s, fresh=fresh, progress=progress, params=params)


def _run_locked(notebooks, missing, *, quick, only, jobs, seed, nb_dir, fig_dir, timeout_s, fresh,
                progress=True, params=None) -> int:
    """:func:`run` while holding the figures folder's lock (one ``wamlab figures`` per folder)."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    t_run = time.perf_counter()
    print(f"wamlab figures: {len(notebooks)} notebook(s) in {nb_dir}/ "
          f"({'quick' if quick else 'full'} budgets, seed {seed}"
          f"{', fresh artifacts' if fresh else ''})")
    for nb in notebooks:  # a notebook whose kernel is missing runs on this interpreter: say so
        note = notebook_kernel(nb)[1]
        if note:
            print(f"wamlab figures: note: {note}")
    results: list[NotebookResult] = []
    if jobs == 1 or len(notebooks) <= 1:
        for nb in notebooks:
            print(f"--> {nb.name}")
            res = execute_notebook(nb, fig_dir, quick=quick, seed=seed, timeout_s=timeout_s, progress=progress,
                                   params=params)
            print(f"    {res.status} in {res.wall_s:.1f} s; {res.cache_line()}"
                  + (f": {res.error}" if res.error else ""))
            results.append(res)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [
                pool.submit(execute_notebook, nb, fig_dir, quick=quick, seed=seed, timeout_s=timeout_s,
                            progress=progress, params=params)
                for nb in notebooks
            ]
            for fut in futures:
                res = fut.result()
                print(f"--> {res.name}: {res.status} in {res.wall_s:.1f} s; {res.cache_line()}"
                      + (f": {res.error}" if res.error else ""))
                results.append(res)
    for r in results:  # index paths relative to the figures folder: the same on every machine
        with contextlib.suppress(ValueError):
            r.output = str(Path(r.output).resolve().relative_to(fig_dir.resolve()))
    summary = {
        "quick": quick,
        "seed": seed,
        "notebooks": [{**asdict(r), **({"params": params} if params else {})} for r in results],
        "missing_studies": missing,
    }
    summary["wall_s"] = time.perf_counter() - t_run
    index_path = fig_dir / "index.json"
    if only is not None and index_path.is_file():  # a partial run updates its notebooks' rows
        prev = load_json(index_path)
        ran = {r.name for r in results}
        kept = [r for r in prev.get("notebooks", []) if r.get("name") not in ran]
        summary["notebooks"] = sorted(kept + summary["notebooks"], key=lambda r: r["name"])
        summary["wall_s"] = None  # not one run any more
    save_json(index_path, summary)
    if not quick:
        write_gallery(fig_dir)
    print("\n  notebook                          status   wall       cache")
    for r in results:
        print(f"  {r.name:<32}  {r.status:<7} {r.wall_s:7.1f} s  {r.cache_line()}")
    print(f"  {'total':<32}  {'':<7} {time.perf_counter() - t_run:7.1f} s")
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


# ----------------------------------------------------------------------------- gallery


def _markdown_cells(nb_path: Path) -> list[str]:
    import nbformat  # lazy: nbformat only when notebooks are read

    nb = nbformat.read(str(nb_path), as_version=4)
    return [c.source for c in nb.cells if c.cell_type == "markdown" and c.source.strip()]


def heading_anchor(heading: str) -> str:
    """The anchor GitHub (and JupyterLab) give a Markdown heading: lower case, punctuation other
    than ``-`` and ``_`` dropped, spaces as ``-`` (``## 00_tour`` -> ``#00_tour``)."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def write_gallery(fig_dir: str | os.PathLike) -> Path:
    """Write ``<fig_dir>/README.md``: per executed notebook its figures (with captions from
    :data:`GALLERY_CAPTIONS`, else ``figures.json``), its closing finding cell (which states the paper's number beside
    ours), its wall time and the command that regenerates it. Built only from files on disk."""
    fig_dir = Path(fig_dir)
    index = load_json(fig_dir / "index.json") if (fig_dir / "index.json").is_file() else {}
    walls = {r["name"]: r.get("wall_s") for r in index.get("notebooks", [])}
    caches = {r["name"]: r.get("cache") or {} for r in index.get("notebooks", [])}
    lines = ["# Figures", "",
             "Every file here is written by `wamlab figures` (`make figures`) from data and "
             "models the repository generates; the numbers behind each figure sit beside it as "
             "JSON/CSV. Paper values appear only where labelled as the paper's. This page is "
             "regenerated by every full run.", ""]
    stems = sorted(p.name for p in fig_dir.iterdir() if p.is_dir() and (p / f"{p.name}.ipynb").is_file())
    missing = [k for k in EXPECTED_STUDIES if k not in stems]
    lines += ["| notebook | study | wall time of the last run | cached artifacts reused / built |",
              "|---|---|---|---|"]
    for stem in stems:
        wall, c = walls.get(stem), caches.get(stem, {})
        wall_text = "" if wall is None else f"{wall / 60:.1f} min"
        cache_text = f"{int(c['hits'])} / {int(c['built'])}" if c else ""
        lines.append(f"| [`{stem}`](#{heading_anchor(stem)}) | {EXPECTED_STUDIES.get(stem, '')} | "
                     f"{wall_text} | {cache_text} |")
    lines.append("")
    for stem in stems:
        folder = fig_dir / stem
        cells = _markdown_cells(folder / f"{stem}.ipynb")
        title = cells[0].splitlines()[0].lstrip("# ").strip() if cells else stem
        lines += [f"## {stem}", "", f"**{title}** — regenerate with `wamlab figures --only {stem}` "
                  f"(quick: `--quick`); executed notebook: [{stem}.ipynb]({stem}/{stem}.ipynb).", ""]
        if (folder / "figures.json").is_file():
            figs = load_json(folder / "figures.json")
        else:  # saved before figures.json existed: every PNG, named by its stem
            figs = {p.stem: {"files": [p.name], "caption": p.stem.replace("_", " ")}
                    for p in sorted(folder.glob("*.png"))}
        for name, entry in figs.items():
            files = [f for f in entry.get("files", []) if (folder / f).is_file()]
            pngs = [f for f in files if f.endswith(".png")]
            htmls = [f for f in files if f.endswith(".html")]
            cap = GALLERY_CAPTIONS.get(stem, {}).get(name) or entry.get("caption") or name
            for f in pngs:
                lines += [f"![{cap}]({stem}/{f})", ""]
            links = ", ".join(f"[interactive]({stem}/{f})" for f in htmls)
            lines += [f"*{cap}*" + (f" ({links})" if links else ""), ""]
        if (folder / FINDING_MD).is_file():  # computed by the notebook from this run's numbers
            lines += [(folder / FINDING_MD).read_text().strip(), ""]
        if len(cells) > 1:
            finding = "\n".join("> " + ln if ln.strip() else ">" for ln in cells[-1].splitlines())
            lines += ["Finding (the notebook's closing cell):", "", finding, ""]
    if missing:
        lines += ["## Not produced yet", ""] + [f"- `{k}`: {EXPECTED_STUDIES[k]}" for k in missing] + [""]
    path = fig_dir / "README.md"
    with atomic_write(path, "w") as f:
        f.write("\n".join(lines))
    return path


# ----------------------------------------------------------------------------- determinism

TIMING_KEY = re.compile(
    r"(wall|time|timing|latency|elapsed|duration|created|_ms(_|$)|(^|_)ms(_|$)|_s$|^s$|per_s|fps|"
    r"hz$|speed|throughput|samples_per|steps_per|exponent|efficiency|cache)", re.IGNORECASE)
"""Names of fields (and files) that hold timings, numbers fitted to timings (scaling
exponents, efficiency tables) or cache reports; :func:`compare_numbers` ignores them."""


def _numbers(folder: Path) -> dict[str, object]:
    out: dict[str, object] = {}

    def walk(prefix: str, v: object) -> None:
        if isinstance(v, dict) and v.get("timing") is True:  # e.g. a findings.Claim about wall time
            return
        if isinstance(v, dict):
            for k, x in v.items():
                if not TIMING_KEY.search(str(k)):
                    walk(f"{prefix}.{k}", x)
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(f"{prefix}[{i}]", x)
        elif isinstance(v, str):  # absolute paths into the run's own folder differ between two runs
            out[prefix] = v.replace(str(folder.resolve()), "<run>")
        else:
            out[prefix] = v

    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.name in ("index.json", "figures.json", "params.json") or TIMING_KEY.search(p.stem):
            continue
        if p.suffix == ".json":
            walk(rel, json.loads(p.read_text()))
        elif p.suffix == ".csv":
            with open(p, newline="") as f:
                walk(rel, [dict(r) for r in csv.DictReader(f)])
    return out


def compare_numbers(a: str | os.PathLike, b: str | os.PathLike, *, rtol: float = 0.0) -> list[str]:
    """Differences between the numbers (JSON/CSV, timing fields ignored) under two figure
    folders; ``[]`` means the two runs agree (exactly, or within ``rtol`` for numbers)."""
    na, nb = _numbers(Path(a)), _numbers(Path(b))
    diffs = [f"only in {a}: {k}" for k in sorted(set(na) - set(nb))]
    diffs += [f"only in {b}: {k}" for k in sorted(set(nb) - set(na))]
    for k in sorted(set(na) & set(nb)):
        x, y = na[k], nb[k]
        if x == y:
            continue
        try:
            fx, fy = float(x), float(y)  # CSV cells are strings
            if fx == fy or (fx != fx and fy != fy) or abs(fx - fy) <= rtol * max(abs(fx), abs(fy)):
                continue
        except (TypeError, ValueError):
            pass
        diffs.append(f"{k}: {x!r} != {y!r}")
    return diffs


UNCOMPARED_SUFFIXES = (".ipynb", ".json", ".csv", ".rrd")
"""Files :func:`compare_files` does not compare byte for byte: executed notebooks (outputs
carry timings), numbers (:func:`compare_numbers` compares them field by field; a study's
``finding.md`` is rendered from its ``finding.json``) and Rerun recordings (they embed a
recording id and wall-clock timestamps)."""


def _timing_figures(folder: Path) -> set[str]:
    """Files of the figures a notebook saved with ``save_figure(..., timing=True)``."""
    index = folder / "figures.json"
    if not index.is_file():
        return set()
    entries = json.loads(index.read_text())
    return {f for e in entries.values() if e.get("timing") for f in e.get("files", [])}


def compare_files(a: str | os.PathLike, b: str | os.PathLike) -> list[str]:
    """Figure files (PNG, HTML, Markdown) whose bytes differ between two figure folders, or
    that only one has. Timing plots — saved with ``timing=True`` or named as such
    (:data:`TIMING_KEY`) — and :data:`UNCOMPARED_SUFFIXES` are left out."""
    def digests(root: Path) -> dict[str, str]:
        out = {}
        timing: dict[Path, set[str]] = {}
        for p in sorted(root.rglob("*")):
            rel = p.relative_to(root).as_posix()
            if (not p.is_file() or p.suffix in UNCOMPARED_SUFFIXES or p.name in ("README.md", FINDING_MD)
                    or rel.startswith("_quick/") or p.name.startswith(".") or TIMING_KEY.search(p.stem)):
                continue
            if p.parent not in timing:
                timing[p.parent] = _timing_figures(p.parent)
            if p.name in timing[p.parent]:
                continue
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        return out

    da, db = digests(Path(a)), digests(Path(b))
    diffs = [f"only in {a}: {k}" for k in sorted(set(da) - set(db))]
    diffs += [f"only in {b}: {k}" for k in sorted(set(db) - set(da))]
    diffs += [f"{k}: bytes differ" for k in sorted(set(da) & set(db)) if da[k] != db[k]]
    return diffs


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(run())

__all__ = ["EXPECTED_STUDIES", "GALLERY_CAPTIONS", "KERNEL", "TIMING_KEY", "compare_files", "compare_numbers",
           "discover", "execute_notebook", "heading_anchor", "missing_studies", "notebook_kernel", "rebase_links",
           "run", "write_gallery"]
