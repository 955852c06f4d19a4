"""decode_batch (numba) is the per-frame path: CRC bit for bit autosar-e2e, values, supervision."""

from __future__ import annotations

import numpy as np
import pytest
from e2e.p01 import e2e_p01_check, e2e_p01_protect

from fluxtrack.dbc.batch import CRC8_TABLE, KIND_OF_CODE, NOT_BATCHED, crc_p01
from fluxtrack.dbc.codec import Codec, Decoded, RejectKind

CODE_OF = {v: k for k, v in KIND_OF_CODE.items()}


def test_crc_table_kernel_is_autosar_e2e_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    n = 3000
    lengths = rng.choice([2, 3, 8, 12, 64], n)
    data = rng.integers(0, 256, (n, 64), dtype=np.uint8)
    ids = rng.integers(0, 1 << 16, n)
    ref = np.empty(n, np.uint8)
    for i in range(n):
        buf = bytearray(data[i, :lengths[i]].tobytes())
        e2e_p01_protect(buf, int(ids[i]), increment_counter=False)
        ref[i] = buf[0]
    got = np.array([crc_p01(data[i], lengths[i], ids[i], CRC8_TABLE) for i in range(n)], np.uint8)  # the kernel's CRC
    assert np.array_equal(got, ref)
    # and the check: random byte 0 (mostly wrong) and the right one, counters other than 15
    for i in range(n):
        buf = bytearray(data[i, :lengths[i]].tobytes())
        if buf[1] & 15 == 15:
            continue
        assert e2e_p01_check(buf, int(ids[i])) == (buf[0] == got[i])
        buf[0] = got[i]
        assert e2e_p01_check(buf, int(ids[i]))


def _frames_of(codec: Codec, rng: np.random.Generator, n: int) -> list[tuple[int, bytes, bool]]:
    """A stream of real frames of every message (encoders own counters), mixed at random."""
    encs = {name: codec.encoder(name) for name in codec.names}
    out = []
    names = list(codec.names)
    for _ in range(n):
        name = names[rng.integers(len(names))]
        enc = encs[name]
        if codec.row_names(name):
            k = int(rng.integers(1, 8))
            rows = [tuple(rng.uniform(-200, 200, len(enc.row_names))) for _ in range(k)]
            data = enc.encode_batch(int(rng.integers(0, 2**32)), rows)
        else:
            data = enc.encode(*rng.uniform(-1000, 1000, len(enc.signal_names)))
        out.append((codec.frame_id(name), data, codec.is_fd(name)))
    return out


def _inject_faults(frames: list[tuple[int, bytes, bool]], rng: np.random.Generator) -> list[tuple[int, bytes, bool]]:
    out = []
    for fid, data, fd in frames:
        r = rng.random()
        if r < 0.05:
            continue  # lost
        if r < 0.08 and out:
            out.append(out[int(rng.integers(max(0, len(out) - 30), len(out)))])  # replayed / repeated
        elif r < 0.11:
            bad = bytearray(data)
            bad[int(rng.integers(len(bad)))] ^= 1 << int(rng.integers(8))
            data = bytes(bad)
        elif r < 0.12:
            data = data[:-1]
        elif r < 0.13:
            fd = not fd
        elif r < 0.14:
            fid = fid + int(rng.integers(1, 16))  # another drive's id (or another message of it)
        elif r < 0.15:
            fid = int(rng.integers(0, 0x800))
        elif r < 0.17 and len(out) > 3:
            out.insert(len(out) - 2, (fid, data, fd))  # reordered
            continue
        out.append((fid, data, fd))
    return out


def _arrays(frames: list[tuple[int, bytes, bool]]) -> tuple[np.ndarray, ...]:
    ids = np.array([f for f, _, _ in frames], np.int64)
    data = np.zeros((len(frames), 64), np.uint8)
    for i, (_, d, _) in enumerate(frames):
        data[i, :len(d)] = np.frombuffer(d, np.uint8)
    lengths = np.array([len(d) for _, d, _ in frames])
    fd = np.array([x for _, _, x in frames])
    return ids, data, lengths, fd


def _assert_same(codec: Codec, r_frame: object, fid: int, res, i: int) -> None:
    code = int(res.kind[i])
    if isinstance(r_frame, Decoded):
        assert KIND_OF_CODE[code] is r_frame.status, (i, r_frame)
        assert res.counter[i] == r_frame.counter and res.lost[i] == r_frame.lost
        flat = list(r_frame.values) + [v for row in (r_frame.rows or ()) for v in row]
        got = res.values[i]
        assert np.array_equal(got[:len(flat)], np.array(flat, float))  # bit for bit (no NaN here)
        assert np.isnan(got[len(flat):]).all()
    else:
        assert KIND_OF_CODE[code] is r_frame.kind, (i, r_frame, code)
        assert np.isnan(res.values[i]).all()


