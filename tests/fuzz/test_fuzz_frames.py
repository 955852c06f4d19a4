"""Receiver.decode on arbitrary ids, bytes, lengths and FD flags: never raises, every rejection
has a one-line detail; valid frames interleaved with garbage still decode."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from fluxtrack.dbc import e2e
from fluxtrack.dbc.codec import Codec, Rejection

CODEC = Codec.load(0)
RX = CODEC.receiver()  # one receiver (building one compiles its decoder): resync per example
IDS = st.one_of(st.integers(0, 0x7FF), st.sampled_from([CODEC.frame_id(n) + d for n in CODEC.names for d in (0, 1, 15)]),
                st.integers(-2**40, 2**40))


@settings(max_examples=400, deadline=None)
@given(frames=st.lists(st.tuples(IDS, st.binary(max_size=72), st.booleans()), min_size=1, max_size=20))
def test_decode_never_raises(frames):
    rx = RX
    rx.resync()
    for fid, data, fd in frames:
        r = rx.decode(fid, data, fd)
        if not r.ok:
            assert isinstance(r, Rejection)
            assert r.detail and "\n" not in r.detail
    stats = rx.stats().as_dict()
    assert all(v >= 0 for v in stats.values())


def _valid_sample(counter_and_payload):
    """A DRIVE_SAMPLE of drive 0 with a right CRC but an arbitrary counter and payload: garbage
    that passes the CRC and reaches the counter supervisor."""
    counter, payload = counter_and_payload
    buf = bytearray(b"\x00" + bytes([(payload[0] & 0xF0) | counter]) + payload[1:])
    e2e.protect(buf, SAMPLE_ID)
    return (SAMPLE_ID, bytes(buf), False)


SAMPLE_ID = CODEC.frame_id("DRIVE_SAMPLE")
JUNK = st.one_of(
    st.tuples(st.sampled_from([0x100, 0x110, 0x160, 0x190]), st.binary(max_size=64), st.booleans()),
    st.tuples(st.integers(0, 15), st.binary(min_size=7, max_size=7)).map(_valid_sample))


@settings(max_examples=300, deadline=None)
@given(junk=st.lists(JUNK, max_size=10))
def test_garbage_between_good_frames_never_corrupts_decoding(junk):
    """Good frame, garbage, good frame, with no resync in between: the second good frame is
    judged exactly as an independent counter supervisor fed only the garbage that passed length,
    FD flag and CRC (bad-CRC garbage must leave the reference untouched)."""
    rx = RX
    rx.resync()  # a fresh reference for this example (setup, not between the frames)
    enc = CODEC.encoder("DRIVE_SAMPLE")
    vals = (1.5, -2.25, 100.0, -50.0)
    first = rx.decode(SAMPLE_ID, enc.encode(*vals))
    assert first.ok
    ref = e2e.CounterSupervisor()
    ref.check(first.counter)
    for fid, data, fd in junk:
        r = rx.decode(fid, data, fd)
        if fid == SAMPLE_ID and not fd and len(data) == CODEC.length("DRIVE_SAMPLE") and e2e.check(data, SAMPLE_ID):
            want, _ = ref.check(data[1] & 0x0F)
            assert (r.status if r.ok else r.kind) is want
        elif fid == SAMPLE_ID:
            assert not r.ok
    second = enc.encode(*vals)
    want, lost = ref.check(second[1] & 0x0F)
    r = rx.decode(SAMPLE_ID, second)
    if isinstance(want, e2e.RejectKind):
        assert not r.ok and r.kind is want, (r, want)
    else:
        assert r.ok and r.status is want and r.lost == lost, (r, want)
        assert all(abs(a - b) < 0.13 for a, b in zip(r.values, vals))


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=64), fd=st.booleans())
def test_fd_batch_and_mux_paths(data, fd):
    rx = RX
    rx.resync()
    for name in ("DRIVE_SAMPLE_FD", "EST_STATE_FD", "EST_PARAMS", "EST_COMMAND"):
        r = rx.decode(CODEC.frame_id(name), data, fd)
        assert r.ok or ("\n" not in r.detail and r.detail)
