"""The service bench's feeder times a reply by its kernel receive time at the feeder's socket
(SO_TIMESTAMPNS), not by when the feeder got round to reading it: a feeder that is descheduled
(or busy sending) must not add its own delay to the service's round trip."""

import socket
import time

from fluxtrack.tools.bench.service import Feeder, _kernel_time
from fluxtrack.dbc.frame_io import _ANC_SIZE as _ANC, _SO_TIMESTAMPNS


def test_a_reply_read_late_keeps_its_arrival_time() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        assert _kernel_stamping(rx, tx), "the kernel never stamped a datagram on arrival"
        feeder = object.__new__(Feeder)  # its socket and counters only: no bus needed for this
        feeder.sock, feeder.count, feeder._id_of = rx, {0x160: 0, 0x140: 0}, lambda raw: raw[0] << 8 | raw[1]
        t_sent = time.time()
        for fid in (0x140, 0x160, 0x160):
            tx.sendto(bytes([fid >> 8, fid & 0xFF]), rx.getsockname())
        t_after = time.time()
        time.sleep(0.05)  # the feeder reads 50 ms late
        stamps: list[float] = []
        reads: list[float] = []
        feeder.drain_stamped(0x160, stamps, reads)
        assert feeder.count == {0x160: 2, 0x140: 1} and len(stamps) == len(reads) == 2
        for a, r in zip(stamps, reads):
            assert t_sent <= a <= t_after  # when it arrived (loopback: during the send)
            assert r - a >= 0.05           # not when it was read
    finally:
        rx.close()
        tx.close()


def _kernel_stamping(rx: socket.socket, tx: socket.socket) -> bool:
    """Wait (bounded) until the kernel stamps datagrams on arrival: it turns receive stamping on
    asynchronously (a deferred switch) when the first socket asks for it, and until then stamps
    at recvmsg time. A probe read 20 ms after its send tells which."""
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        t0 = time.time()
        tx.sendto(b"\x00\x00", rx.getsockname())
        time.sleep(0.02)
        _raw, anc, _flags, _addr = rx.recvmsg(64, _ANC)
        ts = _kernel_time(anc)
        if ts and ts < t0 + 0.015:
            return True
    return False


def test_no_timestamp_in_the_ancillary_data_is_zero() -> None:
    assert _kernel_time([]) == 0.0
    assert _kernel_time([(socket.SOL_SOCKET, 40, b"\x01\x00\x00\x00")]) == 0.0
