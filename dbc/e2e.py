"""AUTOSAR E2E Profile 1 for fluxtrack frames, and the receiver's counter supervision.

Frame layout (every fluxtrack message): byte 0 = CRC-8 SAE J1850 over the data id (mode BOTH:
low byte, then high byte) and bytes 1..n-1; low nibble of byte 1 = the alive counter, +1 per
frame of that message, **strict AUTOSAR P01 by default: 0..14, 15 invalid** (what the C
implementation `autosar-e2e` does with `e2e_p01_protect(increment_counter=True)`;
`AUTOSAR_COUNTER_MODULO`, the default `COUNTER_MODULO`). Data id = the frame id on the wire (see
codec.py).

The 16-value nibble counter (0..15, wrapping 15 -> 0) stays available as an explicit option:
`counter_modulo=16` (`NIBBLE_COUNTER_MODULO`; config `[e2e] counter = "nibble16"`). The CRC is
the same in both modes; only the counter sequence differs; sender and receiver must agree.

    protect(buf, data_id)            CRC into buf[0] (counter already in buf[1]); buf is a bytearray
    protect_next(buf, data_id, prev, modulo=16) -> int   counter after `prev` into buf[1], then CRC
    next_counter(prev, modulo=16) -> int                 (prev + 1) mod modulo (prev -1: first frame, 0)
    check(data, data_id) -> bool     CRC right, any counter? (bytes or bytearray; False for < 2 bytes)
    crc_p01(data, data_id) -> int    the CRC itself (e2e_p01_check refuses counter 15: see there)
    CounterSupervisor(max_delta=3, resync_frames=3, modulo=16).check(counter) -> (status, lost)
    counter_step(next, held, cand, chain, counter, max_delta, resync_frames, modulo)
        -> (next, held, cand, chain, code, lost, resynced)   the rules below as one pure function

`counter_step` is the one implementation of the rules: `CounterSupervisor.check` calls it, the
batch decoder (dbc/batch.py) compiles this same function with numba, the codec's generated
receive path inlines only its first branch (counter == next: OK), and the foreign-DBC input
(runtime/inputs.py) supervises its sample counters with it. tests/dbc/test_counter_reference.py
shows the compiled and generated paths equal to it over every (state, counter) pair and over
long streams with gaps, repeats and wraps.

Counter supervision (per message and sender), delta = (counter - last accepted) mod `modulo`:
    first frame, or first after reset()        INITIAL        (used)
    delta 1                                    OK             (used)
    delta 2..max_delta                         OK_SOME_LOST   (used; lost = delta - 1)
    delta 0                                    REPEATED       (rejected)
    delta > max_delta (incl. backwards)        WRONG_SEQUENCE (rejected)
    counter outside 0..modulo-1                WRONG_SEQUENCE (rejected; 15 with modulo 15)
After a WRONG_SEQUENCE the reference is kept (a stray old frame does not derail the stream);
when `resync_frames` consecutive frames are in sequence with each other (each delta 1..max_delta
from the previous one) but not with the reference, the receiver adopts them: the last of them is
delivered as INITIAL. A frame that fails the CRC never reaches the supervisor. A gap of `modulo`
frames or more aliases (a gap of exactly 16 looks like REPEATED, 17 like OK): the service calls
`resync()` after a receive timeout; FD batches carry a 32-bit SEQ for exact gaps.
"""

from __future__ import annotations

import enum
import functools

from e2e.crc import calculate_crc8
from e2e.p01 import e2e_p01_check, e2e_p01_protect

AUTOSAR_COUNTER_MODULO = 15
"""Strict AUTOSAR P01: counter values 0..14, 15 is invalid (the default, both directions)."""
NIBBLE_COUNTER_MODULO = 16
"""The 16-value nibble counter 0..15, wrapping 15 -> 0: an explicit option (`[e2e] counter = "nibble16"`)."""
COUNTER_MODULO = AUTOSAR_COUNTER_MODULO
"""The default counter modulo: strict AUTOSAR P01."""
COUNTER_MODULI = (AUTOSAR_COUNTER_MODULO, NIBBLE_COUNTER_MODULO)
COUNTER_RULES = {"p01": AUTOSAR_COUNTER_MODULO, "nibble16": NIBBLE_COUNTER_MODULO}
"""Config names of the counter rules (`[e2e] counter`, `sim-ecu --e2e-counter`) -> modulo."""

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
    WRONG_SEQUENCE = "wrong_sequence"  # counter jumped beyond max_delta, backwards, or >= the modulo
    BAD_LENGTH = "bad_length"  # length differs from the DBC
    UNKNOWN_ID = "unknown_id"  # not a fluxtrack frame id of any drive
    FOREIGN_DRIVE = "foreign_drive"  # a fluxtrack message of another drive id
    NOT_FD = "not_fd"  # an FD message in a classic frame
    NOT_CLASSIC = "not_classic"  # a classic message in an FD frame
    DECODE_ERROR = "decode_error"  # CRC right but content invalid (N_SAMPLES, mux page, ...)


