"""Frame I/O on a python-can bus: python-can's `recv`/`send`, with fast paths for `socketcan`
and `udp_multicast`. The service loop and the sim ECU both use it (it lives here, with the
codec, below both).

    io = frame_io(bus, skip_ids, counters)   # after the bus is open (python-can opened it)
    io.recv(timeout) -> (arbitration_id, data, is_fd, timestamp, msg, is_extended_id) | None
    io.send(frame_id, data, is_fd)           # raises can.CanError / OSError like bus.send
    io.fast, io.transport                    # True / "socketcan" | "udp_multicast" on a fast path

Generic buses go through `bus.recv` / `bus.send` unchanged (`msg` is the can.Message).

A fast path (`FastIO`, registered by its python-can interface name in `FAST_PATHS`) works on
the socket of the bus python-can opened and configured (its config conventions stay): a
non-blocking receive first (drains what is queued without a wait per frame), a wait only when
the socket is empty (select(2), to the microsecond: poll(2) rounds up to whole milliseconds);
the kernel receive timestamp (SO_TIMESTAMPNS) as python-can takes it; the kernel's drop count
of the socket (SO_RXQ_OVFL, cumulative, carried on each datagram received after a drop)
added to `counters["rx_overflows"]` -- frames the kernel dropped because the receive queue was
full, which no user-space counter could otherwise see (not on udp_multicast
with its BPF filter: UDP counts the datagrams a socket filter drops in the same count, which
would then be the service's own outputs; `drop_counting` says whether it is on); frames whose id is in
`skip_ids` (the service's own outputs and other ignored ids) counted in `counters["ignored"]`
without decoding; a can.Message built only when asked (`want_msg`, the recorder) and for remote
and error frames (the bus guard counts and drops them, as on any bus).

socketcan (python-can's `SocketcanBus`, `bus.socket` an AF_CAN/CAN_RAW socket): python-can spends
~10 us per frame each way (select, recvmsg, dissect, `can.Message`; build_can_frame, select,
send). The fast path:
- receive: `recvmsg(CANFD_MTU, anc, MSG_DONTWAIT)`, the frame read with one struct unpack of
  `struct can(fd)_frame` (FD by length, as python-can); CAN_RAW_FD_FRAMES is set when the bus is
  FD (python-can sets it too), CAN_RAW_RECV_OWN_MSGS is off (the service never needs its own
  frames back), error frames keep coming (CAN_RAW_ERR_FILTER as python-can set it) and go to the
  guard as can.Messages built by python-can's own `dissect_can_frame` rules;
- kernel filters: the bus's own `can_filters` (the service installs its accept list through
  python-can) stay; a bus opened without filters gets, with `kernel_filter=True`, one joined
  filter set (CAN_RAW_JOIN_FILTERS) of inverted entries that drops the `skip_ids` in the kernel;
  a bus whose filters python-can could only apply in software stays on the generic path;
- send: `struct can(fd)_frame` from a template per (id, length, fd), byte for byte what
  python-can's `build_can_frame` makes (tested); `send(frame, MSG_DONTWAIT)`; a full socket
  buffer waits up to 1 ms once (python-can's send(timeout=0.001)); ENOBUFS (the tx queue is
  full) and ENETDOWN are raised as OSError for the guard, as python-can raises them.

udp_multicast (python-can's `UdpMulticastBus`, one msgpack datagram per frame): python-can spends
~8 us per received frame (select, recvmsg, msgpack, `can.Message(check=True)`) and ~8 us per sent
one, and the service receives each of its own frames back (multicast loop). The fast path works
on the bus's own socket with python-can's wire format:
- receive: the arbitration id is read from the datagram's fixed msgpack prefix, and frames whose id
  is in `skip_ids` (the service's own outputs and other ignored ids) are counted in
  `counters["ignored"]` without unpacking; the rest are unpacked with msgpack into
  (id, data, is_fd, timestamp); a can.Message is built only when asked (`want_msg`, the recorder)
  and for remote and error frames (the bus guard counts and drops them).
  As python-can does, FD frames are dropped on a bus opened without fd.
- send: the datagram is a precomputed msgpack prefix + data + suffix per (id, length, fd),
  byte for byte what python-can's `pack_message` makes for that frame (tested).
A datagram that is not a python-can frame is counted in `counters["undecodable"]` (python-can
would raise from recv and end the loop).

Kernel filter (`kernel_filter=True`, the service without a recorder): a classic BPF socket filter
on the same socket drops the datagrams whose arbitration id is in `skip_ids` before they are
queued -- no wake-up, no `recvmsg`, no receive-buffer space for the service's own ~2 outputs per
sample, as SocketCAN's `can_filters` do; `ignored` then counts only what still reaches user
space. `attach_id_filter(sock, ids, keep=...)` is the same filter for any python-can
udp_multicast socket (the service bench's feeder keeps only the replies). Datagrams that are not
in python-can's layout always pass (keep=False) so that user space still counts them.
"""

