"""Receiver.decode on arbitrary ids, bytes, lengths and FD flags: never raises, every rejection
has a one-line detail; valid frames interleaved with garbage still decode."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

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


@settings(max_examples=200, deadline=None)
@given(junk=st.lists(st.tuples(st.sampled_from([0x100, 0x110, 0x160, 0x190]), st.binary(max_size=64), st.booleans()),
                     max_size=10))
def test_garbage_between_good_frames_never_corrupts_decoding(junk):
    rx = RX
    rx.resync()
    enc = CODEC.encoder("DRIVE_SAMPLE")
    vals = (1.5, -2.25, 100.0, -50.0)
    first = rx.decode(enc.frame_id, enc.encode(*vals))
    assert first.ok
    for fid, data, fd in junk:
        rx.decode(fid, data, fd)
    rx.resync()  # after garbage of unknown length the service resyncs (timeouts do)
    r = rx.decode(enc.frame_id, enc.encode(*vals))
    assert r.ok and all(abs(a - b) < 0.13 for a, b in zip(r.values, vals))


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=64), fd=st.booleans())
def test_fd_batch_and_mux_paths(data, fd):
    rx = RX
    rx.resync()
    for name in ("DRIVE_SAMPLE_FD", "EST_STATE_FD", "EST_PARAMS", "EST_COMMAND"):
        r = rx.decode(CODEC.frame_id(name), data, fd)
        assert r.ok or ("\n" not in r.detail and r.detail)
