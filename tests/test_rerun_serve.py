"""``wamlab view episode DIR --serve`` ends cleanly: Ctrl-C while the viewer is up, or while the
episode is still being logged to it, stops the viewer with no ``ERROR`` line from Rerun's
transport, no traceback and the CLI's Ctrl-C status (130)."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data_samples" / "PushToMark-robot"
READY = "stays up until Ctrl-C"


def _can_bind_loopback() -> bool:
    try:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))  # the viewer takes two free ports like this one
        return True
    except OSError:
        return False


def _have_viewer() -> bool:
    from wamlab.viz import rerun_log

    try:
        rerun_log._rerun_executable()
    except FileNotFoundError:
        return False
    return True


pytestmark = [
    pytest.mark.skipif(not _can_bind_loopback(), reason="cannot bind a port on 127.0.0.1 for the viewer"),
    pytest.mark.skipif(not _have_viewer(), reason="the rerun viewer executable is not installed"),
    pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"{SAMPLE} is missing (make samples)"),
]


def _env() -> dict[str, str]:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1",
               PYTHONUNBUFFERED="1")
    env.pop("RUST_LOG", None)  # Rerun's default log level: ERROR lines show
    return env


def _interactive_sigint() -> None:
    """In the CLI's process before it starts: SIGINT as in a terminal's foreground job. A test
    run started in the background by a shell without job control inherits SIGINT ignored, and
    Python then installs no KeyboardInterrupt handler: the Ctrl-C this test sends would be
    lost."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _descendants(pid: int) -> set[int]:
    """Processes below ``pid`` (from /proc), e.g. the viewer's supervisor and binary."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _check_clean(rc: int, err: str, viewer: set[int]) -> None:
    bad = [ln for ln in err.splitlines() if "ERROR" in ln or "Traceback" in ln]
    assert not bad, "\n".join(bad)
    assert rc == 130, err  # the CLI's Ctrl-C status, after a clean stop
    assert err.strip().splitlines()[-1] == "wamlab: interrupted", err
    deadline = time.monotonic() + 5
    while any(_alive(p) for p in viewer) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in viewer), "the viewer outlived the CLI"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the viewer's processes")
def test_ctrl_c_on_a_served_viewer_stops_it_without_error_lines():
    cmd = [sys.executable, "-m", "wamlab.cli", "view", "episode", str(SAMPLE), "--episode", "0", "--serve"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_interactive_sigint)
    try:
        lines, t0 = [], time.monotonic()
        while time.monotonic() - t0 < 120:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if READY in line:
                break
        assert any(READY in ln for ln in lines), "".join(lines) + proc.stderr.read()
        viewer = _descendants(proc.pid)
        assert viewer, "no viewer process under the CLI"
        time.sleep(1.0)  # the viewer has taken the whole episode
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    _check_clean(proc.returncode, err, viewer)


# Ctrl-C while the episode is still on its way to the viewer (what a user pressing Ctrl-C early
# does): the frames are logged, then KeyboardInterrupt comes before the command returns.
INTERRUPTED_WHILE_LOGGING = textwrap.dedent("""
    import sys
    from wamlab.viz import episode

    real = episode.log_dataset_episode

    def interrupted(rec, ds, ep, prefix=""):
        real(rec, ds, ep, prefix)  # queued for the viewer, not yet sent
        raise KeyboardInterrupt

    episode.log_dataset_episode = interrupted
    from wamlab.cli import main

    sys.exit(main(["view", "episode", sys.argv[1], "--episode", "0", "--serve"]))
""")


def test_ctrl_c_while_logging_to_a_served_viewer_leaves_no_error_lines():
    done = subprocess.run([sys.executable, "-c", INTERRUPTED_WHILE_LOGGING, str(SAMPLE)], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=120)
    _check_clean(done.returncode, done.stderr, set())  # the viewer's group: checked by the test above


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the viewer's processes")
def test_ctrl_c_is_not_held_up_by_a_viewer_that_stopped_answering():
    """A viewer that no longer reads (here: SIGSTOP) leaves Rerun's disconnect waiting for ever;
    the CLI stops it after the flush timeout and exits with the Ctrl-C status."""
    cmd = [sys.executable, "-m", "wamlab.cli", "view", "episode", str(SAMPLE), "--episode", "0", "--serve"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_interactive_sigint)
    viewer: set[int] = set()
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            line = proc.stdout.readline()
            if not line or READY in line:
                break
        viewer = _descendants(proc.pid)
        assert viewer, "no viewer process under the CLI"
        for pid in viewer:
            os.kill(pid, signal.SIGSTOP)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=90)
        waited = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for pid in viewer:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    assert proc.returncode == 130, err
    assert waited < 60, f"Ctrl-C took {waited:.0f} s"
    assert not any(_alive(p) for p in viewer), "the viewer outlived the CLI"
