"""One bus factory over python-can's configuration conventions, used by every command.

Bus options are python-can's own (`--interface/-i`, `--channel/-c`, `--bitrate`, `--fd`,
`--data-bitrate`, `--bus-kwargs`); anything not given falls back to python-can's config files
(`~/can.conf`, `./can.ini`, ...) and `CAN_INTERFACE` / `CAN_CHANNEL` / `CAN_BITRATE` environment
variables, exactly as `can.Bus()` does.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import socket
import sys
from contextlib import contextmanager
from typing import Any, Iterator

import can
import can.cli

from fluxtrack.core.errors import ConfigError


class BusOpenError(ConfigError):
    """The CAN bus could not be opened; the message names the interface and the reason."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add python-can's standard bus options to a command."""
    can.cli.add_bus_arguments(parser, group_title="CAN bus (python-can conventions)")


def bus_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments `can.Bus` gets from the command line (empty ones left out)."""
    out: dict[str, Any] = {}
    for name in ("interface", "channel", "bitrate", "data_bitrate"):
        value = getattr(args, name, None)
        if value is not None:
            out[name] = value
    if getattr(args, "fd", False):
        out["fd"] = True
    extra = getattr(args, "bus_kwargs", None)
    if extra:
        out.update(extra)
    return out


_CLONE_NEWNET = 0x40000000


@contextmanager
def netns_entered(target: str | int) -> Iterator[None]:
    """Move the calling thread into a network namespace (a path such as /proc/PID/ns/net or
    /run/netns/NAME, or an open fd of one) for the block; sockets made meanwhile stay in it."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(target, os.O_RDONLY) if isinstance(target, str) else target
    own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"setns into {target} failed")
        yield
    finally:
        libc.setns(own, _CLONE_NEWNET)
        os.close(own)
        if isinstance(target, str):
            os.close(fd)


def open_bus(default: dict[str, Any] | None = None, **overrides: Any) -> can.BusABC:
    """Open a bus: `overrides` (command line) over `default` (fluxtrack config) over python-can's
    own config files and environment. Raises BusOpenError with a one-line reason.

    `netns` (not python-can's): open the bus inside that network namespace (a path, see
    `netns_entered`; needs root), e.g. a udp_multicast bus of a private namespace while the
    process's zenoh session stays on the host's loopback (`fluxtrack demo --fleet`)."""
    kwargs: dict[str, Any] = dict(default or {})
    kwargs.update({k: v for k, v in overrides.items() if v is not None})
    netns = kwargs.pop("netns", None)
    try:
        if netns:
            with netns_entered(str(netns)):
                return can.Bus(**kwargs)
        return can.Bus(**kwargs)
    except can.CanInterfaceNotImplementedError as exc:
        raise BusOpenError(f"cannot open CAN bus {_describe(kwargs)}: {_one_line(exc)}") from None
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise BusOpenError(f"cannot open CAN bus {_describe(kwargs)}: {_one_line(exc)}") from None


def _describe(kwargs: dict[str, Any]) -> str:
    iface = kwargs.get("interface", "<from python-can config>")
    chan = kwargs.get("channel", "<default>")
    return f"interface={iface} channel={chan}"


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def enlarge_udp_buffer(bus: can.BusABC) -> None:
    """udp_multicast: a larger receive buffer so that a burst does not overflow the 208 kB default.
    (python-can exposes no option for it; best effort on its socket.)"""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    # Python's socket module has no SO_RCVBUFFORCE (Linux: 33; root may exceed rmem_max with it)
    force = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
    for opt in (force, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, 8 << 20)
            return
        except OSError:
            continue
