"""The SocketCAN fast path (`fluxtrack.dbc.frame_io.SocketcanIO`) against python-can's own
view of the same traffic on a real vcan interface: frames (11/29-bit, every classic length),
CAN FD (every FD length, BRS), kernel timestamps, filters (the bus's own and the joined inverted
set for skipped ids), own frames not looped back, error frames and bus-off through the bus guard,
and the kernel's drop count (SO_RXQ_OVFL) on a full receive queue."""
from __future__ import annotations

import socket
import struct

import pytest

can = pytest.importorskip("can")

pytestmark = pytest.mark.vcan

FD_LENGTHS = [0, 1, 7, 8, 12, 16, 20, 24, 32, 48, 64]


def _bus(channel: str, **kw):
    return can.Bus(interface="socketcan", channel=channel, **kw)


def _drain_ref(bus, n: int, timeout: float) -> list:
    out = []
    while len(out) < n and (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


def _drain_fast(io, timeout: float) -> list:
    out = []
    while (r := io.recv(timeout)) is not None:
        out.append(r)
    return out


def _drain_guard(guard, calls: int, timeout: float) -> list:
    """`calls` receives through the bus guard: it returns None for a frame it consumed (error,
    remote) as for a timeout, so a drain cannot stop at the first None."""
    return [r for r in (guard.recv(timeout) for _ in range(calls)) if r is not None]


def _view(r) -> tuple:
    return (r[0], bytes(r[1]), r[2], r[5])


def _msg_view(m) -> tuple:
    return (m.arbitration_id, bytes(m.data), m.is_fd, m.is_extended_id)


def test_classic_frames_and_timestamps_equal_python_cans(vcan_channel, time_scale):
    from fluxtrack.dbc.frame_io import SocketcanIO, frame_io

    with _bus(vcan_channel) as tx, _bus(vcan_channel) as ref, _bus(vcan_channel) as rx:
        counters = {"ignored": 0}
        io = frame_io(rx, set(), counters)
        assert isinstance(io, SocketcanIO) and io.fast and io.transport == "socketcan"
        sent = [can.Message(arbitration_id=0x100 + k, data=bytes(range(k)), is_extended_id=False) for k in range(9)]
        sent += [can.Message(arbitration_id=0x1ABCDE0 + k, data=bytes([k] * k), is_extended_id=True) for k in (0, 3, 8)]
        for m in sent:
            tx.send(m, timeout=1)
        want = _drain_ref(ref, len(sent), 2.0 * time_scale)
        got = _drain_fast(io, 0.5 * time_scale)
        assert [_msg_view(m) for m in want] == [_msg_view(m) for m in sent]
        assert [_view(r) for r in got] == [_msg_view(m) for m in want]
        # one skb per frame, cloned to each socket: the same kernel receive time, to the nanosecond
        assert [r[3] for r in got] == [m.timestamp for m in want]
        assert all(r[4] is None for r in got)  # no can.Message built for data frames
        assert counters["rx_overflows"] == 0


def test_fd_frames_equal_python_cans_and_stay_off_a_classic_socket(vcan_fd_channel, time_scale):
    from fluxtrack.dbc.frame_io import frame_io

    ch = vcan_fd_channel
    with _bus(ch, fd=True) as tx, _bus(ch, fd=True) as ref, _bus(ch, fd=True) as rx, _bus(ch) as rx_classic:
        io = frame_io(rx, set(), {"ignored": 0})
        io_c = frame_io(rx_classic, set(), {"ignored": 0})
        sent = [can.Message(arbitration_id=0x200 + n, data=bytes((i * 7 + n) & 0xFF for i in range(n)),
                            is_extended_id=False, is_fd=True, bitrate_switch=n % 2 == 0) for n in FD_LENGTHS]
        sent.append(can.Message(arbitration_id=0x300, data=b"\x01\x02", is_extended_id=False))  # classic
        for m in sent:
            tx.send(m, timeout=1)
        want = _drain_ref(ref, len(sent), 2.0 * time_scale)
        got = _drain_fast(io, 0.5 * time_scale)
        assert [_view(r) for r in got] == [_msg_view(m) for m in want] == [_msg_view(m) for m in sent]
        assert [r[3] for r in got] == [m.timestamp for m in want]
        # the kernel keeps FD frames from a socket without CAN_RAW_FD_FRAMES
        assert [_view(r) for r in _drain_fast(io_c, 0.3 * time_scale)] == [(0x300, b"\x01\x02", False, False)]
        # sent through the fast path: python-can receives the same FD frame (BRS set, as GenericIO)
        io.send(0x123, bytes(range(48)), True)
        m = ref.recv(2.0 * time_scale)
        assert m is not None and (m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch) == \
            (0x123, bytes(range(48)), True, True)
        with pytest.raises(can.CanOperationError):
            io_c.send(0x123, bytes(12), True)


def test_own_frames_are_not_looped_back_and_others_see_them(vcan_channel, time_scale):
    from fluxtrack.dbc.frame_io import frame_io

    with _bus(vcan_channel, receive_own_messages=True) as rx, _bus(vcan_channel) as ref:
        io = frame_io(rx, set(), {"ignored": 0})  # CAN_RAW_RECV_OWN_MSGS off, whatever python-can set
        for k in range(5):
            io.send(0x140, bytes([k] * 8), False)
        want = _drain_ref(ref, 5, 2.0 * time_scale)
        assert [(m.arbitration_id, bytes(m.data), m.dlc) for m in want] == [(0x140, bytes([k] * 8), 8) for k in range(5)]
        assert _drain_fast(io, 0.3 * time_scale) == []


def test_skipped_ids_are_dropped_in_the_kernel(vcan_channel, time_scale):
    """A bus opened without filters: the joined inverted filter set drops the skipped standard
    ids before user space (not even counted as ignored); a 29-bit id with the same low bits, and
    remote frames, still pass (the guard counts the remote one)."""
    from fluxtrack.runtime.bus_guard import BusGuard
    from fluxtrack.dbc.frame_io import frame_io

    skip = {0x140, 0x150, 0x160}
    with _bus(vcan_channel) as tx, _bus(vcan_channel) as ref, _bus(vcan_channel) as rx:
        counters = {"ignored": 0}
        guard = BusGuard(rx, lambda b: frame_io(b, skip, counters, kernel_filter=True), counters=counters)
        assert guard.io.kernel_filter
        sent = [can.Message(arbitration_id=i, data=b"\x01", is_extended_id=i > 0x7FF)
                for i in (0x100, 0x140, 0x141, 0x150, 0x160, 0x140 | 0x10000, 0x7FF)]
        sent.append(can.Message(arbitration_id=0x140, is_remote_frame=True, dlc=8, is_extended_id=False))
        for m in sent:
            tx.send(m, timeout=1)
        want = _drain_ref(ref, len(sent), 2.0 * time_scale)
        assert len(want) == len(sent)
        got = _drain_guard(guard, len(sent) + 2, 0.3 * time_scale)
        keep = [m for m in want if not m.is_remote_frame and (m.is_extended_id or m.arbitration_id not in skip)]
        assert [_view(r) for r in got] == [_msg_view(m) for m in keep]
        assert counters["ignored"] == 0 and counters["remote_frames"] == 1


def test_the_bus_own_kernel_filters_stay(vcan_channel, time_scale):
    """The service installs its accept list through python-can (can_filters); the fast path keeps
    it and adds nothing: what passes equals what python-can's own recv delivers with the same
    filters."""
    from fluxtrack.dbc.frame_io import frame_io

    flt = [{"can_id": 0x100, "can_mask": 0x7F0 | 0x40000000, "extended": False}]
    with _bus(vcan_channel) as tx, _bus(vcan_channel, can_filters=flt) as ref, \
            _bus(vcan_channel, can_filters=flt) as rx:
        io = frame_io(rx, {0x140}, {"ignored": 0}, kernel_filter=True)
        assert io.fast and not io.kernel_filter
        for i in (0x100, 0x105, 0x10F, 0x110, 0x140, 0x205):
            tx.send(can.Message(arbitration_id=i, data=b"\x02", is_extended_id=False), timeout=1)
        tx.send(can.Message(arbitration_id=0x101, is_remote_frame=True, is_extended_id=False), timeout=1)
        want = _drain_ref(ref, 10, 0.5 * time_scale)
        got = _drain_fast(io, 0.3 * time_scale)
        assert [_view(r) for r in got] == [_msg_view(m) for m in want]
        assert [r[0] for r in got] == [0x100, 0x105, 0x10F]


def test_error_frames_and_bus_off_go_through_the_guard(vcan_channel, time_scale):
    """Error frames are handed up as python-can's Message of the same frame; the guard counts
    them, sets bus_off on CAN_ERR_BUSOFF and back on CAN_ERR_RESTARTED, counts an RX overflow of
    the controller; data frames between them arrive unchanged."""
    from fluxtrack.runtime.bus_guard import BUS_OFF, UP, BusGuard
    from fluxtrack.dbc.frame_io import frame_io

    CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100
    with _bus(vcan_channel) as tx, _bus(vcan_channel) as ref, _bus(vcan_channel) as rx:
        io = frame_io(rx, set(), {"ignored": 0})
        err = can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                          data=bytes([0, 0x01, 0, 0, 0, 0, 0, 0]))  # CAN_ERR_CRTL_RX_OVERFLOW
        tx.send(err, timeout=1)
        m_ref = ref.recv(2.0 * time_scale)
        r = io.recv(2.0 * time_scale)
        assert m_ref is not None and m_ref.is_error_frame and r is not None
        assert r[4] is not None and r[4].equals(m_ref, timestamp_delta=0.0)  # python-can's message, exactly
        counters: dict = {"ignored": 0}
        guard = BusGuard(rx, lambda b: frame_io(b, set(), counters), counters=counters)
        busoff = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False, data=bytes(8))
        restarted = can.Message(arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True, is_extended_id=False,
                                data=bytes(8))
        for m in (err, busoff):
            tx.send(m, timeout=1)
        assert _drain_guard(guard, 4, 0.3 * time_scale) == []  # nothing reaches the loop
        assert guard.state is BUS_OFF
        for m in (restarted, can.Message(arbitration_id=0x100, data=b"\x09", is_extended_id=False)):
            tx.send(m, timeout=1)
        got = _drain_guard(guard, 4, 0.3 * time_scale)
        assert [_view(r) for r in got] == [(0x100, b"\x09", False, False)]
        assert guard.state is UP
        assert counters["error_frames"] == 3 and counters["bus_off"] == 1 and counters["bus_restarts"] == 1
        assert counters["rx_overflows"] == 1  # the controller's report; no kernel drop


