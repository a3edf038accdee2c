"""wamlab.studies.findings: verdict helpers, table rendering, files written for the gallery."""

import json

import pytest

from wamlab.studies import findings as F


def test_ordering_verdicts():
    paper = ["registers", "pooled", "recon", "semantic"]  # best (lowest error) first
    assert F.ordering({"registers": 0.2, "pooled": 0.3, "recon": 1.9, "semantic": 2.7}, paper) == F.AGREES
    assert F.ordering({"registers": 0.2, "pooled": 3.0, "recon": 1.9, "semantic": 2.7}, paper) == F.PARTLY
    assert F.ordering({"registers": 4.2, "pooled": 4.0, "recon": 4.2, "semantic": 3.8}, paper) == F.DISAGREES
    # higher is better: success rates
    assert F.ordering({"a": 0.9, "b": 0.5}, ["a", "b"], lower_is_better=False) == F.AGREES
    assert F.ordering({"a": 0.1, "b": 0.5}, ["a", "b"], lower_is_better=False) == F.DISAGREES
    # a tie is never agreement; all-equal values (every success rate 0) cannot be ranked at all
    assert F.ordering({"a": 0.0, "b": 0.0}, ["a", "b"], lower_is_better=False) == F.NOT_COMPARABLE
    assert F.ordering({"a": 0.5, "b": 0.1, "c": 0.1}, ["a", "b", "c"], lower_is_better=False) == F.PARTLY
    assert F.ordering({"a": 0.5, "b": 0.5, "c": 0.1}, ["a", "b", "c"], lower_is_better=False) == F.DISAGREES
    with pytest.raises(KeyError, match="semantic"):
        F.ordering({"registers": 1.0}, ["registers", "semantic"])


def test_holds_and_reproduced():
    assert F.holds(True) == F.AGREES and F.holds(False) == F.DISAGREES
    assert F.holds(True, partly=True) == F.PARTLY
    assert F.reproduced(0.0, 0.87) == F.DISAGREES
    assert F.reproduced(0.1, 0.87) == F.PARTLY
    assert F.reproduced(0.5, 0.87) == F.AGREES  # 0.5 >= half of 0.87
    assert F.reproduced(0.3, 0.6, floor=0.2) == F.PARTLY  # above the floor, less than half the gain
    assert F.reproduced(0.19, 0.6, floor=0.2) == F.DISAGREES
    assert F.reproduced(0.0, 0.0) == F.NOT_COMPARABLE


def test_claim_validation_names_the_claim():
    with pytest.raises(ValueError, match="verdict"):
        F.Claim("x", 1.0, verdict="maybe")
    with pytest.raises(ValueError, match="'probe error'.*not finite"):
        F.Claim("probe error", float("nan"))
    with pytest.raises(TypeError, match="'sr'"):
        F.Claim("sr", [0.1])
    with pytest.raises(ValueError, match="measured value"):
        F.Claim("sr", None)


def test_format_value():
    assert F.format_value(0.41234, ".2f") == "0.41"
    assert F.format_value(41.0, ".1f", "%") == "41.0%"
    assert F.format_value(4.18, ".2f", "cm") == "4.18 cm"
    assert F.format_value(7) == "7"
    assert F.format_value("7/15") == "7/15"
    assert F.format_value(None) == "-"


def test_report_writes_table_and_json(tmp_path):
    claims = [
        F.Claim("motion / video share | late layers", 0.96, 3.0, F.holds(0.96 > 1.0), "Fig. 5", "x", ".2f"),
        F.Claim("success", "0/10", "7/15", F.NOT_COMPARABLE, "Table 1"),
    ]
    out = F.report(claims, tmp_path / "fig", context={"seeds": 3})
    md = (tmp_path / "fig" / F.FINDING_MD).read_text()
    assert getattr(out, "data", out) == md
    rows = [ln for ln in md.splitlines() if ln.startswith("| ")]
    assert rows[0] == "| measured | ours | paper | paper source | verdict |"
    assert rows[1] == "| motion / video share \\| late layers | 0.96 x | 3.00 x | Fig. 5 | disagrees |"
    assert rows[2] == "| success | 0/10 | 7/15 | Table 1 | not comparable |"
    assert "seeds: 3" in md
    data = json.loads((tmp_path / "fig" / F.FINDING_JSON).read_text())
    assert [F.Claim(**c) for c in data["claims"]] == claims  # exact round trip
    assert data["context"] == {"seeds": 3}
    assert not list((tmp_path / "fig").glob("*.tmp*"))  # nothing half-written left behind
    with pytest.raises(ValueError, match="no claims"):
        F.report([], tmp_path)