from __future__ import annotations

import abc
import errno
import select
import socket
import struct
import time
from typing import Any, ClassVar

import can

_SO_TIMESTAMPNS = 35
_SO_RXQ_OVFL = 40  # asm-generic/socket.h; Python's socket module has no constant
_TS = struct.Struct("@ll")
_OVFL = struct.Struct("@I")
_ANC_SIZE = socket.CMSG_SPACE(_TS.size) + socket.CMSG_SPACE(_OVFL.size)
# pack_message() writes an 11-entry map, "timestamp" first (a float), "arbitration_id" second
_PREFIX = b"\x8b\xa9timestamp\xcb"
_AID = b"\xaearbitration_id"
_AID_AT = len(_PREFIX) + 8
_ID_AT = _AID_AT + len(_AID)
_CLASSIC_TAIL = b"\xa5is_fd\xc2\xaebitrate_switch"

Received = tuple  # (arbitration_id, data, is_fd, timestamp, msg | None, is_extended_id)

# classic BPF (linux/filter.h); a UDP socket filter sees the datagram from its UDP header on
_SO_ATTACH_FILTER = 26
_UDP_HDR = 8
_BPF_LD_W_ABS, _BPF_LD_H_ABS, _BPF_LD_B_ABS = 0x20, 0x28, 0x30
_BPF_JEQ_K, _BPF_JGE_K, _BPF_JA, _BPF_RET_K = 0x15, 0x35, 0x05, 0x06
_INSN = struct.Struct("HBBI")


def _id_filter_program(ids: set[int], keep: bool) -> list[tuple[int, int, int, int]]:
    """A BPF program over python-can's datagram: an id in `ids` -> accepted (keep) / dropped;
    any other id -> the opposite; not python-can's layout -> dropped (keep) / accepted.
    Ids are read as msgpack writes them: fixint, uint8 (0xCC) or uint16 (0xCD)."""
    fix = [i for i in sorted(ids) if i < 0x80]
    u8 = [i for i in sorted(ids) if 0x80 <= i < 0x100]
    u16 = [i for i in sorted(ids) if 0x100 <= i < 0x10000]  # 29-bit ids are never filtered
    hit, miss, alien = ("acc", "drop", "drop") if keep else ("drop", "acc", "acc")
    at = _UDP_HDR
    # (code, jump-if-true label, jump-if-false label, k); a 1-tuple is a label; None = next
    prog: list[tuple] = [
        (_BPF_LD_W_ABS, None, None, at), (_BPF_JEQ_K, None, alien, int.from_bytes(_PREFIX[:4], "big")),
        (_BPF_LD_W_ABS, None, None, at + _AID_AT), (_BPF_JEQ_K, None, alien, int.from_bytes(_AID[:4], "big")),
        (_BPF_LD_B_ABS, None, None, at + _ID_AT),
        (_BPF_JEQ_K, "u16", None, 0xCD), (_BPF_JEQ_K, "u8", None, 0xCC), (_BPF_JGE_K, miss, None, 0x80)]
    prog += [(_BPF_JEQ_K, hit, None, i) for i in fix] + [(_BPF_JA, miss, None, 0)]
    prog += [("u8",), (_BPF_LD_B_ABS, None, None, at + _ID_AT + 1)]
    prog += [(_BPF_JEQ_K, hit, None, i) for i in u8] + [(_BPF_JA, miss, None, 0)]
    prog += [("u16",), (_BPF_LD_H_ABS, None, None, at + _ID_AT + 1)]
    prog += [(_BPF_JEQ_K, hit, None, i) for i in u16] + [(_BPF_JA, miss, None, 0)]
    prog += [("drop",), (_BPF_RET_K, None, None, 0), ("acc",), (_BPF_RET_K, None, None, 0xFFFFFFFF)]
    pos: dict[str, int] = {}
    n = 0
    for ins in prog:
        if len(ins) == 1:
            pos[ins[0]] = n
        else:
            n += 1
    out: list[tuple[int, int, int, int]] = []
    for ins in prog:
        if len(ins) == 1:
            continue
        code, jt, jf, k = ins
        here = len(out) + 1  # jumps are relative to the next instruction
        if code == _BPF_JA:
            out.append((code, 0, 0, pos[jt] - here))
            continue
        jt = pos[jt] - here if jt is not None else 0
        jf = pos[jf] - here if jf is not None else 0
        if not (0 <= jt <= 255 and 0 <= jf <= 255):
            raise ValueError("too many ids for a BPF conditional jump")
        out.append((code, jt, jf, k))
    return out


