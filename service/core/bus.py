"""One bus factory over python-can's configuration conventions, used by every command.

Bus options are python-can's own (`--interface/-i`, `--channel/-c`, `--bitrate`, `--fd`,
`--data-bitrate`, `--bus-kwargs`); anything not given falls back to python-can's config files
(`~/can.conf`, `./can.ini`, ...) and `CAN_INTERFACE` / `CAN_CHANNEL` / `CAN_BITRATE` environment
variables, exactly as `can.Bus()` does.
"""

from __future__ import annotations

import argparse
import socket
import sys
from typing import Any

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


def open_bus(default: dict[str, Any] | None = None, **overrides: Any) -> can.BusABC:
    """Open a bus: `overrides` (command line) over `default` (fluxtrack config) over python-can's
    own config files and environment. Raises BusOpenError with a one-line reason."""
    kwargs: dict[str, Any] = dict(default or {})
    kwargs.update({k: v for k, v in overrides.items() if v is not None})
    try:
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
