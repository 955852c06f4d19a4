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

    from service.frame_io import UdpMulticastIO as _IO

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
    from service.frame_io import UdpMulticastIO, frame_io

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
