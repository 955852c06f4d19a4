"""Counter supervision has one semantics: `fluxtrack.dbc.e2e.counter_step`.

The batch decoder runs that function compiled by numba, and the codec's generated receive path
inlines its first branch. These tests show both equal to the reference over every (state,
counter) pair and over long streams with gaps, repeats and wraps. They also check the reference
itself against the rules written out as a table.
"""

from __future__ import annotations

import itertools
import random

import numpy as np
import pytest

from fluxtrack.dbc.batch import KIND_OF_CODE, _counter_step
from fluxtrack.dbc.codec import Codec
from fluxtrack.dbc.e2e import (CODE_INITIAL, CODE_OK, CODE_OK_SOME_LOST, CODE_REPEATED, CODE_WRONG_SEQUENCE,
                               CounterSupervisor, E2EStatus, RejectKind, counter_step, protect)

MODULI = (15, 16)


def states(modulo: int, resync_frames: int):
    """Every state the supervisor can be in: no candidate (next -1..modulo-1), or a candidate
    open (next -1, held -1..modulo-1, cand 0..modulo-1, chain 1..resync_frames-1)."""
    for nxt in range(-1, modulo):
        yield nxt, -1, -1, 0
    for held, cand, chain in itertools.product(range(-1, modulo), range(modulo), range(1, resync_frames)):
        yield -1, held, cand, chain


@pytest.mark.parametrize("modulo", MODULI)
def test_compiled_step_equals_the_reference_for_every_state_and_counter(modulo: int) -> None:
    n = 0
    for max_delta, resync_frames in itertools.product((1, 2, 3, modulo - 2), (1, 2, 3)):
        for st in states(modulo, resync_frames):
            for c in range(-1, 17):  # the nibble's 16 values, plus out-of-range on both sides
                args = (*st, c, max_delta, resync_frames, modulo)
                assert tuple(_counter_step(*args)) == counter_step(*args), args
                n += 1
    assert n > 10_000


@pytest.mark.parametrize("modulo", MODULI)
@pytest.mark.parametrize("max_delta", [1, 3, 6])
def test_reference_follows_the_rules_for_every_prev_new_pair(modulo: int, max_delta: int) -> None:
    """After an accepted `prev`, the verdict on `new` is the table of the e2e.py docstring."""
    for prev, new in itertools.product(range(modulo), range(16)):
        for resync_frames in (1, 3):
            sup = CounterSupervisor(max_delta, resync_frames, modulo)
            assert sup.check(prev) == (E2EStatus.INITIAL, 0)
            d = (new - prev) % modulo
            if new >= modulo:
                want = (RejectKind.WRONG_SEQUENCE, 0)
            elif d == 0:
                want = (RejectKind.REPEATED, 0)
            elif d == 1:
                want = (E2EStatus.OK, 0)
            elif d <= max_delta:
                want = (E2EStatus.OK_SOME_LOST, d - 1)
            elif resync_frames == 1:  # out of sequence, adopted at once
                want = (E2EStatus.INITIAL, 0)
            else:
                want = (RejectKind.WRONG_SEQUENCE, 0)
            assert sup.check(new) == want, (prev, new, resync_frames)
            accepted = want[0] in (E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL)
            assert sup.reference == (new if accepted else prev)
            assert sup.lost == want[1] and sup.resyncs == (1 if want[0] is E2EStatus.INITIAL else 0)