def attach_id_filter(sock: socket.socket, ids: set[int], keep: bool = False) -> bool:
    """Attach the kernel filter described in the module docstring to a python-can udp_multicast
    (IPv4) socket: drop frames with these ids (keep=False) or keep only them (keep=True).
    False where it cannot be attached (not Linux / IPv4, a refused program): nothing changes."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux") or sock.family != socket.AF_INET:
        return False
    try:
        prog = _id_filter_program(set(ids), keep)
    except ValueError:
        return False
    buf = ctypes.create_string_buffer(b"".join(_INSN.pack(*i) for i in prog))
    fprog = struct.pack("@HP", len(prog), ctypes.addressof(buf))
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)  # the kernel copies the program
    except OSError:
        return False
    return True


_FD_SETSIZE = 1024  # select(2) takes descriptors below it


class GenericIO:
    """python-can's own recv/send."""

    fast = False
    transport = "python-can"

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._recv = bus.recv
        self._send = bus.send

    def recv(self, timeout: float) -> Received | None:
        m = self._recv(timeout)
        if m is None:
            return None
        return (m.arbitration_id, m.data, m.is_fd, m.timestamp, m, m.is_extended_id)

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        self._send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                               is_fd=is_fd, bitrate_switch=is_fd), timeout=0.001)


FAST_PATHS: dict[str, type["FastIO"]] = {}


def register_fast_path(name: str):
    """Class decorator: a FastIO for the python-can interface `name`."""
    def deco(cls: type[FastIO]) -> type[FastIO]:
        cls.transport = name
        FAST_PATHS[name] = cls
        return cls
    return deco


class FastIO(abc.ABC):
    """What the fast paths share (see the module docstring): the bus's socket, non-blocking
    receives with a wait only when it is empty, the ancillary data (SO_TIMESTAMPNS, SO_RXQ_OVFL),
    the counters."""

    fast = True
    transport: ClassVar[str] = ""

    def __init__(self, bus: can.BusABC, sock: socket.socket, skip_ids: set[int], counters: dict[str, int],
                 want_msg: bool) -> None:
        self.bus = bus
        self.sock = sock
        self.skip = frozenset(skip_ids)
        self.counters = counters
        counters.setdefault("ignored", 0)
        counters.setdefault("rx_overflows", 0)
        self.want_msg = want_msg
        self._poll = select.poll()
        self._poll.register(sock.fileno(), select.POLLIN)
        self._rlist = [sock] if sock.fileno() < _FD_SETSIZE else []
        self._poll_out = select.poll()
        self._poll_out.register(sock.fileno(), select.POLLOUT)
        # the kernel's drop count rides on every datagram received after a drop (cumulative)
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
            self.drop_counting = True
        except OSError:
            self.drop_counting = False
        self._drops = 0

    @staticmethod
    @abc.abstractmethod
    def accepts(bus: can.BusABC) -> bool:
        """True when `bus` is this fast path's python-can interface."""

    @abc.abstractmethod
    def recv(self, timeout: float) -> Received | None: ...

    @abc.abstractmethod
    def template(self, frame_id: int, length: int, is_fd: bool) -> tuple[bytes, bytes]:
        """The bytes before and after a frame's payload on this socket (built once per id,
        length and FD flag, kept in ``self._templates``)."""

    def packed(self, frame_id: int, data: bytes, is_fd: bool) -> bytes:
        pre, post = self.template(frame_id, len(data), is_fd)
        return pre + data + post

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        if is_fd and not self._fd_ok:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        pre, post = self._templates.get((frame_id, len(data), is_fd)) or self.template(frame_id, len(data), is_fd)
        self._send_raw(pre + data + post, self._sock_send)

    def _wait(self, timeout: float) -> bool:
        # poll(2) counts whole milliseconds (Python rounds a 100 us wait up to ~1.1 ms): a sender
        # paced at 10 kHz (the sim ECU waits for its next sample's time here) needs select(2)'s
        # microseconds; poll only for a descriptor select cannot take
        if self._rlist:
            return bool(select.select(self._rlist, (), (), timeout)[0])
        return bool(self._poll.poll(timeout * 1000.0))

    def _ancillary(self, ancdata: list) -> float:
        """The kernel receive timestamp (s); a new kernel drop count is added to rx_overflows."""
        ts = 0.0
        for _level, kind, cdata in ancdata:
            if kind == _SO_TIMESTAMPNS and len(cdata) >= _TS.size:
                sec, nsec = _TS.unpack_from(cdata)
                ts = sec + nsec * 1.0e-9
            elif kind == _SO_RXQ_OVFL and len(cdata) >= _OVFL.size:
                drops = _OVFL.unpack_from(cdata)[0]
                if drops != self._drops:
                    self.counters["rx_overflows"] += (drops - self._drops) & 0xFFFFFFFF
                    self._drops = drops
        return ts or time.time()

    def _send_raw(self, payload: bytes, send: Any) -> None:
        try:
            send(payload)
        except BlockingIOError:
            # as python-can's send(timeout=0.001): wait up to 1 ms for buffer space, once
            if not self._poll_out.poll(1.0):
                raise can.CanTimeoutError() from None
            send(payload)


