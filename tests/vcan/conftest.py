"""Fixtures for the SocketCAN (vcan) test tier.

Every module here sets ``pytestmark = pytest.mark.vcan``.  The tier runs where
the kernel has vcan (directly) or inside the QEMU VM: ``deploy/vcan-vm/run.py``.

Fixtures:
  vcan_channel      "vcan0" (or $FLUXTRACK_VCAN_CHANNEL); created if possible, else skip
  vcan_fd_channel   same, but skips unless the interface is CAN FD capable (mtu 72)
  can_process       factory starting helper Python processes (killed at teardown)
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

CAN_MTU, CANFD_MTU = 16, 72
IN_VM = os.environ.get("FLUXTRACK_IN_VCAN_VM") == "1"
# Guest Python under software emulation is ~25x slower than the host: scale waits.
TIME_SCALE = float(os.environ.get("FLUXTRACK_VCAN_TIME_SCALE") or (10.0 if IN_VM else 1.0))


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "vcan: needs a SocketCAN vcan interface (run directly or via deploy/vcan-vm/run.py)")


def _sysnet(name: str) -> Path:
    return Path("/sys/class/net") / name


def _run(cmd: list[str]) -> tuple[bool, str]:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError) as e:
        return False, str(e)
    return r.returncode == 0, (r.stderr or r.stdout).strip()


def ensure_vcan(name: str) -> tuple[bool, str]:
    """Make sure vcan interface ``name`` exists and is up; (ok, reason-if-not)."""
    if not _sysnet(name).exists():
        ok, err = _run(["ip", "link", "add", "dev", name, "type", "vcan"])
        if not ok:
            return False, (f"no {name} and cannot create it ({err or 'ip failed'}): kernel has no "
                           f"CAN/vcan or no permission; run deploy/vcan-vm/run.py, or see "
                           f"deploy/vcan-vm/README.md")
        _run(["ip", "link", "set", name, "mtu", str(CANFD_MTU)])
    operstate = (_sysnet(name) / "operstate").read_text().strip() if _sysnet(name).exists() else ""
    flags = int((_sysnet(name) / "flags").read_text(), 16)
    if not flags & 0x1:  # IFF_UP
        ok, err = _run(["ip", "link", "set", name, "up"])
        if not ok:
            return False, f"{name} exists but is down and cannot be raised ({err}); operstate={operstate}"
    return True, ""


def interface_mtu(name: str) -> int:
    return int((_sysnet(name) / "mtu").read_text())


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    name = os.environ.get("FLUXTRACK_VCAN_CHANNEL", "vcan0")
    ok, reason = ensure_vcan(name)
    if not ok:
        pytest.skip(reason)
    return name


@pytest.fixture(scope="session")
def vcan_fd_channel(vcan_channel: str) -> str:
    mtu = interface_mtu(vcan_channel)
    if mtu != CANFD_MTU:
        ok, _ = _run(["ip", "link", "set", vcan_channel, "mtu", str(CANFD_MTU)])
        if not ok or interface_mtu(vcan_channel) != CANFD_MTU:
            pytest.skip(f"{vcan_channel} is not CAN FD capable (mtu {mtu}); "
                        f"run: ip link set {vcan_channel} down mtu 72 up")
    return vcan_channel


@pytest.fixture(scope="session")
def time_scale() -> float:
    """Multiply wall-clock waits by this (large inside the emulated VM)."""
    return TIME_SCALE


class CanProcess:
    """A helper Python process; stdout lines are collected by a reader thread."""

    def __init__(self, code: str, args: list[str], env: dict | None = None) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-c", code, *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env={**os.environ, **(env or {})}, start_new_session=True)
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._err: list[str] = []
        threading.Thread(target=self._pump, args=(self.proc.stdout, self.lines), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, self._err), daemon=True).start()

    def _pump(self, stream, sink) -> None:
        for line in stream:
            with self._cv:
                sink.append(line.rstrip("\n"))
                self._cv.notify_all()

    @property
    def stderr(self) -> str:
        return "\n".join(self._err)

    def wait_line(self, prefix: str, timeout: float) -> str:
        """Wait (bounded) for a stdout line starting with ``prefix``."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                if self.proc.poll() is not None:
                    if not self._cv.wait(0.2):  # exited and nothing more to read
                        break
                    continue
                self._cv.wait(min(left, 0.5))
        raise AssertionError(
            f"helper did not print {prefix!r} within {timeout:.0f}s (rc={self.proc.poll()}); "
            f"stdout={self.lines[-10:]!r}; stderr:\n{self.stderr[-3000:]}")

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"helper did not exit within {timeout:.0f}s; stderr:\n{self.stderr[-3000:]}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, 9)
            except ProcessLookupError:
                pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        for s in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            try:
                s.close()
            except OSError:
                pass


@pytest.fixture
def can_process():
    """Factory: ``can_process(code, *args, env=None) -> CanProcess``; all are killed at teardown."""
    procs: list[CanProcess] = []

    def start(code: str, *args: str, env: dict | None = None) -> CanProcess:
        p = CanProcess(code, [str(a) for a in args], env)
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            p.kill()