@pytest.mark.parametrize("modulo,seed", [(16, 1), (15, 2), (16, 3)])
def test_batch_equals_per_frame_on_random_streams_with_faults(modulo: int, seed: int) -> None:
    codec = Codec.load(counter_modulo=modulo)
    rng = np.random.default_rng(seed)
    frames = _inject_faults(_frames_of(codec, rng, 1200), rng)
    rx_f, rx_b = codec.receiver(), codec.receiver()
    ids, data, lengths, fd = _arrays(frames)
    split = len(frames) // 3  # the first third per frame on both: the batch continues that state
    for fid, d, x in frames[:split]:
        rx_f.decode(fid, d, x)
        rx_b.decode(fid, d, x)
    res = rx_b.decode_batch(ids[split:], data[split:], lengths[split:], fd[split:])
    kinds = set()
    for j, (fid, d, x) in enumerate(frames[split:]):
        r = rx_f.decode(fid, d, x)
        if res.kind[j] == NOT_BATCHED:
            assert codec.locate(fid)[0] == "EST_PARAMS"
            r_b = rx_b.decode(fid, d, x)  # the documented fallback, in order
            assert (r_b.ok, r_b[2:5] if r_b.ok else r_b.kind) == (r.ok, r[2:5] if r.ok else r.kind)
            continue
        _assert_same(codec, r, fid, res, j)
        kinds.add(r.status if r.ok else r.kind)
    # the faults exercised every path
    assert {RejectKind.BAD_CRC, RejectKind.REPEATED, RejectKind.WRONG_SEQUENCE, RejectKind.BAD_LENGTH,
            RejectKind.UNKNOWN_ID, RejectKind.FOREIGN_DRIVE} <= kinds
    assert len(kinds) >= 9
    assert rx_b.stats() == rx_f.stats()
    for name in codec.names:  # the supervision state came back out of the kernel
        a, b = rx_f.supervisor(name), rx_b.supervisor(name)
        assert (a.state, a.lost, a.resyncs) == (b.state, b.lost, b.resyncs)


def test_batch_values_equal_cantools_for_random_payloads() -> None:
    codec = Codec.load(counter_modulo=16)  # nibble16, max_delta 14: nearly every counter is taken (values under test)
    rng = np.random.default_rng(11)
    for name in codec.names:
        if not codec.is_fast(name):
            continue
        msg = codec.db.get_message_by_name(name)
        n = 300
        data = rng.integers(0, 256, (n, msg.length), dtype=np.uint8)
        for i in range(n):
            buf = bytearray(data[i].tobytes())
            e2e_p01_protect(buf, codec.data_id(name), increment_counter=False)
            data[i] = np.frombuffer(buf, np.uint8)
        rx = codec.receiver(max_delta=14)
        res = rx.decode_batch(np.full(n, codec.frame_id(name)), data, is_fd=np.full(n, codec.is_fd(name)))
        cols = codec.signal_names(name)
        for i in range(n):
            ref = msg.decode(data[i].tobytes(), decode_choices=False)
            if res.kind[i] < 0:
                assert KIND_OF_CODE[int(res.kind[i])] in (RejectKind.DECODE_ERROR, RejectKind.REPEATED,
                                                          RejectKind.WRONG_SEQUENCE), name
                if KIND_OF_CODE[int(res.kind[i])] is RejectKind.DECODE_ERROR:
                    assert not 1 <= ref["N_SAMPLES"] <= 7
                continue
            n_used = len(cols)
            if "N_SAMPLES" in ref:
                n_used = 2 + ref["N_SAMPLES"] * len(codec.row_names(name))
            want = np.array([float(ref[c]) for c in cols[:n_used]])
            assert np.array_equal(res.values[i, :n_used], want), (name, i)
            assert np.isnan(res.values[i, n_used:]).all()


def test_bad_shapes_are_one_line_errors() -> None:
    rx = Codec.load().receiver()
    with pytest.raises(ValueError, match="frame_ids\\[N\\] and data\\[N, W >= 2\\]"):
        rx.decode_batch(np.zeros(3), np.zeros((2, 8)))
    with pytest.raises(ValueError, match="lengths must be 2 values in 0..8"):
        rx.decode_batch(np.zeros(2), np.zeros((2, 8)), lengths=[8, 9])
    res = rx.decode_batch(np.zeros(0), np.zeros((0, 8)))
    assert res.values.shape[0] == 0 and res.ok.shape == (0,)
