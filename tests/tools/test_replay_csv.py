"""Sample CSV reading: bad input names the file line; phase vs alpha/beta currents agree."""

import math

import numpy as np
import pytest

from fluxtrack.tools import samples_io
from fluxtrack.core.errors import ConfigError

T_s = 1e-4
N_P = 2


def write(path, header, rows):
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(str(v) for v in r) + "\n")
    return path


def good_rows(n=20, dt=T_s):
    rows = []
    for k in range(n):
        t = k * dt
        rows.append([repr(t), repr(math.cos(100 * t)), repr(math.sin(100 * t)), repr(10 * math.cos(100 * t)),
                     repr(10 * math.sin(100 * t))])
    return rows


H = ["t", "i_alpha", "i_beta", "u_alpha", "u_beta"]


def test_reads_alpha_beta_and_derives_w_M(tmp_path):
    rows = [r + ["%.17g" % 314.0] for r in good_rows()]
    rec = samples_io.read_csv(write(tmp_path / "a.csv", H + ["w_m"], rows), T_s, N_P)
    assert len(rec) == 20
    assert rec.samples.i_s_ab.shape == (20, 2)
    assert rec.samples.i_s_ab[3, 1] == float(rows[3][2])
    assert rec.truth["w_M"][0] == pytest.approx(157.0)
    assert rec.samples.w_M_meas is None
    assert rec.notes == []


@pytest.mark.parametrize("drop", ["t", "u_beta", "i_beta"])
def test_missing_required_column(tmp_path, drop):
    j = H.index(drop)
    rows = [r[:j] + r[j + 1:] for r in good_rows()]
    with pytest.raises(ConfigError, match=r"line 1: missing required column '(%s|i_a, i_b \(or i_alpha, i_beta\))'" % drop):
        samples_io.read_csv(write(tmp_path / "m.csv", [h for h in H if h != drop], rows), T_s, N_P)


def test_non_numeric_cell_names_line_and_column(tmp_path):
    rows = good_rows()
    rows[6][3] = "abc"  # data row 7 -> file line 8
    with pytest.raises(ConfigError, match=r"line 8: column 'u_alpha': not a number: 'abc'") as ei:
        samples_io.read_csv(write(tmp_path / "b.csv", H, rows), T_s, N_P)
    assert "\n" not in str(ei.value)


def test_non_finite_cell(tmp_path):
    rows = good_rows()
    rows[2][1] = "nan"
    with pytest.raises(ConfigError, match=r"line 4: column 'i_alpha': not a finite number"):
        samples_io.read_csv(write(tmp_path / "n.csv", H, rows), T_s, N_P)


def test_non_monotonic_time(tmp_path):
    rows = good_rows()
    rows[10][0], rows[11][0] = rows[11][0], rows[10][0]  # row 12 (line 13) goes back
    with pytest.raises(ConfigError, match=r"line 13: time not increasing"):
        samples_io.read_csv(write(tmp_path / "c.csv", H, rows), T_s, N_P)


def test_jitter_beyond_tolerance(tmp_path):
    rows = good_rows()
    for r in rows[15:]:
        r[0] = repr(float(r[0]) + 0.02 * T_s)  # 2 % late from data row 16 (line 17)
    path = write(tmp_path / "j.csv", H, rows)
    with pytest.raises(ConfigError, match=r"line 17: sample period .* off T_s = 0.0001 s by more than 1 %"):
        samples_io.read_csv(path, T_s, N_P)
    # accepted with a wider tolerance
    assert len(samples_io.read_csv(path, T_s, N_P, jitter_tol=0.03)) == 20


def test_wrong_sample_period_is_jitter(tmp_path):
    with pytest.raises(ConfigError, match=r"line 3: sample period 0.0002 s"):
        samples_io.read_csv(write(tmp_path / "p.csv", H, good_rows(dt=2 * T_s)), T_s, N_P)


def test_unknown_column_is_noted_once(tmp_path):
    rows = [r + ["1", "2"] for r in good_rows()]
    rec = samples_io.read_csv(write(tmp_path / "u.csv", H + ["foo", "bar"], rows), T_s, N_P)
    assert len(rec.notes) == 1 and "ignoring unknown columns foo, bar" in rec.notes[0]


