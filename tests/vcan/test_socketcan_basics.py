"""SocketCAN basics on a real vcan interface (python-can, interface="socketcan").

These check the kernel behaviour the service relies on: cross-process delivery,
CAN FD, kernel-side filtering, kernel receive timestamps and error-frame
reception.  Runs directly where vcan exists, else via deploy/vcan-vm/run.py.
"""
from __future__ import annotations

import select
import socket
import struct
import time

import pytest

can = pytest.importorskip("can")

pytestmark = pytest.mark.vcan

# Echo peer: receives ids 0x100-0x1FE, answers each with id + 0x200 and the same
# payload/flags; id 0x1FF stops it.  Kernel filter keeps everything else out.
ECHO_PEER = r"""
import sys, can
channel, fd = sys.argv[1], sys.argv[2] == "1"
bus = can.Bus(interface="socketcan", channel=channel, fd=fd,
              can_filters=[{"can_id": 0x100, "can_mask": 0x700, "extended": False}])
print("READY", flush=True)
n = 0
try:
    while True:
        msg = bus.recv(timeout=float(sys.argv[3]))
        if msg is None:
            print("IDLE-TIMEOUT", flush=True)
            break
        if msg.arbitration_id == 0x1FF:
            break
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 0x200, data=msg.data,
                             is_extended_id=False, is_fd=msg.is_fd,
                             bitrate_switch=msg.bitrate_switch))
        n += 1
finally:
    print(f"DONE {n}", flush=True)
    bus.shutdown()
"""

# Burst sender: after "GO" on stdin sends N frames id 0x321 with a counter payload.
BURST_SENDER = r"""
import sys, struct, can
channel, n = sys.argv[1], int(sys.argv[2])
bus = can.Bus(interface="socketcan", channel=channel)
print("READY", flush=True)
if sys.stdin.readline().strip() == "GO":
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x321, data=struct.pack("<I", i), is_extended_id=False),
                 timeout=5)
print("SENT", flush=True)
bus.shutdown()
"""

FD_LENGTHS = [0, 1, 7, 8, 12, 16, 20, 24, 32, 48, 64]


def _bus(channel: str, **kw):
    return can.Bus(interface="socketcan", channel=channel, **kw)


def _recv_ids(bus, count: int, timeout: float, want=lambda m: True) -> list:
    out, deadline = [], time.monotonic() + timeout
    while len(out) < count:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(timeout=left)
        if m is not None and want(m):
            out.append(m)
    return out


def test_classic_frames_between_processes(vcan_channel, can_process, time_scale):
    peer = can_process(ECHO_PEER, vcan_channel, "0", 30 * time_scale)
    peer.wait_line("READY", 20 * time_scale)
    with _bus(vcan_channel) as bus:
        n = 64
        sent = [can.Message(arbitration_id=0x100 + i, is_extended_id=False,
                            data=struct.pack("<HBB", i, i ^ 0xFF, 0xA5)[: 1 + i % 4])
                for i in range(n)]
        for m in sent:
            bus.send(m, timeout=5)
        echoes = _recv_ids(bus, n, 20 * time_scale, want=lambda m: 0x300 <= m.arbitration_id < 0x3FF)
        bus.send(can.Message(arbitration_id=0x1FF, is_extended_id=False))
    assert len(echoes) == n, f"got {len(echoes)}/{n} echoes; peer stderr: {peer.stderr[-2000:]}"
    # same order, same payload, from the other process
    assert [m.arbitration_id for m in echoes] == [m.arbitration_id + 0x200 for m in sent]
    assert [bytes(m.data) for m in echoes] == [bytes(m.data) for m in sent]
    assert all(not m.is_fd and not m.is_error_frame and not m.is_extended_id for m in echoes)
    assert peer.wait_line("DONE", 20 * time_scale) == f"DONE {n}"
    assert peer.wait(20 * time_scale) == 0


