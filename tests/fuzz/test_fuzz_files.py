"""Sample CSV and CAN-log replays on generated files: a Recording or a one-line ConfigError
(naming the line for CSV), never another exception."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

from fuzz_common import EXAMPLES, assert_one_line
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluxtrack.dbc.codec import Codec
from fluxtrack.core.errors import ConfigError
from fluxtrack.tools.samples_io import Recording, read_can_log, read_csv

FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
T_S = 1e-4
COLUMNS = ["t", "i_a", "i_b", "i_c", "i_alpha", "i_beta", "u_alpha", "u_beta", "w_M_enc", "w_M", "theta_e", "psi_r_alpha",
           "tau_L", "junk", ""]
CELLS = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**6, 10**6).map(str),
                  st.sampled_from(["", "nan", "1e400", "abc", "0x10", " 1.5 ", "-", "1,5", '"2"']), st.text(max_size=6))


@st.composite
def csv_text(draw) -> str:
    cols = draw(st.one_of(st.just(["t", "i_a", "i_b", "u_alpha", "u_beta"]),
                          st.lists(st.sampled_from(COLUMNS), min_size=0, max_size=7)))
    n = draw(st.integers(0, 12))
    rows = []
    good = draw(st.booleans())
    for k in range(n):
        if good and draw(st.integers(0, 9)) > 0:  # mostly well-formed rows, some broken
            rows.append(",".join(f"{k * T_S:.6g}" if c == "t" else "0.5" for c in cols))
        else:
            rows.append(",".join(draw(CELLS) for _ in range(draw(st.integers(0, len(cols) + 2)))))
    sep = draw(st.sampled_from(["\n", "\r\n"]))
    return sep.join([",".join(cols)] + rows) + draw(st.sampled_from(["", sep]))


@FUZZ
@given(text=csv_text())
def test_read_csv(text):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "s.csv"
        p.write_text(text, encoding="utf-8")
        try:
            rec = read_csv(p, T_S, 2)
        except ConfigError as exc:
            assert_one_line(exc)
            assert re.search(r"line \d+|column|header|empty|no samples|sample", str(exc)), str(exc)
            return
        assert isinstance(rec, Recording) and len(rec.samples) >= 1


CODEC = Codec.load(0)
ENC_NAMES = ["DRIVE_SAMPLE", "DRIVE_ENCODER", "SIM_TRUTH", "DRIVE_STATUS"]
FRAME = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just(False)),
    st.tuples(st.sampled_from([0x100, 0x110, 0x120, 0x130, 0x170, 0x101]), st.binary(max_size=64), st.booleans()),
    st.tuples(st.just("good"), st.sampled_from(ENC_NAMES), st.just(False)),
)


def _frames(draw_list):
    encs = {n: CODEC.encoder(n) for n in ENC_NAMES}
    out = []
    for fid, data, fd in draw_list:
        if fid == "good":
            enc = encs[data]
            out.append((enc.frame_id, enc.encode_dict({"T_S": T_S, "U_DC": 300.0}) if data == "DRIVE_STATUS"
                        else enc.encode_dict({}), False))
        else:
            out.append((fid, data, fd))
    return out


def _candump(frames, junk):
    lines = []
    for k, (fid, data, fd) in enumerate(frames):
        sep = "##0" if fd else "#"
        lines.append(f"({1000.0 + k * T_S:.6f}) vcan0 {fid:03X}{sep}{data.hex().upper()}")
    lines[len(lines) // 2:len(lines) // 2] = junk
    return "\n".join(lines) + "\n"


def _asc(frames, junk):
    lines = ["date Mon Jan 1 00:00:00.000 am 2024", "base hex  timestamps absolute", "internal events logged",
             "Begin Triggerblock Mon Jan 1 00:00:00.000 am 2024"]
    for k, (fid, data, fd) in enumerate(frames):
        t = k * T_S
        if fd:
            lines.append(f"   {t:.6f} CANFD   1 Rx {fid:x}  0 0 {len(data):x} {len(data)} "
                         + " ".join(f"{b:02X}" for b in data) + " 0 0 0 0 0 0 0 0")
        else:
            lines.append(f"   {t:.6f} 1  {fid:X}             Rx   d {len(data)} " + " ".join(f"{b:02X}" for b in data))
    lines[len(lines) // 2:len(lines) // 2] = junk
    lines.append("End TriggerBlock")
    return "\n".join(lines) + "\n"


@FUZZ
@given(frames=st.lists(FRAME, max_size=25), fmt=st.sampled_from([".log", ".asc"]),
       junk=st.lists(st.one_of(st.text(max_size=30), st.sampled_from(["(x) vcan0 100#", "(1.0) vcan0 ZZZ#00",
                                                                          "   1.0 1 100 Rx d 9 00", "   abc"])),
                     max_size=2))
def test_read_can_log(frames, fmt, junk):
    fr = _frames(frames)
    text = (_candump if fmt == ".log" else _asc)(fr, [j.replace("\n", " ").replace("\r", " ") for j in junk])
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / f"r{fmt}"
        p.write_text(text, encoding="utf-8")
        try:
            rec = read_can_log(p, T_S, 2)
        except ConfigError as exc:
            assert_one_line(exc)
            return
        assert isinstance(rec, Recording)
