"""fluxtrack frame codec: the DBC (via cantools) + compiled fast paths + AUTOSAR E2E P01.

    codec = Codec.load(drive_id=0)            # dbc/fluxtrack.dbc + dbc/fluxtrack_fd.dbc
    Codec.load(drive_id=0, counter_modulo=16) # the nibble16 option: E2E counter 0..15 (default: P01 0..14)
    codec.db                                  # the cantools Database (the reference)
    codec.drive_id, codec.names               # 0..15; message names
    codec.frame_id("DRIVE_SAMPLE")            # wire id for this drive (DBC id + drive_id)
    codec.message_name(0x100)                 # "DRIVE_SAMPLE" (this drive's ids only) or None
    codec.locate(0x103)                       # ("DRIVE_SAMPLE", 3): any drive, or None
    codec.is_fd(name), codec.cycle_time_s(name), codec.per_sample(name)
    codec.signal_names(name), codec.row_names(name), codec.data_id(name)

    enc = codec.encoder("DRIVE_SAMPLE")       # one per sender: holds the E2E counter
    enc.signal_names                          # ('I_A', 'I_B', 'U_ALPHA', 'U_BETA'): the DBC order
    data = enc.encode(i_a, i_b, u_alpha, u_beta)   # SI values -> bytes, E2E applied, counter +1
    enc.saturated                             # values clipped to the signal range so far (never wrapped)
    enc.encode_dict({"MODE": "sensorless"})  # by name, value-table names allowed; missing = 0
    fd = codec.encoder("DRIVE_SAMPLE_FD")
    fd.encode_batch(seq0, rows)               # rows: 1..7 tuples in fd.row_names order
    par = codec.encoder("EST_PARAMS")         # multiplexed: encode() sends the next page in turn,
    par.encode_frames(r_s, l_s, J, tau_L, lam, nis, v_dt)   # or all pages (one frame each)

    rx = codec.receiver()                     # per-message counter supervision state
    rx.decode_source                          # the generated Python of rx.decode (a DecodeFn)
    r = rx.decode(frame_id, data, is_fd=False)     # Decoded or Rejection, never raises on bytes
    if r.ok:   # Decoded: .name .values (signal_names order, SI) .counter .lost .status .rows
        ...    # .status: E2EStatus.OK / OK_SOME_LOST (lost > 0) / INITIAL; batches: .rows
    else:      # Rejection: .kind (RejectKind) .frame_id .name .detail (one line)
        ...
    res = rx.decode_batch(frame_ids, data)    # many frames at once (numba), same semantics and state:
    values, kind, counter, lost = res         # values[N, K] (NaN unused), kind[N] int8 (dbc/batch.py codes),
    res.ok                                    # counter[N], lost[N]; kind 3 = NOT_BATCHED (EST_PARAMS: use decode)
    rx.stats()                                # ReceiverStats: per RejectKind, lost, resyncs
    rx.resync(name=None)                      # forget counters (e.g. after a timeout)

Fast path: every message whose signals are little-endian integers and which is not multiplexed
gets encode and receive functions generated from its cantools layout (dbc/layout.py) and
`exec`ed at load time: straight-line shifts/masks (small fields through lookup tables) or one
precompiled `struct`, the C E2E check, the counter check inline. That is every fluxtrack
message except the multiplexed EST_PARAMS, which goes through cantools behind the same API (as
would a DBC message with big-endian or float signals). Values with a value table come back as
numbers.

Wire ids: drive d sends/receives every message at DBC id + d (base ids are multiples of 0x10).
E2E data id = the wire id (or E2EDataID + d when the DBC sets that attribute).

E2E counter: +1 per frame and encoder, all 16 values, wrapping 15 -> 0 (the contract;
`counter_modulo=16`, the default). `counter_modulo=15` serves strict AUTOSAR P01 peers: the
counter runs 0..14 (what `e2e_p01_protect(increment_counter=True)` produces) and a received 15
is WRONG_SEQUENCE. Sender and receiver must agree; the CRC is the same in both modes.

Receiver checks, in order: known id (else UNKNOWN_ID, or FOREIGN_DRIVE for another drive's
fluxtrack id), FD flag (NOT_FD / NOT_CLASSIC), length (BAD_LENGTH), CRC (BAD_CRC; a payload sent
under another id or drive lands here too: masquerade), content (DECODE_ERROR: N_SAMPLES outside
1..rows, a bad mux page), then the counter (REPEATED, WRONG_SEQUENCE; see dbc/e2e.py). A rejected
frame never changes the counter state except as described for WRONG_SEQUENCE resync.

Encoding: values in SI, in `signal_names` order; out-of-range values (incl. +-inf) are clipped to
the DBC range and counted in `enc.saturated`; NaN raises ValueError; a wrong number of values
raises TypeError. `bytes` are returned. Counters are per encoder: one encoder per sender.
"""

from __future__ import annotations

import functools
import linecache
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple, Protocol

import cantools
import cantools.database.can as can_db
import numpy as np
from e2e.crc import calculate_crc8
from e2e.p01 import e2e_p01_check, e2e_p01_protect

from fluxtrack.core.errors import CodecError
from fluxtrack.dbc import DBC_DIR
from fluxtrack.dbc.e2e import (AUTOSAR_COUNTER_MODULO, COUNTER_MODULI, COUNTER_MODULO, DEFAULT_MAX_DELTA,
                               DEFAULT_RESYNC_FRAMES, E2E_KINDS, CounterSupervisor, E2EStatus, RejectKind,
                               _data_id_state, protect_next)
