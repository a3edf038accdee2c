"""wamlab.diagnose: errors along expert trajectories, and closed-loop traces."""

import numpy as np
import pytest

from wamlab.diagnose import expert_replay_error, input_excursions, normalised_errors, rollout_trace

pytestmark = pytest.mark.usefixtures("one_thread")

TASK = "PushToMark"
SEEDS = (100000, 100001)
STEPS = 20


def test_normalised_errors_match_a_loop_over_dimensions():
    rng = np.random.default_rng(3)
    expert = rng.normal(size=(50, 4))
    expert[:, 2] = 0.7  # a dimension the expert never moves
    policy = expert + rng.normal(scale=0.3, size=expert.shape)
    pol, base, raw, constant = normalised_errors(policy, expert)
    assert constant == [2]
    for d in range(4):
        col, ref = policy[:, d], expert[:, d]
        assert raw[d] == pytest.approx(sum(abs(a - b) for a, b in zip(col, ref)) / len(ref))
        if d == 2:
            assert np.isnan(pol[d]) and np.isnan(base[d])
            continue
        mean = sum(ref) / len(ref)
        std = (sum((x - mean) ** 2 for x in ref) / len(ref)) ** 0.5
        assert pol[d] == pytest.approx(raw[d] / std)
        assert base[d] == pytest.approx(sum(abs(mean - x) for x in ref) / len(ref) / std)
    with pytest.raises(ValueError, match="one shape"):
        normalised_errors(policy[:, :3], expert)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A bc policy after one optimizer step on one short expert episode."""
    from wamlab.data.collect import CollectConfig, collect
    from wamlab.train_entry import train_cli

    root = tmp_path_factory.mktemp("diagnose")
    collect(CollectConfig(task=TASK, episodes=1, seed=0, max_steps=STEPS), root / "data", progress=False)
    train_cli("bc", root / "data", steps=1, out_dir=root / "run", overrides=["batch_size=2", "progress=false"])
    return root / "run"


def test_replay_queries_the_policy_at_every_expert_step(run):
    from wamlab.evaluate import evaluate

    rep = expert_replay_error(run, TASK, SEEDS, max_steps=STEPS)
    expert = evaluate("expert", TASK, episodes=len(SEEDS), seed=SEEDS[0], max_steps=STEPS, progress=False)
    assert rep.steps == sum(e.steps for e in expert.episodes)
    assert rep.policy == "bc" and rep.seeds == list(SEEDS) and len(rep.policy_l1) == 16
    assert rep.dim_names[13:] == ["locomotion[0]", "locomotion[1]", "locomotion[2]"]
    pol, base = rep.mean()
    assert np.isfinite(pol) and np.isfinite(base) and base > 0
    d = rep.to_dict()
    assert d["mean"] == {"policy": pol, "baseline": base}
    assert all(d["policy_l1"][c] is None for c in rep.constant_dims)


def test_trace_of_the_expert_reaches_down_to_the_block(run):
    tr = rollout_trace(run, TASK, SEEDS[0], max_steps=200, autopilot=True)
    assert tr["success"] and tr["error"] is None and len(tr["rows"]) == tr["steps"]
    heights = np.array([min(r["ee_pos"][0][2], r["ee_pos"][1][2]) for r in tr["rows"]])
    assert heights.min() < heights[0] - 0.05  # the pushing palm goes down to the block
    assert set(tr["rows"][0]["objects"]) and all(len(v) == 3 for v in tr["rows"][0]["objects"].values())


def test_trace_follows_the_cabinet_door_the_expert_closes(run):
    tr = rollout_trace(run, "CloseCabinet", SEEDS[0], max_steps=200, autopilot=True)
    door = [r["door_deg"] for r in tr["rows"]]
    assert tr["success"] and all(isinstance(d, float) for d in door)
    assert door[0] > 20.0 and door[-1] < 5.0  # open at the start; closed (the task's 5 degree check) at the end
    assert min(door) == pytest.approx(min(door[-5:]), abs=1.0)


def test_input_excursions_read_the_demonstration_in_range(run):
    # the expert replaying the one demonstration the policy's stats came from (seed 0): every
    # normalised state lies near [-1, 1], and the summary is the maximum over the rows
    ex = input_excursions(run, TASK, 0, max_steps=STEPS, autopilot=True, threshold=1.5)
    rows = ex["rows"]
    assert [r["step"] for r in rows] == list(range(ex["steps"])) and ex["hold_constant"] is True
    peak = ex["peak"]["observation.state"]
    assert peak["max_abs"] == max(r["observation.state"]["max_abs"] for r in rows) < 1.5
    assert ex["first_above"]["observation.state"] is None
    low = input_excursions(run, TASK, 0, max_steps=STEPS, autopilot=True, threshold=0.0, hold_constant=False)
    assert low["first_above"]["observation.state"] == 0 and low["hold_constant"] is False
