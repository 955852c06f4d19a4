"""The DBC contract: loads in cantools, fixed names, units, cycles, value tables, FD, ids."""

from __future__ import annotations

import subprocess
import sys

import cantools
import pytest

from fluxtrack.dbc import DBC_DIR
from fluxtrack.dbc.codec import N_DRIVES, Codec
from fluxtrack.core.signals import ALGORITHM_IDS, EstimatorState, SpeedReference

FIXED = {
    "DRIVE_SAMPLE": {"I_A", "I_B", "U_ALPHA", "U_BETA", "COUNTER", "CRC"},
    "DRIVE_STATUS": {"U_DC", "T_S", "MACHINE", "MODE", "FAULT"},
    "DRIVE_ENCODER": {"W_M", "THETA_M"},
    "SIM_TRUTH": {"PSI_R_ALPHA", "PSI_R_BETA", "THETA_E", "TAU_L"},
    "EST_STATE": {"W_M", "THETA_E", "PSI_R", "COUNTER", "CRC"},
    "EST_PARAMS": {"R_S", "L_S", "J", "TAU_L", "LAMBDA", "V_DT"},
    "EST_STATUS": {"STATE", "ALGORITHM", "E2E_ERRORS", "SAMPLES_LOST", "REJECTED", "SPEED_REF"},
    "EST_COMMAND": {"ALGORITHM", "RESET", "TRACKING", "COUNTER", "CRC"},
    "EST_LOAD": {"STATE", "TAU_L", "TAU_M", "COUNTER", "CRC"},
    "DRIVE_SAMPLE_FD": {"SEQ", "COUNTER", "CRC"} | {f"{b}_{k}" for b in ("I_A", "I_B", "U_ALPHA", "U_BETA") for k in range(7)},
    "EST_STATE_FD": {"SEQ", "COUNTER", "CRC"} | {f"{b}_{k}" for b in ("W_M", "THETA_E", "PSI_R") for k in range(7)},
}
UNITS = {"I_A": "A", "I_B": "A", "U_ALPHA": "V", "U_BETA": "V", "U_DC": "V", "T_S": "s", "W_M": "rad/s",
         "THETA_M": "rad", "THETA_E": "rad", "PSI_R": "Wb", "PSI_R_ALPHA": "Wb", "PSI_R_BETA": "Wb",
         "TAU_L": "Nm", "TAU_M": "Nm", "R_S": "Ohm", "L_S": "H", "J": "kg.m2", "V_DT": "V"}
FD_DLC = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64}


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.load()


def test_both_files_load_alone_and_dump_cleanly() -> None:
    for f in ("fluxtrack.dbc", "fluxtrack_fd.dbc"):
        db = cantools.database.load_file(DBC_DIR / f, strict=True)
        assert db.messages
        res = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DBC_DIR / f)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        assert res.stderr == ""
        for m in db.messages:
            assert f"Name:           {m.name}" in res.stdout


def test_fixed_names_and_units(codec: Codec) -> None:
    for name, sigs in FIXED.items():
        msg = codec.db.get_message_by_name(name)
        have = {s.name for s in msg.signals}
        assert sigs <= have, (name, sigs - have)
        for s in msg.signals:
            base = s.name.rsplit("_", 1)[0] if s.name[-1].isdigit() else s.name
            if base in UNITS:
                assert s.unit == UNITS[base], (name, s.name, s.unit)


def test_every_message_and_the_database_are_commented_and_e2e_protected(codec: Codec) -> None:
    for msg in codec.db.messages:
        assert msg.comment and len(msg.comment) > 40, msg.name
        crc, ctr = msg.get_signal_by_name("CRC"), msg.get_signal_by_name("COUNTER")
        assert (crc.start, crc.length, ctr.start, ctr.length) == (0, 8, 8, 4)
    for f in ("fluxtrack.dbc", "fluxtrack_fd.dbc"):
        text = (DBC_DIR / f).read_text()
        assert text.count('CM_ "') == 1 and "Profile 1" in text and "MaxDelta" in text


def test_cycle_times_and_per_sample(codec: Codec) -> None:
    for name in ("DRIVE_STATUS", "EST_STATUS", "EST_PARAMS"):
        assert codec.cycle_time_s(name) == pytest.approx(0.1)
        assert not codec.per_sample(name)
    for name in ("DRIVE_SAMPLE", "DRIVE_ENCODER", "SIM_TRUTH", "EST_STATE", "EST_LOAD"):
        assert codec.per_sample(name) and codec.cycle_time_s(name) is None
    assert codec.cycle_time_s("EST_COMMAND") is None and not codec.per_sample("EST_COMMAND")


def test_value_tables_match_the_estimator_interface(codec: Codec) -> None:
    st = codec.db.get_message_by_name("EST_STATUS")
    assert {int(k): str(v) for k, v in st.get_signal_by_name("STATE").choices.items()} == \
        {s.value: s.name.lower() for s in EstimatorState}
    # EST_LOAD (the per-sample acknowledgement) carries the same state table
    ld = codec.db.get_message_by_name("EST_LOAD").get_signal_by_name("STATE")
    assert {int(k): str(v) for k, v in ld.choices.items()} == {s.value: s.name.lower() for s in EstimatorState}
    assert (ld.start, ld.length, ld.is_signed) == (12, 4, False)
    algo = {str(v): int(k) for k, v in st.get_signal_by_name("ALGORITHM").choices.items()}
    assert algo.pop("none") == 0
    assert algo == {k.replace("-", "_"): v for k, v in ALGORITHM_IDS.items()}
    cmd_algo = {str(v): int(k) for k, v in codec.db.get_message_by_name("EST_COMMAND")
                .get_signal_by_name("ALGORITHM").choices.items()}
    assert cmd_algo.pop("keep") == 0 and cmd_algo == algo
    assert {int(k): str(v) for k, v in st.get_signal_by_name("SPEED_REF").choices.items()} == \
        {s.value: s.name.lower() for s in SpeedReference}
    ds = codec.db.get_message_by_name("DRIVE_STATUS")
    assert {str(v) for v in ds.get_signal_by_name("MACHINE").choices.values()} == {"induction", "pmsm"}
    for sig in ("MODE", "FAULT"):
        assert len(ds.get_signal_by_name(sig).choices) >= 3


