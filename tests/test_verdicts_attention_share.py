"""The verdicts of notebook 01 (wamlab.studies.verdicts.attention_share): the committed full
run's claims come back field for field from its saved numbers, and synthetic numbers shaped like
the paper's Fig. 5 agree while numbers shaped like ours disagree."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from wamlab.studies.findings import AGREES, DISAGREES, FINDING_JSON, PARTLY, WITHIN_NOISE
from wamlab.studies.verdicts import attention_share
from wamlab.viz.save import save_numbers

COMMITTED_RUN = Path(__file__).resolve().parents[1] / "figures" / "01_attention_share"
ACTION_SHARE = 0.15  # the raw share the action queries give the action tokens themselves


def test_committed_run_round_trips():
    finding = json.loads((COMMITTED_RUN / FINDING_JSON).read_text())
    numbers = attention_share.load(COMMITTED_RUN)
    assert [asdict(claim) for claim in attention_share.claims(numbers)] == finding["claims"]
    # the notebook builds its report's context from the same numbers
    assert numbers.n_layers == finding["context"]["layers"]
    assert numbers.summary["seeds"] == finding["context"]["seeds"]


def _write_run(folder: Path, shares_by_seed: list[list[tuple[float, float, float]]]) -> Path:
    """Save, as the notebook does, rows of ``(image, motion, video)`` shares per seed and layer."""
    rows = []
    for seed, layers in enumerate(shares_by_seed):
        for layer, (image, motion, video) in enumerate(layers):
            assert abs(image + motion + video - 1.0) < 1e-9
            raw = {name: share * (1.0 - ACTION_SHARE) for name, share in
                   (("image", image), ("flow", motion), ("video", video))}
            rows.append({"seed": seed, "layer": layer, "raw_image": raw["image"], "raw_flow": raw["flow"],
                         "raw_video": raw["video"], "raw_action": ACTION_SHARE, "share_image": image,
                         "share_flow": motion, "share_video": video})
    save_numbers(rows, "attention_share_rows", folder)
    save_numbers({"quick": True, "seeds": list(range(len(shares_by_seed))), "n_train_windows": 8,
                  "n_test_windows": 2}, "summary", folder)
    return folder


def _claims(folder: Path, shares_by_seed):
    return attention_share.claims(attention_share.load(_write_run(folder, shares_by_seed)))


def _nudged(layers, by):
    """``layers`` with ``by`` moved from image to motion at every layer (another seed)."""
    return [(image - by, motion + by, video) for image, motion, video in layers]


# near uniform at the input layer, motion rising to dominate, video falling to the lowest share
PAPER_LIKE = [(0.34, 0.35, 0.31), (0.30, 0.45, 0.25), (0.25, 0.58, 0.17), (0.28, 0.62, 0.10)]
# the committed run's shape: video above motion, motion falling with depth, image lowest
OURS_LIKE = [(0.15, 0.45, 0.40), (0.15, 0.42, 0.43), (0.17, 0.38, 0.45), (0.17, 0.33, 0.50)]


def test_paper_like_shares_agree(tmp_path):
    claims = _claims(tmp_path, [PAPER_LIKE, _nudged(PAPER_LIKE, 0.01), _nudged(PAPER_LIKE, -0.01)])
    assert [claim.verdict for claim in claims] == [AGREES] * 7
    assert claims[0].ours > 2.0 and claims[0].paper == attention_share.PAPER_MOTION_OVER_VIDEO
    assert claims[1].ours.endswith("(3/3 above 1)")
    assert claims[2].ours.startswith("motion ") and claims[2].ours.split(" > ")[-1].startswith("video ")
    assert claims[3].what.startswith("motion share at the late layers (layers 2-3 of 4)")
    assert claims[6].ours == "4/4"


def test_ours_like_shares_disagree(tmp_path):
    claims = _claims(tmp_path, [OURS_LIKE, _nudged(OURS_LIKE, 0.01)])
    assert [claim.verdict for claim in claims] == [DISAGREES] * 7
    assert claims[0].ours < 1.0
    assert claims[1].ours.endswith("(0/2 above 1)")
    assert claims[4].ours < -attention_share.FLAT_TOLERANCE
    assert claims[6].ours == "0/4"


def test_mixed_shares_are_partly(tmp_path):
    # motion above video by less than the paper's ratio; video lowest at the deepest layer without
    # having fallen from the input layer, and lowest at only some layers
    layers = [(0.30, 0.50, 0.20), (0.20, 0.45, 0.35), (0.25, 0.50, 0.25), (0.35, 0.45, 0.20)]
    claims = _claims(tmp_path, [layers])
    assert 1.0 < claims[0].ours < 2.0
    assert [claims[i].verdict for i in (0, 1, 5, 6)] == [PARTLY] * 4
    assert claims[6].ours == "2/4"


def test_no_attention_to_video_gives_no_ratio(tmp_path):
    claims = _claims(tmp_path, [[(0.5, 0.5, 0.0), (0.4, 0.6, 0.0)]])
    assert (claims[0].ours, claims[0].verdict) == ("n/a", DISAGREES)
    assert (claims[1].ours, claims[1].verdict) == ("n/a", DISAGREES)


# runs whose summary names its interval over seeds, with their training records

def _write_interval_run(folder: Path, shares_by_seed, converged=None) -> Path:
    """:func:`_write_run`, with the summary's ``interval`` (the claims then read the spread over
    seeds) and, with ``converged`` (one bool per seed and stage), the training records."""
    _write_run(folder, shares_by_seed)
    summary = json.loads((folder / "summary.json").read_text())
    summary["interval"] = {"level": 0.95, "method": "student-t over seeds"}
    save_numbers(summary, "summary", folder)
    if converged is not None:
        save_numbers([{"seed": seed, "stage": stage, "step_cap": 4000 if stage == "mid" else 2000,
                       "stop_step": 1200 if done else (4000 if stage == "mid" else 2000), "best_step": 700,
                       "stop_reason": "plateau" if done else "max_steps", "converged": done, "best_val_loss": 0.5}
                      for (seed, stage), done in converged.items()], "attention_share_training", folder)
    return folder


def _interval_claims(folder: Path, shares_by_seed, converged=None):
    return attention_share.claims(attention_share.load(_write_interval_run(folder, shares_by_seed, converged)))


THREE_PAPER_LIKE = [PAPER_LIKE, _nudged(PAPER_LIKE, 0.01), _nudged(PAPER_LIKE, -0.01)]


def test_paper_like_seeds_agree_through_their_intervals(tmp_path):
    converged = {(seed, stage): True for seed in range(3) for stage in ("mid", "ft")}
    claims = _interval_claims(tmp_path, THREE_PAPER_LIKE, converged)
    assert [claim.verdict for claim in claims] == [AGREES] * 8
    assert claims[0].ours.startswith("2.41x [") and claims[0].ours.endswith("] over 3 seeds")
    assert claims[-1].ours == "0/6 stages not converged"


def test_a_ratio_whose_interval_includes_parity_is_within_noise(tmp_path):
    # one seed attends more to motion, one more to video: the layer-averaged ratio straddles 1
    motion_heavy = [(0.15, 0.55, 0.30)] * 4
    video_heavy = [(0.15, 0.30, 0.55)] * 4
    even = [(0.15, 0.43, 0.42)] * 4
    claims = _interval_claims(tmp_path, [motion_heavy, video_heavy, even])
    assert claims[0].verdict == WITHIN_NOISE
    assert claims[2].verdict == WITHIN_NOISE  # motion vs video ranks differently by seed
    assert len(claims) == 7  # no training records: no convergence claim


def test_a_stage_that_reached_its_cap_still_improving_disagrees(tmp_path):
    converged = {(seed, stage): (seed, stage) != (1, "ft") for seed in range(3) for stage in ("mid", "ft")}
    claim = _interval_claims(tmp_path, THREE_PAPER_LIKE, converged)[-1]
    assert claim.what.endswith("(not converged)")
    assert (claim.ours, claim.verdict) == ("1/6 stages not converged (seed 1 ft)", DISAGREES)


def test_interval_claims_of_ours_like_shares_disagree(tmp_path):
    claims = _interval_claims(tmp_path, [OURS_LIKE, _nudged(OURS_LIKE, 0.01), _nudged(OURS_LIKE, -0.01)])
    assert [claim.verdict for claim in claims] == [DISAGREES] * 7
