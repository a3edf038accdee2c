"""Tests of the task registry, subtask checks and the World API (wamlab.sim.tasks / wamlab.sim.world)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim import scene  # noqa: E402
from wamlab.sim.tasks import Subtask, TaskSpec, get_task, register_task, task_names  # noqa: E402
from wamlab.sim.world import RANDOMIZATION_AXES, World, WorldConfig  # noqa: E402

MAIN_TASKS = ["MovePick", "PickMovePlace", "MovePickMovePlace", "BoxStowing", "BoxTransport",
              "ObjectSorting", "PutInBowl", "CloseCabinet", "PushToMark"]  # fmt: skip


def make(task: str, **kw) -> World:
    kw.setdefault("cameras", ("head",))
    return World(WorldConfig(task=task, **kw))


def test_registry_names_and_errors():
    names = task_names()
    for t in MAIN_TASKS + ["Move", "Pick", "CarryMove", "Place", "BimanualGrasp", "CarryTote"]:
        assert t in names
    assert set(task_names(include_segments=False)) == set(MAIN_TASKS)
    with pytest.raises(ValueError, match="unknown task 'NoSuchTask'.*MovePick"):
        get_task("NoSuchTask")
    with pytest.raises(ValueError, match="already registered"):
        register_task(get_task("MovePick"))
    with pytest.raises(TypeError):
        register_task("MovePick")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown subtask kind"):
        Subtask("fly")
    spec = get_task("MovePickMovePlace")
    assert isinstance(spec, TaskSpec)
    assert [s.kind for s in spec.subtasks] == ["move", "pick", "move", "place"]
    assert spec.instruction.startswith("Walk to the table")
    assert [s.kind for s in get_task("Place").subtasks] == ["place"]


def test_world_config_validation_names_the_field():
    with pytest.raises(ValueError, match="unknown task"):
        WorldConfig(task="Nope")
    with pytest.raises(ValueError, match="embodiment"):
        WorldConfig(task="MovePick", embodiment="cat")
    with pytest.raises(ValueError, match="action_mode"):
        WorldConfig(task="MovePick", action_mode="torque")
    with pytest.raises(ValueError, match="randomize"):
        WorldConfig(task="MovePick", randomize=("position", "weather"))
    with pytest.raises(ValueError, match="image_size"):
        WorldConfig(task="MovePick", image_size=0)
    with pytest.raises(ValueError, match="max_steps"):
        WorldConfig(task="MovePick", max_steps=-3)
    assert WorldConfig(task="MovePick", randomize="camera").randomize == ("camera",)
    assert set(RANDOMIZATION_AXES) == {"object", "background", "position", "camera", "distractors"}


@pytest.mark.parametrize("task", MAIN_TASKS)
def test_every_task_resets_deterministically(task):
    w = make(task)
    w.reset(7)
    q7, p7 = w.data.qpos.copy(), dict(w.params)
    assert len(w.subtasks) >= 1 and w.instruction and w.subtask_index() == 0 and w.progress() == 0.0
    assert w.diverged() is None
    w.reset(8)
    q8 = w.data.qpos.copy()
    w.reset(7)
    assert np.array_equal(w.data.qpos, q7) and w.params == p7
    assert not np.allclose(q7, q8)  # different placements / start pose
    obj_q = [w.handles.object_qpos[o] for o in get_task(task).movable]
    if obj_q:
        idx = np.concatenate([np.arange(a, a + 2) for a in obj_q])
        assert not np.allclose(q7[idx], q8[idx])
    w.close()


def test_rise_parameters_vary_with_the_seed():
    w = make("MovePickMovePlace")
    seen = set()
    for seed in range(12):
        w.reset(seed)
        seen.add((w.params["object"], w.params["goal"]))
        assert w.params["object"] in w.instruction
    assert {o for o, _ in seen} == set(scene.RISE_OBJECTS) and {g for _, g in seen} == {
        "sink",
        "trash",
    }


def test_place_checks_flip_when_object_is_put_in_region():
    w = make("PutInBowl")
    w.reset(0)
    m, d = w.model, w.data
    obj = w.params["object"]
    place = w.subtasks[1]
    assert place.kind == "place" and place.target == "bowl"
    assert not place.check(w)
    centre, _, _ = w.region_centre("bowl")
    scene.place_object(m, d, obj, centre + [0, 0, 0.01])
    scene.settle(m, d, 0.2)
    assert place.check(w)
    # RISE goals and the push mark
    w2 = make("PickMovePlace")
    for goal in ("sink", "trash"):
        st = Subtask("place", ("apple",), goal)
        assert not st.check(w2)
        c, half, _ = w2.region_centre(goal)
        scene.place_object(w2.model, w2.data, "apple", c - [0, 0, half[2] - 0.05])
        scene.settle(w2.model, w2.data, 0.2)
        assert st.check(w2)
    w3 = make("PushToMark")
    push = w3.subtasks[0]
    assert not push.check(w3)
    c, _, _ = w3.region_centre("mark")
    scene.place_object(w3.model, w3.data, "block", c)
    scene.settle(w3.model, w3.data, 0.1)
    assert push.check(w3)


def test_progress_latches_and_success():
    w = make("CloseCabinet")
    w.reset(1)
    assert not w.success() and w.progress() == 0.0 and scene.door_angle(w.model, w.data) > 0.5
    scene.set_door_angle(w.model, w.data, 0.0)
    hold = np.concatenate([w.embodiment.upper_body_targets(w.data), [0, 0], [0, 0, 0]])
    w.apply_action(hold)
    assert w.success() and w.progress() == 1.0 and w.subtasks_done() == [True]
    assert w.subtask_done_steps() == [1] and w.subtask_index() == 1
    scene.set_door_angle(w.model, w.data, 1.0)  # latched: stays done
    w.apply_action(hold)
    assert w.success()


def test_action_errors_observation_and_privileged():
    w = make("PutInBowl", cameras=("head", "wrist_left"), depth=True, segmentation=True)
    assert w.action_dim == 16 and w.control_dt == pytest.approx(0.05)
    with pytest.raises(ValueError, match=r"shape \(16,\)"):
        w.apply_action(np.zeros(5))
    bad = np.zeros(16)
    bad[3] = np.nan
    with pytest.raises(ValueError, match=r"NaN.*\[3\]"):
        w.apply_action(bad)
    with pytest.raises(ValueError, match="apply_action"):
        w.apply_human(None, np.zeros(2), np.zeros(3))
    obs = w.observation()
    assert set(obs["images"]) == {"head", "wrist_left"}
    assert obs["images"]["head"].shape == (64, 64, 3) and obs["images"]["head"].dtype == np.uint8
    assert obs["depth"]["head"].dtype == np.float32 and obs["segmentation"]["head"].shape == (
        64,
        64,
    )
    assert obs["state"].shape == (35,) and obs["state"].dtype == np.float32
    assert obs["keypoints"].hands.shape == (2, 3)
    priv = w.privileged()
    assert set(priv["objects"]) >= {"apple", "cup", "bowl"} and priv["ee_pos"].shape == (2, 3)
    assert set(priv["contacts"]) == {"left", "right"} and priv["subtask_index"] == 0
    assert make("MovePick", action_mode="ee").action_dim == 17


def test_human_world_and_errors():
    w = make("PutInBowl", embodiment="human")
    assert w.action_dim == 0
    with pytest.raises(ValueError, match="human"):
        w.apply_action(np.zeros(16))
    with pytest.raises(ValueError, match="hand_targets"):
        w.apply_human(np.zeros((3, 3)), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="closure"):
        w.apply_human(None, np.array([np.nan, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match="command"):
        w.apply_human(None, np.zeros(2), np.zeros(2))
    x0 = w.base_pose()[0]
    w.apply_human(None, np.zeros(2), np.array([0.2, 0.0, 0.0]))
    assert w.steps == 1 and w.base_pose()[0] > x0 - 0.05
    assert w.observation()["state"].shape == (17,)


def test_build_time_axes_rebuild_and_appearance_axes():
    w = make("PutInBowl", randomize=("position", "distractors", "background", "camera", "object"))
    w.reset(0)
    n0 = len(w.handles.distractors)
    model0 = w.model
    assert 2 <= n0 <= 4
    w.reset(0)
    assert w.model is model0  # same draw: no rebuild
    rgba = w.model.mat_rgba.copy()
    w.reset(5)
    assert not np.allclose(rgba, w.model.mat_rgba) or w.model is not model0


@pytest.mark.parametrize("task,radius", [("BoxStowing", 0.15), ("BoxTransport", 0.15), ("ObjectSorting", 0.20)])
def test_mimo_tasks_use_the_papers_radii(task, radius):
    """MIMO §IV-B: objects within 15 / 20 cm, robot start within 30 cm; draws are collision-free."""
    from wamlab.sim.tasks import _object_rect, _rects_overlap, start_is_clear

    spec = get_task(task)
    radii = spec.randomization_radii()
    assert radii["robot_start_m"] == 0.30 and set(radii["objects_m"].values()) == {radius}
    rng = np.random.default_rng(0)
    offsets, starts = [], []
    for _ in range(60):
        pl = {o: spec.scene.placement(o) for o in spec.scene.objects}
        pl.update(spec.sampler(rng, spec, {}))
        names = list(pl)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                if pl[a][0] == pl[b][0]:
                    assert not _rects_overlap(_object_rect(a, *pl[a]), _object_rect(b, *pl[b]))
        x, y, yaw = spec.start_sampler(rng, spec, {}, pl)
        assert start_is_clear(spec, pl, x, y, yaw)
        starts.append(np.hypot(x - spec.start[0], y - spec.start[1]))
        o = spec.movable[0]
        offsets.append(np.hypot(pl[o][1] - spec.scene.placement(o)[1], pl[o][2] - spec.scene.placement(o)[2]))
    assert max(starts) <= 0.30 + 1e-9 and max(starts) > 0.2  # the whole 30 cm disc is used
    assert max(offsets) > 0.6 * radius  # objects move well beyond the old 5 cm jitter
    w = make(task)
    w.reset(5)
    q = w.data.qpos.copy()
    w.reset(5)
    assert np.allclose(q, w.data.qpos)  # deterministic per seed