# Result codes (ints, so that numba shares them): accepted >= 0, rejected -1 - (index in RejectKind).
CODE_OK, CODE_OK_SOME_LOST, CODE_INITIAL = 0, 1, 2
REJECT_CODE: dict[RejectKind, int] = {k: -1 - i for i, k in enumerate(RejectKind)}
CODE_REPEATED = REJECT_CODE[RejectKind.REPEATED]
CODE_WRONG_SEQUENCE = REJECT_CODE[RejectKind.WRONG_SEQUENCE]
STATUS_OF_CODE: dict[int, E2EStatus | RejectKind] = {
    CODE_OK: E2EStatus.OK, CODE_OK_SOME_LOST: E2EStatus.OK_SOME_LOST, CODE_INITIAL: E2EStatus.INITIAL,
    **{v: k for k, v in REJECT_CODE.items()}}

# The E2E kinds: what EST_STATUS.E2E_ERRORS counts.
E2E_KINDS = frozenset({RejectKind.BAD_CRC, RejectKind.REPEATED, RejectKind.WRONG_SEQUENCE,
                       RejectKind.BAD_LENGTH, RejectKind.NOT_FD, RejectKind.NOT_CLASSIC,
                       RejectKind.DECODE_ERROR})


def protect(buf: bytearray, data_id: int) -> None:
    """Write the P01 CRC into buf[0]; the counter must already be in the low nibble of buf[1]."""
    e2e_p01_protect(buf, data_id, increment_counter=False)


def next_counter(prev: int, modulo: int = COUNTER_MODULO) -> int:
    """The counter after `prev` (0 for the first frame: prev = modulo - 1 or -1)."""
    return 0 if prev < 0 else (prev + 1) % modulo


def protect_next(buf: bytearray, data_id: int, prev: int, modulo: int = COUNTER_MODULO) -> int:
    """Put the counter after `prev` into the low nibble of buf[1], the CRC into buf[0]; return it.

    The C library increments mod 15 itself, and its call without keyword arguments is the
    cheapest one (a keyword costs ~0.3 us): it is used wherever its increment is ours.
    """
    c = next_counter(prev, modulo)
    buf[1] = (buf[1] & 0xF0) | (prev & 15)
    if 0 <= prev < 14:  # (prev + 1) % 15 == (prev + 1) % 16
        e2e_p01_protect(buf, data_id)
    else:
        buf[1] = (buf[1] & 0xF0) | c
        e2e_p01_protect(buf, data_id, increment_counter=False)
    return c


@functools.lru_cache(maxsize=4096)
def _data_id_state(data_id: int) -> int:
    """CRC register after the data id bytes (mode BOTH), as E2E P01 chains Crc_CalculateCRC8."""
    return calculate_crc8(bytes([(data_id >> 8) & 0xFF]), calculate_crc8(bytes([data_id & 0xFF]), 0xFF, False), False)


def crc_p01(data: bytes | bytearray, data_id: int) -> int:
    """The P01 CRC of `data` (bytes 1..n-1) for `data_id`, from the library's own CRC-8 routine.

    `e2e_p01_check` also judges the counter (it returns False for counter 15, invalid in
    AUTOSAR P01), so frames with counter 15 have their CRC checked through this.
    """
    return calculate_crc8(bytes(data[1:]), _data_id_state(data_id), False) ^ 0xFF


def check_any_counter(data: bytes | bytearray, data_id: int, data_id_mode: int | None = None) -> bool:
    """The P01 CRC of `data` for `data_id` in any data id mode, whatever the counter (0..15):
    `e2e_p01_check` also refuses counter 15, which a nibble16 sender uses."""
    if len(data) < 2:
        return False
    buf = bytearray(data)
    if data_id_mode is None:
        return e2e_p01_check(buf, data_id) or (buf[1] & 15 == 15 and crc_p01(buf, data_id) == buf[0])
    if e2e_p01_check(buf, data_id, data_id_mode=data_id_mode):
        return True
    if buf[1] & 15 != 15:
        return False
    ref = bytearray(buf)
    e2e_p01_protect(ref, data_id, data_id_mode=data_id_mode, increment_counter=False)
    return ref[0] == buf[0]


def check(data: bytes | bytearray, data_id: int) -> bool:
    """True when buf[0] is the P01 CRC of `data` for `data_id`, any counter 0..15 (False under 2 bytes)."""
    if len(data) < 2:
        return False
    if type(data) is not bytearray:
        data = bytearray(data)  # the C check wants a mutable buffer
    return e2e_p01_check(data, data_id) or (data[1] & 15 == 15 and crc_p01(data, data_id) == data[0])


