"""The compiled fast path is bit-for-bit cantools, over the full signal ranges (hypothesis)."""

from __future__ import annotations

import math
import struct

import pytest
from e2e.p01 import e2e_p01_protect
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluxtrack.dbc.codec import Codec, Decoded, E2EStatus, RejectKind
from fluxtrack.dbc.layout import layout_of

FAST = ["DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "DRIVE_ENCODER", "SIM_TRUTH", "EST_STATE", "EST_STATE_FD", "EST_LOAD"]
COMPILED = FAST + ["DRIVE_STATUS", "EST_STATUS", "EST_COMMAND"]  # compiled too, though not per sample
CODEC = Codec.load()
SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _same(a: object, b: object) -> bool:
    """Equal values and, for floats, equal bits."""
    if isinstance(a, float) or isinstance(b, float):
        return struct.pack("<d", float(a)) == struct.pack("<d", float(b))  # type: ignore[arg-type]
    return a == b


def _bounds(name: str) -> dict[str, tuple[float, float]]:
    lay = layout_of(CODEC.db.get_message_by_name(name))
    assert lay is not None
    return {f.name: (f.minimum, f.maximum) for f in lay.fields}


def test_the_per_sample_messages_are_compiled() -> None:
    for name in COMPILED:
        assert CODEC.is_fast(name), name
    assert not CODEC.is_fast("EST_PARAMS")  # multiplexed: cantools
    shapes = {n: layout_of(CODEC.db.get_message_by_name(n)).shape for n in FAST}
    assert shapes["DRIVE_SAMPLE_FD"] == shapes["EST_STATE_FD"] == "struct"  # byte-aligned batches
    assert shapes["DRIVE_SAMPLE"] == "int"  # 13-bit signals


@st.composite
def physical_values(draw: st.DrawFn, name: str) -> list[float]:
    out = []
    for sig, (lo, hi) in _bounds(name).items():
        span = hi - lo
        v = draw(st.one_of(
            st.floats(lo, hi, allow_nan=False),
            st.floats(lo - span, hi + span, allow_nan=False),
            st.sampled_from([lo, hi, math.inf, -math.inf, 0.0]),
            st.integers(int(lo), int(hi)),
        ))
        out.append(v)
    return out


@pytest.mark.parametrize("name", COMPILED)
def test_encode_equals_cantools_after_saturation(name: str) -> None:
    msg = CODEC.db.get_message_by_name(name)
    bounds = _bounds(name)

    @SETTINGS
    @given(values=physical_values(name))
    def check(values: list[float]) -> None:
        enc = CODEC.encoder(name)
        data = enc.encode(*values)
        clipped = {s: min(max(v, lo), hi) for (s, (lo, hi)), v in zip(bounds.items(), values)}
        n_out = sum(1 for (s, (lo, hi)), v in zip(bounds.items(), values) if not lo <= v <= hi)
        assert enc.saturated == n_out
        ref = bytearray(msg.encode({"CRC": 0, "COUNTER": 0, **clipped}, strict=True))
        e2e_p01_protect(ref, CODEC.data_id(name), increment_counter=False)
        assert data == bytes(ref)
        assert enc.counter == 0 and data[1] & 15 == 0

    check()


@pytest.mark.parametrize("name", COMPILED)
def test_decode_equals_cantools_for_any_payload(name: str) -> None:
    msg = CODEC.db.get_message_by_name(name)
    rx = CODEC.receiver()
    fid, fd = CODEC.frame_id(name), CODEC.is_fd(name)
    names = CODEC.signal_names(name)
    rows_names = CODEC.row_names(name)

    @SETTINGS
    @given(payload=st.binary(min_size=msg.length, max_size=msg.length), counter=st.integers(0, CODEC.counter_modulo - 1))
    def check(payload: bytes, counter: int) -> None:
        buf = bytearray(payload)
        buf[1] = (buf[1] & 0xF0) | counter
        e2e_p01_protect(buf, CODEC.data_id(name), increment_counter=False)
        rx.resync(name)
        r = rx.decode(fid, bytes(buf), fd)
        ref = msg.decode(bytes(buf), decode_choices=False)
        if rows_names:
            n = ref["N_SAMPLES"]
            if not 1 <= n <= 7:
                assert not r.ok and r.kind is RejectKind.DECODE_ERROR
                return
            assert isinstance(r, Decoded)
            assert len(r.rows) == n
            for k, row in enumerate(r.rows):
                for base, v in zip(rows_names, row):
                    assert _same(v, ref[f"{base}_{k}"]), (base, k)
            assert all(_same(v, ref[s]) for s, v in zip(("N_SAMPLES", "SEQ"), r.values))
        else:
            assert isinstance(r, Decoded) and r.rows is None
            assert len(r.values) == len(names)
            for s, v in zip(names, r.values):
                assert _same(v, ref[s]), s
        assert r.counter == ref["COUNTER"] == counter and r.status is E2EStatus.INITIAL and r.lost == 0

    check()


@pytest.mark.parametrize("name", COMPILED)
def test_round_trip_within_half_a_step(name: str) -> None:
    msg = CODEC.db.get_message_by_name(name)
    enc, rx = CODEC.encoder(name), CODEC.receiver()
    fid, fd = CODEC.frame_id(name), CODEC.is_fd(name)

    @SETTINGS
    @given(values=physical_values(name))
    def check(values: list[float]) -> None:
        if CODEC.row_names(name):
            values[0] = 7  # N_SAMPLES: a full batch, every row compared
        r = rx.decode(fid, enc.encode(*values), fd)
        assert r.ok and r.status in (E2EStatus.OK, E2EStatus.INITIAL), r
        got = list(r.values) + [v for row in (r.rows or ()) for v in row]
        for sig_name, v_in, v_out in zip(CODEC.signal_names(name), values, got):
            sig = msg.get_signal_by_name(sig_name)
            lo, hi = _bounds(name)[sig_name]
            expect = min(max(v_in, lo), hi)
            assert abs(v_out - expect) <= abs(sig.scale) / 2 * (1 + 1e-9) + 1e-12 * abs(expect), sig_name

    check()


def test_batch_encode_and_decode() -> None:
    enc, rx = CODEC.encoder("DRIVE_SAMPLE_FD"), CODEC.receiver()
    rows = [(0.005 * k, -0.01 * k, 0.02 * k, -0.04 * k) for k in range(1, 4)]
    r = rx.decode(CODEC.frame_id("DRIVE_SAMPLE_FD"), enc.encode_batch(2**32 + 5, rows), True)
    assert r.ok and r.values == (3, 5) and len(r.rows) == 3
    for got, want in zip(r.rows, rows):
        assert got == pytest.approx(want, abs=1e-12)
    with pytest.raises(ValueError, match="1..7 rows"):
        enc.encode_batch(0, [(0, 0, 0, 0)] * 8)
    with pytest.raises(ValueError, match="rows need 4"):
        enc.encode_batch(0, [(0, 0, 0)])


def test_encode_errors_are_clear() -> None:
    enc = CODEC.encoder("DRIVE_SAMPLE")
    with pytest.raises(ValueError, match="DRIVE_SAMPLE: cannot encode a NaN"):
        enc.encode(math.nan, 0.0, 0.0, 0.0)
    with pytest.raises(TypeError):
        enc.encode(1.0, 2.0)
    assert enc.counter is None  # nothing was sent


@pytest.mark.parametrize("name", ["DRIVE_SAMPLE", "SIM_TRUTH", "EST_STATE"])
def test_table_and_arithmetic_decoders_agree(name: str) -> None:
    """The lookup-table decoder and the plain shift/scale decoder give the same bits."""
    rx_t, rx_a = CODEC.receiver(), CODEC.receiver(tables=False)
    msg = CODEC.db.get_message_by_name(name)
    fid = CODEC.frame_id(name)

    @SETTINGS
    @given(payload=st.binary(min_size=msg.length, max_size=msg.length))
    def check(payload: bytes) -> None:
        buf = bytearray(payload)
        buf[1] &= 0xF0
        e2e_p01_protect(buf, CODEC.data_id(name), increment_counter=False)
        rx_t.resync()
        rx_a.resync()
        a, b = rx_t.decode(fid, bytes(buf)), rx_a.decode(fid, bytes(buf))
        assert a.ok and b.ok and all(_same(x, y) for x, y in zip(a.values, b.values))

    check()


def test_the_generated_decoder_is_typed_and_its_source_readable() -> None:
    import inspect
    import textwrap
    import typing

    from fluxtrack.dbc.codec import DecodeFn, Receiver

    assert typing.get_type_hints(Receiver)["decode"] is DecodeFn  # declared, not a stub
    assert "decode" not in vars(Receiver)
    codec = Codec.load(drive_id=3)
    rx = codec.receiver()
    fid = codec.frame_id("DRIVE_SAMPLE")
    assert rx.decode_source.startswith("def decode(frame_id, data, is_fd=False):")
    assert f"if frame_id == {fid}:" in rx.decode_source
    # inspect (and tracebacks) find the generated lines
    assert textwrap.dedent(inspect.getsource(rx.decode)) == rx.decode_source
    r = rx.decode(fid, codec.encoder("DRIVE_SAMPLE").encode(1.0, -1.0, 10.0, -10.0))
    assert r.ok and r.values == pytest.approx((1.0, -1.0, 10.0, -10.0), abs=0.01)
