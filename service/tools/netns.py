"""A private network namespace with multicast routed on lo only, for python-can's `udp_multicast`
between processes without a packet leaving the host (the demo, the service bench, the tests).

A holder process (`unshare -n`) keeps the namespace alive; `entered()` moves the calling thread
into it for the duration of the block, so sockets and child processes made meanwhile live there.
Needs root, util-linux (`unshare`) and iproute2 (`ip`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from contextlib import contextmanager
from typing import Iterator

from fluxtrack.core.bus import netns_entered

def netns_unavailable() -> str | None:
    """None when a private namespace can be made here, else the reason (one line)."""
    if os.geteuid() != 0:
        return "needs root to create a private network namespace (unshare -n)"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"needs {tool} (util-linux / iproute2)"
    try:
        import msgpack  # noqa: F401  (python-can's udp_multicast needs it)
    except ImportError:
        return "python-can udp_multicast needs msgpack (pip install msgpack)"
    return None


class PrivateNetns:
    """The namespace and its holder; `close()` ends both (idempotent)."""

    def __init__(self) -> None:
        self.fd: int | None = None
        self.holder = subprocess.Popen(
            ["unshare", "-n", "sh", "-c", "ip link set lo up && ip link set lo multicast on && "
             "ip route add 224.0.0.0/4 dev lo && echo ready && exec cat"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        if self.holder.stdout.readline().strip() != "ready":
            self.close()
            raise RuntimeError("cannot create a private network namespace")
        self.fd = os.open(f"/proc/{self.holder.pid}/ns/net", os.O_RDONLY)

    @contextmanager
    def entered(self) -> Iterator["PrivateNetns"]:
        with netns_entered(self.fd):
            yield self

    @property
    def path(self) -> str:
        """The namespace as a path (`[bus] netns`, `open_bus(netns=...)`)."""
        return f"/proc/{self.holder.pid}/ns/net"

    def popen(self, argv, **kwargs) -> subprocess.Popen:
        """Start a process inside the namespace."""
        with self.entered():
            return subprocess.Popen(argv, **kwargs)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        if self.holder.poll() is None:
            self.holder.stdin.close()
            try:
                self.holder.wait(2.0)
            except subprocess.TimeoutExpired:
                self.holder.kill()
                self.holder.wait(2.0)