from fluxtrack.dbc.e2e import check as check_crc
from fluxtrack.dbc.layout import (COUNT_SIGNAL, E2E_SIGNALS, LayoutError, MessageLayout, decode_source,
                                  encode_source, layout_of)

__all__ = ["Codec", "Encoder", "Receiver", "DecodeFn", "Decoded", "BatchDecoded", "Rejection", "RejectKind", "E2EStatus",
           "ReceiverStats", "CodecError", "DEFAULT_PATHS", "N_DRIVES", "DRIVE_ID_MASK"]

DEFAULT_PATHS: tuple[Path, ...] = (DBC_DIR / "fluxtrack.dbc", DBC_DIR / "fluxtrack_fd.dbc")
N_DRIVES = 16
DRIVE_ID_MASK = 0xF
MAX_STANDARD_ID = 0x7FF


class Decoded(tuple):
    """An accepted frame: (name, values, counter, lost, status, rows) with attribute access."""

    __slots__ = ()
    ok = True

    name = property(lambda self: self[0], doc="message name")
    values = property(lambda self: self[1], doc="signal values in signal_names order, SI (None: not on this mux page)")
    counter = property(lambda self: self[2], doc="E2E counter of the frame (None if unprotected)")
    lost = property(lambda self: self[3], doc="frames of this message lost before this one (counter gap)")
    status = property(lambda self: self[4], doc="E2EStatus")
    rows = property(lambda self: self[5], doc="batch messages: the valid rows (row_names order); else None")

    def __repr__(self) -> str:
        return (f"Decoded(name={self[0]!r}, values={self[1]!r}, counter={self[2]!r}, lost={self[3]!r}, "
                f"status={self[4]}, rows={self[5]!r})")


# Bypass the tuple subclass' Python-level construction on the hot path.
_new_decoded = functools.partial(tuple.__new__, Decoded)


class BatchDecoded(NamedTuple):
    """Result of `Receiver.decode_batch` (unpacks as values, kind, counter, lost)."""

    values: np.ndarray  # [N, K] float64, signal_names order of each frame's message, NaN unused
    kind: np.ndarray  # [N] int8: 0 OK, 1 OK_SOME_LOST, 2 INITIAL, 3 NOT_BATCHED, < 0 rejected
    counter: np.ndarray  # [N] int8, -1 when the frame was rejected before the counter was read
    lost: np.ndarray  # [N] int32, frames lost before this one (OK_SOME_LOST)

    @property
    def ok(self) -> np.ndarray:
        """[N] bool: accepted frames (OK, OK_SOME_LOST, INITIAL)."""
        return (self.kind >= 0) & (self.kind <= 2)


@dataclass(frozen=True, slots=True)
class Rejection:
    """A rejected frame; `detail` is a one-line explanation."""

    kind: RejectKind
    frame_id: int
    name: str | None
    detail: str
    ok = False  # class attribute (not a field): Decoded.ok is True


@dataclass(frozen=True)
class ReceiverStats:
    """Counts of a receiver: rejections per kind, frames lost (counter gaps), resyncs."""

    rejected: dict[RejectKind, int] = field(default_factory=dict)
    lost: int = 0
    resyncs: int = 0

    @property
    def e2e_errors(self) -> int:
        """Rejections by E2E and framing checks (what EST_STATUS.E2E_ERRORS reports)."""
        return sum(n for k, n in self.rejected.items() if k in E2E_KINDS)

    def as_dict(self) -> dict[str, int]:
        d = {k.value: self.rejected.get(k, 0) for k in RejectKind}
        d.update(lost=self.lost, resyncs=self.resyncs, e2e_errors=self.e2e_errors)
        return d


@dataclass(frozen=True)
class _MsgInfo:
    name: str
    message: can_db.Message
    layout: MessageLayout | None
    e2e: bool
    base_id: int
    wire_id: int
    data_id: int
    signal_names: tuple[str, ...]
    row_names: tuple[str, ...]
    pages: tuple[tuple[int, str, tuple[str, ...]], ...]  # mux: (page value, mux signal, signals)


@functools.lru_cache(maxsize=8)
def _load_db(paths: tuple[str, ...]) -> can_db.Database:
    db = cantools.database.load_file(paths[0], strict=True)
    for p in paths[1:]:
        db.add_dbc_file(p)
    return db


def _mux_pages(msg: can_db.Message) -> tuple[tuple[int, str, tuple[str, ...]], ...]:
    pages = []
    for node in msg.signal_tree:
        if isinstance(node, dict):
            for mux_name, branches in node.items():
                for value, sigs in branches.items():
                    if any(isinstance(s, dict) for s in sigs):
                        raise CodecError(f"{msg.name}: nested multiplexers are not supported")
                    pages.append((value, mux_name, tuple(sigs)))
    return tuple(pages)


def _plain_signal_names(msg: can_db.Message, e2e: bool) -> tuple[str, ...]:
    names: list[str] = []
    for node in msg.signal_tree:
        if isinstance(node, dict):
            for branches in node.values():
                for sigs in branches.values():
                    names += [s for s in sigs if s not in names]
        elif not (e2e and node in E2E_SIGNALS):
            names.append(node)
    return tuple(names)


