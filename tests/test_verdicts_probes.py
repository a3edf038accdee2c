"""The verdicts of notebook 02 (wamlab.studies.verdicts.probes): the committed full run's claims
computed again from its numbers files, and synthetic runs whose claims must agree, disagree, be
partly true, within noise or not comparable. Closed-loop success reads Wilson 95 % intervals, so
the synthetic runs use 40 rollouts per policy, enough for the rates below to separate; the
few-rollout runs check that overlapping intervals never decide."""

from __future__ import annotations

import ast
import json
from dataclasses import asdict
from pathlib import Path

import pytest

from wamlab.codekey import module_closure
from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, PARTLY, WITHIN_NOISE
from wamlab.studies.verdicts import probes as verdicts
from wamlab.viz.save import save_numbers

REPO = Path(__file__).resolve().parents[1]
FULL_RUN = REPO / "figures" / "02_ridge_probes"
EPISODES = 40
STUDY = {"task": "PushToMark", "train_episodes": 36, "probe_episodes": 12, "seed": 0, "steps": 400,
         "batch_size": 16, "eval_episodes": EPISODES, "eval_max_steps": 120, "probe_stride": 3}


def test_the_committed_full_run_round_trips():
    """Every field of every claim in the committed finding.json, computed again from the numbers
    files beside it."""
    committed = json.loads((FULL_RUN / "finding.json").read_text())["claims"]
    computed = [asdict(claim) for claim in verdicts.claims(verdicts.load(FULL_RUN))]
    assert [c["what"] for c in computed] == [c["what"] for c in committed]
    assert computed == committed


# ----------------------------------------------------------------------------------
# synthetic runs, written as the notebook writes them (save_numbers)


def _policy(variant, latent_cm, action_cm, sr=None, mse=0.05, mean_cm=6.0, episodes=EPISODES):
    """A row of core_table / ablation_table; ``sr=None``: probed only, not rolled out (over
    ``episodes`` rollouts otherwise); ``mse=None``: no open-loop error."""
    row = {"variant": variant, "probe_latent_cm": latent_cm, "probe_target_cm": 1.0, "probe_action_cm": action_cm,
           "probe_mean_baseline_cm": mean_cm, "open_loop_mse": mse}
    if sr is not None:
        row.update({"sr": sr, "tp": sr, "eval_episodes": episodes})
    return row


def _write_run(folder, core, ablations=(), generalization=None):
    """A run's numbers files: ``ablations`` (rows after the default, which is copied from the
    core's registers row as the notebook does), ``generalization`` ({condition: success rate})."""
    registers = next(row for row in core if row["variant"] == "geometry_registers")
    save_numbers(core, "core_table", folder)
    if ablations:
        save_numbers([{**registers, "changes": "{} (default)"}, *ablations], "ablation_table", folder)
    if generalization:
        save_numbers([{"variant": "geometry_registers", "condition": condition, "sr": sr, "tp": sr}
                      for condition, sr in generalization.items()], "generalization_table", folder)
    save_numbers({"quick": False, "seed": 0, "study": STUDY}, "summary", folder)
    return verdicts.claims(verdicts.load(folder))


def _by_start(claims, start):
    found = [c for c in claims if c.what.startswith(start)]
    assert len(found) == 1, [c.what for c in claims]
    return found[0]


def _core(registers_cm=1.0, pooled_cm=1.5, autoencoder_cm=2.5, semantic_cm=3.0, *, sr=0.75, no_latent_sr=0.375,
          action_cm=1.5, no_latent_action_cm=2.0, mse=0.05, no_latent_mse=0.06):
    return [_policy("geometry_registers", registers_cm, action_cm, sr, mse),
            _policy("geometry_pooled", pooled_cm, 1.6, 0.625),
            _policy("reconstruction", autoencoder_cm, 1.7, 0.5),
            _policy("semantic", semantic_cm, 1.8, 0.5),
            _policy("none", None, no_latent_action_cm, no_latent_sr, no_latent_mse)]


