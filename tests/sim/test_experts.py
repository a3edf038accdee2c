"""End-to-end tests of the scripted experts (wamlab.sim.experts)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim.experts import EpisodeResult, make_expert, run_episode  # noqa: E402
from wamlab.sim.world import World, WorldConfig  # noqa: E402


def make(task: str, **kw) -> World:
    kw.setdefault("cameras", ("head",))
    return World(WorldConfig(task=task, **kw))


@pytest.mark.parametrize("task,seed", [("MovePick", 1), ("PushToMark", 1), ("CloseCabinet", 1)])
def test_robot_expert_solves_short_tasks(task, seed):
    w = make(task)
    steps = []
    r = run_episode(w, seed=seed, on_step=lambda world, a: steps.append(np.asarray(a).shape))
    assert isinstance(r, EpisodeResult)
    assert r.success and r.progress == 1.0 and r.error is None, r.phases
    assert r.steps == len(steps) and all(s == (16,) for s in steps)
    assert all(s is not None for s in r.subtask_done_steps)
    assert r.subtask_done_steps == sorted(r.subtask_done_steps)  # ordered


def test_expert_is_deterministic_under_a_seed():
    w = make("MovePick")
    a = run_episode(w, seed=2)
    b = run_episode(w, seed=2)
    assert (a.success, a.steps, a.subtask_done_steps) == (b.success, b.steps, b.subtask_done_steps)


def test_robot_expert_in_ee_mode():
    w = make("MovePick", action_mode="ee")
    ex = make_expert(w)
    w.reset(1)
    ex.reset(w)
    a = ex.act(w)
    assert a.shape == (17,) and np.isfinite(a).all()
    r = run_episode(w, ex, seed=1)
    assert r.progress >= 0.5  # walks to the table at least


def test_human_expert_solves_put_in_bowl():
    w = make("PutInBowl", embodiment="human")
    r = run_episode(w, seed=0)
    assert r.success and r.error is None, r.phases
    t, c, cmd = make_expert(w).act_human(w)
    assert t.shape == (2, 3) and c.shape == (2,) and cmd.shape == (3,)


def test_segmented_start_state_holds_the_object():
    w = make("MovePickMovePlace")
    w.set_state_for_subtask(3, np.random.default_rng(0))
    assert w.subtask_index() == 3 and w.steps == 0 and w.segment == 3
    obj = w.params["object"]
    assert obj in w.held().values()
    assert not w.success() and w.progress() == 0.75
    ex = make_expert(w)
    ex.reset(w)
    while w.steps < 150 and not w.success():
        w.apply_action(ex.act(w))
    assert w.success()
    with pytest.raises(ValueError, match="subtask index"):
        w.set_state_for_subtask(9)