class Codec:
    """The fluxtrack DBC for one drive id; makes encoders and receivers (see the module doc)."""

    def __init__(self, db: can_db.Database, drive_id: int = 0, *, max_delta: int = DEFAULT_MAX_DELTA,
                 resync_frames: int = DEFAULT_RESYNC_FRAMES, counter_modulo: int = COUNTER_MODULO) -> None:
        if not isinstance(drive_id, int) or not 0 <= drive_id < N_DRIVES:
            raise CodecError(f"drive id must be 0..{N_DRIVES - 1}, not {drive_id!r}")
        if counter_modulo not in COUNTER_MODULI:  # the 4-bit E2E nibble: 0..15 or strict P01's 0..14
            raise CodecError(f"counter modulo must be 16 (0..15) or 15 (AUTOSAR P01, 0..14), not {counter_modulo!r}")
        try:
            CounterSupervisor(max_delta, resync_frames, counter_modulo)  # validates the other two
        except ValueError as exc:
            raise CodecError(str(exc)) from None
        self.counter_modulo = counter_modulo
        self.db = db
        self.drive_id = drive_id
        self.max_delta = max_delta
        self.resync_frames = resync_frames
        self._info: dict[str, _MsgInfo] = {}
        self._by_wire: dict[int, str] = {}
        self._by_base: dict[int, str] = {}
        for msg in db.messages:
            self._add(msg)

    @classmethod
    def load(cls, drive_id: int = 0, paths: Sequence[Path | str] | None = None, *,
             max_delta: int = DEFAULT_MAX_DELTA, resync_frames: int = DEFAULT_RESYNC_FRAMES,
             counter_modulo: int = COUNTER_MODULO) -> Codec:
        """Load the DBC file(s) (default: ours) for `drive_id`; the parsed DBC is cached.

        counter_modulo: 16 (E2E counter 0..15, the contract) or 15 (strict AUTOSAR P01 peers:
        0..14, 15 invalid), for encoders and receivers alike.
        """
        ps = tuple(str(p) for p in (paths if paths else DEFAULT_PATHS))
        try:
            db = _load_db(ps)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CodecError(f"cannot load DBC {', '.join(ps)}: {first}") from None
        return cls(db, drive_id, max_delta=max_delta, resync_frames=resync_frames, counter_modulo=counter_modulo)

    def _add(self, msg: can_db.Message) -> None:
        if msg.is_extended_frame or msg.frame_id & DRIVE_ID_MASK or msg.frame_id + DRIVE_ID_MASK > MAX_STANDARD_ID:
            raise CodecError(f"{msg.name}: DBC id {msg.frame_id:#x} must be an 11-bit id with low nibble 0 "
                             "(the low nibble carries the drive id)")
        if msg.frame_id in self._by_base:
            raise CodecError(f"{msg.name}: id {msg.frame_id:#x} also used by {self._by_base[msg.frame_id]}")
        try:
            lay = layout_of(msg)
        except LayoutError as exc:
            raise CodecError(str(exc)) from None
        e2e = lay.e2e if lay is not None else _has_e2e(msg)
        wire = msg.frame_id + self.drive_id
        attr = msg.dbc.attributes.get("E2EDataID") if msg.dbc is not None else None
        data_id = (int(attr.value) + self.drive_id) if attr is not None and int(attr.value) else wire
        pages = _mux_pages(msg) if msg.is_multiplexed() else ()
        info = _MsgInfo(
            name=msg.name, message=msg, layout=lay, e2e=e2e, base_id=msg.frame_id, wire_id=wire,
            data_id=data_id & 0xFFFF,
            signal_names=lay.signal_names if lay is not None else _plain_signal_names(msg, e2e),
            row_names=lay.row_names if lay is not None else (), pages=pages,
        )
        self._info[msg.name] = info
        self._by_wire[wire] = msg.name
        self._by_base[msg.frame_id] = msg.name

    # ------------------------------------------------------------ look-ups

    def _get(self, name: str) -> _MsgInfo:
        try:
            return self._info[name]
        except KeyError:
            raise CodecError(f"unknown message {name!r}; the DBC has {', '.join(sorted(self._info))}") from None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._info)

    def frame_id(self, name: str) -> int:
        """Wire frame id of `name` for this drive."""
        return self._get(name).wire_id

    def data_id(self, name: str) -> int:
        """E2E data id of `name` for this drive."""
        return self._get(name).data_id

    def message_name(self, frame_id: int) -> str | None:
        """Name of the message with this wire id for this drive, else None."""
        return self._by_wire.get(frame_id)

    def locate(self, frame_id: int) -> tuple[str, int] | None:
        """(message name, drive id) for a fluxtrack wire id of any drive, else None."""
        if not isinstance(frame_id, int) or not 0 <= frame_id <= MAX_STANDARD_ID:
            return None
        name = self._by_base.get(frame_id & ~DRIVE_ID_MASK)
        return None if name is None else (name, frame_id & DRIVE_ID_MASK)

    def is_fd(self, name: str) -> bool:
        return bool(self._get(name).message.is_fd)

    def length(self, name: str) -> int:
        return self._get(name).message.length

    def cycle_time_s(self, name: str) -> float | None:
        """GenMsgCycleTime in seconds; None for per-sample and event messages."""
        ms = self._get(name).message.cycle_time
        return ms / 1000.0 if ms else None

    def per_sample(self, name: str) -> bool:
        """True for messages sent once per sample period (DBC attribute FtPerSample = 1)."""
        attr = self._get(name).message.dbc.attributes.get("FtPerSample")
        return attr is not None and int(attr.value) == 1

    def signal_names(self, name: str) -> tuple[str, ...]:
        return self._get(name).signal_names

    def row_names(self, name: str) -> tuple[str, ...]:
        return self._get(name).row_names

    def is_fast(self, name: str) -> bool:
        """True when `name` has a compiled layout (else it goes through cantools)."""
        return self._get(name).layout is not None

    def encoder(self, name: str) -> Encoder:
        return Encoder(self._get(name), self.counter_modulo)

    def receiver(self, max_delta: int | None = None, resync_frames: int | None = None, *,
                 tables: bool = True) -> Receiver:
        """A receiver with its own counter supervision (defaults: the codec's max_delta/resync_frames).

        tables=False: decode small fields by arithmetic instead of lookup tables (same results).
        """
        return Receiver(self, self.max_delta if max_delta is None else max_delta,
                        self.resync_frames if resync_frames is None else resync_frames, tables=tables)


