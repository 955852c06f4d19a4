"""The IM filters' standstill resistance and start-sequence zero-speed update (kernels step 8,
tuning.dc_block): at zero stator frequency in steady state u_s = R_s i_s, so a drive's DC
magnetisation tells R_s alone, whatever the parameter file says.

Measured before: sensorless with the drive's R_s 25 % high, a 0.4 s DC magnetisation from zero
flux moved the filter's speed to 8 rad/s over a machine at rest (tau_L -19 N m), and the start
that followed was trapped at ~19 rad/s over a rotor near standstill. Data from the sim_ecu plant
(its own equations, the FOC and inverter), never from the filter's model.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fluxtrack.core.signals import Sample
from fluxtrack.estimators import base as est_base
from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.drive import DriveSimulation
from fluxtrack.sim_ecu.foc import Feedback
from fluxtrack.sim_ecu.scenario import load_scenario
from fluxtrack.tools.closed_loop import run_closed_loop


def _magnetise(sc, est, feedback=None):
    """Plant and filter over the scenario's DC magnetisation; per-sample measured current (A),
    true speed (rad/s), the filter's speed and R_s."""
    sim = DriveSimulation(sc)
    n = sim.n_magnetise
    i_s, w_M, w_est, R_s = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        m = sim.measure()
        e = est.step(Sample(float(m.t), k, m.i_s_ab, m.u_s_ab, None))
        sim.actuate(feedback)
        i_s[k], w_M[k], w_est[k], R_s[k] = m.i_s_ab, m.w_M, e.w_M, e.R_s
    return sim, i_s, w_M, w_est, R_s


def test_dc_magnetisation_holds_the_flux_current_on_alpha_whatever_the_feedback():
    sc = load_scenario("im-real-start")
    assert sc.initial.magnetise == 0.4 and not sc.initial.premagnetise
    sc = replace(sc, sensors=None).shortened(0.4)
    est = est_base.create("ekf", sc.estimator_params, sc.T_s, realtime=False)
    # a feedback that would turn any frame: ignored while the drive magnetises
    sim, i_s, w_M, _, _ = _magnetise(sc, est, Feedback(w_M=50.0, theta_e=1.0, psi_r=0.3))
    i_d = sim.gains.psi_ref / sc.estimator_params.L_m
    late = slice(len(w_M) // 2, None)
    assert np.abs(i_s[late, 0] / i_d - 1.0).max() < 0.01
    assert np.abs(i_s[late, 1]).max() < 0.01 * i_d
    assert np.abs(w_M).max() < 1e-3  # a DC field gives no torque on a rotor at rest
    m = sim.measure()
    assert m.psi_r_ab[0] > 0.9 * sim.gains.psi_ref and abs(m.psi_r_ab[1]) < 1e-3


def test_magnetise_is_for_induction_machines():
    from fluxtrack.core.errors import ConfigError
    from fluxtrack.sim_ecu import scenario as S

    import tomllib

    doc = tomllib.loads((S.SCENARIO_DIR / "pmsm-real-low-speed.toml").read_text())
    doc["initial"] = {"magnetise": 0.2}
    with pytest.raises(ConfigError, match="initial.magnetise only applies to an induction machine"):
        S.scenario_from_dict(doc, "x", base_dir=S.SCENARIO_DIR)


@pytest.mark.parametrize("dead_time", [False, True])
def test_standstill_resistance_of_a_dc_magnetisation(dead_time):
    """The file's R_s is 25 % high; the resistance taken up is the plant's, plus (with the
    inverter's dead time) the residual device drop per unit of current: (4/3) dV / i_d for the
    sign pattern (+, -, -) of a current on the alpha axis."""
    sc = load_scenario("im-real-start")
    noise = sc.noise if dead_time else replace(sc.noise, dead_time_voltage=0.0, dead_time_compensation=0.0)
    sc = replace(sc, noise=noise).shortened(0.4)
    pr, ep = sc.params, sc.estimator_params
    assert ep.R_s == pytest.approx(1.25 * pr.R_s)
    est = est_base.create("ekf", ep, sc.T_s, realtime=False)
    sim, i_s, w_M, w_est, R_s = _magnetise(sc, est)
    r_dc, n = est.dc_resistance
    assert n == 1
    i_d = float(np.mean(i_s[-1000:, 0]))
    dv = sc.noise.dead_time_voltage - sc.noise.dead_time_compensation
    expected = pr.R_s + 4.0 / 3.0 * dv / i_d
    assert r_dc == pytest.approx(expected, rel=0.02)
    assert R_s[-1] == r_dc
    # taken up within 2.5 rotor time constants of the file from the start (4 blocks of 0.5 T_r)
    k_first = int(np.argmax(R_s != ep.R_s))
    assert k_first * sc.T_s < 2.5 * ep.T_r
    # the start sequence's zero-speed update: the speed is held at the rotor's (at rest)
    settled = int(est.tuning.dc_block * ep.T_r / sc.T_s) + 200
    assert np.abs(w_est[settled:]).max() == 0.0 and np.abs(w_M).max() < 0.02  # the sensors' errors: a little torque
    est.close()


def test_a_rotating_start_has_no_dc_run():
    """A premagnetised drive that ramps from t = 0 shows no DC run: nothing is taken up and the
    estimates are those of the filter without the feature, sample for sample."""
    sc = load_scenario("im-real-low-speed").shortened(1.0)
    ep = sc.estimator_params
    runs = {}
    for block in (0.5, 0.0):
        est = est_base.create("ekf", ep, sc.T_s, with_changes(default_im_tuning(ep, sc.T_s), dc_block=block),
                              realtime=False)
        runs[block] = run_closed_loop(sc, "ekf", "sensorless", estimator=est)
        assert est.dc_resistance[1] == 0 and est.st[K.ST_DC_MOVED] == (1.0 if block else 0.0)
        est.close()
    np.testing.assert_array_equal(runs[0.5].est.w_M, runs[0.0].est.w_M)
    np.testing.assert_array_equal(runs[0.5].est.R_s, runs[0.0].est.R_s)


def test_a_magnetised_start_with_a_wrong_file_is_not_trapped():
    """Sensorless, the wrong file (R_s x1.25, R_r x0.8, L_m x0.9), saturation, sensors, dead time:
    with the standstill resistance the start follows the plant (measured 1.26 rad/s RMS over the
    run); without it the estimate is trapped at ~17-19 rad/s over a rotor near rest (23.4)."""
    sc = load_scenario("im-real-start")
    ep = sc.estimator_params
    rms = {}
    for block in (0.5, 0.0):
        est = est_base.create("ekf", ep, sc.T_s, with_changes(default_im_tuning(ep, sc.T_s), dc_block=block),
                              realtime=False)
        r = run_closed_loop(sc, "ekf", "sensorless", estimator=est)
        late = r.t >= 2.4  # rated load at 6 rad/s
        err = r.est.w_M - r.truth["w_M"]
        rms[block] = (math.sqrt(np.mean(err**2)), math.sqrt(np.mean(err[late] ** 2)))
        est.close()
    assert rms[0.5][0] < 2.5 and rms[0.5][1] < 2.5
    assert rms[0.0][1] > 10.0  # the trap: what the feature cures
