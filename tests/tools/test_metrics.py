"""Metrics on synthetic signals whose right answer is known by hand."""

import math

import numpy as np
import pytest

from fluxtrack.tools import metrics as M

T_s = 1e-3
t = np.arange(0, 2.0, T_s)


def test_constant_offset_rms_and_max():
    w = 50.0 + 0 * t
    est = {"w_M": w + 0.3}
    truth = {"w_M": w}
    rows = M.segment_metrics(t, est, truth, {"first": (0.0, 1.0)})
    assert rows[0].segment == "all" and rows[0].n == t.size
    assert rows[0].w_M_rms == pytest.approx(0.3)
    assert rows[0].w_M_max == pytest.approx(0.3)
    assert rows[1].n == 1000


def test_sine_error_rms_is_amplitude_over_sqrt2():
    e = 2.0 * np.sin(2 * np.pi * 5 * t)  # whole periods
    assert M.rms(e) == pytest.approx(2.0 / math.sqrt(2), rel=1e-6)
    assert M.max_abs(e) == pytest.approx(2.0, rel=1e-4)


def test_segment_windows_separate_errors():
    est = {"w_M": np.where(t < 1.0, 1.0, 3.0)}
    truth = {"w_M": np.zeros_like(t)}
    rows = {r.segment: r for r in M.segment_metrics(t, est, truth, {"a": (0, 1.0), "b": (1.0, 2.0)})}
    assert rows["a"].w_M_rms == pytest.approx(1.0)
    assert rows["b"].w_M_rms == pytest.approx(3.0)
    assert rows["all"].w_M_rms == pytest.approx(math.sqrt((1 + 9) / 2))


def test_flux_magnitude_error_percent_ignores_phase():
    th = 2 * np.pi * 10 * t
    psi = 0.8 * np.c_[np.cos(th), np.sin(th)]
    psi_hat = 0.82 * np.c_[np.cos(th + 0.1), np.sin(th + 0.1)]  # 2.5 % bigger, rotated
    e = M.flux_error_pct(psi_hat, psi)
    assert np.allclose(e, 2.5)
    # below the floor: not computed
    assert np.isnan(M.flux_error_pct(psi_hat[:3], 0.01 * psi[:3])).all()


def test_angle_error_wraps_across_pi():
    theta = np.array([3.1, -3.1, 0.0, math.pi])
    theta_hat = np.array([-3.1, 3.1, 2 * math.pi + 0.2, -math.pi])
    e = M.angle_error(theta_hat, theta)
    assert e == pytest.approx([2 * math.pi - 6.2, -(2 * math.pi - 6.2), 0.2, 0.0], abs=1e-12)
    assert M.wrap_angle(math.pi) == pytest.approx(math.pi)  # (-pi, pi]
    assert M.wrap_angle(-math.pi) == pytest.approx(math.pi)


def test_convergence_time_of_exponential_decay():
    tau = 0.1
    e = 5.0 * np.exp(-t / tau)
    # |e| < 1 from t = tau ln 5 on (first sample after that)
    tc = M.convergence_time(t, e, 1.0)
    assert tc == pytest.approx(tau * math.log(5.0), abs=T_s)
    # a late excursion moves the convergence time past it
    e2 = e.copy()
    e2[(t > 1.5) & (t < 1.6)] = 2.0
    assert M.convergence_time(t, e2, 1.0) == pytest.approx(1.6, abs=T_s)
    # never converges
    assert math.isnan(M.convergence_time(t, 2 + 0 * t, 1.0))


def test_step_delay_50_of_a_pure_delay():
    delay = 0.037
    truth = 2.0 + 78.0 * (1 - np.exp(-np.clip(t - 0.5, 0, None) / 0.05))
    est = 2.0 + 78.0 * (1 - np.exp(-np.clip(t - 0.5 - delay, 0, None) / 0.05))
    d = M.step_delay_50(t, est, truth, t_step=0.5, t_end=2.0)
    assert d == pytest.approx(delay, abs=1e-4)  # linear interpolation between samples
    # the alignment finds it to the sample
    assert M.alignment_lag(t, est, truth, max_lag=0.2) == pytest.approx(delay, abs=T_s)
    # estimate leading: negative
    assert M.alignment_lag(t, truth, est, max_lag=0.2) == pytest.approx(-delay, abs=T_s)


