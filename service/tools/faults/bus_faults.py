"""Bus faults through the service's BusGuard (service/runtime/bus_guard.py), on a fault-injecting bus.

`FaultyBus(channel)` is a real python-can bus (a `can.BusABC` over a `virtual` bus) whose
faults are switched on schedule: `inject_error(error_class, data)` queues an error frame,
`enobufs_every = k` makes every k-th send fail with ENOBUFS (as SocketCAN's full tx queue does),
`down = True` makes recv/send raise `can.CanOperationError(ENETDOWN)` and drops what arrives (an
interface that went down), `drop_next = n` silently drops the next n received frames (a full
kernel receive buffer). The service on it is the real one (Harness: shipped config, lockstep).

Cases (`run_cases`): error frames between samples, bus-off + restart, ENOBUFS on send, the
interface down for a while and up again, receive-buffer overflow bursts.
"""

from __future__ import annotations

import collections
import errno
import time
from dataclasses import dataclass
from typing import Any

import can

from fluxtrack.runtime.bus_guard import (CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_OVERFLOW,
                                         CAN_ERR_RESTARTED)
from fluxtrack.tools.faults.harness import Harness, sample_payloads, trajectory, wait_for


class FaultyBus(can.BusABC):
    """A virtual bus with scheduled faults (see the module docstring)."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel, **kwargs)
        self.channel_info = f"faulty virtual {channel}"
        self.down = False
        self.enobufs_every = 0
        self.drop_next = 0
        self.sends = self.enobufs = self.dropped = self.down_recv_calls = self.dropped_down = 0
        self._errors: collections.deque[can.Message] = collections.deque()
        super().__init__(channel=channel)

    def inject_error(self, error_class: int, data: bytes = bytes(8)) -> None:
        self._errors.append(can.Message(arbitration_id=error_class, data=data, is_error_frame=True,
                                        is_extended_id=False, timestamp=time.time()))

    def _recv_internal(self, timeout: float | None):
        if self.down:
            self.down_recv_calls += 1
            while self.inner.recv(0.0) is not None:  # the kernel drops what arrives on a down interface
                self.dropped_down += 1
            raise can.CanOperationError("Error receiving: [Errno 100] Network is down", errno.ENETDOWN)
        if self._errors:
            return self._errors.popleft(), True
        while True:
            m = self.inner.recv(timeout)
            if m is None:
                return None, True
            if self.drop_next > 0:
                self.drop_next -= 1
                self.dropped += 1
                timeout = 0.0
                continue
            return m, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.down:
            raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down", errno.ENETDOWN)
        self.sends += 1
        if self.enobufs_every and self.sends % self.enobufs_every == 0:
            self.enobufs += 1
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available", errno.ENOBUFS)
        self.inner.send(msg, timeout)

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


@dataclass
class BusCase:
    name: str
    what: str
    injected: int
    counted: dict[str, int]
    samples_in: int         # sample frames sent by the ECU
    samples_done: int       # estimates published + rejected (the service dealt with them)
    est_state_out: int      # EST_STATE frames seen on the bus
    alive: bool             # the service loop still running at the end
    ok: bool                # the counters match what was injected
    extra: str = ""


def _harness(lockstep: bool = False) -> tuple[Harness, FaultyBus]:
    holder: dict[str, FaultyBus] = {}

    def make(channel: str) -> FaultyBus:
        holder["bus"] = FaultyBus(channel)
        return holder["bus"]

    h = Harness(bus_factory=make, lockstep=lockstep)
    return h, holder["bus"]


def _frames(n: int, start: int = 0):
    tr = trajectory("im-load-step", 0.8)
    return sample_payloads(tr, range(start, start + n))


def _est_state(h: Harness, outs: list[can.Message]) -> int:
    fid = h.drive.id_state
    return sum(1 for m in outs if m.arbitration_id == fid)


def case_error_frames(n: int = 600, every: int = 3) -> BusCase:
    """An error frame after every `every`-th sample; classes cycling through controller problems,
    protocol violations, bus errors, and 0x100 (RESTARTED: numerically DRIVE_SAMPLE's id)."""
    h, bus = _harness()
    try:
        classes = (0x100, CAN_ERR_CRTL, 0x008, 0x080, 0x002)
        inj = 0
        for i, (k, fid, data) in enumerate(_frames(n)):
            h.send(fid, data)
            if i % every == 0:
                bus.inject_error(classes[inj % len(classes)], bytes([0, CAN_ERR_CRTL_RX_OVERFLOW if classes[inj % len(classes)] == CAN_ERR_CRTL else 0, 0, 0, 0, 0, 0, 0]))
                inj += 1
        wait_for(lambda: h.svc.service_counters["error_frames"] >= inj, 5.0)
        sc = dict(h.svc.service_counters)
        sup = h.drive.sup
        outs = h.outputs()
        alive = h.thread.is_alive()
        n_crtl = sum(1 for j in range(inj) if classes[j % len(classes)] == CAN_ERR_CRTL)
        ok = (sc["error_frames"] == inj and sup.decoded == n and sum(sup.rejected.values()) == 0
              and sc["unknown_id"] == 0 and sc["rx_overflows"] == n_crtl)
        return BusCase("error frames", f"{inj} error frames between {n} samples", inj,
                       {"error_frames": sc["error_frames"], "rx_overflows": sc["rx_overflows"],
                        "decoded": sup.decoded, "rejected": sum(sup.rejected.values())},
                       n, h.outcomes(), _est_state(h, outs), alive, ok)
    finally:
        h.close()


def case_bus_off(n: int = 600) -> BusCase:
    """Bus-off (error class BUSOFF) at 1/3, controller restart (RESTARTED) at 2/3."""
    h, bus = _harness()
    try:
        fr = _frames(n)
        states = []
        for i, (k, fid, data) in enumerate(fr):
            if i == n // 3:
                bus.inject_error(CAN_ERR_BUSOFF)
                wait_for(lambda: h.svc.io.state == "bus_off", 2.0)
                states.append(h.svc.io.state)
            if i == 2 * n // 3:
                bus.inject_error(CAN_ERR_RESTARTED)
                wait_for(lambda: h.svc.io.state == "up", 2.0)
                states.append(h.svc.io.state)
            h.send(fid, data)
        sc = dict(h.svc.service_counters)
        outs = h.outputs()
        ok = sc["bus_off"] == 1 and sc["bus_restarts"] == 1 and states == ["bus_off", "up"] and h.drive.sup.decoded == n
        return BusCase("bus-off + restart", "BUSOFF error frame, samples, RESTARTED error frame", 2,
                       {"bus_off": sc["bus_off"], "bus_restarts": sc["bus_restarts"], "error_frames": sc["error_frames"]},
                       n, h.outcomes(), _est_state(h, outs), h.thread.is_alive(), ok, extra=f"states seen {states}")
    finally:
        h.close()


def case_enobufs(n: int = 1000, every: int = 7) -> BusCase:
    """Every `every`-th send fails with ENOBUFS."""
    h, bus = _harness()
    try:
        bus.enobufs_every = every
        for k, fid, data in _frames(n):
            h.send(fid, data)
        time.sleep(0.02)
        sc = dict(h.svc.service_counters)
        sup = h.drive.sup
        outs = h.outputs()
        n_state = _est_state(h, outs)
        total_out = sum(1 for m in outs if m.arbitration_id in (h.drive.id_state, h.drive.id_status, h.drive.id_params)
                        or h.drive.codec.message_name(m.arbitration_id) == "EST_LOAD")
        ok = (sc["send_errors_enobufs"] == bus.enobufs and sc["send_errors"] == 0 and sup.decoded == n
              and total_out == bus.sends - bus.enobufs)
        return BusCase("ENOBUFS on send", f"every {every}th send fails (errno {errno.ENOBUFS})", bus.enobufs,
                       {"send_errors_enobufs": sc["send_errors_enobufs"], "published": sup.published,
                        "frames out": total_out, "sends tried": bus.sends},
                       n, h.outcomes(), n_state, h.thread.is_alive(), ok)
    finally:
        h.close()


def case_down_up(n: int = 600, down_s: float = 0.5) -> BusCase:
    """The interface goes down for `down_s` (recv/send raise ENETDOWN; frames sent meanwhile are
    lost), then up: reconnect with backoff 0.1 s doubling; samples flow again."""
    h, bus = _harness()
    try:
        fr = _frames(n)
        half = n // 2
        for k, fid, data in fr[:half]:
            h.send(fid, data)
        bus.down = True
        t_down = time.monotonic()
        wait_for(lambda: h.svc.io.state == "bus_down", 2.0)
        state_while = h.svc.io.state
        flag_while = h.svc.service_counters["bus_down"]
        lost_while = 0
        while time.monotonic() - t_down < down_s:
            k, fid, data = fr[half + lost_while]
            h.ecu.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=time.time()))
            lost_while += 1
            time.sleep(0.01)
        bus.down = False
        t_up = time.monotonic()
        wait_for(lambda: h.svc.io.state == "up", 10.0)
        t_rec = time.monotonic() - t_up
        for k, fid, data in fr[half + lost_while:]:
            h.send(fid, data)
        sc = dict(h.svc.service_counters)
        g = h.svc.io
        outs = h.outputs()
        after = n - half - lost_while
        ok = (state_while == "bus_down" and flag_while == 1 and sc["reconnects"] == 1 and sc["bus_down"] == 0
              and abs(g.down_time_s - (t_up - t_down)) <= 0.1 * 2 ** (sc["reconnect_failures"]) + 0.05
              and h.outcomes() >= half + after - 3)
        return BusCase("interface down / up", f"down {down_s:.1f} s, {lost_while} frames sent meanwhile", 1,
                       {"reconnects": sc["reconnects"], "reconnect_failures": sc["reconnect_failures"],
                        "down_time_ms": int(round(g.down_time_s * 1e3)), "send_dropped_down": sc["send_dropped_down"],
                        "samples_lost": h.drive.sup.samples_lost, "discontinuities": h.drive.sup.discontinuities,
                        "resets": h.drive.sup.resets},
                       n, h.outcomes(), _est_state(h, outs), h.thread.is_alive(), ok,
                       extra=f"state while down {state_while!r}; back up {t_rec * 1e3:.0f} ms after the interface")
    finally:
        h.close()


