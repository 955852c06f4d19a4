"""E2E P01 and the counter supervision: every error kind is detected, nothing bad passes."""

from __future__ import annotations

import pytest

from fluxtrack.dbc.codec import Codec, Decoded, E2EStatus, RejectKind, Rejection
from e2e.p01 import e2e_p01_check, e2e_p01_protect

from fluxtrack.dbc.e2e import (AUTOSAR_COUNTER_MODULO, COUNTER_MODULO, NIBBLE_COUNTER_MODULO, CounterSupervisor,
                               check, crc_p01, protect)

# most tests here run the nibble16 option (0..15: counter 15 and the 16-wrap covered); the
# default, strict AUTOSAR P01 (0..14), has its own tests
CODEC = Codec.load(counter_modulo=NIBBLE_COUNTER_MODULO)
FID = CODEC.frame_id("DRIVE_SAMPLE")


def frames(n: int, name: str = "DRIVE_SAMPLE", codec: Codec = CODEC) -> list[bytes]:
    enc = codec.encoder(name)
    return [enc.encode(0.1 * i, -0.1 * i, 1.0 * i, -1.0 * i) for i in range(n)]


def test_crc_is_p01_over_data_id_both_then_payload(kit) -> None:
    for data in frames(20):
        assert data[0] == kit.p01_crc(FID, data)
        assert check(data, FID) and not check(data, FID + 1)


def test_encoder_counter_runs_0_to_15_and_wraps(kit) -> None:
    assert NIBBLE_COUNTER_MODULO == 16 and CODEC.counter_modulo == 16
    assert [f[1] & 15 for f in frames(40)] == [i % 16 for i in range(40)]
    par = CODEC.encoder("EST_PARAMS")  # the cantools path counts alike
    assert [par.encode(1, 0.1, 0.1, 0, 1, 0, 0)[1] & 15 for _ in range(40)] == [i % 16 for i in range(40)]
    data = frames(40)
    for f in data:  # the CRC of every counter, 15 included, is the P01 CRC
        assert f[0] == kit.p01_crc(FID, f) == crc_p01(f, FID)


def test_counter_15_frames_pass_the_crc_check_and_only_with_the_right_crc() -> None:
    f15 = frames(16)[15]
    assert f15[1] & 15 == 15
    assert not e2e_p01_check(bytearray(f15), FID)  # the C check refuses 15 (invalid in AUTOSAR P01)
    assert check(f15, FID) and not check(f15, FID + 1)
    rx = CODEC.receiver()
    for bit in range(64):
        bad = bytearray(f15)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert rx.decode(FID, bytes(bad)).kind is RejectKind.BAD_CRC, bit
    r = rx.decode(FID, f15)
    assert r.ok and r.counter == 15


def test_strict_autosar_p01_is_the_default_and_counts_0_to_14_like_the_c_library() -> None:
    assert COUNTER_MODULO == AUTOSAR_COUNTER_MODULO == 15
    strict = Codec.load()
    assert strict.counter_modulo == 15 and CounterSupervisor().modulo == 15
    got = frames(40, codec=strict)
    assert [f[1] & 15 for f in got] == [i % 15 for i in range(40)]
    # a strict P01 sender: the C library increments the counter itself (14 -> 0)
    ref = bytearray(got[0])
    for f in got[1:]:
        nxt = bytearray(f)
        nxt[1] = (nxt[1] & 0xF0) | (ref[1] & 15)
        e2e_p01_protect(nxt, FID)
        assert bytes(nxt) == f
        ref = nxt
    rx = strict.receiver()
    statuses = [rx.decode(FID, x) for x in got[12:17]]  # counters 12, 13, 14, 0, 1
    assert [s.status for s in statuses] == [E2EStatus.INITIAL] + [E2EStatus.OK] * 4
    f15 = frames(16)[15]  # a 0..15 sender's counter 15: invalid for a strict receiver
    rx.resync()
    assert rx.decode(FID, frames(15)[14]).ok
    assert rx.decode(FID, f15).kind is RejectKind.WRONG_SEQUENCE
    with pytest.raises(ValueError, match="counter modulo must be 16"):
        Codec.load(counter_modulo=8)


