"""Keep the service's CAN bus alive: error frames, bus-off, ENOBUFS, the interface going down.

    io = BusGuard(bus, make_io, reopen=..., counters=svc.service_counters, log=svc.log)
    io.recv(timeout) -> Received | None      # the frame_io interface, never raises
    io.send(frame_id, data, is_fd)           # ENOBUFS / timeouts / a down bus: counted, frame dropped
    io.state                                 # "up" | "bus_off" | "bus_down"
    io.down_time_s, io.stats(), io.shutdown()

One job: the loop above it sees frames or None, never an exception from the bus.
- Error frames (`msg.is_error_frame`, SocketCAN delivers them regardless of the id filters) are
  counted (`error_frames`) and never handed on: their arbitration id is an error class, which
  could otherwise alias a fluxtrack frame id. Class CAN_ERR_BUSOFF sets state `bus_off`
  (`bus_off` counted), CAN_ERR_RESTARTED or any good frame ends it (`bus_restarts`);
  CAN_ERR_CRTL with RX overflow is counted (`rx_overflows`).
- send: ENOBUFS (the SocketCAN tx queue is full) -> `send_errors_enobufs`, the frame is dropped;
  a send timeout -> `send_timeouts`, dropped; ENETDOWN & co. -> the bus is down (below); any other
  error is raised (the service counts it as `send_errors`).
- recv/send failing with the interface gone (can.CanOperationError / OSError): state `bus_down`,
  the bus is shut down, and reopened with exponential backoff (backoff_initial_s doubling to
  backoff_max_s, reset on success); a reopened SocketCAN bus counts as up only once its interface
  is IFF_UP (a socket binds to a down interface without complaint). Without `reopen` (a bus given
  by the caller) the same bus is retried on the same schedule. Frames sent while down are dropped
  (`send_dropped_down`). `reconnects`, `reconnect_failures`, `bus_down` (0/1) and `bus_down_ms`
  (total) go into `counters`; `bus_down` / `bus_up` / `bus_off` events into the log.

A full kernel receive buffer drops frames: on the fast paths the socket's kernel drop count
(SO_RXQ_OVFL, `frame_io`) goes into `rx_overflows` too; the E2E counters make the gaps visible
(`samples_lost` / `discontinuities` of the drive's supervisor); with SocketCAN the controller may
also report CAN_ERR_CRTL_RX_OVERFLOW (counted here).
"""

from __future__ import annotations

import errno
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import can

from fluxtrack.runtime.logs import event

# linux/can/error.h
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
# errnos that mean "the interface is not there / not up" (not a transient full queue)
DOWN_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF, errno.ENETUNREACH,
                         errno.EPIPE, errno.EIO})
UP, BUS_OFF, DOWN = "up", "bus_off", "bus_down"
COUNTERS = ("error_frames", "remote_frames", "bus_off", "bus_restarts", "rx_overflows", "send_errors_enobufs", "send_timeouts",
            "send_dropped_down", "reconnects", "reconnect_failures", "bus_down", "bus_down_ms")


@dataclass(frozen=True)
class BusGuardConfig:
    """Reconnect backoff (s): first wait, factor, ceiling."""

    backoff_initial_s: float = 0.1
    backoff_factor: float = 2.0
    backoff_max_s: float = 5.0


def error_code(exc: BaseException) -> int | None:
    """The errno behind a python-can / OS error (python-can puts it in `error_code`)."""
    for e in (exc, exc.__cause__, exc.__context__):
        if e is None:
            continue
        code = getattr(e, "errno", None) if isinstance(e, OSError) else getattr(e, "error_code", None)
        if isinstance(code, int):
            return code
    return None


def socketcan_up(channel: str) -> bool:
    """IFF_UP of a network interface (False when it does not exist)."""
    try:
        return bool(int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16) & 0x1)
    except (OSError, ValueError):
        return False