def test_paper_like_numbers_agree(tmp_path):
    # the default 30/40 [0.598, 0.858]: above half the paper's 92 % and the intervals of no latent
    # supervision (15/40 [0.242, 0.530]) and the coupled mask (10/40 [0.142, 0.402]); the probed-only
    # ablations by open-loop error
    claims = _write_run(tmp_path, _core(),
                        ablations=[_policy("coupled", 1.4, 1.9, sr=0.25), _policy("lambda_1.0", 0.9, 1.6, mse=0.07),
                                   _policy("rope_1d", 1.2, 1.6, mse=0.065)],
                        generalization={"original": 0.75, "object": 0.625, "distractors": 0.75, "background": 0.625})
    assert len(claims) == 9
    assert [c.verdict for c in claims] == [AGREES] * 9
    assert claims[0].ours == 1.0 and claims[0].paper == 0.23
    ranking = _by_start(claims, "Table III: latent targets ranked")
    assert ranking.ours == "registers 1.00 < pooled 1.50 < autoencoder 2.50 < semantic 3.00"
    assert ranking.paper == "registers 0.23 < pooled 0.29 < autoencoder (Wan VAE) 1.88 < semantic (DINOv3) 2.69"
    assert _by_start(claims, "Fig. 3a: closed-loop").ours == "30/40 [0.60, 0.86] (75 %)"
    assert _by_start(claims, "Fig. 3a / Table IV").ours == "SR 30/40 [0.60, 0.86] vs 15/40 [0.24, 0.53]"
    assert _by_start(claims, "Fig. 3a / Table IV").paper == "SR 92.0 vs 81.8 %"
    assert _by_start(claims, "Fig. 3c").ours == "SR 30/40 [0.60, 0.86] vs 10/40 [0.14, 0.40]"
    assert _by_start(claims, "Table IV: lambda_lat").ours == "open-loop MSE 0.0500 vs 0.0700"  # probed only
    assert _by_start(claims, "Fig. 3e").paper == "SR 92.0 vs 84.4 %"
    table_vi = _by_start(claims, "Table VI")
    assert table_vi.ours == ("original 30/40 [0.60, 0.86], object 25/40 [0.47, 0.76], "
                             "distractors 30/40 [0.60, 0.86], background 25/40 [0.47, 0.76]")
    assert table_vi.paper == "original 70, object 55 (-21 %), distractors 70 (-0 %)"


def test_contrary_numbers_disagree(tmp_path):
    # no better than predicting the mean, the paper's ranking reversed, no success anywhere, and
    # every comparison the other way round (by open-loop error, as no policy succeeds: 0/40 [0, 0.088]
    # everywhere, wholly below half the paper's 92 %, and the tied zero rates do not decide)
    core = _core(6.0, 4.0, 3.0, 2.0, sr=0.0, no_latent_sr=0.0, action_cm=2.5, no_latent_action_cm=2.0,
                 mse=0.05, no_latent_mse=0.04)
    claims = _write_run(tmp_path, core,
                        ablations=[_policy("coupled", 5.0, 2.0, sr=0.0, mse=0.03),
                                   _policy("lambda_1.0", 5.0, 2.0, mse=0.04), _policy("rope_1d", 5.0, 2.0, mse=0.02)],
                        generalization={"original": 0.0, "object": 0.0, "distractors": 0.0})
    assert [c.verdict for c in claims[:8]] == [DISAGREES] * 8
    assert _by_start(claims, "Fig. 3a / Table IV").ours == (
        "open-loop MSE 0.0500 vs 0.0400; SR 0/40 [0.00, 0.09] vs 0/40 [0.00, 0.09] (within noise)")
    assert _by_start(claims, "Table IV: lambda_lat").ours == "open-loop MSE 0.0500 vs 0.0400"  # probed only
    table_vi = _by_start(claims, "Table VI")
    assert table_vi.verdict == NOT_COMPARABLE
    assert table_vi.ours.endswith("(no success at the base, so no drop to measure)")