def test_timing_claims_are_marked_and_left_out_of_run_comparisons(tmp_path):
    from wamlab import figures

    for run, ms in (("a", 24.2), ("b", 31.0)):
        F.report([F.Claim("success", "1/10", "7/15", F.PARTLY),
                  F.Claim("cached query", ms, "< 10 ms", F.holds(ms < 10), unit="ms", timing=True)],
                 tmp_path / run / "06_x")
    md = (tmp_path / "a" / "06_x" / F.FINDING_MD).read_text()
    assert "| cached query (wall-clock timing; varies from run to run) | 24.2 ms |" in md
    assert figures.compare_numbers(tmp_path / "a", tmp_path / "b") == []
    assert figures.compare_files(tmp_path / "a", tmp_path / "b") == []  # finding.md: via its json
    F.report([F.Claim("success", "2/10", "7/15", F.PARTLY)], tmp_path / "b" / "06_x")
    assert any("claims[0].ours" in d for d in figures.compare_numbers(tmp_path / "a", tmp_path / "b"))


def test_rate_carries_its_wilson_interval():
    from wamlab.metrics import wilson_interval

    rate = F.Rate(3, 10)
    assert rate.interval == wilson_interval(3, 10) and rate.value == 0.3 and rate.measured
    lo, hi = wilson_interval(3, 10)
    assert rate.text() == f"3/10 [{lo:.2f}, {hi:.2f}]"
    assert rate.text(percent=True) == f"3/10 [{100 * lo:.0f}, {100 * hi:.0f}] %"
    assert F.Rate.pooled([F.Rate(1, 4), F.Rate(2, 6), F.Rate(0, 0)]) == F.Rate(3, 10)
    unmeasured = F.Rate(0, 0)
    assert not unmeasured.measured and unmeasured.value is None and unmeasured.interval == (0.0, 1.0)
    assert unmeasured.text() == "not run"
    with pytest.raises(ValueError, match="k=5, n=4"):
        F.Rate(5, 4)


def test_intervals_order_only_when_disjoint():
    assert F.compare_intervals((0.6, 0.9), (0.1, 0.5)) == F.ABOVE
    assert F.compare_intervals((0.1, 0.5), (0.6, 0.9)) == F.BELOW
    assert F.compare_intervals((0.1, 0.6), (0.6, 0.9)) == F.WITHIN_NOISE  # touching is overlapping
    assert F.threshold_verdict((0.8, 0.9), 0.8) == F.AGREES
    assert F.threshold_verdict((0.7, 0.79), 0.8) == F.DISAGREES
    assert F.threshold_verdict((0.7, 0.85), 0.8) == F.WITHIN_NOISE


def test_rate_above_reads_the_intervals():
    assert F.rate_above(F.Rate(25, 30), F.Rate(5, 30)) == F.AGREES
    assert F.rate_above(F.Rate(5, 30), F.Rate(25, 30)) == F.DISAGREES
    assert F.rate_above(F.Rate(0, 10), F.Rate(0, 10)) == F.WITHIN_NOISE  # two zeros: a tie the trials cannot break
    assert F.rate_above(F.Rate(3, 4), F.Rate(1, 4)) == F.WITHIN_NOISE  # 0.75 vs 0.25 on 4 trials each
    assert F.rate_above(F.Rate(3, 4), F.Rate(0, 0)) == F.NOT_COMPARABLE