def case_rx_overflow(bursts: tuple[int, ...] = (1, 2, 5, 50), spacing: int = 200) -> BusCase:
    """Bursts of frames dropped before the service sees them (a full receive buffer). The ECU is
    in lockstep (as the counts below assume): only the counter may tell the service of a loss,
    not a wall-clock pause of the feeder on a loaded machine."""
    h, bus = _harness(lockstep=True)
    try:
        n = spacing * (len(bursts) + 1) + sum(bursts)
        fr = _frames(n)
        i = 0
        dropped = 0
        for b in bursts:
            for k, fid, data in fr[i:i + spacing]:
                h.send(fid, data)
            i += spacing
            bus.drop_next = b
            for k, fid, data in fr[i:i + b]:
                h.send(fid, data, sync=False)
            wait_for(lambda: bus.drop_next == 0, 2.0)
            dropped += b
            i += b
        for k, fid, data in fr[i:]:
            h.send(fid, data)
        sup = h.drive.sup
        outs = h.outputs()
        exp_lost, exp_disc, aliased = expected_gap_counts(bursts)
        ok = sup.samples_lost == exp_lost and sup.discontinuities == exp_disc and h.thread.is_alive()
        return BusCase("receive buffer full", f"bursts of {', '.join(map(str, bursts))} frames dropped", dropped,
                       {"samples_lost": sup.samples_lost, "discontinuities": sup.discontinuities,
                        "rejected (resync)": sum(sup.rejected.values()), "coasted": sup.coasted},
                       n, h.outcomes(), _est_state(h, outs), h.thread.is_alive(), ok,
                       extra=f"expected from the 4-bit counter: samples_lost {exp_lost}, discontinuities {exp_disc}; "
                             f"a burst is seen as (b + 1) mod 16 - 1 lost frames while that is < max_delta, else as a "
                             f"discontinuity (length unknown, 2 frames rejected for the resync); {aliased} dropped frames "
                             "aliased away (bursts >= 16 with no silence: the counter wraps; only timestamps could tell)")
    finally:
        h.close()