def test_mixed_numbers_are_partly_true(tmp_path):
    # the probe between half and 90 % of the mean's error; registers best but the rest out of the
    # paper's order; some success, below half the paper's (10/40 [0.142, 0.402]: under 0.46, above 0)
    claims = _write_run(tmp_path, _core(4.2, 5.0, 4.8, 4.5, sr=0.25, no_latent_sr=0.125))
    assert claims[0].verdict == PARTLY
    assert _by_start(claims, "Table III: latent targets ranked").verdict == PARTLY
    assert _by_start(claims, "Fig. 3a: closed-loop").verdict == PARTLY
    assert _by_start(claims, "Fig. 3a: closed-loop").ours == "10/40 [0.14, 0.40] (25 %)"


def test_few_rollouts_are_within_noise(tmp_path):
    """8 rollouts each: the default's 3/8 [0.137, 0.694] straddles half the paper's 92 % (within
    noise, where the old point estimate was partly) and overlaps no latent supervision's 2/8 [0.072,
    0.591] and the coupled mask's 0/8 [0, 0.324], so the open-loop errors decide, whichever way the
    point estimates point: worse than no latent (0.06 vs 0.05) disagrees, better than coupled (0.05 vs
    0.07) agrees."""
    core = [{**row, "eval_episodes": 8} if "sr" in row else row
            for row in _core(sr=0.375, no_latent_sr=0.25, mse=0.06, no_latent_mse=0.05)]
    claims = _write_run(tmp_path, core, ablations=[_policy("coupled", 1.4, 1.9, sr=0.0, mse=0.07, episodes=8)])
    default = _by_start(claims, "Fig. 3a: closed-loop")
    assert (default.ours, default.verdict) == ("3/8 [0.14, 0.69] (38 %)", WITHIN_NOISE)
    latent = _by_start(claims, "Fig. 3a / Table IV")
    assert (latent.ours, latent.verdict) == (
        "open-loop MSE 0.0600 vs 0.0500; SR 3/8 [0.14, 0.69] vs 2/8 [0.07, 0.59] (within noise)", DISAGREES)
    coupled = _by_start(claims, "Fig. 3c")
    assert (coupled.ours, coupled.verdict) == (
        "open-loop MSE 0.0600 vs 0.0700; SR 3/8 [0.14, 0.69] vs 0/8 [0.00, 0.32] (within noise)", AGREES)


def test_missing_or_tied_open_loop_error_is_not_comparable(tmp_path):
    """Where the success rates do not separate -- both 0/10 [0, 0.278], or the other policy not rolled
    out -- a missing open-loop MSE, or a tie, leaves the comparison not comparable (never
    "disagrees"); a missing action-token probe leaves the geometry claim not comparable too. Where the
    rates do separate (30/40 [0.598, 0.858] over 0/40 [0, 0.088]) the missing MSE does not matter."""
    core = [{**row, "eval_episodes": 10} if "sr" in row else row
            for row in _core(sr=0.0, no_latent_sr=0.0, no_latent_mse=None, no_latent_action_cm=None)]
    claims = _write_run(tmp_path, core, ablations=[_policy("coupled", 1.4, 1.9, sr=0.0, mse=None, episodes=10),
                                                   _policy("lambda_1.0", 0.9, 1.6, mse=None),
                                                   _policy("rope_1d", 1.2, 1.6, mse=0.05)])
    latent = _by_start(claims, "Fig. 3a / Table IV")
    assert (latent.ours, latent.verdict) == (
        "open-loop MSE 0.0500 vs n/a; SR 0/10 [0.00, 0.28] vs 0/10 [0.00, 0.28] (within noise)", NOT_COMPARABLE)
    geometry = _by_start(claims, "latent supervision adds geometry")
    assert (geometry.ours, geometry.verdict) == ("1.50 vs n/a cm", NOT_COMPARABLE)
    assert [(_by_start(claims, start).ours, _by_start(claims, start).verdict) for start in
            ("Fig. 3c", "Table IV: lambda_lat", "Fig. 3e")] == [
        ("open-loop MSE 0.0500 vs n/a; SR 0/10 [0.00, 0.28] vs 0/10 [0.00, 0.28] (within noise)", NOT_COMPARABLE),
        ("open-loop MSE 0.0500 vs n/a", NOT_COMPARABLE),  # probed only, no MSE
        ("open-loop MSE 0.0500 vs 0.0500", NOT_COMPARABLE)]  # a tie is not better
    separated = _write_run(tmp_path / "separated", _core(no_latent_sr=0.0, no_latent_mse=None))
    latent = _by_start(separated, "Fig. 3a / Table IV")
    assert (latent.ours, latent.verdict) == ("SR 30/40 [0.60, 0.86] vs 0/40 [0.00, 0.09]", AGREES)


