"""Exclusive locks on the folders (and files) that long commands write.

One run per output: ``wamlab collect``, ``wamlab train`` (its ``--out``), ``wamlab eval
--out``, ``wamlab figures`` and the artifact cache's builds each hold an
:class:`OutputLock` for as long as they write. The lock is ``fcntl.flock`` on a lock file
(``<folder>/.wamlab.lock``; for a single output file ``<dir>/.<name>.lock`` beside it)
that also records the holder: its PID, command line and start time, as JSON.

* A second run on the same output is refused at once with :class:`OutputBusyError`, one
  line naming the holder's PID and command (``wait=True``, as the cache uses, waits for
  the holder to finish instead).
* The kernel drops a flock when its holder dies, so a lock left by a killed run (kill -9,
  a crash) is stale by construction and the next run takes it over. Children forked by
  the killed run (e.g. DataLoader workers) share its lock until they exit too; when the
  recorded PID is dead the next run waits up to ``stale_wait_s`` for them.
* The lock file is removed when the holder releases it (``remove=True``, the default), so
  a finished output holds no trace of it (nor an empty folder the lock itself created, when
  the run failed before writing anything). Removal is safe against a contender that opened
  the old file: after a contender's flock succeeds it checks that the path still names the
  file it locked, and starts over otherwise.
* Locks are re-entrant within a process: ``train_cli`` locks the run folder and ``train``
  locks it again without deadlocking; the lock is released when the outermost holder
  exits.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shlex
import sys
import threading
import time
from pathlib import Path
from typing import Any

from wamlab.bounds import describe_os_error
from wamlab.errors import ConfigError, OutputBusyError

__all__ = ["LOCK_NAME", "OutputBusyError", "OutputLock", "holder", "lock_path_for"]

LOCK_NAME = ".wamlab.lock"

_HELD: dict[str, list[Any]] = {}  # lock file (resolved) -> [open file, depth, folder created]
_HELD_GUARD = threading.Lock()


def lock_path_for(target: str | os.PathLike, *, is_file: bool = False) -> Path:
    """The lock file of an output folder (inside it) or of an output file (beside it)."""
    target = Path(target)
    if is_file:
        return target.parent / f".{target.name}.lock"
    return target / LOCK_NAME


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:  # a zombie still answers kill(0) but holds nothing
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            stat = f.read()
        return stat[stat.rindex(")") + 2:].split()[0] != "Z"
    except (OSError, ValueError, IndexError):
        return True


def holder(lock_file: str | os.PathLike) -> dict[str, Any] | None:
    """The holder record of a lock file (``pid``, ``command``, ``started``), or None if
    there is none or it cannot be read."""
    try:
        text = Path(lock_file).read_text(encoding="utf-8")
        rec = json.loads(text) if text.strip() else None
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and isinstance(rec.get("pid"), int) else None


def _describe(rec: dict[str, Any] | None) -> str:
    if rec is None:
        return "another process (its record is not readable yet)"
    cmd = rec.get("command") or "?"
    started = rec.get("started")
    when = f", since {started}" if isinstance(started, str) else ""
    return f"PID {rec['pid']} ({cmd}{when})"


def _default_command() -> str:
    argv = list(sys.argv) or [sys.executable]
    if argv and argv[0].endswith(("cli.py", "__main__.py")) or argv[0] == "-m":
        argv[0] = "wamlab"
    elif argv and Path(argv[0]).name == "wamlab":
        argv[0] = "wamlab"
    return shlex.join(str(a) for a in argv)


class OutputLock:
    """Hold an exclusive lock on the output ``target`` for a ``with`` block.

    Args:
        target: the output folder (created if missing), or with ``is_file=True`` the
            output file (its folder is created; the lock file sits beside it).
        what: the command, for messages (e.g. ``"wamlab collect"``).
        command: recorded as the holder's command line (default: this process's argv).
        wait: wait for the holder to finish instead of refusing (``timeout_s`` bounds it).
        remove: delete the lock file on release (keep it for lock files shared with
            processes that do not remove it, as the cache's ``<key>.lock``).
        lock_file: an explicit lock file instead of the one :func:`lock_path_for` names.
        stale_wait_s: when the recorded holder is dead but the lock is still held (its
            forked children have not exited yet), how long to wait for them.

    Raises :class:`OutputBusyError` (a ``WamlabError``) naming the holder when the output
    is taken, and :class:`~wamlab.errors.ConfigError` when the folder cannot be created.
    """

    def __init__(self, target: str | os.PathLike, *, what: str = "wamlab", command: str | None = None,
                 wait: bool = False, timeout_s: float | None = None, remove: bool = True,
                 is_file: bool = False, lock_file: str | os.PathLike | None = None,
                 stale_wait_s: float = 15.0) -> None:
        self.target = Path(target)
        self.what = what
        self.command = command
        self.wait = wait
        self.timeout_s = timeout_s
        self.remove = remove
        self.stale_wait_s = stale_wait_s
        self.path = Path(lock_file) if lock_file is not None else lock_path_for(self.target, is_file=is_file)
        self.took_over: dict[str, Any] | None = None  # the dead holder's record, when one was replaced
        self._key: str | None = None

    # ------------------------------------------------------------------ acquire / release

    def acquire(self) -> OutputLock:
        created = not self.path.parent.exists()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise ConfigError(f"{self.path.parent}: exists and is not a folder") from None
        except OSError as exc:
            raise ConfigError(f"cannot create the output folder: {describe_os_error(exc)}") from None
        key = os.path.realpath(self.path)
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is not None:  # re-entrant: this process holds it already
                held[1] += 1
                self._key = key
                return self
        deadline = None if self.timeout_s is None else time.monotonic() + self.timeout_s
        stale_since: float | None = None
        while True:
            fh = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held past this block
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                fh.close()
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                rec = holder(self.path)
                dead = rec is not None and not _pid_alive(int(rec["pid"]))
                now = time.monotonic()
                if dead:  # its forked children still hold the lock: they exit shortly
                    stale_since = stale_since if stale_since is not None else now
                    if now - stale_since < self.stale_wait_s:
                        time.sleep(0.1)
                        continue
                if not self.wait or (deadline is not None and now >= deadline):
                    if dead:
                        raise OutputBusyError(
                            f"{self.target}: locked by processes left by PID {rec['pid']} "
                            f"({rec.get('command') or '?'}), which has exited; they still run after "
                            f"{self.stale_wait_s:.0f} s: stop them, then rerun") from None
                    raise OutputBusyError(
                        f"{self.target}: in use by {_describe(rec)}; {self.what} refuses to write "
                        "into it at the same time: wait for it to finish, or use another output") from None
                time.sleep(0.2)
                continue
            # the path may have been unlinked (and maybe recreated) by the holder we waited for
            try:
                same = os.fstat(fh.fileno()).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                fh.close()
                continue
            break
        previous = holder(self.path)
        if previous is not None and int(previous["pid"]) != os.getpid():
            self.took_over = previous
        record = {"pid": os.getpid(), "command": self.command or _default_command(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        fh.seek(0)
        fh.truncate()
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        with _HELD_GUARD:
            _HELD[key] = [fh, 1, created]
        self._key = key
        return self

    def release(self) -> None:
        key, self._key = self._key, None
        if key is None:
            return
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is None:
                return
            held[1] -= 1
            if held[1] > 0:
                return
            del _HELD[key]
        fh = held[0]
        try:
            if self.remove:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)  # while still locked: a contender re-checks the inode
            else:
                fh.seek(0)
                fh.truncate()
                fh.flush()
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()
        if self.remove and held[2]:  # a folder this lock created and nothing else filled
            with contextlib.suppress(OSError):
                os.rmdir(self.path.parent)

    @property
    def held(self) -> bool:
        return self._key is not None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"OutputLock({str(self.target)!r}, held={self.held})"
