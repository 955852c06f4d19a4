"""Input mapping from a foreign DBC: mA currents with inverted sign, duty-cycle voltages with the
DC link, two messages aligned by counter / timestamp / arrival, E2E P01 per message."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from e2e.p01 import e2e_p01_protect

from fluxtrack.runtime.config import load_config
from fluxtrack.runtime.inputs import ForeignSource, InputMapping, SignalRef, build_converter, load_dbc

DATA = Path(__file__).resolve().parents[1] / "data"
SQRT3 = math.sqrt(3.0)


@pytest.fixture(scope="module")
def trajectory():
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    return run(load_scenario("im-load-step").shortened(0.3))


@pytest.fixture(scope="module")
def cfg():
    return load_config(DATA / "foreign.toml")


def _frames(tr, db, u_dc=560.0, start=0, stop=None):
    """(frame_id, data) pairs of the foreign inverter for samples start..stop, E2E protected."""
    cur, pwm = db.get_message_by_name("INV_CURRENTS"), db.get_message_by_name("INV_PWM")
    i_al, i_be = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1]
    i_a, i_b = i_al, 0.5 * (-i_al + SQRT3 * i_be)
    u_al, u_be = tr.u_s_ab[:, 0], tr.u_s_ab[:, 1]
    u_a, u_b = u_al, -0.5 * u_al + SQRT3 / 2 * u_be
    u_c = -u_a - u_b
    out = []
    for k in range(start, len(tr) if stop is None else stop):
        c = k % 15
        d1 = bytearray(cur.encode({"CRC": 0, "CNT": c, "IA_MA": round(-1000 * i_a[k]), "IB_MA": round(-1000 * i_b[k])}))
        e2e_p01_protect(d1, cur.frame_id, increment_counter=False)
        duty = [0.5 + u / u_dc for u in (u_a[k], u_b[k], u_c[k])]
        d2 = bytearray(pwm.encode({"CRC": 0, "CNT": c, "DUTY_A": duty[0], "DUTY_B": duty[1], "DUTY_C": duty[2], "UDC": u_dc}))
        e2e_p01_protect(d2, pwm.frame_id, increment_counter=False)
        out.append((k, (cur.frame_id, bytes(d1)), (pwm.frame_id, bytes(d2))))
    return out


def _source(cfg, rejects):
    d = cfg.drives[0]
    return ForeignSource(d.input, load_dbc(d.input.dbc), d.T_s, lambda kind, detail: rejects.append(kind))


def test_foreign_mapping_reproduces_the_drive_samples(cfg, trajectory):
    tr = trajectory
    db = load_dbc(cfg.drives[0].input.dbc)
    rejects: list[str] = []
    src = _source(cfg, rejects)
    samples = []
    for k, f1, f2 in _frames(tr, db):
        assert src.feed(*f1, k * tr.T_s) is None  # half a sample
        s = src.feed(*f2, k * tr.T_s)
        samples.append(s)
    assert rejects == []
    assert [s.seq for s in samples] == list(range(len(tr)))
    i = np.array([s.i_s_ab for s in samples])
    u = np.array([s.u_s_ab for s in samples])
    # 1 mA current LSB, duty LSB 0.00025 * 560 V = 0.14 V per phase
    assert np.max(np.abs(i - tr.i_s_ab)) < 2e-3
    assert np.max(np.abs(u - tr.u_s_ab)) < 0.2
    assert np.max(np.abs(tr.u_s_ab)) > 50  # the test would notice a lost voltage


def test_bad_crc_wrong_length_repeat_and_gap_are_reported(cfg, trajectory):
    tr = trajectory
    db = load_dbc(cfg.drives[0].input.dbc)
    frames = _frames(tr, db, stop=12)
    rejects: list[str] = []
    src = _source(cfg, rejects)
    got = []
    for k, f1, f2 in frames:
        if k == 3:  # corrupt one current frame: the sample is incomplete, never emitted
            f1 = (f1[0], bytes([f1[1][0] ^ 0x55]) + f1[1][1:])
        if k == 5:
            f2 = (f2[0], f2[1][:7])
        if k in (7, 8):  # lost entirely
            continue
        for f in (f1, f2):
            s = src.feed(*f, k * tr.T_s)
            if s is not None:
                got.append(s.seq)
        if k == 9:  # a replayed frame
            assert src.feed(*f2, k * tr.T_s) is None
    assert got == [0, 1, 2, 4, 6, 9, 10, 11]
    assert rejects == ["BAD_CRC", "BAD_LENGTH", "REPEATED"]


def test_timestamp_and_arrival_alignment(cfg, trajectory):
    from dataclasses import replace

    tr = trajectory
    d = cfg.drives[0]
    db = load_dbc(d.input.dbc)
    for align in ("timestamp", "arrival"):
        m = replace(d.input, align=align, e2e={})
        rejects: list[str] = []
        src = ForeignSource(m, db, d.T_s, lambda k, x: rejects.append(k))
        seqs = []
        for k, f1, f2 in _frames(tr, db, stop=20):
            if k == 10:
                continue  # a missing sample: visible in the timestamp numbering only
            t = 100.0 + k * tr.T_s
            src.feed(*f2, t + 2e-6)  # voltage first this time
            s = src.feed(*f1, t + 5e-6)
            if s is not None:
                seqs.append(s.seq)
                assert s.i_s_ab[0] == pytest.approx(tr.i_s_ab[k, 0], abs=2e-3)
        expect = [k for k in range(20) if k != 10]
        assert seqs == (expect if align == "timestamp" else list(range(19))), align
        assert rejects == []


def test_converter_phase_voltages_and_three_phase_currents():
    m = InputMapping(
        dbc=(Path("x.dbc"),), current_kind="phase",
        current={"a": SignalRef("M", "A"), "b": SignalRef("M", "B"), "c": SignalRef("M", "C")},
        voltage_kind="phase", voltage={"a": SignalRef("M", "UA", 2.0), "b": SignalRef("M", "UB", 2.0),
                                       "c": SignalRef("M", "UC", 2.0)})
    names = ["A", "B", "C", "UA", "UB", "UC"]
    conv = build_converter(m, lambda r: names.index(r.signal))
    th = 0.7
    # a balanced set plus a common offset of 0.3 A in the currents and 10 V (raw) in the voltages
    i = [math.cos(th - k * 2 * math.pi / 3) + 0.3 for k in range(3)]
    u = [50 * math.cos(th - k * 2 * math.pi / 3) + 10 for k in range(3)]
    i_ab, u_ab = conv(i + u)
    assert i_ab == pytest.approx((math.cos(th), math.sin(th)), abs=1e-12)
    assert u_ab == pytest.approx((100 * math.cos(th), 100 * math.sin(th)), abs=1e-9)