@pytest.mark.parametrize("generalization, verdict", [
    # of 40 rollouts each; the base 30/40 [0.60, 0.86] halved is [0.30, 0.43], 20/40 halved [0.18, 0.33]
    ({"original": 0.75, "object": 0.625, "distractors": 0.75, "background": 0.625}, AGREES),  # 25/40 [0.47, 0.76]
    ({"original": 0.75, "object": 0.0, "distractors": 0.75}, PARTLY),  # 0/40 [0, 0.09]: lost; 30/40 kept
    # 0/40 lost twice, 5/40 [0.05, 0.26] within noise of [0.18, 0.33]
    ({"original": 0.5, "object": 0.0, "distractors": 0.125, "background": 0.0}, DISAGREES),
    ({"original": 0.5, "object": 0.25, "distractors": 0.375}, WITHIN_NOISE),  # 10/40 [0.14, 0.40], 15/40 [0.24, 0.53]
    ({"original": 0.0, "object": 0.0}, NOT_COMPARABLE),
])
def test_success_kept_under_ood(tmp_path, generalization, verdict):
    claims = _write_run(tmp_path, _core(), generalization=generalization)
    assert _by_start(claims, "Table VI").verdict == verdict


def test_rows_the_run_did_not_produce_are_left_out(tmp_path):
    # a run with the registers policy only, probed but not rolled out: only the probe row remains
    claims = _write_run(tmp_path, [_policy("geometry_registers", 2.0, 1.5)])
    assert [c.what.split(":")[0] for c in claims] == ["Table III"]
    assert claims[0].verdict == AGREES


# ----------------------------------------------------------------------------------
# the paper's constants and where the module stands in the import graph


def _study_constant(name):
    """A literal constant of wamlab/studies/probes.py, read without importing the study."""
    tree = ast.parse((REPO / "wamlab" / "studies" / "probes.py").read_text())
    for node in tree.body:
        target = node.target if isinstance(node, ast.AnnAssign) else (node.targets[0] if isinstance(node, ast.Assign)
                                                                       else None)
        if isinstance(target, ast.Name) and target.id == name:
            return ast.literal_eval(node.value)
    raise KeyError(name)


def test_the_paper_constants_are_those_of_the_study_tables():
    paper = _study_constant("PAPER")
    assert {short: paper["table_iii_error_cm"][variant] for variant, short in verdicts.TARGETS.items()} \
        == verdicts.PAPER_PROBE_CM
    assert verdicts.PAPER_SR_DEFAULT == paper["fig3a_sr"]["geometry_registers"] == paper["table_iv_lambda_sr"]["0.1"]
    assert verdicts.PAPER_SR_NO_LATENT == paper["fig3a_sr"]["none"] == paper["table_iv_lambda_sr"]["0"]
    study_sr = {"coupled": paper["fig3c_mask_sr"]["coupled"], "lambda_1.0": paper["table_iv_lambda_sr"]["1.0"],
                "rope_1d": paper["fig3e_rope_sr"]["1d"]}
    assert {name: sr for name, (_, sr, _) in verdicts.PAPER_ABLATIONS.items()} == study_sr
    paper_name = _study_constant("PAPER_OOD_NAME")
    assert verdicts.PAPER_OOD_SR == {c: paper["table_vi_sr"][paper_name[c]] for c in verdicts.PAPER_OOD_SR}


def test_no_build_of_the_study_depends_on_its_verdicts():
    closure = module_closure(["wamlab.studies.probes", "wamlab.studies.last_open_loop", "wamlab.models.last"])
    assert not [m for m in closure if m.startswith("wamlab.studies.verdicts")]