def counter_step(nxt: int, held: int, cand: int, chain: int, counter: int, max_delta: int, resync_frames: int,
                 modulo: int) -> tuple[int, int, int, int, int, int, int]:
    """One frame of counter supervision (the rules in the module docstring), as a pure function.

    State: `nxt`, the counter that continues the sequence with delta 1 (-1 while initial or
    while a resync candidate is open); `held`, the `nxt` kept while a candidate is open (else
    -1); `cand`, the last out-of-sequence counter (-1: none); `chain`, how many candidates in a
    row were in sequence with each other. Returns the new state, the result code (CODE_*), the
    frames lost (OK_SOME_LOST) and 1 when this frame resynchronised. Plain ints only: numba
    compiles this very function for the batch decoder.
    """
    if counter == nxt and counter >= 0:  # delta 1 (nxt >= 0 only while no candidate is open)
        return (counter + 1) % modulo, -1, -1, 0, CODE_OK, 0, 0
    exp = nxt if cand < 0 else held
    if counter < 0 or counter >= modulo:
        if cand >= 0:  # an invalid counter breaks any resync chain
            return exp, -1, -1, 0, CODE_WRONG_SEQUENCE, 0, 0
        return nxt, held, cand, chain, CODE_WRONG_SEQUENCE, 0, 0
    if exp < 0:
        return (counter + 1) % modulo, -1, -1, 0, CODE_INITIAL, 0, 0
    delta = (counter - exp + 1) % modulo
    if delta == 0:
        return nxt, held, cand, chain, CODE_REPEATED, 0, 0
    if delta <= max_delta:
        if delta == 1:
            return (counter + 1) % modulo, -1, -1, 0, CODE_OK, 0, 0
        return (counter + 1) % modulo, -1, -1, 0, CODE_OK_SOME_LOST, delta - 1, 0
    # Out of sequence with the reference: maybe the start of a new sequence.
    if cand >= 0 and 1 <= (counter - cand) % modulo <= max_delta:
        chain += 1
    else:
        chain = 1
    if cand < 0:  # while a candidate is open, every frame comes here (nxt = -1)
        held, nxt = nxt, -1
    if chain >= resync_frames:
        return (counter + 1) % modulo, -1, -1, 0, CODE_INITIAL, 0, 1
    return nxt, held, counter, chain, CODE_WRONG_SEQUENCE, 0, 0


class CounterSupervisor:
    """Per-message counter supervision: `counter_step` with its state (see the module docstring).

    `next` is the counter that continues the sequence with delta 1 (-1 while initial or
    resynchronising): the codec's compiled fast path accepts `counter == next` inline as OK and
    sets `next = (counter + 1) % modulo`, which is `counter_step`'s first branch; every other
    counter goes through `check`. `modulo`: 16 (0..15, the E2E default) or 15 (strict AUTOSAR
    P01); the foreign-DBC input uses other moduli for its sample counters (any >= 3).
    """

    __slots__ = ("max_delta", "resync_frames", "modulo", "next", "held", "cand", "chain", "resyncs", "lost")

    def __init__(self, max_delta: int = DEFAULT_MAX_DELTA, resync_frames: int = DEFAULT_RESYNC_FRAMES,
                 modulo: int = COUNTER_MODULO) -> None:
        if isinstance(modulo, bool) or not isinstance(modulo, int) or modulo < 3:
            raise ValueError(f"counter modulo must be an integer >= 3, not {modulo!r}")
        if not 1 <= max_delta <= modulo - 2:
            raise ValueError(f"max_delta must be 1..{modulo - 2}, not {max_delta}")
        if resync_frames < 1:
            raise ValueError(f"resync_frames must be >= 1, not {resync_frames}")
        self.modulo = modulo
        self.max_delta = max_delta
        self.resync_frames = resync_frames
        self.resyncs = 0  # resynchronisations after WRONG_SEQUENCE
        self.lost = 0  # frames lost according to OK_SOME_LOST deltas
        self.reset()

    def reset(self) -> None:
        """Forget the reference: the next frame is INITIAL (call it after a timeout)."""
        self.next = -1  # the reference is next - 1 (the codec's fast path advances it)
        self.held = -1
        self.cand = -1
        self.chain = 0

    @property
    def state(self) -> tuple[int, int, int, int]:
        """(next, held, cand, chain): `counter_step`'s state."""
        return self.next, self.held, self.cand, self.chain

    @property
    def reference(self) -> int | None:
        """Counter of the last accepted frame (None while initial)."""
        exp = self.next if self.cand < 0 else self.held
        return None if exp < 0 else (exp - 1) % self.modulo

    def check(self, counter: int) -> tuple[E2EStatus | RejectKind, int]:
        """Judge `counter` (of a frame whose CRC is right): (status or RejectKind, frames lost)."""
        self.next, self.held, self.cand, self.chain, code, lost, resynced = counter_step(
            self.next, self.held, self.cand, self.chain, counter, self.max_delta, self.resync_frames, self.modulo)
        if lost:
            self.lost += lost
        if resynced:
            self.resyncs += 1
        return STATUS_OF_CODE[code], lost