def _exec_generated(src: str, filename: str, ns: dict[str, Any]) -> None:
    """exec our own generated source; linecache holds it, so tracebacks and inspect show it."""
    linecache.cache[filename] = (len(src), None, src.splitlines(keepends=True), filename)
    exec(compile(src, filename, "exec"), ns)  # noqa: S102 - our own generated source


def _has_e2e(msg: can_db.Message) -> bool:
    from fluxtrack.dbc.layout import e2e_header
    try:
        return e2e_header(msg)
    except LayoutError as exc:
        raise CodecError(str(exc)) from None


# ---------------------------------------------------------------- encoding

class Encoder:
    """Encodes one message for one sender; owns its E2E counter and saturation count."""

    def __init__(self, info: _MsgInfo, counter_modulo: int = COUNTER_MODULO) -> None:
        self._info = info
        self.counter_modulo = counter_modulo
        self.name = info.name
        self.frame_id = info.wire_id
        self.data_id = info.data_id
        self.is_fd = bool(info.message.is_fd)
        self.length = info.message.length
        self.signal_names = info.signal_names
        self.row_names = info.row_names
        self.n_rows = info.layout.n_rows if info.layout is not None else 0
        self.saturated = 0
        self._c = counter_modulo - 1  # previous counter: the first frame carries 0
        self._sent = False
        self._page = 0
        lay = info.layout
        if lay is not None:
            self.encode = self._compile(lay)  # type: ignore[method-assign]

    @property
    def counter(self) -> int | None:
        """Counter of the last frame sent (None before the first)."""
        return self._c if self._sent else None

    def _compile(self, lay: MessageLayout) -> Callable[..., bytes]:
        epilogue = []
        if lay.e2e and self.counter_modulo == AUTOSAR_COUNTER_MODULO:
            # the C library increments 0..14 itself (the previous counter is in buf[1])
            epilogue += [f"_protect(buf, {self.data_id})", "self._c = buf[1] & 15"]
        elif lay.e2e:
            # 0..15: the library's own increment (its cheapest call: a keyword argument costs
            # ~0.3 us) agrees with ours except after 14 and 15
            epilogue += ["if self._c < 14:", f"    _protect(buf, {self.data_id})",
                         "else:", "    buf[1] = (buf[1] & 240) | (15 if self._c == 14 else 0)",
                         f"    _protect(buf, {self.data_id}, increment_counter=False)",
                         "self._c = buf[1] & 15"]
        epilogue += ["self._sent = True", "if n:", "    self.saturated += n", "return bytes(buf)"]
        src, fmt = encode_source(lay, f"encode_{lay.name}", "self._c" if lay.e2e else "0", epilogue)
        scope: dict[str, Any] = {
            "self": self, "_round": round, "_bytearray": bytearray, "_protect": e2e_p01_protect,
            "_pack_into": struct.Struct(fmt).pack_into if fmt else None,
        }
        _exec_generated(src, f"<fluxtrack.dbc.codec encode {lay.name} data id {self.data_id:#x} mod {self.counter_modulo}>", scope)
        return scope[f"encode_{lay.name}"]

    def encode(self, *values: float) -> bytes:
        """Signal values (SI, signal_names order) -> frame bytes with E2E; counter +1."""
        info = self._info
        if len(values) != len(self.signal_names):
            raise TypeError(f"{self.name}: expected {len(self.signal_names)} values "
                            f"({', '.join(self.signal_names)}), got {len(values)}")
        vals = dict(zip(self.signal_names, values))
        if info.pages:
            page = info.pages[self._page]
            self._page = (self._page + 1) % len(info.pages)
            return self._encode_page(vals, page)
        return self._encode_cantools(vals)

    def encode_dict(self, values: Mapping[str, Any]) -> bytes:
        """Encode by signal name; value-table names allowed; missing signals are 0 (clipped into range)."""
        unknown = set(values) - set(self.signal_names)
        if unknown:
            raise TypeError(f"{self.name}: unknown signals {', '.join(sorted(unknown))}")
        return self.encode(*(self._number(n, values.get(n, 0)) for n in self.signal_names))

    def _number(self, signal: str, value: Any) -> Any:
        """A value-table name (e.g. MODE "sensorless") -> its number; numbers pass through."""
        if not isinstance(value, str):
            return value
        choices = self._info.message.get_signal_by_name(signal).choices or {}
        for number, label in choices.items():
            if str(label) == value:
                return int(number)
        names = ", ".join(str(v) for v in choices.values()) or "none"
        raise ValueError(f"{self.name}.{signal}: unknown value {value!r} (value table: {names})")

    def encode_frames(self, *values: float) -> list[bytes]:
        """All frames for these values: one per mux page (EST_PARAMS), else one."""
        if not self._info.pages:
            return [self.encode(*values)]
        if len(values) != len(self.signal_names):
            raise TypeError(f"{self.name}: expected {len(self.signal_names)} values "
                            f"({', '.join(self.signal_names)}), got {len(values)}")
        vals = dict(zip(self.signal_names, values))
        return [self._encode_page(vals, page) for page in self._info.pages]

    def encode_batch(self, seq0: int, rows: Sequence[Sequence[float]]) -> bytes:
        """Batch messages: row k is sample seq0 + k (seq0 wraps at 2^32); 1..n_rows rows."""
        lay = self._info.layout
        if lay is None or not lay.row_names:
            raise TypeError(f"{self.name} is not a batch message")
        k = len(rows)
        if not 1 <= k <= lay.n_rows:
            raise ValueError(f"{self.name}: 1..{lay.n_rows} rows per frame, got {k}")
        per = len(lay.row_names)
        flat: list[float] = []
        for row in rows:
            if len(row) != per:
                raise ValueError(f"{self.name}: rows need {per} values ({', '.join(lay.row_names)}), got {len(row)}")
            flat.extend(row)
        flat.extend([0] * (per * (lay.n_rows - k)))
        scalars = {"SEQ": int(seq0) & 0xFFFFFFFF, COUNT_SIGNAL: k}
        try:
            head = [scalars[n] for n in lay.scalar_names]
        except KeyError as exc:
            raise TypeError(f"{self.name}: encode_batch knows SEQ and {COUNT_SIGNAL}, not {exc}") from None
        return self.encode(*head, *flat)

    # cantools path (slow messages)
    def _saturate(self, vals: dict[str, Any]) -> dict[str, Any]:
        msg = self._info.message
        out = {}
        for name, v in vals.items():
            sig = msg.get_signal_by_name(name)
            if isinstance(v, str):  # a value-table name: cantools resolves it
                out[name] = v
                continue
            if isinstance(v, float) and math.isnan(v):
                raise ValueError(f"{self.name}: cannot encode a NaN ({name})")
            lo, hi = _bounds(sig)
            if v > hi:
                v, self.saturated = hi, self.saturated + 1
            elif v < lo:
                v, self.saturated = lo, self.saturated + 1
            out[name] = v
        return out

    def _finish(self, data: bytes) -> bytes:
        buf = bytearray(data)
        if self._info.e2e:
            self._c = protect_next(buf, self.data_id, self._c, self.counter_modulo)
        self._sent = True
        return bytes(buf)

    def _encode_cantools(self, vals: dict[str, Any]) -> bytes:
        return self._encode_saturated(self._saturate(vals))

    def _encode_page(self, vals: dict[str, Any], page: tuple[int, str, tuple[str, ...]]) -> bytes:
        value, mux, sigs = page
        d = self._saturate({s: vals[s] for s in sigs})
        d[mux] = value
        return self._encode_saturated(d)

    def _encode_saturated(self, d: dict[str, Any]) -> bytes:
        """cantools encodes the (saturated) values, with CRC 0 and the counter under E2E; then
        `_finish` protects the frame."""
        if self._info.e2e:
            d["CRC"], d["COUNTER"] = 0, self._c
        try:
            data = self._info.message.encode(d, scaling=True, padding=False, strict=True)
        except (cantools.database.EncodeError, KeyError, ValueError) as exc:
            raise ValueError(f"{self.name}: {str(exc).splitlines()[0]}") from None
        return self._finish(data)