def test_burst_from_other_process_arrives_complete_and_in_order(vcan_channel, can_process, time_scale):
    n = 200
    sender = can_process(BURST_SENDER, vcan_channel, n)
    with _bus(vcan_channel, can_filters=[{"can_id": 0x321, "can_mask": 0x7FF, "extended": False}]) as bus:
        sender.wait_line("READY", 20 * time_scale)
        sender.send("GO")
        got = _recv_ids(bus, n, 20 * time_scale)
    sender.wait_line("SENT", 20 * time_scale)
    counters = [struct.unpack("<I", bytes(m.data))[0] for m in got]
    assert counters == list(range(n))


def test_canfd_64_byte_round_trip(vcan_fd_channel, can_process, time_scale):
    peer = can_process(ECHO_PEER, vcan_fd_channel, "1", 30 * time_scale)
    peer.wait_line("READY", 20 * time_scale)
    with _bus(vcan_fd_channel, fd=True) as bus:
        sent = []
        for i, ln in enumerate(FD_LENGTHS):
            m = can.Message(arbitration_id=0x140 + i, is_extended_id=False, is_fd=True,
                            bitrate_switch=bool(i % 2), data=bytes((i * 7 + k) & 0xFF for k in range(ln)))
            sent.append(m)
            bus.send(m, timeout=5)
        echoes = _recv_ids(bus, len(sent), 20 * time_scale,
                           want=lambda m: 0x340 <= m.arbitration_id < 0x3FF)
        bus.send(can.Message(arbitration_id=0x1FF, is_extended_id=False))
    assert len(echoes) == len(sent), f"peer stderr: {peer.stderr[-2000:]}"
    for s, e in zip(sent, echoes):
        assert e.arbitration_id == s.arbitration_id + 0x200
        assert e.is_fd, "echo of an FD frame is not an FD frame"
        assert e.bitrate_switch == s.bitrate_switch
        assert bytes(e.data) == bytes(s.data)
        assert len(e.data) == len(s.data)
    assert len(echoes[-1].data) == 64


def test_fd_frame_not_delivered_to_classic_socket(vcan_fd_channel):
    """A socket without CAN_RAW_FD_FRAMES must not see FD frames; classic ones still arrive."""
    with _bus(vcan_fd_channel, fd=False) as classic, _bus(vcan_fd_channel, fd=True) as tx:
        tx.send(can.Message(arbitration_id=0x55, is_fd=True, is_extended_id=False, data=bytes(range(64))))
        tx.send(can.Message(arbitration_id=0x56, is_extended_id=False, data=b"\x01\x02"))
        got = _recv_ids(classic, 1, 10.0)
        extra = classic.recv(timeout=0.5)
    assert [m.arbitration_id for m in got] == [0x56], "FD frame reached a classic socket"
    assert extra is None, f"unexpected frame on the classic socket: {extra}"


def test_kernel_filters_keep_foreign_ids_out(vcan_channel):
    filters = [
        {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},       # exactly 0x123 (11-bit)
        {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},  # 29-bit 0x18FFxxxx
    ]
    with _bus(vcan_channel, can_filters=filters) as rx, _bus(vcan_channel) as tx:
        foreign = [(0x122, False), (0x124, False), (0x023, False), (0x523, False),
                   (0x123, True),          # same number but 29-bit: must not match filter 1
                   (0x18FE0001, True), (0x08FF0001, True)]
        for arb, ext in foreign:
            tx.send(can.Message(arbitration_id=arb, is_extended_id=ext, data=b"\xEE"))
        # Kernel filtering: nothing must even be queued on the receiving socket
        # (python-can's software filter would still let the socket become readable).
        readable, _, _ = select.select([rx.socket], [], [], 0.5)
        assert readable == [], f"foreign frame reached the socket: {rx.recv(0)}"
        wanted = [(0x123, False), (0x18FF1234, True)]
        for arb, ext in wanted:
            tx.send(can.Message(arbitration_id=arb, is_extended_id=ext, data=b"\x01"))
        got = _recv_ids(rx, len(wanted), 10.0)
        extra = rx.recv(timeout=0.5)
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == wanted
    assert extra is None, f"unexpected frame passed the filters: {extra}"


