"""wamlab view: an expert rollout streamed to a fake meshcat visualizer, and the static-HTML record."""

import base64
import re

import numpy as np
import pytest

from wamlab import cli
from wamlab.sim import view as wview

TASK = "MovePick"  # starts with a walk: the robot's bodies move from the first step


class FakeNode:
    def __init__(self, log, path):
        self.log, self.path = log, path

    def set_object(self, geometry, material=None):
        self.log["objects"][self.path] = geometry

    def set_transform(self, T=None):
        self.log["transforms"].setdefault(self.path, []).append(
            np.eye(4) if T is None else np.array(T)
        )

    def delete(self):
        self.log["deleted"].append(self.path)


class FakeVis:
    def __init__(self):
        self.log = {"objects": {}, "transforms": {}, "deleted": []}

    def __getitem__(self, path):
        return FakeNode(self.log, path)

    def url(self):
        return "http://127.0.0.1:7000/static/"


@pytest.fixture(scope="module")
def rollout():
    vis = FakeVis()
    lines = []
    results = wview.view_task(TASK, seed=0, episodes=1, vis=vis, max_steps=6, log=lines.append)
    return vis, results, lines


def test_expert_rollout_streams_moving_body_poses(rollout):
    vis, results, lines = rollout
    assert len(results) == 1 and results[0].steps == 6 and results[0].error is None
    assert any("127.0.0.1" in line for line in lines)  # the URL is printed
    tf = vis.log["transforms"]
    pelvis = tf["wamlab/bodies/g1_pelvis"]
    assert len(pelvis) == 1 + 6  # reset + one per control step
    assert np.linalg.norm(pelvis[-1][:3, 3] - pelvis[0][:3, 3]) > 1e-3  # walking
    assert len(tf["wamlab/bodies/table_a"]) == 1  # static bodies are sent once


def test_current_subtask_targets_are_marked(rollout):
    vis, _, _ = rollout
    markers = [p for p in vis.log["objects"] if "/overlays/target_" in p]
    assert any(p.endswith("target_stand_table_a") for p in markers)  # MovePick's first subtask


def test_record_writes_static_html_without_a_server(tmp_path):
    out = tmp_path / "view.html"
    rc = cli.main(["view", TASK, "--record", str(out), "--max-steps", "4", "--no-browser"])
    assert rc == 0
    html = out.read_text()
    assert "MeshCat.Viewer" in html and "handle_command_bytearray" in html
    blobs = [base64.b64decode(b) for b in re.findall(r"base64,([A-Za-z0-9+/=]+)", html)]
    assert any(b"set_animation" in b for b in blobs)  # the episode as an animation
    assert any(b"g1_pelvis" in b and b"set_transform" in b for b in blobs)  # final frame


def test_view_is_a_cli_subcommand(capsys):
    with pytest.raises(SystemExit):
        cli.main(["view", "--help"])
    out = capsys.readouterr().out
    for flag in ("--embodiment", "--seed", "--episodes", "--realtime", "--no-browser", "--record"):
        assert flag in out