@functools.lru_cache(maxsize=256)
def _bounds_cached(sig_id: int, length: int, signed: bool, scale: float, offset: float,
                   minimum: float | None, maximum: float | None) -> tuple[float, float]:
    raw_lo = -(1 << (length - 1)) if signed else 0
    raw_hi = (1 << (length - 1)) - 1 if signed else (1 << length) - 1
    ends = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
    lo = ends[0] if minimum is None else max(minimum, ends[0])
    hi = ends[1] if maximum is None else min(maximum, ends[1])
    return lo, hi


def _bounds(sig: can_db.Signal) -> tuple[float, float]:
    """Physical saturation bounds of a signal: the DBC range clipped to the raw bits."""
    return _bounds_cached(id(sig), sig.length, sig.is_signed, sig.scale, sig.offset, sig.minimum, sig.maximum)


# ---------------------------------------------------------------- receiving

# Body of one message's receive path; names ending in {s} are bound per message. Every path returns.
_BODY_TEMPLATE = """\
if _len(data) != {length} or {fd_test}:
    return reject_format{s}(data, is_fd)
if type(data) is not _bytearray:
    data = _bytearray(data)
if not _check(data, {data_id}):
    if data[1] & 15 != 15 or _crc8(data[1:], {id_state}, False) ^ 255 != data[0]:  # the C check refuses 15
        return reject{s}()
{lines}
{count_check}
c = data[1] & 15
if c == sup{s}.next:
    sup{s}.next = {advance}
    return _new(_D, ({name!r}, {values}, c, 0, OK, {rows}))
status, lost = sup{s}.check(c)
if status.__class__ is _RejectKind:
    return reject_seq{s}(status, c)
return _new(_D, ({name!r}, {values}, c, lost, status, {rows}))
"""
_SHARED = ("_check", "_crc8", "_from_bytes", "_new", "_D", "_bytearray", "_len", "OK", "_RejectKind")


def _indent(src: str, n: int) -> str:
    return "".join(" " * n + line + "\n" if line.strip() else "" for line in src.splitlines())


