"""Tests for the LaST ridge-probe study (wamlab.studies.probes)."""

import numpy as np
import pytest

from wamlab.studies import probes

pytestmark = pytest.mark.usefixtures("one_thread")


def _episodes(n_eps=6, T=30, F=4, seed=0):
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(n_eps * T, F, 3)) * 0.05
    valid = np.ones((n_eps * T, F), dtype=bool)
    valid[T - 2:T, -1] = False
    episode = np.repeat(np.arange(n_eps), T)
    return r, valid, episode


def test_probe_recovers_a_linear_code_and_not_noise():
    r, valid, episode = _episodes()
    rng = np.random.default_rng(1)
    W = rng.normal(size=(3, 20))
    lin = r @ W + 1e-4 * rng.normal(size=r.shape[:2] + (20,))
    good = probes.ridge_probe(lin, r, valid, episode)
    noise = probes.ridge_probe(rng.normal(size=lin.shape), r, valid, episode)
    assert good["error_cm"] < 0.05 * good["mean_baseline_cm"]
    assert noise["error_cm"] > 0.9 * noise["mean_baseline_cm"]
    assert good["n_samples"] == int(valid.sum()) and good["n_episodes"] == 6
    assert len(good["per_step_cm"]) == 4 and len(good["alphas"]) == 4


def test_probe_scores_on_held_out_episodes_only():
    # features that identify the episode, with a per-episode constant target: a probe fit on
    # the scored episodes would be perfect; one scored on unseen episodes cannot beat the mean.
    n_eps, T = 8, 20
    rng = np.random.default_rng(2)
    per_ep = rng.normal(size=(n_eps, 3)) * 0.05
    episode = np.repeat(np.arange(n_eps), T)
    r = np.repeat(per_ep[episode][:, None], 2, axis=1)
    x = np.repeat(np.eye(n_eps)[episode][:, None], 2, axis=1)
    valid = np.ones((n_eps * T, 2), dtype=bool)
    res = probes.ridge_probe(x, r, valid, episode)
    assert res["error_cm"] > 0.8 * res["mean_baseline_cm"] > 0
    with pytest.raises(ValueError, match="2 held-out"):
        probes.ridge_probe(x[:T], r[:T], valid[:T], episode[:T])


def test_split_is_disjoint_and_probe_episodes_are_never_trained_on():
    s = probes.ProbeStudy(train_episodes=5, probe_episodes=3)
    train, held = probes.split_episodes(s)
    assert train == [0, 1, 2, 3, 4] and held == [5, 6, 7]
    with pytest.raises(ValueError, match="probe_episodes"):
        probes.ProbeStudy(probe_episodes=1)
    with pytest.raises(ValueError, match="steps"):
        probes.ProbeStudy(steps=0)


def test_relative_positions_pick_the_moving_object_and_closest_palm():
    T = 10
    names = [f"{o}.{c}" for o in ("apple", "block", "left_palm", "right_palm")
             for c in ("x", "y", "z", "qw", "qx", "qy", "qz")] + ["base.x", "base.y", "base.yaw"]
    env = np.zeros((T, len(names)), np.float32)
    col = {n: i for i, n in enumerate(names)}
    env[:, col["apple.x"]] = 1.0  # static
    env[:, col["block.x"]] = np.linspace(0.5, 0.7, T)  # moves 20 cm
    env[:, col["left_palm.y"]] = 0.5
    env[:, col["right_palm.x"]] = np.linspace(0.3, 0.69, T)
    r, obj, ee = probes.relative_positions(env, names)
    assert (obj, ee) == ("block", "right_palm")
    np.testing.assert_allclose(r[:, 0], env[:, col["block.x"]] - env[:, col["right_palm.x"]], rtol=1e-6)
    np.testing.assert_allclose(r[:, 1:], 0.0)


def test_variants_resolve_to_one_change_each():
    assert probes._variant("semantic") == ("semantic", {})
    assert probes._variant("rope_1d") == ("geometry_registers", {"rope": "1d"})
    with pytest.raises(ValueError, match="unknown variant"):
        probes._variant("lambda_7")
    assert set(probes.PAPER["table_iii_error_cm"]) >= {"geometry_registers", "semantic"}


def test_table_vi_paper_values_land_on_the_matching_condition():
    from wamlab.studies.probes import OOD_AXES, PAPER, PAPER_OOD_NAME

    assert set(PAPER_OOD_NAME) <= set(OOD_AXES)
    assert set(PAPER_OOD_NAME.values()) <= set(PAPER["table_vi_sr"])
    # the paper's "background" OOD scatters distractors; our texture axis has no paper number
    assert PAPER["table_vi_sr"][PAPER_OOD_NAME["distractors"]] == 70.0
    assert "background" not in PAPER_OOD_NAME