def test_a_broken_chain_is_not_adopted_and_an_in_sequence_one_is() -> None:
    sup = CounterSupervisor(max_delta=3, resync_frames=3, modulo=16)
    # a jump to 12: the chain 12, 13, 15 is adopted at 15; then a stray 9, 10 is rejected and
    # the stream goes on in sequence with the kept reference (0 after 15)
    seq = [5, 6, 12, 13, 15, 9, 10, 0]
    got = [sup.check(c)[0] for c in seq]
    assert got == [E2EStatus.INITIAL, E2EStatus.OK, RejectKind.WRONG_SEQUENCE, RejectKind.WRONG_SEQUENCE,
                   E2EStatus.INITIAL, RejectKind.WRONG_SEQUENCE, RejectKind.WRONG_SEQUENCE, E2EStatus.OK]
    assert sup.reference == 0 and sup.resyncs == 1
    sup = CounterSupervisor(max_delta=3, resync_frames=3, modulo=15)
    # a 15 (invalid under strict P01) breaks the chain 3, 4 that would have resynchronised at 5
    assert [sup.check(c)[0] for c in (10, 3, 4, 15, 5, 6, 7)] == [
        E2EStatus.INITIAL, RejectKind.WRONG_SEQUENCE, RejectKind.WRONG_SEQUENCE, RejectKind.WRONG_SEQUENCE,
        RejectKind.WRONG_SEQUENCE, RejectKind.WRONG_SEQUENCE, E2EStatus.INITIAL]


def _stream(modulo: int, seed: int) -> list[int]:
    """Every triple of nibble values in a row (so every state reached from every counter), then
    a random walk with steps 0 (repeat), 1, gaps, jumps back and invalid values."""
    out = [c for t in itertools.product(range(16), repeat=3) for c in t]
    rng = random.Random(seed)
    c = 0
    for _ in range(6000):
        c = (c + rng.choice([1] * 12 + [0, 2, 3, 4, 5, 9, 14])) % modulo
        out.append(15 if rng.random() < 0.01 else c)
    return out


@pytest.mark.parametrize("modulo", MODULI)
def test_generated_decoder_and_batch_kernel_equal_the_reference_on_streams(modulo: int) -> None:
    codec = Codec.load(counter_modulo=modulo)
    fid = codec.frame_id("DRIVE_SAMPLE")
    base = bytearray(codec.encoder("DRIVE_SAMPLE").encode(1.0, -1.0, 10.0, -10.0))
    counters = _stream(modulo, seed=modulo)
    frames = []
    for c in counters:
        f = bytearray(base)
        f[1] = (f[1] & 0xF0) | c
        protect(f, fid)
        frames.append(bytes(f))
    ref = CounterSupervisor(codec.max_delta, codec.resync_frames, modulo)
    want = [ref.check(c) for c in counters]
    assert {s for s, _ in want} == {E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL,
                                    RejectKind.REPEATED, RejectKind.WRONG_SEQUENCE}

    rx = codec.receiver()  # the generated per-frame path (DRIVE_SAMPLE is inlined in decode)
    got = []
    for f in frames:
        r = rx.decode(fid, f)
        got.append((r.status, r.lost) if r.ok else (r.kind, 0))
    assert got == want
    sup = rx.supervisor("DRIVE_SAMPLE")
    assert (sup.state, sup.lost, sup.resyncs) == (ref.state, ref.lost, ref.resyncs)

    rx = codec.receiver()  # the numba kernel, the whole stream in one call
    res = rx.decode_batch(np.full(len(frames), fid), np.frombuffer(b"".join(frames), np.uint8).reshape(len(frames), -1))
    assert [(KIND_OF_CODE[int(k)], int(n)) for k, n in zip(res.kind, res.lost)] == want
    sup = rx.supervisor("DRIVE_SAMPLE")
    assert (sup.state, sup.lost, sup.resyncs) == (ref.state, ref.lost, ref.resyncs)


def test_result_codes_are_the_batch_kinds() -> None:
    assert KIND_OF_CODE[CODE_OK] is E2EStatus.OK and KIND_OF_CODE[CODE_OK_SOME_LOST] is E2EStatus.OK_SOME_LOST
    assert KIND_OF_CODE[CODE_INITIAL] is E2EStatus.INITIAL
    assert KIND_OF_CODE[CODE_REPEATED] is RejectKind.REPEATED
    assert KIND_OF_CODE[CODE_WRONG_SEQUENCE] is RejectKind.WRONG_SEQUENCE