@pytest.mark.parametrize("modulo", [16, 15])
def test_lost_frames_counted_across_the_wrap(modulo: int) -> None:
    codec = Codec.load(counter_modulo=modulo)
    f = frames(40, codec=codec)
    for start in range(modulo - 4, modulo):
        rx = codec.receiver()
        assert rx.decode(FID, f[start]).ok
        r = rx.decode(FID, f[start + 3])  # across the wrap for every start
        assert r.ok and r.status is E2EStatus.OK_SOME_LOST and r.lost == 2, (modulo, start)
        r = rx.decode(FID, f[start + 4])
        assert r.ok and r.status is E2EStatus.OK and r.counter == (start + 4) % modulo
        assert rx.stats().lost == 2


def test_gap_of_16_frames_aliases_as_documented() -> None:
    f = frames(40)
    rx = CODEC.receiver()
    assert rx.decode(FID, f[3]).ok
    assert rx.decode(FID, f[19]).kind is RejectKind.REPEATED  # 16 later: the same counter
    r = rx.decode(FID, f[20])  # 17 later: looks like the next frame
    assert r.ok and r.status is E2EStatus.OK and r.lost == 0


def test_every_single_bit_flip_is_a_bad_crc() -> None:
    for name in ("DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "EST_STATUS"):
        enc = CODEC.encoder(name)
        good = enc.encode(*([1] * len(enc.signal_names)))
        fid, fd = CODEC.frame_id(name), CODEC.is_fd(name)
        rx = CODEC.receiver()
        for bit in range(8 * len(good)):
            bad = bytearray(good)
            bad[bit // 8] ^= 1 << (bit % 8)
            r = rx.decode(fid, bytes(bad), fd)
            assert isinstance(r, Rejection) and r.kind is RejectKind.BAD_CRC, (name, bit)
        r = rx.decode(fid, good, fd)
        assert r.ok and r.status is E2EStatus.INITIAL  # the bad frames left no state behind
        assert rx.stats().rejected == {RejectKind.BAD_CRC: 8 * len(good)}


def test_repeated_frame_never_passes() -> None:
    f = frames(3)
    rx = CODEC.receiver()
    assert rx.decode(FID, f[0]).status is E2EStatus.INITIAL
    for _ in range(5):
        r = rx.decode(FID, f[0])
        assert not r.ok and r.kind is RejectKind.REPEATED and "repeats" in r.detail
    assert rx.decode(FID, f[1]).status is E2EStatus.OK
    assert rx.decode(FID, f[1]).kind is RejectKind.REPEATED
    assert rx.decode(FID, f[2]).status is E2EStatus.OK


@pytest.mark.parametrize("start", [0, 12, 13, 14])
def test_skipped_frames_are_counted_across_the_wrap(start: int) -> None:
    f = frames(40)
    rx = CODEC.receiver()  # default max_delta 3: up to 2 lost frames tolerated
    assert rx.decode(FID, f[start]).ok
    r = rx.decode(FID, f[start + 2])
    assert r.ok and r.status is E2EStatus.OK_SOME_LOST and r.lost == 1
    r = rx.decode(FID, f[start + 5])
    assert r.ok and r.status is E2EStatus.OK_SOME_LOST and r.lost == 2
    r = rx.decode(FID, f[start + 6])
    assert r.ok and r.status is E2EStatus.OK and r.lost == 0
    assert rx.stats().lost == 3 and not rx.stats().rejected


def test_wrap_15_to_0_is_in_sequence() -> None:
    f = frames(18)
    rx = CODEC.receiver()
    statuses = [rx.decode(FID, x) for x in f[14:18]]  # counters 14, 15, 0, 1
    assert [s.counter for s in statuses] == [14, 15, 0, 1]
    assert [s.status for s in statuses] == [E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OK, E2EStatus.OK]


def test_out_of_order_and_too_far_are_wrong_sequence_and_resync() -> None:
    f = frames(40)
    rx = CODEC.receiver(max_delta=3, resync_frames=3)
    assert rx.decode(FID, f[5]).ok
    assert rx.decode(FID, f[4]).kind is RejectKind.WRONG_SEQUENCE  # backwards
    assert rx.decode(FID, f[6]).status is E2EStatus.OK  # the stray frame did not derail the stream
    # a gap of 4 frames (delta 5 > max_delta): wrong sequence, then resync after 3 in-sequence frames
    assert rx.decode(FID, f[11]).kind is RejectKind.WRONG_SEQUENCE
    assert rx.decode(FID, f[12]).kind is RejectKind.WRONG_SEQUENCE
    r = rx.decode(FID, f[13])
    assert r.ok and r.status is E2EStatus.INITIAL
    assert rx.decode(FID, f[14]).status is E2EStatus.OK
    s = rx.stats()
    assert s.rejected == {RejectKind.WRONG_SEQUENCE: 3} and s.resyncs == 1 and s.e2e_errors == 3


def test_replayed_old_frames_interleaved_do_not_resync() -> None:
    f = frames(40)
    rx = CODEC.receiver()
    assert rx.decode(FID, f[20]).ok
    for i in range(21, 30):
        old = rx.decode(FID, f[i - 8])  # an attacker replays old frames in between
        assert not old.ok
        r = rx.decode(FID, f[i])
        assert r.ok and r.status is E2EStatus.OK, i


def test_wrong_length_unknown_foreign_masquerade_and_frame_format() -> None:
    rx = CODEC.receiver()
    good = frames(1)[0]
    assert rx.decode(FID, good[:7]).kind is RejectKind.BAD_LENGTH
    assert rx.decode(FID, good + b"\0").kind is RejectKind.BAD_LENGTH
    assert rx.decode(0x7F0, good).kind is RejectKind.UNKNOWN_ID
    assert rx.decode(0x20, good).kind is RejectKind.UNKNOWN_ID
    foreign = rx.decode(FID + 3, good)
    assert foreign.kind is RejectKind.FOREIGN_DRIVE and foreign.name == "DRIVE_SAMPLE" and "drive 3" in foreign.detail
    # masquerade: a valid DRIVE_SAMPLE payload under the EST_STATE id, and drive 1's frame at drive 0's id
    assert rx.decode(CODEC.frame_id("EST_STATE"), good).kind is RejectKind.BAD_CRC
    drive1 = frames(1, codec=Codec.load(1))[0]
    assert rx.decode(FID, drive1).kind is RejectKind.BAD_CRC
    assert rx.decode(FID, good, True).kind is RejectKind.NOT_CLASSIC
    fd = CODEC.encoder("DRIVE_SAMPLE_FD").encode_batch(0, [(1, 2, 3, 4)])
    assert rx.decode(CODEC.frame_id("DRIVE_SAMPLE_FD"), fd, False).kind is RejectKind.NOT_FD
    r = rx.decode(FID, good)
    assert isinstance(r, Decoded) and r.status is E2EStatus.INITIAL  # none of that touched the counter
    counts = rx.stats().as_dict()
    assert counts["bad_length"] == 2 and counts["unknown_id"] == 2 and counts["foreign_drive"] == 1
    assert counts["bad_crc"] == 2 and counts["not_fd"] == 1 and counts["not_classic"] == 1


def test_another_drive_receives_its_own_frames() -> None:
    c5 = Codec.load(5)
    rx = c5.receiver()
    f = frames(2, codec=c5)
    assert c5.frame_id("DRIVE_SAMPLE") == 0x105
    assert rx.decode(0x105, f[0]).ok and rx.decode(0x105, f[1]).status is E2EStatus.OK
    assert rx.decode(0x100, frames(1)[0]).kind is RejectKind.FOREIGN_DRIVE


def test_bad_batch_count_is_a_decode_error() -> None:
    name = "DRIVE_SAMPLE_FD"
    fid = CODEC.frame_id(name)
    good = bytearray(CODEC.encoder(name).encode_batch(0, [(1, 2, 3, 4)]))
    rx = CODEC.receiver()
    for n in (0, 8, 15):
        bad = bytearray(good)
        bad[1] = (bad[1] & 15) | n << 4
        protect(bad, fid)
        assert rx.decode(fid, bytes(bad), True).kind is RejectKind.DECODE_ERROR
    assert rx.decode(fid, bytes(good), True).status is E2EStatus.INITIAL


def test_saturation_is_counted_and_never_wraps() -> None:
    enc, rx = CODEC.encoder("DRIVE_SAMPLE"), CODEC.receiver()
    r = rx.decode(FID, enc.encode(1e6, -1e6, 600.0, float("-inf")))
    assert enc.saturated == 4
    assert r.values == (102.375, -102.4, 511.875, -512.0)
    st = CODEC.encoder("EST_STATUS")
    d = rx.decode(CODEC.frame_id("EST_STATUS"), st.encode(2, 3, 1000, 70000, 300, 1, 1))
    assert d.values[2:5] == (255, 65535, 255) and st.saturated == 3


def test_slow_messages_through_cantools() -> None:
    rx = CODEC.receiver()
    par = CODEC.encoder("EST_PARAMS")
    got = {}
    for f in par.encode_frames(1.54, 0.1004, 0.15, -3.25, 1.05, 2.5, -2.875):
        r = rx.decode(CODEC.frame_id("EST_PARAMS"), f)
        assert r.ok
        got.update({k: v for k, v in zip(CODEC.signal_names("EST_PARAMS"), r.values) if v is not None})
    assert got == pytest.approx({"R_S": 1.54, "L_S": 0.1004, "J": 0.15, "TAU_L": -3.25, "LAMBDA": 1.05, "NIS": 2.5,
                                 "V_DT": -2.875})
    # encode() rotates through the pages, each frame with the next counter
    pages = [rx.decode(CODEC.frame_id("EST_PARAMS"), par.encode(1, 0.1, 0.1, 0, 1, 0, 0)) for _ in range(4)]
    assert [p.status for p in pages] == [E2EStatus.OK] * 4 and [p.counter for p in pages] == [4, 5, 6, 7]
    cmd = CODEC.encoder("EST_COMMAND")
    r = rx.decode(CODEC.frame_id("EST_COMMAND"), cmd.encode_dict({"ALGORITHM": 3, "TRACKING": 2}))
    assert r.values == (3, 0, 2)
    bad_page = bytearray(8)
    bad_page[1] = 0x70  # PAGE 7 does not exist
    protect(bad_page, CODEC.frame_id("EST_PARAMS"))
    assert rx.decode(CODEC.frame_id("EST_PARAMS"), bytes(bad_page)).kind is RejectKind.DECODE_ERROR


@pytest.mark.parametrize("modulo", [16, 15])
def test_supervisor_model(modulo: int) -> None:
    """CounterSupervisor against a straightforward reading of the rules, on random streams."""
    import random
    rng = random.Random(1)
    for max_delta in (1, 2, 3, 6):
        sup = CounterSupervisor(max_delta, resync_frames=2, modulo=modulo)
        ref = None
        for _ in range(3000):
            c = rng.randrange(16)
            status, lost = sup.check(c)
            if ref is None:
                assert status is E2EStatus.INITIAL
                ref = c
                continue
            if c >= modulo:
                assert status is RejectKind.WRONG_SEQUENCE
                continue
            d = (c - ref) % modulo
            if d == 0:
                assert status is RejectKind.REPEATED
            elif d <= max_delta:
                assert status in (E2EStatus.OK, E2EStatus.OK_SOME_LOST) and lost == d - 1
                ref = c
            else:
                assert status in (RejectKind.WRONG_SEQUENCE, E2EStatus.INITIAL)
                if status is E2EStatus.INITIAL:
                    ref = c
            assert sup.reference == ref


def test_encode_dict_takes_value_table_names() -> None:
    enc, rx = CODEC.encoder("DRIVE_STATUS"), CODEC.receiver()
    r = rx.decode(CODEC.frame_id("DRIVE_STATUS"),
                  enc.encode_dict({"U_DC": 310.0, "T_S": 1e-4, "MACHINE": "pmsm", "MODE": "sensorless"}))
    assert r.ok and r.values[2:] == (1, 3, 0) and r.values[0] == pytest.approx(310.0)
    assert r.values[1] == pytest.approx(1e-4, abs=1e-7)
    with pytest.raises(ValueError, match="DRIVE_STATUS.MODE: unknown value 'bogus'"):
        enc.encode_dict({"MODE": "bogus"})
    with pytest.raises(TypeError, match="unknown signals"):
        enc.encode_dict({"SPEED": 1})