# ---- socketcan -------------------------------------------------------------------------------
# linux/can.h, linux/can/raw.h
_CAN_EFF_FLAG, _CAN_RTR_FLAG, _CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_CAN_EFF_MASK, _CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF
_CAN_INV_FILTER = 0x20000000
_SOL_CAN_RAW = 101
_CAN_RAW_FILTER, _CAN_RAW_RECV_OWN_MSGS, _CAN_RAW_FD_FRAMES, _CAN_RAW_JOIN_FILTERS = 1, 4, 5, 6
_CAN_MTU, _CANFD_MTU = 16, 72
_CANFD_BRS, _CANFD_FDF = 0x01, 0x04
_CAN_HDR = struct.Struct("=IBB2x")  # can_id, len, flags (FD), __res0, __res1 / len8_dlc
_MSG_DONTWAIT = socket.MSG_DONTWAIT


@register_fast_path("socketcan")
class SocketcanIO(FastIO):
    """The SocketCAN fast path (see the module docstring)."""

    @staticmethod
    def accepts(bus: can.BusABC) -> bool:
        return type(bus).__name__ == "SocketcanBus" and isinstance(getattr(bus, "socket", None), socket.socket)

    def __init__(self, bus: can.BusABC, skip_ids: set[int], counters: dict[str, int],
                 want_msg: bool = False, kernel_filter: bool = False) -> None:
        from can.interfaces.socketcan.socketcan import build_can_frame

        sock: socket.socket = bus.socket
        if sock.family != socket.AF_CAN or sock.proto != socket.CAN_RAW or not bus.channel:
            raise OSError(errno.EINVAL, "not a CAN_RAW socket bound to one interface")
        if bus.filters and not getattr(bus, "_is_filtered", False):
            # python-can filters in software: its recv would apply them, this path would not
            raise OSError(errno.EINVAL, "software-filtered bus")
        super().__init__(bus, sock, skip_ids, counters, want_msg)
        self._fd_ok = bus.protocol is can.CanProtocol.CAN_FD
        if self._fd_ok:
            sock.setsockopt(_SOL_CAN_RAW, _CAN_RAW_FD_FRAMES, 1)
        sock.setsockopt(_SOL_CAN_RAW, _CAN_RAW_RECV_OWN_MSGS, 0)
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)  # python-can sets it too
        self._build = build_can_frame
        self._templates: dict[tuple[int, int, bool], tuple[bytes, bytes]] = {}
        self.kernel_filter = False
        if kernel_filter and not want_msg and self.skip and not bus.filters:
            self.kernel_filter = self._drop_ids_in_kernel(self.skip)
        self._sock_send = lambda payload: sock.send(payload, _MSG_DONTWAIT)  # noqa: E731

    def _drop_ids_in_kernel(self, ids: frozenset[int]) -> bool:
        """One joined set of inverted filters: a standard data frame passes only if its id is none
        of `ids` (extended and remote frames with those low bits still pass: the loop and the
        guard count them)."""
        mask = _CAN_EFF_FLAG | _CAN_RTR_FLAG | _CAN_SFF_MASK
        flt = b"".join(struct.pack("=II", i | _CAN_INV_FILTER, mask) for i in sorted(ids) if i <= _CAN_SFF_MASK)
        try:
            self.sock.setsockopt(_SOL_CAN_RAW, _CAN_RAW_JOIN_FILTERS, 1)
            self.sock.setsockopt(_SOL_CAN_RAW, _CAN_RAW_FILTER, flt)
        except OSError:
            return False
        return True

    # ---- receive -----------------------------------------------------------------------------
    def recv(self, timeout: float) -> Received | None:
        sock, skip, hdr = self.sock, self.skip, _CAN_HDR.unpack_from
        waited = False
        while True:
            try:
                cf, ancdata, flags, _addr = sock.recvmsg(_CANFD_MTU, _ANC_SIZE, _MSG_DONTWAIT)
            except BlockingIOError:
                if waited or not self._wait(timeout):
                    return None
                waited = True
                continue
            can_id, length, _fdflags = hdr(cf)
            is_fd = len(cf) == _CANFD_MTU
            if can_id & (_CAN_ERR_FLAG | _CAN_RTR_FLAG) or self.want_msg:
                ts = self._ancillary(ancdata)
                msg = self._message(cf, ts, flags)
                return (msg.arbitration_id, msg.data, is_fd, ts, msg, msg.is_extended_id)
            if can_id & _CAN_EFF_FLAG:
                ts = self._ancillary(ancdata)
                return (can_id & _CAN_EFF_MASK, cf[8:8 + length], is_fd, ts, None, True)
            if can_id in skip:
                if ancdata:
                    self._ancillary(ancdata)
                self.counters["ignored"] += 1
                continue
            return (can_id, cf[8:8 + length], is_fd, self._ancillary(ancdata), None, False)

    def _message(self, cf: bytes, ts: float, flags: int) -> can.Message:
        """The can.Message python-can's capture_message makes of this frame."""
        from can.interfaces.socketcan.socketcan import dissect_can_frame

        can_id, dlc, fdflags, data = dissect_can_frame(cf)
        ext = bool(can_id & _CAN_EFF_FLAG)
        return can.Message(timestamp=ts, channel=self.bus.channel,
                           arbitration_id=can_id & (_CAN_EFF_MASK if ext else _CAN_SFF_MASK),
                           is_extended_id=ext, is_remote_frame=bool(can_id & _CAN_RTR_FLAG),
                           is_error_frame=bool(can_id & _CAN_ERR_FLAG), is_fd=len(cf) == _CANFD_MTU,
                           is_rx=not bool(flags & socket.MSG_DONTROUTE), bitrate_switch=bool(fdflags & _CANFD_BRS),
                           error_state_indicator=bool(fdflags & 0x02), dlc=dlc, data=data)

    # ---- send --------------------------------------------------------------------------------
    def template(self, frame_id: int, length: int, is_fd: bool) -> tuple[bytes, bytes]:
        """(header, padding) around the data bytes of build_can_frame() for this frame."""
        key = (frame_id, length, is_fd)
        t = self._templates.get(key)
        if t is None:
            packed = self._build(can.Message(arbitration_id=frame_id, data=bytes(length), is_extended_id=False,
                                             is_fd=is_fd, bitrate_switch=is_fd))
            t = self._templates[key] = (packed[:8], packed[8 + length:])
        return t


