"""The verdicts of notebook 01 (wamlab.studies.verdicts.attention_share): the committed full
run's claims come back field for field from its saved numbers, and synthetic numbers shaped like
the paper's Fig. 5 agree while numbers shaped like ours disagree."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from wamlab.studies.findings import AGREES, DISAGREES, FINDING_JSON, PARTLY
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