def test_first_crossing_on_a_ramp():
    x = 10.0 * t  # ramp of 10 per s
    assert M.first_crossing(t, x, 4.2345, rising=True) == pytest.approx(0.42345, abs=1e-9)
    assert math.isnan(M.first_crossing(t, x, 100.0, rising=True))


def test_find_steps_ignores_ramps():
    ref = np.where(t < 0.5, 2.0, 80.0)
    ref = np.where(t >= 1.5, 50.0, ref)
    ref = ref + 0.5 * t  # slow ramp on top: 0.0005 per sample
    steps = M.find_steps(t, ref, 1.0)
    assert [s[0] for s in steps] == pytest.approx([0.5, 1.5])
    assert steps[0][2] - steps[0][1] == pytest.approx(78.0, abs=1e-3)


def test_param_error_and_settling_after_jump():
    p = np.where(t < 1.0, 1.54, 1.2 * 1.54)
    tau = 0.2
    p_hat = np.where(t < 1.0, 1.54, 1.54 + 0.2 * 1.54 * (1 - np.exp(-np.clip(t - 1.0, 0, None) / tau)))
    # error is 20 % exp(-s/tau) of 1.54 relative to 1.848: within 5 % when
    # 0.2*1.54 exp(-s/tau) <= 0.05 * 1.848  ->  s = tau ln(0.308 / 0.0924)
    expected = tau * math.log(0.2 * 1.54 / (0.05 * 1.2 * 1.54))
    assert M.settling_time(t, p_hat, p, 1.0, 0.05) == pytest.approx(expected, abs=T_s)
    e = M.param_error_pct(p_hat, p)
    assert e[t.searchsorted(1.0)] == pytest.approx(100 * (1.54 - 1.848) / 1.848)


def test_run_events_finds_steps_and_parameter_jumps():
    ref = np.where(t < 0.5, 2.0, 80.0)
    truth_w = ref.copy()
    est_w = np.where(t < 0.52, 2.0, 80.0)  # 20 ms late
    R = np.where(t < 1.0, 1.0, 1.2)
    R_hat = np.where(t < 1.3, 1.0, 1.2)
    ev = M.run_events(t, {"w_M": est_w, "R_s": R_hat}, {"w_M": truth_w, "R_s": R}, w_M_ref=ref)
    assert len(ev.steps) == 1
    assert ev.steps[0].delay_50 == pytest.approx(0.02, abs=T_s)
    assert ev.steps[0].lag == pytest.approx(0.02, abs=T_s)
    assert ev.conv_w_M == pytest.approx(0.52, abs=T_s)
    assert len(ev.settling) == 1 and ev.settling[0].name == "R_s"
    assert ev.settling[0].settling == pytest.approx(0.3, abs=T_s)
    d = ev.as_dict()
    assert d["conv_theta_e"] is None  # NaN -> null in JSON


def test_segment_table_markdown():
    est = {"w_M": 1.0 + 0 * t}
    truth = {"w_M": 0 * t}
    rows = M.segment_metrics(t, est, truth, {"a": (0, 1.0)})
    md = M.segment_table([(("stf", "sensored"), r) for r in rows], key_headers=("algorithm", "variant"))
    lines = md.splitlines()
    assert lines[0].startswith("| algorithm | variant | segment")
    assert "w_M RMS (rad/s)" in lines[0] and "psi_r" not in lines[0]  # empty columns dropped
    assert lines[2].split("|")[4].strip() == "0-1.999"
    assert lines[2].split("|")[5].strip() == "1.000"


def test_windows_beyond_the_data_are_left_out():
    rows = M.segment_metrics(t, {"w_M": 0 * t}, {"w_M": 0 * t}, {"in": (0.5, 1.0), "later": (5.0, 6.0)})
    assert [r.segment for r in rows] == ["all", "in"]