# ---- udp_multicast ---------------------------------------------------------------------------
@register_fast_path("udp_multicast")
class UdpMulticastIO(FastIO):
    """The udp_multicast fast path (see the module docstring)."""

    @staticmethod
    def accepts(bus: can.BusABC) -> bool:
        return type(bus).__name__ == "UdpMulticastBus" and getattr(bus, "_multicast", None) is not None

    def __init__(self, bus: can.BusABC, skip_ids: set[int], counters: dict[str, int],
                 want_msg: bool = False, kernel_filter: bool = False) -> None:
        import msgpack

        from can.interfaces.udp_multicast.utils import pack_message

        mc = bus._multicast  # python-can's GeneralPurposeUdpMulticastBus
        super().__init__(bus, mc._socket, skip_ids, counters, want_msg)
        self.sock.setblocking(False)
        self._dest = mc._send_destination
        self._fd_ok = bus.protocol is can.CanProtocol.CAN_FD
        self._anc = _ANC_SIZE if mc.timestamp_nanosecond else socket.CMSG_SPACE(_OVFL.size)
        counters.setdefault("undecodable", 0)
        self._unpack = msgpack.unpackb
        self._pack_message = pack_message
        self._templates: dict[tuple[int, int, bool], tuple[bytes, bytes]] = {}
        # a recorder wants every frame: no kernel filter then
        self.kernel_filter = bool(kernel_filter and not want_msg and self.skip
                                  and attach_id_filter(self.sock, set(self.skip)))
        if self.kernel_filter and self.drop_counting:
            # UDP counts what a socket filter drops in the same sk_drops as a full queue: the
            # count would be the service's own outputs, not lost frames
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 0)
            self.drop_counting = False
        sock, dest = self.sock, self._dest
        self._sock_send = lambda payload: sock.sendto(payload, dest)  # noqa: E731

    # ---- receive -----------------------------------------------------------------------------
    def recv(self, timeout: float) -> Received | None:
        sock, anc, skip = self.sock, self._anc, self.skip
        waited = False
        while True:
            try:
                raw, ancdata, _flags, _addr = sock.recvmsg(4096, anc)
            except BlockingIOError:
                if waited or not self._wait(timeout):
                    return None
                waited = True
                continue
            # the id from the fixed prefix: own / ignored frames cost no unpacking
            if raw.startswith(_PREFIX) and raw.startswith(_AID, _AID_AT):
                b = raw[_ID_AT]
                if b < 0x80:
                    fid = b
                elif b == 0xCD:
                    fid = (raw[_ID_AT + 1] << 8) | raw[_ID_AT + 2]
                elif b == 0xCC:
                    fid = raw[_ID_AT + 1]
                else:
                    fid = -1
                if fid in skip and not self.want_msg and (self._fd_ok or _CLASSIC_TAIL in raw):
                    if len(ancdata) > 1:
                        self._ancillary(ancdata)  # a drop count rides along
                    self.counters["ignored"] += 1
                    continue
            ts = self._ancillary(ancdata)
            try:
                d = self._unpack(raw, raw=False)
                fid, data, is_fd = d["arbitration_id"], d["data"], d["is_fd"]
            except Exception:
                self.counters["undecodable"] += 1
                continue
            if is_fd and not self._fd_ok:
                continue  # as python-can: FD frames are dropped on a classic bus
            msg = None
            # remote and error frames go up as python-can messages, so that the bus guard counts
            # and drops them as on any other bus (they carry no sample, whatever their id)
            if self.want_msg or d.get("is_remote_frame") or d.get("is_error_frame"):
                d["timestamp"] = ts
                try:
                    msg = can.Message(check=True, **d)
                except Exception:
                    self.counters["undecodable"] += 1
                    continue
            return (fid, data, is_fd, ts, msg, d.get("is_extended_id", False))

    # ---- send --------------------------------------------------------------------------------
    def template(self, frame_id: int, length: int, is_fd: bool) -> tuple[bytes, bytes]:
        """(prefix, suffix) around the data bytes of pack_message() for this frame."""
        key = (frame_id, length, is_fd)
        t = self._templates.get(key)
        if t is None:
            probe = bytes(length)
            packed = self._pack_message(can.Message(arbitration_id=frame_id, data=probe, is_extended_id=False,
                                                    is_fd=is_fd, bitrate_switch=is_fd))
            marker = b"\xa4data" + (b"\xc4" + bytes([length]) if length < 256 else b"")
            at = packed.index(marker) + len(marker)
            t = self._templates[key] = (packed[:at], packed[at + length:])
        return t


def frame_io(bus: can.BusABC, skip_ids: set[int], counters: dict[str, int], want_msg: bool = False,
             kernel_filter: bool = False):
    """The fastest I/O this bus supports (see the module docstring)."""
    for cls in FAST_PATHS.values():
        if cls.accepts(bus):
            try:
                return cls(bus, skip_ids, counters, want_msg, kernel_filter)
            except (AttributeError, ImportError, OSError):  # another python-can layout: stay generic
                break
    return GenericIO(bus)