def _stamping_on(rx: can.BusABC, tx: can.BusABC, lag: float = 0.05, tries: int = 50) -> bool:
    """Wait (bounded) until the kernel stamps frames as they arrive. Linux turns receive
    timestamps on lazily once a socket asks for them (a deferred static key), and until then
    stamps a frame when recvmsg() reads it: a frame sent `lag` s before its read carries a stamp
    at least ~lag older than the read once stamping is on."""
    for _ in range(tries):
        tx.send(can.Message(arbitration_id=0x0F, is_extended_id=False))
        time.sleep(lag)
        t_read = time.time()
        got = _recv_ids(rx, 1, 5.0)
        if got and t_read - got[0].timestamp >= 0.5 * lag:
            return True
    return False


def test_receive_timestamps_are_kernel_timestamps(vcan_channel):
    gap = 0.3
    with _bus(vcan_channel) as rx, _bus(vcan_channel) as tx:
        # seen once in CI (a QEMU VM on a loaded host): the first frame stamped at its read, 0.3 s
        # after the burst that followed it, before the kernel had turned stamping on
        assert _stamping_on(rx, tx), "the kernel never stamped a frame on arrival"
        t_start = time.time()
        tx.send(can.Message(arbitration_id=0x10, is_extended_id=False))
        time.sleep(gap)
        for i in range(20):
            tx.send(can.Message(arbitration_id=0x11, is_extended_id=False, data=[i]))
        time.sleep(gap)
        t_before_recv = time.time()
        got = _recv_ids(rx, 21, 10.0)
        t_end = time.time()
    assert len(got) == 21
    ts = [m.timestamp for m in got]
    assert ts == sorted(ts), "receive timestamps not monotonic"
    # wall-clock (time.time()) domain, taken when the kernel queued the frame ...
    assert t_start - 0.01 <= ts[0] <= ts[-1] <= t_before_recv + 0.01 <= t_end + 0.01
    # ... not when python called recv(): the sleeps before recv() show up as gaps
    assert ts[1] - ts[0] >= gap * 0.9
    assert t_before_recv - ts[-1] >= gap * 0.9
    assert ts[-1] - ts[1] < gap, "a burst sent back-to-back was stamped far apart"


def test_error_frame_reception_does_not_break_normal_traffic(vcan_channel, can_process, time_scale):
    """With every error class enabled, normal traffic is unaffected and an error frame is
    delivered as such (and only to sockets that asked for error frames)."""
    n = 50
    CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING = 0x04, 0x04
    sender = can_process(BURST_SENDER, vcan_channel, n)
    with _bus(vcan_channel, ignore_rx_error_frames=False) as rx, \
            _bus(vcan_channel, ignore_rx_error_frames=True) as rx_plain, _bus(vcan_channel) as tx:
        # every error class enabled on rx (CAN_RAW_ERR_FILTER = CAN_ERR_MASK)
        SOL_CAN_RAW, CAN_RAW_ERR_FILTER = socket.SOL_CAN_BASE + socket.CAN_RAW, 2
        rx.socket.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 0x1FFFFFFF)
        mask, = struct.unpack("I", rx.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 4))
        assert mask == 0x1FFFFFFF
        sender.wait_line("READY", 20 * time_scale)
        sender.send("GO")
        sender.wait_line("SENT", 20 * time_scale)
        # a controller-problem error frame (as a driver would report it), then normal traffic
        tx.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                            data=bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0])))
        tx.send(can.Message(arbitration_id=0x322, is_extended_id=False, data=b"\x42"))
        got = _recv_ids(rx, n + 2, 20 * time_scale)
        got_plain = _recv_ids(rx_plain, n + 1, 20 * time_scale)
        assert rx_plain.recv(timeout=0.3) is None
    normal = [m for m in got if not m.is_error_frame]
    errors = [m for m in got if m.is_error_frame]
    assert [struct.unpack("<I", bytes(m.data))[0] for m in normal[:n]] == list(range(n))
    assert normal[n].arbitration_id == 0x322 and bytes(normal[n].data) == b"\x42"
    assert len(errors) == 1
    assert errors[0].arbitration_id & 0x1FFFFFFF == CAN_ERR_CRTL
    assert errors[0].data[1] == CAN_ERR_CRTL_RX_WARNING
    assert not any(m.is_error_frame for m in got_plain)
    assert [m.arbitration_id for m in got_plain] == [0x321] * n + [0x322]
