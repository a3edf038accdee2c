"""Hardening, issue 12 items 4 and 6: viewers listen on loopback, and their faults are survivable.

* meshcat (both its ZeroMQ socket and its web server: meshcat's own server would put the
  web page on every interface) and the Rerun gRPC / web viewer listen on 127.0.0.1 only;
  checked in ``/proc/net/tcp`` / ``tcp6``.
* A rollout with a viewer attached continues, with one warning, when the viewer dies,
  stops answering or cannot be started.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import time
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest

from wamlab.evaluate import evaluate
from wamlab.viz import rerun_log
from wamlab.viz.meshcat_view import GuardedVisualizer, MeshcatView, ViewerWarning

XML = """<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
<body name="b" pos="0 0 1"><freejoint/><geom type="box" size=".1 .1 .1"/></body></worldbody></mujoco>"""
TASK = "Pick"  # ~30 expert control steps
ROOT = Path(__file__).resolve().parents[1]


# the listening-socket scan of scripts/reliability_check.py (a script, so loaded by path)
_spec = importlib.util.spec_from_file_location("listening_ports", ROOT / "scripts" / "listening_ports.py")
ports = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ports)


def _group(pid: int) -> set[int]:
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if os.getpgid(int(d)) == pid:
                    out.add(int(d))
            except OSError:
                pass
    return out


# ---------------------------------------------------------------------------- loopback


def test_meshcat_server_listens_on_loopback_only():
    model = mujoco.MjModel.from_xml_string(XML)
    view = MeshcatView(model)
    try:
        proc = view.server[0]
        socks = ports.listening(_group(proc.pid))
        assert len(socks) == 2, socks  # ZeroMQ + web server
        assert all(addrs <= ports.LOOPBACK for addrs in socks.values()), socks
        assert view.url().startswith("http://127.0.0.1:")
        view.update(mujoco.MjData(model))
        assert view.alive
    finally:
        view.close()
    assert proc.poll() is not None
    with pytest.raises(ValueError, match="127.0.0.1"):
        MeshcatView(model, host="0.0.0.0")  # another address must be asked for (expose=True)


def test_rerun_viewer_listens_on_loopback_only():
    proc, grpc_url, web_url = rerun_log.serve_viewer()
    try:
        time.sleep(0.5)
        socks = ports.listening(_group(proc.pid))
        assert socks and all(addrs <= ports.LOOPBACK for addrs in socks.values()), socks
        assert grpc_url.startswith("rerun+http://127.0.0.1:") and web_url.startswith("http://127.0.0.1:")
    finally:
        rerun_log.stop_viewer(proc)


# ---------------------------------------------------------------------------- faults


def test_meshcat_server_killed_mid_stream_warns_once_and_goes_on():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    view = MeshcatView(model, timeout_s=0.5)
    try:
        view.update(data)
        os.killpg(view.server[0].pid, signal.SIGKILL)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            for _ in range(20):
                mujoco.mj_step(model, data)
                view.update(data)
                view.set_marker("target", np.zeros(3))
            elapsed = time.perf_counter() - t0
    finally:
        view.close()
    assert not view.alive
    assert [w.category for w in caught] == [ViewerWarning]
    assert elapsed < 5.0  # one timeout, not one per call (and never meshcat's unbounded wait)


class _DyingVis:
    """A meshcat-like visualizer whose connection breaks after ``n`` calls."""

    def __init__(self, n: int):
        self.n = n

    def __getitem__(self, path):
        return self

    def _tick(self, *a, **k):
        self.n -= 1
        if self.n < 0:
            raise ConnectionResetError("viewer went away")

    set_object = set_transform = delete = set_property = _tick

    def url(self):
        return "http://127.0.0.1:1/static/"


def test_evaluate_with_a_dying_meshcat_viewer_completes():
    ref = evaluate("expert", TASK, episodes=1, seed=0, progress=False, image_size=16)
    vis = GuardedVisualizer(_DyingVis(200))
    with pytest.warns(ViewerWarning, match="viewer went away"):
        res = evaluate("expert", TASK, episodes=1, seed=0, live="meshcat", vis=vis, progress=False,
                       image_size=16, log_fn=lambda s: None)
    assert not vis.alive
    assert [e.outcome() for e in res.episodes] == [e.outcome() for e in ref.episodes]


def test_evaluate_when_the_rerun_viewer_cannot_start_or_dies(monkeypatch, tmp_path):
    def broken(**kw):
        raise rerun_log.ViewerError("rerun viewer exited with code 1")

    monkeypatch.setattr(rerun_log, "serve_viewer", broken)
    rrd = tmp_path / "r.rrd"
    with pytest.warns(RuntimeWarning, match="exited with code 1"):
        res = evaluate("expert", TASK, episodes=1, seed=0, live="rerun", rerun_save=rrd, progress=False,
                       image_size=16, log_fn=lambda s: None)
    assert res.episodes and rrd.stat().st_size > 1000  # the file sink is unaffected
    monkeypatch.undo()

    real = rerun_log.serve_viewer

    def dies_at_once(**kw):
        proc, grpc, web = real(**kw)
        rerun_log.stop_viewer(proc)
        return proc, grpc, web

    monkeypatch.setattr(rerun_log, "serve_viewer", dies_at_once)
    with pytest.warns(rerun_log.ViewerWarning):
        res = evaluate("expert", TASK, episodes=1, seed=0, live="rerun", progress=False, image_size=16,
                       log_fn=lambda s: None)
    assert len(res.episodes) == 1


def test_guarded_recording_to_a_dead_viewer():
    import rerun as rr

    proc, grpc, _ = rerun_log.serve_viewer()
    rec = rerun_log.open_recording("hardening", connect=grpc, guard=True)
    rec.log("x", rr.Scalars(1.0))
    rec.flush()
    assert rec.alive
    rerun_log.stop_viewer(proc)
    with pytest.warns(rerun_log.ViewerWarning):
        for t in range(3):
            rec.set_time("frame", sequence=t)
            rec.log("img", rr.Image(np.zeros((4, 4, 3), np.uint8)))
        rec.flush(timeout_sec=5.0)
    assert not rec.alive
    assert rerun_log.log_episode(rec, {"action": np.zeros((3, 2))}, fps=10) == 3  # a no-op now
    with pytest.raises(ValueError, match="own"):
        rerun_log.open_recording("x", save="a.rrd", guard=True)