def test_fd_messages(codec: Codec) -> None:
    for msg in codec.db.messages:
        assert msg.is_fd == msg.name.endswith("_FD")
        if msg.is_fd:
            assert msg.length in FD_DLC and msg.length > 8
            assert msg.dbc.attributes["VFrameFormat"].value == 14  # StandardCAN_FD
        else:
            assert msg.length == 8


def test_ranges_cover_the_requirements(codec: Codec) -> None:
    for name, sig in (("EST_STATE", "W_M"), ("EST_STATE_FD", "W_M_0"), ("DRIVE_ENCODER", "W_M")):
        s = codec.db.get_message_by_name(name).get_signal_by_name(sig)
        assert s.minimum <= -650 and s.maximum >= 650
    for name, sig in (("EST_STATE", "THETA_E"), ("SIM_TRUTH", "THETA_E"), ("DRIVE_ENCODER", "THETA_M")):
        s = codec.db.get_message_by_name(name).get_signal_by_name(sig)
        assert s.minimum < -3.1416 and s.maximum > 3.1415
    # EST_LOAD feeds the speed loop: +-800 N m at 0.001 N m or finer; the codec's value order is
    # by start bit (STATE 12|4 first), so consumers index by name
    load = codec.db.get_message_by_name("EST_LOAD")
    assert codec.signal_names("EST_LOAD") == ("STATE", "TAU_L", "TAU_M", "SAMPLE_COUNTER")
    for sig in ("TAU_L", "TAU_M"):
        s = load.get_signal_by_name(sig)
        assert s.is_signed and s.scale <= 0.001 and s.minimum <= -800 and s.maximum >= 800
        assert (1 << (s.length - 1)) * s.scale >= 800  # the raw bits hold the range


def test_ids_of_all_drives_are_distinct_and_per_sample_frames_win_arbitration() -> None:
    seen: dict[int, tuple[int, str]] = {}
    for d in range(N_DRIVES):
        c = Codec.load(d)
        for name in c.names:
            fid = c.frame_id(name)
            assert fid < 0x800 and fid & 0xF == d
            assert fid not in seen, (fid, seen.get(fid), (d, name))
            seen[fid] = (d, name)
            assert c.message_name(fid) == name and c.locate(fid) == (name, d)
            assert c.data_id(name) == fid
    c0 = Codec.load(0)
    ecu_per_sample = ["DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "DRIVE_ENCODER", "SIM_TRUTH"]
    others = [n for n in c0.names if n not in ecu_per_sample]
    # lowest id wins: every drive's per-sample ECU frames beat every other fluxtrack frame
    c15 = Codec.load(15)
    assert max(c15.frame_id(n) for n in ecu_per_sample) < min(c0.frame_id(n) for n in others)
    # EST_LOAD (speed-loop feed-forward, every sample) beats the 100 ms frames and commands of every drive
    slow = [n for n in c0.names if c0.cycle_time_s(n) is not None] + ["EST_COMMAND"]
    assert c15.frame_id("EST_LOAD") < min(c0.frame_id(n) for n in slow)
    assert {"EST_STATUS", "EST_PARAMS"} <= set(slow)


def test_bad_drive_id_and_bad_paths() -> None:
    from fluxtrack.dbc.codec import CodecError
    with pytest.raises(CodecError, match="drive id"):
        Codec.load(16)
    with pytest.raises(CodecError, match="cannot load DBC"):
        Codec.load(0, ["/nonexistent.dbc"])
    with pytest.raises(CodecError, match="unknown message"):
        Codec.load().frame_id("NOPE")


def test_replies_name_the_sample_they_answer(codec: Codec) -> None:
    """EST_STATE and EST_LOAD carry SAMPLE_COUNTER (the answered DRIVE_SAMPLE's 4-bit counter) in
    the top nibble; the compiled codec and cantools agree on it."""
    for name, values in (("EST_STATE", (123.456, -2.5, 0.8008, 13)), ("EST_LOAD", (2, -12.3456, 45.6784, 14))):
        msg = codec.db.get_message_by_name(name)
        s = msg.get_signal_by_name("SAMPLE_COUNTER")
        assert (s.start, s.length, s.is_signed, s.scale) == (60, 4, False, 1)
        assert codec.signal_names(name)[-1] == "SAMPLE_COUNTER"
        data = codec.encoder(name).encode(*values)
        ref = msg.decode(data, decode_choices=False)
        assert ref["SAMPLE_COUNTER"] == values[-1]
        r = codec.receiver().decode(codec.frame_id(name), data)
        assert r.ok and r.values[-1] == values[-1]
        assert all(abs(a - ref[n]) < 1e-9 for a, n in zip(r.values, codec.signal_names(name)))
