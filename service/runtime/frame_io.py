"""Frame I/O for the service loop: python-can's `recv`/`send`, with a fast path for `udp_multicast`.

    io = frame_io(bus, skip_ids, counters)   # after the bus is open
    io.recv(timeout) -> (arbitration_id, data, is_fd, timestamp, msg, is_extended_id) | None
    io.send(frame_id, data, is_fd)           # raises can.CanError / OSError like bus.send
    io.fast                                  # True on the udp_multicast fast path

Generic buses go through `bus.recv` / `bus.send` unchanged (`msg` is the can.Message).

udp_multicast (python-can's `UdpMulticastBus`, one msgpack datagram per frame): python-can spends
~8 us per received frame (select, recvmsg, msgpack, `can.Message(check=True)`) and ~8 us per sent
one, and the service receives each of its own frames back (multicast loop). The fast path works
on the bus's own socket with python-can's wire format:
- receive: non-blocking `recvmsg` first (drains what is queued without a poll per frame), a
  poll only when the socket is empty; the kernel timestamp (SO_TIMESTAMPNS) as python-can takes
  it; the arbitration id is read from the datagram's fixed msgpack prefix, and frames whose id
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

import select
import socket
import struct

import can

_SO_TIMESTAMPNS = 35
_TS = struct.Struct("@ll")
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


class GenericIO:
    """python-can's own recv/send."""

    fast = False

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


class UdpMulticastIO:
    """The udp_multicast fast path (see the module docstring)."""

    fast = True

    def __init__(self, bus: can.BusABC, skip_ids: set[int], counters: dict[str, int],
                 want_msg: bool = False, kernel_filter: bool = False) -> None:
        import msgpack

        from can.interfaces.udp_multicast.utils import pack_message

        mc = bus._multicast  # python-can's GeneralPurposeUdpMulticastBus
        self.bus = bus
        self.sock: socket.socket = mc._socket
        self.sock.setblocking(False)
        self._dest = mc._send_destination
        self._fd_ok = bus.protocol is can.CanProtocol.CAN_FD
        self._anc = socket.CMSG_SPACE(_TS.size) if mc.timestamp_nanosecond else 0
        self._poll = select.poll()
        self._poll.register(self.sock.fileno(), select.POLLIN)
        self._poll_out = select.poll()
        self._poll_out.register(self.sock.fileno(), select.POLLOUT)
        self.skip = frozenset(skip_ids)
        self.counters = counters
        counters.setdefault("undecodable", 0)
        self.want_msg = want_msg
        self._unpack = msgpack.unpackb
        self._pack_message = pack_message
        self._templates: dict[tuple[int, int, bool], tuple[bytes, bytes]] = {}
        # a recorder wants every frame: no kernel filter then
        self.kernel_filter = bool(kernel_filter and not want_msg and self.skip
                                  and attach_id_filter(self.sock, set(self.skip)))

    # ---- receive -----------------------------------------------------------------------------
    def recv(self, timeout: float) -> Received | None:
        sock, anc, skip = self.sock, self._anc, self.skip
        waited = False
        while True:
            try:
                raw, ancdata, _flags, _addr = sock.recvmsg(4096, anc)
            except BlockingIOError:
                if waited or not self._poll.poll(timeout * 1000.0):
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
                    self.counters["ignored"] += 1
                    continue
            if ancdata:
                level, kind, cdata = ancdata[0]
                sec, nsec = _TS.unpack(cdata) if kind == _SO_TIMESTAMPNS and len(cdata) >= _TS.size else (0, 0)
                ts = sec + nsec * 1.0e-9
            else:
                import time

                ts = time.time()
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

    def packed(self, frame_id: int, data: bytes, is_fd: bool) -> bytes:
        pre, post = self.template(frame_id, len(data), is_fd)
        return pre + data + post

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        if is_fd and not self._fd_ok:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        pre, post = self._templates.get((frame_id, len(data), is_fd)) or self.template(frame_id, len(data), is_fd)
        payload = pre + data + post
        try:
            self.sock.sendto(payload, self._dest)
        except BlockingIOError:
            # as python-can's send(timeout=0.001): wait up to 1 ms for buffer space, once
            if not self._poll_out.poll(1.0):
                raise can.CanTimeoutError() from None
            self.sock.sendto(payload, self._dest)


def frame_io(bus: can.BusABC, skip_ids: set[int], counters: dict[str, int], want_msg: bool = False,
             kernel_filter: bool = False):
    """The fastest I/O this bus supports (see the module docstring)."""
    if type(bus).__name__ == "UdpMulticastBus" and getattr(bus, "_multicast", None) is not None:
        try:
            return UdpMulticastIO(bus, skip_ids, counters, want_msg, kernel_filter)
        except (AttributeError, ImportError, OSError):  # another python-can layout: stay generic
            pass
    return GenericIO(bus)