class DecodeFn(Protocol):
    """`Receiver.decode`: one frame -> Decoded or Rejection, never raises on bytes."""

    def __call__(self, frame_id: int, data: bytes | bytearray, is_fd: bool = False) -> Decoded | Rejection: ...


class Receiver:
    """Decodes frames of one drive with per-message counter supervision; see the module doc.

    `decode` is generated per receiver from the DBC layouts (straight-line code, the counter
    check inline) and compiled in __init__; `decode_source` is its Python source, and
    tracebacks through it show those lines.
    """

    decode: DecodeFn
    decode_source: str

    def __init__(self, codec: Codec, max_delta: int = DEFAULT_MAX_DELTA,
                 resync_frames: int = DEFAULT_RESYNC_FRAMES, *, tables: bool = True) -> None:
        self.codec = codec
        self.counter_modulo = codec.counter_modulo
        self._batch: dict[str, Any] | None = None  # decode_batch tables, built on first use
        self._use_tables = tables  # lookup tables for small scaled fields (False: arithmetic)
        # the generated source differs with these; one linecache entry per variant
        self._source_tag = f" drive {codec.drive_id} mod {codec.counter_modulo}{'' if tables else ' arith'}"
        self._counts: dict[RejectKind, int] = {k: 0 for k in RejectKind}
        self._sup: dict[str, CounterSupervisor] = {}
        handlers: dict[int, Callable[[Any, bool], Decoded | Rejection]] = {}
        inline: list[tuple[int, str]] = []  # (wire id, body) of the per-sample fast messages
        scope: dict[str, Any] = dict(zip(_SHARED, (e2e_p01_check, calculate_crc8, int.from_bytes, tuple.__new__, Decoded,
                                                    bytearray, len, E2EStatus.OK, RejectKind)))
        for i, (name, info) in enumerate(codec._info.items()):
            sup = self._sup[name] = CounterSupervisor(max_delta, resync_frames, codec.counter_modulo)
            if info.layout is not None and info.e2e:
                body = self._fast_body(info, sup, f"_{i}", scope)
                handlers[info.wire_id] = self._compile(f"def handle(data, is_fd):\n{_indent(body, 4)}",
                                                       "handle", name, scope)
                if codec.per_sample(name):
                    inline.append((info.wire_id, body))
            else:
                handlers[info.wire_id] = self._slow_handler(info, sup)
        scope["_get"], scope["_unknown"] = handlers.get, self._unknown
        # One function for the per-sample messages: their bodies inline behind an id compare
        # (no second call per frame), everything else through the handler table.
        src = "def decode(frame_id, data, is_fd=False):\n"
        for wire_id, body in inline:
            src += f"    if frame_id == {wire_id}:\n{_indent(body, 8)}"
        src += ("    h = _get(frame_id)\n    if h is None:\n        return _unknown(frame_id, data)\n"
                "    return h(data, is_fd)\n")
        self.decode_source = src
        self.decode = self._compile(src, "decode", "decode", scope)  # a closure: no attribute look-ups per frame

    # -------------------------------------------------------- rejections

    def _reject(self, kind: RejectKind, frame_id: int, name: str | None, detail: str) -> Rejection:
        self._counts[kind] += 1
        return Rejection(kind, frame_id, name, detail)

    def _unknown(self, frame_id: Any, data: Any) -> Rejection:
        where = self.codec.locate(frame_id) if isinstance(frame_id, int) else None
        fid = frame_id if isinstance(frame_id, int) else -1
        if where is not None:
            name, drive = where
            return self._reject(RejectKind.FOREIGN_DRIVE, fid, name,
                                f"{name} of drive {drive} at {fid:#x}; this receiver is drive {self.codec.drive_id}")
        return self._reject(RejectKind.UNKNOWN_ID, fid, None, f"frame id {frame_id!r} is not a fluxtrack message")

    def _rejectors(self, info: _MsgInfo) -> dict[str, Callable[..., Rejection]]:
        fid, name, want_fd, length = info.wire_id, info.name, bool(info.message.is_fd), info.message.length

        def reject() -> Rejection:
            return self._reject(RejectKind.BAD_CRC, fid, name,
                                f"{name}: E2E CRC wrong for data id {info.data_id:#x} (corrupted, or sent under another id)")

        def reject_format(data: Any, is_fd: bool) -> Rejection:
            if bool(is_fd) != want_fd:
                kind = RejectKind.NOT_FD if want_fd else RejectKind.NOT_CLASSIC
                return self._reject(kind, fid, name, f"{name} is {'a CAN FD' if want_fd else 'a classic CAN'} "
                                    f"message, received in a{' classic' if want_fd else 'n FD'} frame")
            try:
                n = len(data)
            except TypeError:
                n = -1
            return self._reject(RejectKind.BAD_LENGTH, fid, name, f"{name}: {n} bytes, the DBC says {length}")

        def reject_count(n: int) -> Rejection:
            return self._reject(RejectKind.DECODE_ERROR, fid, name,
                                f"{name}: {COUNT_SIGNAL} = {n}, must be 1..{info.layout.n_rows if info.layout else 0}")

        def reject_seq(kind: RejectKind, c: int) -> Rejection:
            sup = self._sup[name]
            ref = sup.reference
            what = "repeats" if kind is RejectKind.REPEATED else "is out of sequence after"
            return self._reject(kind, fid, name, f"{name}: counter {c} {what} {ref} (max delta {sup.max_delta})")

        return dict(reject=reject, reject_format=reject_format, reject_count=reject_count, reject_seq=reject_seq)

    # -------------------------------------------------------- handlers

    def _compile(self, src: str, func: str, label: str, scope: dict[str, Any]) -> Callable[..., Any]:
        """exec generated source in a closure factory whose arguments are the names in `scope`."""
        names = list(scope)
        factory = f"def make({', '.join(names)}):\n{_indent(src, 4)}    return {func}\n"
        ns: dict[str, Any] = {}
        _exec_generated(factory, f"<fluxtrack.dbc.codec receive {label}{self._source_tag}>", ns)
        return ns["make"](*(scope[n] for n in names))

    def _fast_body(self, info: _MsgInfo, sup: CounterSupervisor, sfx: str, scope: dict[str, Any]) -> str:
        """The receive-path source of a compiled message; its bindings are added to `scope`."""
        lay = info.layout
        assert lay is not None
        tables: dict[str, tuple] = {}
        lines, fmt, values, rows = decode_source(lay, tables if self._use_tables else None)
        count_check = ""
        if lay.has_count:
            f = next(f for f in lay.fields if f.name == COUNT_SIGNAL)
            if f.aligned:
                n_expr = f"s_{f.name}"
            elif lay.shape == "struct":
                n_expr = f"((b{f.start // 8} >> {f.start % 8}) & {f.mask})"
            else:
                n_expr = f"((v >> {f.start}) & {f.mask})"
            count_check = (f"n_rows = {n_expr}\n"
                           f"if not 1 <= n_rows <= {lay.n_rows}:\n"
                           f"    return reject_count{sfx}(n_rows)")
            rows = f"{rows}[:n_rows]"
        lines = [ln.replace("_unpack(", f"_unpack{sfx}(") for ln in lines]
        r = self._rejectors(info)
        scope.update({f"sup{sfx}": sup, f"_unpack{sfx}": struct.Struct(fmt).unpack_from if fmt else None,
                      **{f"{k}{sfx}": r[k] for k in ("reject", "reject_format", "reject_count", "reject_seq")},
                      **tables})
        return _BODY_TEMPLATE.format(
            id_state=_data_id_state(info.data_id), length=lay.length, fd_test="not is_fd" if lay.is_fd else "is_fd", data_id=info.data_id,
            lines="\n".join(lines), count_check=count_check, s=sfx,
            advance=("(c + 1) & 15" if self.counter_modulo == 16 else f"c + 1 if c != {self.counter_modulo - 1} else 0"),
            name=lay.name, values=values, rows=rows,
        )

    def _slow_handler(self, info: _MsgInfo, sup: CounterSupervisor) -> Callable[[Any, bool], Decoded | Rejection]:
        r = self._rejectors(info)
        msg, names, length, want_fd = info.message, info.signal_names, info.message.length, bool(info.message.is_fd)
        e2e, data_id = info.e2e, info.data_id

        def handle(data: Any, is_fd: bool) -> Decoded | Rejection:
            try:
                n = len(data)
            except TypeError:
                n = -1
            if n != length or bool(is_fd) != want_fd:
                return r["reject_format"](data, is_fd)
            try:
                data = bytearray(data)
            except (TypeError, ValueError):
                return r["reject_format"](data, is_fd)
            if e2e and not check_crc(data, data_id):
                return r["reject"]()
            try:
                d = msg.decode(bytes(data), decode_choices=False, scaling=True, allow_truncated=False)
            except Exception as exc:  # cantools raises several types for bad content  # noqa: BLE001
                line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                return self._reject(RejectKind.DECODE_ERROR, info.wire_id, info.name, f"{info.name}: {line}")
            values = tuple(d.get(s) for s in names)
            if not e2e:
                return _new_decoded((info.name, values, None, 0, E2EStatus.OK, None))
            c = data[1] & 15
            status, lost = sup.check(c)
            if isinstance(status, RejectKind):
                return r["reject_seq"](status, c)
            return _new_decoded((info.name, values, c, lost, status, None))

        return handle

    # -------------------------------------------------------- batches

    def _batch_tables(self) -> dict[str, Any]:
        """Per-message layout arrays for the batch kernel (built on the first decode_batch)."""
        from fluxtrack.dbc import batch as B
        infos = list(self.codec._info.values())
        m_n = len(infos)
        f_max = max((len(i.layout.fields) for i in infos if i.layout is not None), default=1)
        t: dict[str, Any] = {
            "by_wire": np.full(MAX_STANDARD_ID + 1, -1, np.int16), "by_base": np.full(MAX_STANDARD_ID + 1, -1, np.int16),
            "msg_len": np.zeros(m_n, np.int64), "msg_fd": np.zeros(m_n, np.bool_),
            "msg_data_id": np.zeros(m_n, np.int64), "msg_batched": np.zeros(m_n, np.bool_),
            "msg_nf": np.zeros(m_n, np.int64), "f_start": np.zeros((m_n, f_max), np.int64),
            "f_len": np.zeros((m_n, f_max), np.int64), "f_signed": np.zeros((m_n, f_max), np.bool_),
            "f_scale": np.zeros((m_n, f_max)), "f_offset": np.zeros((m_n, f_max)),
            "msg_count_f": np.full(m_n, -1, np.int64), "msg_n_scalars": np.zeros(m_n, np.int64),
            "msg_per_row": np.ones(m_n, np.int64),
        }
        for m, info in enumerate(infos):
            t["by_wire"][info.wire_id] = m
            t["by_base"][info.base_id] = m
            t["msg_len"][m], t["msg_fd"][m] = info.message.length, bool(info.message.is_fd)
            t["msg_data_id"][m] = info.data_id
            lay = info.layout
            if lay is None or not info.e2e or any(f.length > B.MAX_FIELD_BITS for f in lay.fields):
                continue
            t["msg_batched"][m] = True
            t["msg_nf"][m] = len(lay.fields)
            for k, f in enumerate(lay.fields):
                t["f_start"][m, k], t["f_len"][m, k], t["f_signed"][m, k] = f.start, f.length, f.signed
                t["f_scale"][m, k], t["f_offset"][m, k] = f.scale, f.offset
            t["msg_n_scalars"][m] = len(lay.scalar_names)
            if lay.row_names:
                t["msg_per_row"][m] = len(lay.row_names)
            if lay.has_count:
                t["msg_count_f"][m] = lay.signal_names.index(COUNT_SIGNAL)
        t["width"] = f_max
        return t

    def decode_batch(self, frame_ids: Any, data: Any, lengths: Any = None, is_fd: Any = None) -> BatchDecoded:
        """Many frames at once, in order, with the per-frame semantics (compiled, numba).

        frame_ids[N] (ints), data[N, W] uint8 (row i = frame i, zero padded), lengths[N]
        (default W), is_fd[N] (default lengths > 8). Returns BatchDecoded(values[N, K] float64
        in signal_names order, NaN where unused, K = the most signals of a message present; kind[N] int8: 0 OK, 1 OK_SOME_LOST, 2 INITIAL,
        3 NOT_BATCHED (multiplexed EST_PARAMS: decode it with `decode`), < 0 a rejection
        (`fluxtrack.dbc.batch.KIND_OF_CODE`); counter[N] int8 (-1 when not read); lost[N] int32).
        Counter state and rejection counts are shared with `decode`. ValueError for bad shapes.
        """
        from fluxtrack.dbc import batch as B
        if self._batch is None:
            self._batch = self._batch_tables()
        t = self._batch
        fids = np.ascontiguousarray(frame_ids, dtype=np.int64)
        buf = np.ascontiguousarray(data, dtype=np.uint8)
        if fids.ndim != 1 or buf.ndim != 2 or buf.shape[0] != fids.shape[0] or buf.shape[1] < 2:
            raise ValueError(f"decode_batch wants frame_ids[N] and data[N, W >= 2], got {fids.shape} and {buf.shape}")
        n, w = buf.shape
        lens = np.full(n, w, np.int64) if lengths is None else np.ascontiguousarray(lengths, dtype=np.int64)
        if lens.shape != (n,) or (n and (lens.min() < 0 or lens.max() > w)):
            raise ValueError(f"decode_batch: lengths must be {n} values in 0..{w}")
        fd = lens > 8 if is_fd is None else np.ascontiguousarray(is_fd, dtype=np.bool_)
        if fd.shape != (n,):
            raise ValueError(f"decode_batch: is_fd must be {n} flags")
        sups = list(self._sup.values())
        st = np.array([(*s.state, s.lost, s.resyncs) for s in sups], dtype=np.int64)
        # K: the widest message present (a DRIVE_SAMPLE log needs 4 columns, not the FD batch's 30)
        present = t["by_wire"][np.clip(fids, 0, MAX_STANDARD_ID)] if n else np.zeros(0, np.int16)
        present = present[(present >= 0) & (fids >= 0) & (fids <= MAX_STANDARD_ID)]
        width = max(int(t["msg_nf"][present].max()) if present.size else 0, 1)
        values = np.full((n, width), np.nan)
        kind = np.empty(n, np.int8)
        counter = np.empty(n, np.int8)
        lost = np.empty(n, np.int32)
        s0 = sups[0]
        B.decode_frames(fids, buf, lens, fd, t["by_wire"], t["by_base"], t["msg_len"], t["msg_fd"],
                        t["msg_data_id"], t["msg_batched"], t["msg_nf"], t["f_start"], t["f_len"], t["f_signed"],
                        t["f_scale"], t["f_offset"], t["msg_count_f"], t["msg_n_scalars"], t["msg_per_row"],
                        st, s0.max_delta, s0.resync_frames, s0.modulo, B.CRC8_TABLE, values, kind, counter, lost)
        for s, row in zip(sups, st.tolist()):
            s.next, s.held, s.cand, s.chain, s.lost, s.resyncs = row
        rejected = kind[kind < 0]
        if rejected.size:
            for code, cnt in enumerate(np.bincount(-rejected.astype(np.int64)).tolist()):
                if cnt:
                    self._counts[B.KIND_OF_CODE[-code]] += cnt
        return BatchDecoded(values, kind, counter, lost)

    # -------------------------------------------------------- state

    def stats(self) -> ReceiverStats:
        """A snapshot of the counts (rejections per kind, lost frames, resyncs)."""
        return ReceiverStats(
            rejected={k: n for k, n in self._counts.items() if n},
            lost=sum(s.lost for s in self._sup.values()),
            resyncs=sum(s.resyncs for s in self._sup.values()),
        )

    def supervisor(self, name: str) -> CounterSupervisor:
        """The counter supervisor of message `name` (state inspection, tests)."""
        self.codec._get(name)
        return self._sup[name]

    def resync(self, name: str | None = None) -> None:
        """Forget the counter reference of `name` (or of every message): the next frame is INITIAL."""
        for n, s in self._sup.items():
            if name is None or n == name:
                s.reset()
