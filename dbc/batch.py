"""Vectorised decoding of many frames at once (numba): layouts, E2E P01 CRC, counter supervision.

`Receiver.decode_batch` (dbc/codec.py) is the API; this module holds the compiled kernel and the
tables it reads. Semantics are the per-frame path's, frame by frame in array order:

- checks in the same order (known id / foreign drive, FD flag, length, CRC, N_SAMPLES, counter);
- the CRC is CRC-8 SAE J1850 (0x1D) over data id (BOTH) and bytes 1..n-1 from a 256-entry table,
  effective init 0x00 and no final xor, which is E2E P01's chained Crc_CalculateCRC8 (tested bit
  for bit against autosar-e2e's `e2e_p01_protect` / `e2e_p01_check`, which remain the reference);
- the counter supervision is `fluxtrack.dbc.e2e.counter_step` itself, compiled by numba (the function
  `CounterSupervisor.check` calls; its first branch, delta 1, inlined); the receiver copies its supervisors' state in and back out, so
  per-frame and batch decoding interleave freely;
- values are cantools' `raw * scale + offset` in float64, in `codec.signal_names(name)` order
  (batch messages: the scalars, then the rows row-major; rows at or beyond N_SAMPLES are NaN).

Result codes (`kind`): 0 OK, 1 OK_SOME_LOST, 2 INITIAL (used); `NOT_BATCHED` (3): a message the
kernel does not decode (multiplexed EST_PARAMS: pass it to `rx.decode`; its state is untouched);
negative: a rejection, `-1 - i` for the i-th member of `RejectKind` (see `KIND_OF_CODE`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fluxtrack.dbc.e2e import (CODE_INITIAL, CODE_OK, CODE_OK_SOME_LOST, REJECT_CODE, STATUS_OF_CODE, E2EStatus,
                               RejectKind, counter_step)

NOT_BATCHED = 3
_REJECT = REJECT_CODE
KIND_OF_CODE: dict[int, E2EStatus | RejectKind | None] = {**STATUS_OF_CODE, NOT_BATCHED: None}
"""Result code -> E2EStatus (accepted), RejectKind (rejected) or None (NOT_BATCHED)."""

R_BAD_CRC = _REJECT[RejectKind.BAD_CRC]
R_BAD_LENGTH = _REJECT[RejectKind.BAD_LENGTH]
R_UNKNOWN_ID = _REJECT[RejectKind.UNKNOWN_ID]
R_FOREIGN_DRIVE = _REJECT[RejectKind.FOREIGN_DRIVE]
R_NOT_FD = _REJECT[RejectKind.NOT_FD]
R_NOT_CLASSIC = _REJECT[RejectKind.NOT_CLASSIC]
R_DECODE_ERROR = _REJECT[RejectKind.DECODE_ERROR]

MAX_FIELD_BITS = 57  # a field is gathered from at most 8 bytes into one uint64

# supervisor state columns (CounterSupervisor: next, held, cand, chain, lost, resyncs)
S_NEXT, S_HELD, S_CAND, S_CHAIN, S_LOST, S_RESYNCS = range(6)


def crc8_table() -> np.ndarray:
    """CRC-8 SAE J1850 (polynomial 0x1D) of every single byte, register starting at 0."""
    t = np.zeros(256, np.uint8)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[i] = c
    return t


CRC8_TABLE = crc8_table()


@njit(cache=True, inline="always")
def crc_p01(row: np.ndarray, length: int, data_id: int, table: np.ndarray) -> int:
    """P01 CRC of row[1:length] for `data_id` (what decode_frames compares with row[0])."""
    c = table[data_id & 0xFF]
    c = table[c ^ ((data_id >> 8) & 0xFF)]
    for j in range(1, length):
        c = table[c ^ row[j]]
    return c


# The counter rules: the reference function itself, compiled (one implementation).
_counter_step = njit(cache=True)(counter_step)


@njit(cache=True)
def decode_frames(frame_ids, data, lengths, is_fd, by_wire, by_base, msg_len, msg_fd, msg_data_id, msg_batched,
                  msg_nf, f_start, f_len, f_signed, f_scale, f_offset, msg_count_f, msg_n_scalars, msg_per_row,
                  st, max_delta, resync_frames, modulo, table, values, kind, counter, lost):
    """Decode every frame into the preallocated outputs (values NaN-filled by the caller)."""
    n = frame_ids.shape[0]
    for i in range(n):
        counter[i] = -1
        lost[i] = 0
        fid = frame_ids[i]
        if fid < 0 or fid >= by_wire.shape[0]:
            kind[i] = R_UNKNOWN_ID
            continue
        m = by_wire[fid]
        if m < 0:
            kind[i] = R_FOREIGN_DRIVE if by_base[fid & 0x7F0] >= 0 else R_UNKNOWN_ID
            continue
        if not msg_batched[m]:
            kind[i] = NOT_BATCHED
            continue
        length = msg_len[m]
        if is_fd[i] != msg_fd[m]:
            kind[i] = R_NOT_FD if msg_fd[m] else R_NOT_CLASSIC
            continue
        if lengths[i] != length:
            kind[i] = R_BAD_LENGTH
            continue
        if crc_p01(data[i], length, msg_data_id[m], table) != data[i, 0]:
            kind[i] = R_BAD_CRC
            continue
        n_rows_valid = -1
        cf = msg_count_f[m]
        if cf >= 0:  # N_SAMPLES: 1..rows
            s, ln = f_start[m, cf], f_len[m, cf]
            n_rows_valid = (data[i, s // 8] >> (s % 8)) & ((1 << ln) - 1)
            n_rows_max = (msg_nf[m] - msg_n_scalars[m]) // msg_per_row[m]
            if n_rows_valid < 1 or n_rows_valid > n_rows_max:
                kind[i] = R_DECODE_ERROR
                continue
        c = np.int64(data[i, 1] & 15)
        counter[i] = c
        if c == st[m, S_NEXT]:  # counter_step's first branch (delta 1), inlined as in the codec
            st[m, S_NEXT] = (c + 1) % modulo
            kind[i] = CODE_OK
        else:
            nxt, held, cand, chain, code, nl, resynced = _counter_step(
                st[m, S_NEXT], st[m, S_HELD], st[m, S_CAND], st[m, S_CHAIN], c, max_delta, resync_frames, modulo)
            st[m, S_NEXT], st[m, S_HELD], st[m, S_CAND], st[m, S_CHAIN] = nxt, held, cand, chain
            st[m, S_LOST] += nl
            st[m, S_RESYNCS] += resynced
            kind[i] = code
            lost[i] = nl
            if code < 0:
                continue
        n_used = msg_nf[m]
        if n_rows_valid >= 0:
            n_used = msg_n_scalars[m] + n_rows_valid * msg_per_row[m]
        for k in range(n_used):
            s = f_start[m, k]
            ln = f_len[m, k]
            b0 = s >> 3
            sh = s & 7
            v = 0
            for j in range((sh + ln + 7) >> 3):
                v |= np.int64(data[i, b0 + j]) << (8 * j)
            raw = (v >> sh) & ((np.int64(1) << ln) - 1)
            if f_signed[m, k] and raw >= (np.int64(1) << (ln - 1)):
                raw -= np.int64(1) << ln
            values[i, k] = raw * f_scale[m, k] + f_offset[m, k]