def expected_gap_counts(bursts: tuple[int, ...]) -> tuple[int, int, int]:
    """(samples_lost, discontinuities, frames aliased away) the counter supervision must report
    for bursts of dropped frames (no silence: lockstep)."""
    from fluxtrack.dbc.e2e import DEFAULT_MAX_DELTA
    from fluxtrack.tools.faults.e2e_injection import counter_modulo

    m = counter_modulo()
    lost = disc = aliased = 0
    for b in bursts:
        delta = (b + 1) % m
        if 1 <= delta <= DEFAULT_MAX_DELTA:
            lost += delta - 1
            aliased += b - (delta - 1)
        else:
            disc += 1
    return lost, disc, aliased


def run_cases(quick: bool = False) -> list[BusCase]:
    n = 300 if quick else 1500
    return [case_error_frames(n), case_bus_off(n), case_enobufs(n), case_down_up(n, 0.5 if quick else 1.5),
            case_rx_overflow()]


def section(quick: bool):
    from fluxtrack.tools.faults.fault_report import SectionResult

    res = run_cases(quick)
    rows = [{"fault": r.name, "what": r.what, "injected": r.injected,
             "counted": ", ".join(f"{k} {v}" for k, v in r.counted.items()),
             "samples in": r.samples_in, "samples dealt with": r.samples_done, "EST_STATE out": r.est_state_out,
             "service alive": "yes" if r.alive else "NO", "counts match": "yes" if r.ok else "NO"} for r in res]
    notes = ["A real Service (shipped config) on FaultyBus, a python-can bus over a virtual bus whose recv/send fail on "
             "schedule; the service's BusGuard (service/runtime/bus_guard.py) handles every fault; samples fed in lockstep."]
    notes += [f"{r.name}: {r.extra}" for r in res if r.extra]
    return SectionResult("Bus faults: error frames, bus-off, ENOBUFS, interface down, rx overflow", rows, notes)
