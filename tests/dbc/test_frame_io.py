"""The udp_multicast fast path of the service loop: byte-identical datagrams to python-can's,
the same frames and timestamps received as python-can's own recv, own ids skipped uncounted
by the decoder but counted as ignored."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings, strategies as st

from can.interfaces.udp_multicast.utils import pack_message, unpack_message

_FD_LENGTHS = (0, 1, 8, 12, 16, 20, 24, 32, 48, 64)


class _Templates:
    """UdpMulticastIO's datagram builder without a socket."""

    from fluxtrack.dbc.frame_io import UdpMulticastIO as _IO

    def __init__(self) -> None:
        self._templates = {}
        self._pack_message = pack_message

    template = _IO.template
    packed = _IO.packed


@settings(max_examples=200, deadline=None)
@given(fid=st.integers(0, 0x7FF), fd=st.booleans(), data=st.data())
def test_datagrams_are_byte_identical_to_python_cans(fid, fd, data):
    n = data.draw(st.sampled_from(_FD_LENGTHS) if fd else st.integers(0, 8))
    payload = data.draw(st.binary(min_size=n, max_size=n))
    t = _Templates()
    want = pack_message(can.Message(arbitration_id=fid, data=payload, is_extended_id=False, is_fd=fd,
                                    bitrate_switch=fd))
    got = t.packed(fid, payload, fd)
    assert got == want
    back = unpack_message(got)
    assert back.arbitration_id == fid and bytes(back.data) == payload and back.is_fd == fd


@pytest.mark.netns
def test_fast_receive_matches_python_can_and_skips_own_ids(netns_bus):
    from fluxtrack.dbc.frame_io import UdpMulticastIO, frame_io

    tx = netns_bus.bus(fd=True)
    ref = netns_bus.bus(fd=True)      # python-can's own recv, for comparison
    raw = netns_bus.bus(fd=False)     # the fast path on a classic bus
    counters = {"ignored": 0}
    io = frame_io(raw, {0x140, 0x150}, counters)
    try:
        assert isinstance(io, UdpMulticastIO) and io.fast
        sent = [can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False),
                can.Message(arbitration_id=0x140, data=b"\x01" * 8, is_extended_id=False),   # skipped
                can.Message(arbitration_id=0x110, data=bytes(64), is_extended_id=False, is_fd=True),  # FD: dropped
                can.Message(arbitration_id=0x150, data=bytes(64), is_extended_id=False, is_fd=True),  # FD: dropped
                can.Message(arbitration_id=0x1ABCDE, data=b"\x07", is_extended_id=True),
                can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False)]
        for m in sent:
            tx.send(m)
        want = []
        while len(want) < len(sent):
            m = ref.recv(2.0)
            assert m is not None
            want.append(m)
        got = []
        while True:
            r = io.recv(0.5)
            if r is None:
                break
            got.append(r)
        keep = [m for m in want if not m.is_fd and m.arbitration_id not in (0x140, 0x150)]
        assert [(r[0], bytes(r[1]), r[2], r[5]) for r in got] == \
            [(m.arbitration_id, bytes(m.data), m.is_fd, m.is_extended_id) for m in keep]
        # the kernel's timestamp of the same datagram on two sockets: within a few microseconds
        for r, m in zip(got, keep):
            assert abs(r[3] - m.timestamp) < 0.01
        assert counters["ignored"] == 1  # the classic 0x140; FD frames are dropped as python-can does
        # sending through the fast path is received by python-can as the same frame
        io.send(0x123, b"\x05\x06", False)
        m = ref.recv(2.0)
        while m is not None and m.arbitration_id != 0x123:
            m = ref.recv(2.0)
        assert m is not None and bytes(m.data) == b"\x05\x06" and not m.is_fd
    finally:
        for b in (tx, ref, raw):
            b.shutdown()


def _drain(bus) -> list[tuple[int, bool]]:
    got = []
    while (m := bus.recv(0.3)) is not None:
        got.append((m.arbitration_id, m.is_extended_id))
    return got


