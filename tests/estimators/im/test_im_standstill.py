"""The IM filters' standstill resistance and start-sequence zero-speed update (kernels step 8,
tuning.dc_block): at zero stator frequency in steady state u_s = R_s i_s, so a drive's DC
magnetisation tells R_s alone, whatever the parameter file says, and two levels of it (a flux
boost) tell R_s from the inverter's residual voltage error.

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
    assert sc.initial.magnetise == 0.6 and sc.initial.magnetise_boost == 1.5 and not sc.initial.premagnetise
    sc = replace(sc, sensors=None).shortened(0.6)
    est = est_base.create("ekf", sc.estimator_params, sc.T_s, realtime=False)
    # a feedback that would turn any frame: ignored while the drive magnetises
    sim, i_s, w_M, _, _ = _magnetise(sc, est, Feedback(w_M=50.0, theta_e=1.0, psi_r=0.3))
    i_d = sim.gains.psi_ref / sc.estimator_params.L_m
    n = len(w_M)
    for sl, level in ((slice(n // 4, n // 2), 1.5), (slice(3 * n // 4, None), 1.0)):  # the flux boost, then 1x
        assert np.abs(i_s[sl, 0] / (level * i_d) - 1.0).max() < 0.01
        assert np.abs(i_s[sl, 1]).max() < 0.01 * i_d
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


@pytest.mark.parametrize("boost", [1.0, 1.5])
@pytest.mark.parametrize("dead_time", [False, True])
def test_standstill_resistance_of_a_dc_magnetisation(dead_time, boost):
    """The file's R_s is 25 % high. One DC level: the resistance taken up is the plant's plus the
    inverter's residual device drop per unit of current, (4/3) dV / i_d for the sign pattern
    (+, -, -) of a current on the alpha axis. Two levels (a flux boost): the plant's R_s and the
    residual dV itself, taken up as the model's V_dt."""
    sc = load_scenario("im-real-start")
    noise = sc.noise if dead_time else replace(sc.noise, dead_time_voltage=0.0, dead_time_compensation=0.0)
    sc = replace(sc, noise=noise, initial=replace(sc.initial, magnetise_boost=boost)).shortened(0.6)
    pr, ep = sc.params, sc.estimator_params
    assert ep.R_s == pytest.approx(1.25 * pr.R_s)
    est = est_base.create("ekf", ep, sc.T_s, realtime=False)
    sim, i_s, w_M, w_est, R_s = _magnetise(sc, est)
    r_dc, n = est.dc_resistance
    dv = sc.noise.dead_time_voltage - sc.noise.dead_time_compensation
    if boost == 1.0:
        assert n == 1
        i_d = float(np.mean(i_s[-1000:, 0]))
        assert r_dc == pytest.approx(pr.R_s + 4.0 / 3.0 * dv / i_d, rel=0.02)
        assert est.v_dt == 0.0  # one level cannot tell the two apart: R_s holds both
    else:
        assert n == 2  # one per level
        assert r_dc == pytest.approx(pr.R_s, rel=0.02)  # measured 0.990x
        if dead_time:
            assert est.v_dt == pytest.approx(dv, rel=0.05)  # measured 1.468 V of 1.5
        else:
            assert abs(est.v_dt) < 0.1
    assert R_s[-1] == r_dc
    # taken up within 2.5 rotor time constants of the file from the start (4 blocks of 0.5 T_r)
    k_first = int(np.argmax(R_s != ep.R_s))
    assert k_first * sc.T_s < 2.5 * ep.T_r
    # the start sequence's zero-speed update: the speed is held at the rotor's (at rest), but for
    # the block between the two levels
    block = int(est.tuning.dc_block * ep.T_r / sc.T_s)
    held = np.ones(len(w_est), bool)
    held[: block + 200] = False
    if boost != 1.0:
        held[len(w_est) // 2 - 10: len(w_est) // 2 + block + 200] = False
    # (the first block is the filter's start: INIT, the current's step from zero)
    # between the levels it drifts (measured 0.25 rad/s, 0.2 % of rated) for the block unheld
    assert np.abs(w_est[held]).max() == 0.0 and np.abs(w_est[block + 200:]).max() < 0.5
    assert np.abs(w_M).max() < 0.02  # the sensors' errors: a little torque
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


@pytest.mark.parametrize("name", ["im-real-start", "im-real-start-reversal"])
def test_a_magnetised_start_with_a_wrong_file_is_not_trapped(name):
    """Sensorless, the wrong file (R_s x1.25, R_r x0.8, L_m x0.9), saturation, sensors, dead time:
    with the standstill resistance and voltage error the drive follows the plant in every
    segment, the generating side of the reversal included (measured: 1.72 and 1.03 rad/s RMS over
    the runs, at most 2.3 per segment, R_r's error under rated load); without them the estimate
    is trapped over a rotor near rest (~23 rad/s RMS)."""
    sc = load_scenario(name)
    ep = sc.estimator_params
    seg = {}
    for block in (0.5, 0.0):
        est = est_base.create("ekf", ep, sc.T_s, with_changes(default_im_tuning(ep, sc.T_s), dc_block=block),
                              realtime=False)
        r = run_closed_loop(sc, "ekf", "sensorless", estimator=est)
        err = r.est.w_M - r.truth["w_M"]
        seg[block] = {k: math.sqrt(np.mean(err[(r.t >= a) & (r.t < b)] ** 2)) for k, (a, b) in r.segments.items()}
        seg[block]["all"] = math.sqrt(np.mean(err**2))
        est.close()
    assert seg[0.5]["all"] < 2.5 and max(seg[0.5].values()) < 3.0, seg[0.5]
    last = list(r.segments)[-1]  # rated load / generating at -7.5 rad/s
    assert seg[0.0][last] > 10.0, seg[0.0]  # the trap: what the feature cures


def test_replay_batch_and_step_take_up_the_same_identification():
    """`fluxtrack replay` runs the batch kernel, `serve` the per-sample one: over a recorded
    two-level magnetisation and start both take up the same R_s and V_dt at the same samples."""
    from fluxtrack.core.signals import SampleBatch
    from fluxtrack.sim_ecu.drive import run

    sc = load_scenario("im-real-start").shortened(1.0)
    tr = run(sc)  # the drive on its own sensors (sensored FOC): a recording to replay
    ep = sc.estimator_params
    a = est_base.create("ekf", ep, sc.T_s, realtime=False)
    b = est_base.create("ekf", ep, sc.T_s, realtime=False)
    eb = a.run_batch(SampleBatch(t=tr.t, i_s_ab=tr.i_s_ab, u_s_ab=tr.u_s_ab))
    es = [b.step(Sample(float(tr.t[k]), k, tuple(tr.i_s_ab[k]), tuple(tr.u_s_ab[k]), None)) for k in range(len(tr.t))]
    assert a.dc_resistance[1] == 2 and a.dc_resistance == b.dc_resistance and a.v_dt == b.v_dt > 0.0
    np.testing.assert_array_equal(eb.w_M, [e.w_M for e in es])
    np.testing.assert_array_equal(eb.R_s, [e.R_s for e in es])  # sample for sample, as it moved
    assert len(set(eb.R_s)) > 2 and eb.R_s[-1] == pytest.approx(sc.params.R_s, rel=0.02)
    a.close(), b.close()