def test_kernel_drops_are_counted(vcan_channel, time_scale):
    """SO_RXQ_OVFL: a receive queue too small for a burst drops frames in the kernel; received +
    rx_overflows = sent, exactly, and what arrives is what python-can's socket saw (in order)."""
    from fluxtrack.dbc.frame_io import frame_io

    n = 300
    with _bus(vcan_channel) as tx, _bus(vcan_channel) as rx:
        rx.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)  # the kernel's minimum
        counters = {"ignored": 0}
        io = frame_io(rx, set(), counters)
        assert io.drop_counting
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x321, data=struct.pack("<I", i), is_extended_id=False), timeout=1)
        got = [struct.unpack("<I", bytes(r[1]))[0] for r in _drain_fast(io, 0.3 * time_scale)]
        tx.send(can.Message(arbitration_id=0x321, data=struct.pack("<I", n), is_extended_id=False), timeout=1)
        r = io.recv(2.0 * time_scale)  # carries the final drop count
        assert r is not None
        got.append(struct.unpack("<I", bytes(r[1]))[0])
        assert 0 < len(got) < n + 1 and got == sorted(got)
        assert len(got) + counters["rx_overflows"] == n + 1


def test_service_on_socketcan_uses_the_fast_path(vcan_channel):
    from dataclasses import replace

    from fluxtrack.runtime.config import apply_overrides, load_config
    from fluxtrack.dbc.frame_io import SocketcanIO
    from fluxtrack.runtime.loop import Service

    cfg = apply_overrides(load_config(None), bus={"interface": "socketcan", "channel": vcan_channel})
    svc = Service(replace(cfg, zenoh=replace(cfg.zenoh, enabled=False)))
    svc.open()
    try:
        assert isinstance(svc.io.io, SocketcanIO) and svc.io.transport == "socketcan"
        assert svc.bus._is_filtered and not svc.io.io.kernel_filter  # the service's accept list stays
    finally:
        svc.close()
