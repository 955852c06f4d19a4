"""DriveSimulation: timing convention, measurement noise and quantisation, seeding, parameter
steps, voltage limit and dead time in the loop, the replay CSV."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest

from fluxtrack.sim_ecu.drive import DriveSimulation, run
from fluxtrack.sim_ecu.scenario import NoiseParams, load_scenario


def short(name: str, duration: float, **kw):
    return replace(load_scenario(name), **kw).shortened(duration)


def test_sample_k_carries_the_voltage_of_the_previous_period():
    sim = DriveSimulation(short("pmsm-inertia-paper", 0.01))
    m0 = sim.measure()
    assert m0.u_s_ab == (0.0, 0.0) and m0.k == 0 and m0.t == 0.0
    for k in range(50):
        u = sim.actuate()
        m = sim.measure()
        assert m.k == k + 1 and m.t == pytest.approx((k + 1) * sim.T_s)
        assert m.u_s_ab == u


def test_measure_is_idempotent_within_a_sample_and_reports_truth():
    sim = DriveSimulation(short("im-stf-paper", 0.05))
    for _ in range(100):
        sim.actuate()
    a, b = sim.measure(), sim.measure()
    assert a == b
    assert a.w_m == pytest.approx(2 * a.w_M)
    assert a.theta_e == pytest.approx(math.atan2(a.psi_r_ab[1], a.psi_r_ab[0]))


def test_current_noise_is_seeded_gaussian_and_quantised():
    s = short("pmsm-load-step", 0.3, noise=NoiseParams(i_sigma=0.05))
    tr1, tr2, tr3 = run(s), run(s), run(s, seed=99)
    np.testing.assert_array_equal(tr1.i_s_ab, tr2.i_s_ab)
    assert not np.array_equal(tr1.i_s_ab, tr3.i_s_ab)
    err = (tr1.i_s_ab - tr1.i_s_ab_true).ravel()
    assert np.std(err) == pytest.approx(0.05, rel=0.05) and abs(np.mean(err)) < 0.002
    q = run(short("pmsm-load-step", 0.1, noise=NoiseParams(i_lsb=0.01)))
    np.testing.assert_allclose(q.i_s_ab / 0.01, np.round(q.i_s_ab / 0.01), atol=1e-9)
    assert np.abs(q.i_s_ab - q.i_s_ab_true).max() <= 0.005 + 1e-12


def test_parameter_steps_change_the_true_plant_at_their_time():
    s = load_scenario("im-stf-paper")
    r_s_step = next(p for p in s.parameter_steps if p.param == "R_s")
    sim = DriveSimulation(s.shortened(r_s_step.t + 0.2))
    k_step = int(round(r_s_step.t / s.T_s))
    for _ in range(k_step):
        sim.actuate()
    assert sim.params_now.R_s == 1.54
    sim.actuate()
    assert sim.params_now.R_s == pytest.approx(1.54 * r_s_step.factor)


def test_reported_voltage_is_limited_and_dead_time_enters_the_plant_only():
    s = short("im-stf-paper", 2.3)  # includes the 2 -> 80 rad/s step, voltage-limited
    tr = run(s)
    u_max = s.U_DC / math.sqrt(3)
    mag = np.hypot(*tr.u_s_ab.T)
    assert mag.max() <= u_max * (1 + 1e-12)
    assert (mag > 0.999 * u_max).sum() > 10  # the limit is actually reached
    # with the same references, removing the dead time changes the currents the plant draws
    no_dt = run(replace(s, noise=replace(s.noise, dead_time_voltage=0.0)).shortened(0.5))
    with_dt = run(replace(s, noise=replace(s.noise, dead_time_voltage=10.0)).shortened(0.5))
    m = with_dt.t > 0.3
    # the speed loop compensates, so the reported voltage differs by about the dead-time error
    du = np.hypot(*(with_dt.u_s_ab[m] - no_dt.u_s_ab[m]).T).mean()
    assert 5.0 < du < 20.0


def test_imposed_mechanics_holds_the_profile_speed_and_commands_torque():
    s = replace(load_scenario("pmsm-load-step"), mechanics="imposed", noise=NoiseParams()).shortened(0.7)
    tr = run(s)
    np.testing.assert_allclose(tr.w_M[1:], tr.w_M_ref[:-1], atol=1e-12)
    m = (tr.t > 0.6) & (tr.t < 0.7)  # load profile 2 N m acts as torque command
    assert np.mean(tr.tau_M[m]) == pytest.approx(2.0, rel=0.01)


def test_csv_has_the_replay_columns_and_phase_currents(tmp_path):
    tr = run(short("pmsm-inertia-paper", 0.02))
    path = tmp_path / "t.csv"
    tr.to_csv(path)
    with open(path) as f:
        rows = list(csv.reader(f))
    header = rows[0]
    for col in ("t", "i_a", "i_b", "u_alpha", "u_beta", "w_m", "w_M", "theta_e", "psi_r_alpha",
                "psi_r_beta", "tau_L"):
        assert col in header
    data = np.array(rows[1:], dtype=float)
    assert data.shape[0] == len(tr)
    i_a, i_b = data[:, header.index("i_a")], data[:, header.index("i_b")]
    # amplitude-invariant Clarke of the phase currents gives back the measured alpha/beta
    np.testing.assert_allclose(i_a, tr.i_s_ab[:, 0], atol=1e-8)
    np.testing.assert_allclose((i_a + 2 * i_b) / math.sqrt(3), tr.i_s_ab[:, 1], atol=1e-8)
    np.testing.assert_allclose(data[:, header.index("u_beta")], tr.u_s_ab[:, 1], rtol=1e-9, atol=1e-8)


def test_non_finite_feedback_is_rejected_and_the_plant_stays_finite():
    from fluxtrack.sim_ecu.foc import Feedback

    sim = DriveSimulation(short("pmsm-load-step", 0.05))
    for k in range(300):
        m = sim.measure()
        bad = k % 7 == 3
        sim.actuate(Feedback(w_M=float("nan") if bad else m.w_M, theta_e=m.theta_e))
    m = sim.measure()
    assert sim.rejected_feedback == len([k for k in range(300) if k % 7 == 3])
    assert all(math.isfinite(v) for v in (*m.i_s_ab_true, m.w_M, *m.u_s_ab))
    assert m.w_M > 5.0  # still accelerating along the ramp