def test_ragged_row(tmp_path):
    rows = good_rows()
    rows[4] = rows[4][:3]
    with pytest.raises(ConfigError, match=r"line 6: 3 cells, the header has 5"):
        samples_io.read_csv(write(tmp_path / "r.csv", H, rows), T_s, N_P)


def test_phase_currents_give_the_same_alpha_beta(tmp_path):
    rng = np.random.default_rng(1)
    n = 50
    th = 2 * np.pi * 50 * np.arange(n) * T_s
    amp = 5.0 + rng.normal(0, 0.1, n)
    i_a = amp * np.cos(th)
    i_b = amp * np.cos(th - 2 * np.pi / 3)
    i_c = -i_a - i_b
    t = np.arange(n) * T_s
    u = rng.normal(0, 10, (n, 2))
    f = lambda x: "%.17g" % x  # noqa: E731
    two = write(tmp_path / "two.csv", ["t", "i_a", "i_b", "u_alpha", "u_beta"],
                [[f(t[k]), f(i_a[k]), f(i_b[k]), f(u[k, 0]), f(u[k, 1])] for k in range(n)])
    three = write(tmp_path / "three.csv", ["t", "i_a", "i_b", "i_c", "u_alpha", "u_beta"],
                  [[f(t[k]), f(i_a[k]), f(i_b[k]), f(i_c[k]), f(u[k, 0]), f(u[k, 1])] for k in range(n)])
    r2 = samples_io.read_csv(two, T_s, N_P)
    r3 = samples_io.read_csv(three, T_s, N_P)
    # balanced three-phase currents: i_alpha = amp cos(th), i_beta = amp sin(th)
    assert r2.samples.i_s_ab[:, 0] == pytest.approx(amp * np.cos(th), abs=1e-12)
    assert r2.samples.i_s_ab[:, 1] == pytest.approx(amp * np.sin(th), abs=1e-12)
    assert r3.samples.i_s_ab == pytest.approx(r2.samples.i_s_ab, abs=1e-12)
    assert r3.notes == []


def test_three_phase_sum_offset_is_removed_and_noted(tmp_path):
    n = 20
    t = np.arange(n) * T_s
    th = 2 * np.pi * 50 * t
    i_a, i_b = 4 * np.cos(th), 4 * np.cos(th - 2 * np.pi / 3)
    i_c = -i_a - i_b
    off = 0.6  # the same offset on every phase: zero sequence
    rows = [["%.17g" % v for v in (t[k], i_a[k] + off, i_b[k] + off, i_c[k] + off, 0.0, 0.0)] for k in range(n)]
    rec = samples_io.read_csv(write(tmp_path / "o.csv", ["t", "i_a", "i_b", "i_c", "u_alpha", "u_beta"], rows), T_s, N_P)
    assert rec.samples.i_s_ab[:, 0] == pytest.approx(4 * np.cos(th), abs=1e-12)
    assert rec.samples.i_s_ab[:, 1] == pytest.approx(4 * np.sin(th), abs=1e-12)
    assert len(rec.notes) == 1 and "line 2: i_a + i_b + i_c = 1.8 A" in rec.notes[0]


def test_estimates_csv_roundtrip_is_lossless(tmp_path):
    from fluxtrack.core.signals import EstimateBatch

    rng = np.random.default_rng(0)
    n = 7
    arr = lambda: rng.normal(size=n) * 1e3 / 7  # noqa: E731
    est = EstimateBatch(t=arr(), w_M=arr(), w_m=arr(), theta_e=arr(), psi_r_ab=rng.normal(size=(n, 2)), tau_L=arr(),
                        R_s=arr(), L_s=arr(), J=arr(), lam=arr(), nis=arr(), state=np.array([0, 1, 2, 2, 3, 4, 2]))
    p = tmp_path / "e.csv"
    samples_io.write_estimates_csv(p, est, {"w_M_err": est.w_M - 1.0 / 3})
    back = samples_io.read_estimates_csv(p)
    assert list(back)[:11] == list(samples_io.ESTIMATE_COLUMNS)
    assert np.array_equal(back["w_M_hat"], est.w_M)
    assert np.array_equal(back["psi_r_beta_hat"], est.psi_r_ab[:, 1])
    assert np.array_equal(back["w_M_err"], est.w_M - 1.0 / 3)
    assert list(back["state"]) == ["init", "converging", "valid", "valid", "degraded", "fault", "valid"]