@pytest.mark.netns
def test_kernel_filter_drops_skipped_ids_before_user_space(netns_bus):
    """kernel_filter: the skipped ids (fixint, uint8 and uint16 encodings) never reach the socket,
    so they are not even counted as ignored; every other frame, a 29-bit id whose low bits equal
    a skipped id, and a datagram that is not python-can's still arrive."""
    import socket

    from fluxtrack.dbc.frame_io import UdpMulticastIO, attach_id_filter, frame_io

    tx = netns_bus.bus(fd=True)
    rx = netns_bus.bus(fd=True)
    keep = netns_bus.bus(fd=True)
    counters = {"ignored": 0}
    skip = {0x7F, 0x90, 0x140, 0x150}
    io = frame_io(rx, skip, counters, kernel_filter=True)
    try:
        assert isinstance(io, UdpMulticastIO) and io.kernel_filter
        assert attach_id_filter(keep._multicast._socket, {0x140, 0x7F}, keep=True)
        ids = [0x100, 0x140, 0x7F, 0x7E, 0x90, 0x91, 0x150, 0x141, 0x140 | 0x10000]
        for i in ids:
            tx.send(can.Message(arbitration_id=i, data=b"\x01\x02", is_extended_id=i > 0x7FF))
        tx._multicast._socket.sendto(b"not a python-can frame", tx._multicast._send_destination)
        got = []
        while (r := io.recv(0.3)) is not None:
            got.append((r[0], r[5]))
        assert got == [(i, i > 0x7FF) for i in ids if i not in skip]
        assert counters == {"ignored": 0, "undecodable": 1, "rx_overflows": 0}
        # keep=True: only the listed ids, nothing foreign
        assert _drain(keep) == [(0x140, False), (0x7F, False)]
        assert rx._multicast._socket.family == socket.AF_INET
    finally:
        for b in (tx, rx, keep):
            b.shutdown()


@pytest.mark.netns
def test_kernel_filter_is_off_for_a_recorder(netns_bus):
    """A recorder wants every received frame: with want_msg the filter is not attached and own ids
    are handed on as python-can messages."""
    from fluxtrack.dbc.frame_io import frame_io

    tx = netns_bus.bus(fd=True)
    rx = netns_bus.bus(fd=True)
    io = frame_io(rx, {0x140}, {"ignored": 0}, want_msg=True, kernel_filter=True)
    try:
        assert not io.kernel_filter
        tx.send(can.Message(arbitration_id=0x140, data=b"\x05", is_extended_id=False))
        r = io.recv(1.0)
        assert r is not None and r[0] == 0x140 and r[4].arbitration_id == 0x140
    finally:
        for b in (tx, rx):
            b.shutdown()


@pytest.mark.netns
def test_fast_path_remote_and_error_frames_are_counted_and_dropped_by_the_guard(netns_bus):
    """An RTR frame with a sample's id and an error frame on udp_multicast: the fast path hands
    them up as messages, the bus guard counts them (remote_frames, error_frames) and nothing
    reaches the loop; the data frame after them does."""
    import time

    from fluxtrack.runtime.bus_guard import BusGuard
    from fluxtrack.dbc.frame_io import frame_io

    tx = netns_bus.bus(fd=True)
    rx = netns_bus.bus(fd=True)
    counters = {"ignored": 0}
    guard = BusGuard(rx, lambda b: frame_io(b, {0x140}, counters, kernel_filter=True), counters=counters)
    try:
        assert guard.fast
        tx.send(can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x020, data=bytes(8), is_error_frame=True, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False))
        got = []
        deadline = time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            r = guard.recv(0.2)
            if r is not None:
                got.append(r)
        assert [(r[0], bytes(r[1])) for r in got] == [(0x100, bytes(range(8)))]
        assert counters["remote_frames"] == 1 and counters["error_frames"] == 1
    finally:
        for b in (tx, rx):
            b.shutdown()


@pytest.mark.netns
def test_service_receive_buffer_is_enlarged_past_rmem_max(netns_bus):
    """serve's udp_multicast socket gets an 8 MB receive buffer (SO_RCVBUFFORCE as root; Python's
    socket module lacks the constant), not the 208 kB default or the rmem_max cap."""
    import socket
    from pathlib import Path

    from fluxtrack.core.bus import enlarge_udp_buffer as _enlarge_udp_buffer

    rx = netns_bus.bus(fd=True)
    try:
        sock = rx._multicast._socket
        _enlarge_udp_buffer(rx)
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # the kernel doubles the request
        assert got >= 2 * (8 << 20), (got, Path("/proc/sys/net/core/rmem_max").read_text().strip())
    finally:
        rx.shutdown()