def test_rate_ordering_orders_only_separated_rates():
    paper = ["a", "b", "c"]
    assert F.rate_ordering({"a": F.Rate(29, 30), "b": F.Rate(15, 30), "c": F.Rate(1, 30)}, paper) == F.AGREES
    # a is above both, b and c overlap: only the paper's best is established
    assert F.rate_ordering({"a": F.Rate(29, 30), "b": F.Rate(5, 30), "c": F.Rate(3, 30)}, paper) == F.PARTLY
    # c wholly above a: reversed by more than the noise
    assert F.rate_ordering({"a": F.Rate(1, 30), "b": F.Rate(10, 30), "c": F.Rate(29, 30)}, paper) == F.DISAGREES
    # every rate 0: nothing can be ordered
    assert F.rate_ordering({k: F.Rate(0, 12) for k in paper}, paper) == F.WITHIN_NOISE
    # items not measured drop out; fewer than two left: not comparable
    assert F.rate_ordering({"a": F.Rate(29, 30), "b": F.Rate(0, 0)}, paper) == F.NOT_COMPARABLE
    assert F.rate_ordering({"a": F.Rate(29, 30), "c": F.Rate(1, 30)}, paper) == F.AGREES


def test_rate_reproduced_reads_the_interval_against_half_the_paper():
    # the mark is half of the paper's 0.9: 0.45
    assert F.rate_reproduced(F.Rate(30, 30), 0.9) == F.AGREES  # (0.886, 1)
    assert F.rate_reproduced(F.Rate(0, 30), 0.9) == F.DISAGREES  # (0, 0.114)
    assert F.rate_reproduced(F.Rate(5, 30), 0.9) == F.PARTLY  # (0.073, 0.336): above 0, below the mark
    assert F.rate_reproduced(F.Rate(3, 4), 0.9) == F.WITHIN_NOISE  # (0.30, 0.95) straddles 0.45
    assert F.rate_reproduced(F.Rate(0, 4), 0.9) == F.WITHIN_NOISE  # (0, 0.49): 4 trials cannot rule it out
    assert F.rate_reproduced(F.Rate(0, 0), 0.9) == F.NOT_COMPARABLE
    assert F.rate_reproduced(F.Rate(3, 4), 0.0) == F.NOT_COMPARABLE


def test_all_of_combines_the_parts_it_can_compare():
    assert F.all_of([]) == F.NOT_COMPARABLE
    assert F.all_of([F.NOT_COMPARABLE, F.NOT_COMPARABLE]) == F.NOT_COMPARABLE
    assert F.all_of([F.AGREES, F.NOT_COMPARABLE]) == F.AGREES
    assert F.all_of([F.AGREES, F.WITHIN_NOISE]) == F.PARTLY
    assert F.all_of([F.AGREES, F.DISAGREES]) == F.PARTLY
    assert F.all_of([F.WITHIN_NOISE, F.DISAGREES]) == F.DISAGREES
    assert F.all_of([F.WITHIN_NOISE, F.WITHIN_NOISE]) == F.WITHIN_NOISE


def test_interval_verdicts_over_seeds():
    from wamlab.metrics import seed_interval

    spread = seed_interval([0.2, 0.3, 0.4])  # mean 0.3, t(0.975, 2) * 0.1 / sqrt(3) = 0.248
    assert spread["lo"] == pytest.approx(0.3 - 0.2484, abs=1e-3) and spread["hi"] == pytest.approx(0.5484, abs=1e-3)
    assert F.interval_above(spread) == F.AGREES  # the whole interval above 0
    assert F.interval_above(spread, 0.1) == F.WITHIN_NOISE  # 0.1 inside [0.05, 0.55]
    assert F.interval_below(spread, 0.6) == F.AGREES and F.interval_below(spread, 0.0) == F.DISAGREES
    assert F.interval_within(spread, (0.0, 1.0)) == F.AGREES
    assert F.interval_within(spread, (0.6, 1.0)) == F.DISAGREES
    assert F.interval_within(spread, (0.4, 1.0)) == F.WITHIN_NOISE
    one_seed = seed_interval([0.3])  # no spread: its value decides
    assert one_seed["lo"] is None and F.interval_above(one_seed, 0.2) == F.AGREES
    assert F.interval_text(spread, ".2f") == "0.30 [0.05, 0.55]" and F.interval_text(one_seed, ".1f") == "0.3 (1 seed)"
    same = seed_interval([0.5, 0.5, 0.5])
    assert same["lo"] == same["hi"] == 0.5
