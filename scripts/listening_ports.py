"""The listening TCP sockets of this machine, read from ``/proc/net/tcp`` and ``tcp6`` (Linux).

One scan for the reliability checks: ``scripts/reliability_check.py`` (the ports a viewer
leaves behind) and ``tests/test_hardening_viewers.py`` (viewers listen on loopback only),
which loads this file by path. Standard library only: ``psutil.net_connections`` would do
the same, but psutil is not one of wamlab's dependencies.
"""

from __future__ import annotations

import os
from pathlib import Path

LOOPBACK = frozenset({"0100007F", "00000000000000000000000001000000"})
"""127.0.0.1 and ::1 as ``/proc/net/tcp*`` writes local addresses (hex)."""

_LISTEN = "0A"  # the TCP state column's value for LISTEN


def _socket_inodes(pids: set[int]) -> set[str]:
    """The inodes of the sockets the processes ``pids`` hold open (those it may read)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:  # gone, or not ours to read
            continue
    return inodes


def listening(pids: set[int] | None = None) -> dict[int, set[str]]:
    """``port -> local addresses`` (hex, as in ``/proc/net/tcp*``) of every listening TCP
    socket, or only of the sockets owned by ``pids`` when given."""
    inodes = None if pids is None else _socket_inodes(pids)
    out: dict[int, set[str]] = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            addr, port = fields[1].split(":")
            if fields[3] == _LISTEN and (inodes is None or fields[9] in inodes):
                out.setdefault(int(port, 16), set()).add(addr)
    return out