@pytest.mark.netns
def test_kernel_drops_on_a_full_receive_queue_are_counted(netns_bus):
    """SO_RXQ_OVFL on the udp_multicast fast path (no BPF filter: a recorder, or no skipped ids):
    a receive buffer too small for a burst drops datagrams in the kernel; every one of them is
    counted in rx_overflows, so received + counted = sent exactly."""
    import socket

    from fluxtrack.dbc.frame_io import frame_io

    tx = netns_bus.bus(fd=True)
    rx = netns_bus.bus(fd=True)
    counters = {"ignored": 0}
    sock = rx._multicast._socket
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the kernel's minimum: a few datagrams
    io = frame_io(rx, set(), counters)
    try:
        assert io.fast and io.drop_counting
        n = 400
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x100, data=i.to_bytes(2, "little"), is_extended_id=False))
        got = []
        while (r := io.recv(0.3)) is not None:
            got.append(int.from_bytes(bytes(r[1]), "little"))
        # one more datagram after the drops carries the final count (it rides on each datagram)
        tx.send(can.Message(arbitration_id=0x100, data=n.to_bytes(2, "little"), is_extended_id=False))
        r = io.recv(1.0)
        assert r is not None
        got.append(int.from_bytes(bytes(r[1]), "little"))
        assert 0 < len(got) < n  # the burst overflowed the queue
        assert got == sorted(got)
        assert len(got) + counters["rx_overflows"] == n + 1
    finally:
        for b in (tx, rx):
            b.shutdown()


@pytest.mark.netns
def test_no_drop_count_with_the_bpf_filter(netns_bus):
    """UDP counts what a socket filter drops as drops: with the BPF filter attached, SO_RXQ_OVFL
    is off, so the service's own filtered outputs are never counted as overflows."""
    from fluxtrack.dbc.frame_io import frame_io

    tx = netns_bus.bus(fd=True)
    rx = netns_bus.bus(fd=True)
    counters = {"ignored": 0}
    io = frame_io(rx, {0x140}, counters, kernel_filter=True)
    try:
        assert io.kernel_filter and not io.drop_counting
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x140, data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x100, data=b"\x02", is_extended_id=False))
        r = io.recv(1.0)
        assert r is not None and r[0] == 0x100
        assert counters["rx_overflows"] == 0
    finally:
        for b in (tx, rx):
            b.shutdown()


@settings(max_examples=200, deadline=None)
@given(fid=st.integers(0, 0x7FF), fd=st.booleans(), data=st.data())
def test_socketcan_frames_are_byte_identical_to_python_cans(fid, fd, data):
    """SocketcanIO's send templates: struct can(fd)_frame exactly as python-can's
    build_can_frame, and read back by python-can's dissect_can_frame as the same frame."""
    from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

    from fluxtrack.dbc.frame_io import SocketcanIO

    class _T:
        _templates: dict = {}
        _build = staticmethod(build_can_frame)
        template = SocketcanIO.template
        packed = SocketcanIO.packed

    n = data.draw(st.sampled_from(_FD_LENGTHS) if fd else st.integers(0, 8))
    payload = data.draw(st.binary(min_size=n, max_size=n))
    t = _T()
    t._templates = {}
    want = build_can_frame(can.Message(arbitration_id=fid, data=payload, is_extended_id=False, is_fd=fd,
                                       bitrate_switch=fd))
    got = t.packed(fid, payload, fd)
    assert got == want and len(got) == (72 if fd else 16)
    can_id, dlc, flags, back = dissect_can_frame(got)
    assert can_id == fid and bytes(back) == payload and dlc == n


def test_fast_paths_are_registered_by_interface_name():
    from fluxtrack.dbc.frame_io import FAST_PATHS, FastIO, GenericIO, SocketcanIO, UdpMulticastIO, frame_io

    assert FAST_PATHS == {"socketcan": SocketcanIO, "udp_multicast": UdpMulticastIO}
    assert all(issubclass(c, FastIO) and c.transport == k for k, c in FAST_PATHS.items())
    bus = can.Bus(interface="virtual", channel="fio-reg")
    try:
        io = frame_io(bus, {0x140}, {"ignored": 0})
        assert isinstance(io, GenericIO) and not io.fast  # any other interface: python-can's path
    finally:
        bus.shutdown()