class BusGuard:
    """The frame_io interface over a bus that may fail (see the module docstring)."""

    def __init__(self, bus: can.BusABC, make_io: Callable[[can.BusABC], Any],
                 reopen: Callable[[], can.BusABC] | None = None, counters: dict[str, Any] | None = None,
                 log: logging.Logger | None = None, settings: BusGuardConfig = BusGuardConfig(),
                 probe: Callable[[can.BusABC], bool] | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        self.bus = bus
        self.make_io = make_io
        self.reopen = reopen
        self.counters = counters if counters is not None else {}
        for k in COUNTERS:
            self.counters.setdefault(k, 0)
        self.log = log or logging.getLogger("fluxtrack.bus")
        self.settings = settings
        self.probe = probe
        self.clock = clock
        self.sleep = sleep
        self.state = UP
        self._bus_shut = False
        self._backoff = settings.backoff_initial_s
        self._next_try = 0.0
        self._t_down = 0.0
        self._t_off = 0.0
        self._attempts = 0
        self._set_io(make_io(bus))

    def _set_io(self, io: Any) -> None:
        self.io = io
        self.fast = getattr(io, "fast", False)
        self.transport = getattr(io, "transport", "python-can")
        self._recv = io.recv
        self._send = io.send

    # ---- receive (hot path: one call and two tests per frame) --------------------------------
    def recv(self, timeout: float) -> tuple | None:
        if self.state is DOWN:
            return self._recv_down(timeout)
        try:
            r = self._recv(timeout)
        except (can.CanError, OSError) as exc:
            self._went_down("recv", exc)
            return None
        if r is not None:
            m = r[4]
            if m is not None and (m.is_error_frame or m.is_remote_frame):
                if m.is_error_frame:
                    self._error_frame(m)
                else:  # an RTR frame carries no data: never a sample, whatever its id
                    self.counters["remote_frames"] += 1
                return None
            if self.state is BUS_OFF:
                self._restarted("frame received")
        return r

    def _error_frame(self, m: can.Message) -> None:
        c = self.counters
        c["error_frames"] += 1
        cls = m.arbitration_id
        if cls & CAN_ERR_CRTL and len(m.data) > 1 and m.data[1] & CAN_ERR_CRTL_RX_OVERFLOW:
            c["rx_overflows"] += 1
        if cls & CAN_ERR_BUSOFF and self.state is UP:
            c["bus_off"] += 1
            self.state = BUS_OFF
            self._t_off = self.clock()
            event(self.log, "bus_off", logging.WARNING, count=c["bus_off"], error_class=hex(cls))
        elif cls & CAN_ERR_RESTARTED and self.state is BUS_OFF:
            self._restarted("controller restarted")
        elif c["error_frames"] in (1, 10, 100, 1000) or c["error_frames"] % 10000 == 0:
            event(self.log, "error_frames", logging.WARNING, count=c["error_frames"], error_class=hex(cls))

    def _restarted(self, why: str) -> None:
        self.counters["bus_restarts"] += 1
        self.state = UP
        event(self.log, "bus_restarted", logging.WARNING, reason=why,
              bus_off_s=round(self.clock() - self._t_off, 3))

    # ---- send ----------------------------------------------------------------------------------
    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        if self.state is DOWN:
            self.counters["send_dropped_down"] += 1
            return
        try:
            self._send(frame_id, data, is_fd)
        except can.CanTimeoutError:
            self.counters["send_timeouts"] += 1
        except (can.CanError, OSError) as exc:
            code = error_code(exc)
            c = self.counters
            if code == errno.ENOBUFS:
                c["send_errors_enobufs"] += 1
                n = c["send_errors_enobufs"]
                if n in (1, 10, 100, 1000) or n % 10000 == 0:
                    event(self.log, "send_enobufs", logging.WARNING, count=n)
            elif code in DOWN_ERRNOS:
                self._went_down("send", exc)
                c["send_dropped_down"] += 1
            else:
                raise

    # ---- down / reconnect ------------------------------------------------------------------------
    def _went_down(self, where: str, exc: BaseException) -> None:
        now = self.clock()
        self.state = DOWN
        self._t_down = now
        self._backoff = self.settings.backoff_initial_s
        self._next_try = now + self._backoff
        self._attempts = 0
        self.counters["bus_down"] = 1
        event(self.log, "bus_down", logging.ERROR, where=where, error=" ".join(str(exc).split()) or type(exc).__name__,
              errno=error_code(exc), retry_in_s=self._backoff)
        if self.reopen is not None:
            self._shut_bus()

    def _shut_bus(self) -> None:
        if self._bus_shut:
            return
        self._bus_shut = True
        try:
            self.bus.shutdown()
        except Exception:  # a dead bus may fail to close: it is dropped either way
            pass

    def _recv_down(self, timeout: float) -> tuple | None:
        now = self.clock()
        if now < self._next_try:
            self.sleep(max(0.0, min(timeout, self._next_try - now)))
            return None
        self._attempts += 1
        first = None
        try:
            if self.reopen is not None:
                bus = self.reopen()
                self.bus, self._bus_shut = bus, False
                if self.probe is not None and not self.probe(bus):
                    raise OSError(errno.ENETDOWN, "interface still down")
                self._set_io(self.make_io(bus))
            else:
                # the same bus: a non-blocking receive tells whether it works again
                first = self._recv(0.0)
                if self.probe is not None and not self.probe(self.bus):
                    raise OSError(errno.ENETDOWN, "interface still down")
        except Exception as exc:  # anything a reopen can raise: try again later
            self.counters["reconnect_failures"] += 1
            if self.reopen is not None:
                self._shut_bus()
            self._backoff = min(self._backoff * self.settings.backoff_factor, self.settings.backoff_max_s)
            self._next_try = self.clock() + self._backoff
            if self._attempts in (1, 2, 5) or self._attempts % 20 == 0:
                event(self.log, "bus_reconnect_failed", logging.WARNING, attempt=self._attempts,
                      error=" ".join(str(exc).split()) or type(exc).__name__, retry_in_s=round(self._backoff, 3))
            return None
        down_s = self.clock() - self._t_down
        c = self.counters
        c["reconnects"] += 1
        c["bus_down"] = 0
        c["bus_down_ms"] += int(round(down_s * 1e3))
        self.state = UP
        self._backoff = self.settings.backoff_initial_s
        event(self.log, "bus_up", logging.WARNING, down_s=round(down_s, 3), attempts=self._attempts,
              reconnects=c["reconnects"])
        if first is not None and first[4] is not None and first[4].is_error_frame:
            self._error_frame(first[4])
            return None
        return first

    # ---- reporting / shutdown ------------------------------------------------------------------
    @property
    def down_time_s(self) -> float:
        """Total time spent down (s), including a current outage."""
        t = self.counters["bus_down_ms"] * 1e-3
        return t + (self.clock() - self._t_down) if self.state is DOWN else t

    def stats(self) -> dict[str, Any]:
        out = {k: self.counters[k] for k in COUNTERS}
        out["state"] = self.state
        out["down_time_s"] = round(self.down_time_s, 3)
        return out

    def shutdown(self) -> None:
        self._shut_bus()


def service_guard(svc: Any, make_io: Callable[[can.BusABC], Any], bus_kwargs: dict[str, Any] | None,
                  reopen: Callable[[], can.BusABC] | None) -> BusGuard:
    """The guard the service loop uses: counters in `svc.service_counters`, events in its log; a
    SocketCAN bus the service opened itself is reopened and probed for IFF_UP."""
    probe = None
    if bus_kwargs and bus_kwargs.get("interface") == "socketcan" and bus_kwargs.get("channel"):
        ch = str(bus_kwargs["channel"])
        probe = lambda _bus: socketcan_up(ch)  # noqa: E731
    return BusGuard(svc.bus, make_io, reopen=reopen, counters=svc.service_counters, log=svc.log, probe=probe)
