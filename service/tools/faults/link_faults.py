"""A lossy CAN link between a drive ECU and the service: corrupted, lost and repeated frames,
and a stalled receiver -- what a lockstep client must survive without attributing a reply to
the neighbouring sample (EST_STATE / EST_LOAD carry SAMPLE_COUNTER for that).

    link = LossyLink(can.Bus(interface="virtual", channel=ch), send_ids={0x100}, recv_ids={0x140, 0x160})
    ecu = SimEcu(scenario, link, EcuConfig(clock="lockstep", ...))    # the ECU's side of the wire
    svc_bus = StallingBus(ch, at=1000, stall_s=0.3)                   # the service's side: one stall

Faults are drawn per frame of the chosen ids from seeded generators (one per direction, so the
pattern does not depend on how sends and receives interleave): `corrupt` (one payload bit
flipped, so E2E must reject it), `lose` (dropped), `repeat` (delivered twice). The first `grace`
frames of each direction pass untouched (start-up). Counts in `link.counts`.
"""

from __future__ import annotations

import random
import time
from typing import Any, Iterable

import can


class LossyLink(can.BusABC):
    """A python-can bus wrapped with seeded frame faults on send and on receive (module doc)."""

    def __init__(self, inner: can.BusABC, send_ids: Iterable[int] = (), recv_ids: Iterable[int] = (),
                 corrupt: float = 0.01, lose: float = 0.01, repeat: float = 0.005, grace: int = 30,
                 seed: int = 0) -> None:
        self.inner = inner
        self.channel_info = f"lossy {getattr(inner, 'channel_info', '')}"
        self.rates = (corrupt, lose, repeat)
        self.grace = grace
        self._ids = {"send": frozenset(send_ids), "recv": frozenset(recv_ids)}
        self._rnd = {"send": random.Random(seed), "recv": random.Random(seed + 1)}
        self._seen = {"send": 0, "recv": 0}
        self.counts = {f"{d}_{k}": 0 for d in ("send", "recv") for k in ("corrupted", "lost", "repeated")}
        self._pending: list[can.Message] = []
        super().__init__(channel=getattr(inner, "channel_info", None))

    def _faults(self, direction: str, msg: can.Message) -> list[can.Message]:
        if msg.arbitration_id not in self._ids[direction]:
            return [msg]
        self._seen[direction] += 1
        rnd = self._rnd[direction]
        r = rnd.random()
        bit = rnd.randrange(8 * len(msg.data)) if msg.data else 0
        if self._seen[direction] <= self.grace:
            return [msg]
        corrupt, lose, repeat = self.rates
        if r < corrupt:
            self.counts[f"{direction}_corrupted"] += 1
            data = bytearray(msg.data)
            data[bit // 8] ^= 1 << (bit % 8)
            return [_copy(msg, bytes(data))]
        if r < corrupt + lose:
            self.counts[f"{direction}_lost"] += 1
            return []
        if r < corrupt + lose + repeat:
            self.counts[f"{direction}_repeated"] += 1
            return [msg, _copy(msg, bytes(msg.data))]
        return [msg]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        for m in self._faults("send", msg):
            self.inner.send(m, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending:
            rem = None if deadline is None else max(0.0, deadline - time.monotonic())
            m = self.inner.recv(rem)
            if m is None:
                return None, True
            self._pending = self._faults("recv", m)
        return self._pending.pop(0), True

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


class StallingBus(can.BusABC):
    """A virtual bus whose receiver stalls once for `stall_s` (a loaded or descheduled service)
    before handing out the `at`-th frame of id `stall_id`; `stalled` says when it has."""

    def __init__(self, channel: str, at: int, stall_s: float, stall_id: int = 0x100, **kwargs: Any) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel, **kwargs)
        self.channel_info = f"stalling virtual {channel}"
        self.at, self.stall_s, self.stall_id = at, stall_s, stall_id
        self.seen = 0
        self.stalled = False
        super().__init__(channel=channel)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        m = self.inner.recv(timeout)
        if m is not None and m.arbitration_id == self.stall_id:
            self.seen += 1
            if self.seen == self.at:
                time.sleep(self.stall_s)  # the fault itself: the receiver does nothing meanwhile
                self.stalled = True
        return m, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def _copy(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=msg.is_extended_id,
                       is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, timestamp=msg.timestamp,
                       channel=msg.channel, is_rx=msg.is_rx)
