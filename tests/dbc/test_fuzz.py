"""Random ids, bytes, lengths and FD flags never raise; nothing unprotected is accepted."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluxtrack.dbc.codec import Codec, Decoded, Rejection
from fluxtrack.dbc.e2e import check

CODEC = Codec.load()
RX = CODEC.receiver()
IDS = [CODEC.frame_id(n) for n in CODEC.names]


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frame_id=st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF), st.integers(-10, 2**29 + 5)),
    data=st.one_of(st.binary(max_size=64), st.binary(min_size=8, max_size=8), st.binary(min_size=64, max_size=64)),
    is_fd=st.booleans(),
    as_bytearray=st.booleans(),
)
def test_decode_never_raises(frame_id: int, data: bytes, is_fd: bool, as_bytearray: bool) -> None:
    r = RX.decode(frame_id, bytearray(data) if as_bytearray else data, is_fd)
    assert isinstance(r, (Decoded, Rejection))
    if isinstance(r, Decoded):
        # random bytes only pass when their CRC happens to be right for this id
        assert check(data, CODEC.data_id(r.name)) and CODEC.frame_id(r.name) == frame_id
    else:
        assert r.detail and "\n" not in r.detail


def test_rejections_are_counted() -> None:
    rx = CODEC.receiver()
    n = 0
    for fid in IDS:
        for length in (0, 1, 7, 8, 63, 64):
            r = rx.decode(fid, bytes(length), CODEC.is_fd(CODEC.message_name(fid)))
            n += not r.ok
    assert sum(rx.stats().rejected.values()) == n > 0
