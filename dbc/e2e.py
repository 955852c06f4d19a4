"""AUTOSAR E2E Profile 1 for fluxtrack frames, and the receiver's counter supervision.

Frame layout (every fluxtrack message): byte 0 = CRC-8 SAE J1850 over the data id (mode BOTH:
low byte, then high byte) and bytes 1..n-1; low nibble of byte 1 = the alive counter, +1 per
frame, 0..14, wrapping 14 -> 0. The value 15 is invalid: that is AUTOSAR P01, and it is what the
C implementation (`autosar-e2e`, `e2e_p01_protect(increment_counter=True)`) produces, so any
client using that library interoperates. Data id = the frame id on the wire (see codec.py).

    protect(buf, data_id)            CRC into buf[0] (counter already in buf[1]); buf is a bytearray
    check(data, data_id) -> bool     CRC right? (bytes or bytearray; False for < 2 bytes)
    CounterSupervisor(max_delta=3, resync_frames=3).check(counter) -> (status, lost)

Counter supervision (per message and sender), delta = (counter - last accepted) mod 15:
    first frame, or first after reset()        INITIAL        (used)
    delta 1                                    OK             (used)
    delta 2..max_delta                         OK_SOME_LOST   (used; lost = delta - 1)
    delta 0                                    REPEATED       (rejected)
    delta > max_delta (incl. backwards), 15    WRONG_SEQUENCE (rejected)
After a WRONG_SEQUENCE the reference is kept (a stray old frame does not derail the stream);
when `resync_frames` consecutive frames are in sequence with each other (each delta 1..max_delta
from the previous one) but not with the reference, the receiver adopts them: the last of them is
delivered as INITIAL. A frame that fails the CRC never reaches the supervisor.
"""

from __future__ import annotations

import enum

from e2e.p01 import e2e_p01_check, e2e_p01_protect

COUNTER_MODULO = 15
"""Counter values 0..14 (AUTOSAR P01); 15 is invalid."""

DEFAULT_MAX_DELTA = 3
DEFAULT_RESYNC_FRAMES = 3


class E2EStatus(enum.Enum):
    """Status of an accepted frame."""

    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"
    INITIAL = "initial"


class RejectKind(enum.Enum):
    """Why a frame was rejected (a returned value, never an exception)."""

    BAD_CRC = "bad_crc"  # CRC wrong: corrupted, or a masquerade (payload of another id/drive)
    REPEATED = "repeated"  # same counter as the last accepted frame
    WRONG_SEQUENCE = "wrong_sequence"  # counter jumped beyond max_delta, backwards, or 15
    BAD_LENGTH = "bad_length"  # length differs from the DBC
    UNKNOWN_ID = "unknown_id"  # not a fluxtrack frame id of any drive
    FOREIGN_DRIVE = "foreign_drive"  # a fluxtrack message of another drive id
    NOT_FD = "not_fd"  # an FD message in a classic frame
    NOT_CLASSIC = "not_classic"  # a classic message in an FD frame
    DECODE_ERROR = "decode_error"  # CRC right but content invalid (N_SAMPLES, mux page, ...)


# The E2E kinds: what EST_STATUS.E2E_ERRORS counts.
E2E_KINDS = frozenset({RejectKind.BAD_CRC, RejectKind.REPEATED, RejectKind.WRONG_SEQUENCE,
                       RejectKind.BAD_LENGTH, RejectKind.NOT_FD, RejectKind.NOT_CLASSIC,
                       RejectKind.DECODE_ERROR})


def protect(buf: bytearray, data_id: int) -> None:
    """Write the P01 CRC into buf[0]; the counter must already be in the low nibble of buf[1]."""
    e2e_p01_protect(buf, data_id, increment_counter=False)


def check(data: bytes | bytearray, data_id: int) -> bool:
    """True when buf[0] is the P01 CRC of `data` for `data_id` (False for frames under 2 bytes)."""
    if len(data) < 2:
        return False
    if type(data) is not bytearray:
        data = bytearray(data)  # the C check wants a mutable buffer
    return e2e_p01_check(data, data_id)


class CounterSupervisor:
    """Per-message counter supervision (see the module docstring).

    `next` is the counter that continues the sequence with delta 1 (-1 while initial or
    resynchronising): the codec's compiled fast path accepts `counter == next` inline as OK and
    sets `next = (counter + 1) % 15`, which is exactly what `check` would do; every other
    counter goes through `check`.
    """

    __slots__ = ("max_delta", "resync_frames", "next", "resyncs", "lost", "_held", "_cand", "_chain")

    def __init__(self, max_delta: int = DEFAULT_MAX_DELTA, resync_frames: int = DEFAULT_RESYNC_FRAMES) -> None:
        if not 1 <= max_delta <= COUNTER_MODULO - 2:
            raise ValueError(f"max_delta must be 1..{COUNTER_MODULO - 2}, not {max_delta}")
        if resync_frames < 1:
            raise ValueError(f"resync_frames must be >= 1, not {resync_frames}")
        self.max_delta = max_delta
        self.resync_frames = resync_frames
        self.resyncs = 0  # resynchronisations after WRONG_SEQUENCE
        self.lost = 0  # frames lost according to OK_SOME_LOST deltas
        self.reset()

    def reset(self) -> None:
        """Forget the reference: the next frame is INITIAL (call it after a timeout)."""
        self.next = -1  # the state itself: the reference is next - 1 (the fast path keeps it)
        self._held = -1  # `next` while a resync candidate is open (then next = -1)
        self._cand: int | None = None
        self._chain = 0

    def _expected(self) -> int:
        return self.next if self._cand is None else self._held

    @property
    def reference(self) -> int | None:
        """Counter of the last accepted frame (None while initial)."""
        exp = self._expected()
        return None if exp < 0 else (exp - 1) % COUNTER_MODULO

    def _accept(self, counter: int) -> None:
        self.next = (counter + 1) % COUNTER_MODULO
        self._held = -1
        self._cand = None
        self._chain = 0

    def check(self, counter: int) -> tuple[E2EStatus | RejectKind, int]:
        """Judge `counter` (of a frame whose CRC is right): (status or RejectKind, frames lost)."""
        exp = self._expected()
        if not 0 <= counter < COUNTER_MODULO:
            if self._cand is not None:  # an invalid counter breaks any resync chain
                self._cand, self._chain = None, 0
                self.next, self._held = exp, -1
            return RejectKind.WRONG_SEQUENCE, 0
        if exp < 0:
            self._accept(counter)
            return E2EStatus.INITIAL, 0
        delta = (counter - exp + 1) % COUNTER_MODULO
        if delta == 0:
            return RejectKind.REPEATED, 0
        if delta <= self.max_delta:
            self._accept(counter)
            if delta == 1:
                return E2EStatus.OK, 0
            self.lost += delta - 1
            return E2EStatus.OK_SOME_LOST, delta - 1
        # Out of sequence with the reference: maybe the start of a new sequence.
        if self._cand is not None and 1 <= (counter - self._cand) % COUNTER_MODULO <= self.max_delta:
            self._chain += 1
        else:
            self._chain = 1
        if self._cand is None:
            self._held, self.next = self.next, -1  # while a candidate is open, every frame comes here
        self._cand = counter
        if self._chain >= self.resync_frames:
            self._accept(counter)
            self.resyncs += 1
            return E2EStatus.INITIAL, 0
        return RejectKind.WRONG_SEQUENCE, 0
