"""The inverter's voltage error in the IM model and its tracking: the dead-time shape against the
plant's own inverter model (sim_ecu, an independent implementation), the fitness that profiles
V_dt out so that R_s no longer absorbs it, and stf-pso through a loaded reversal with a 3 V dead
time (sensorless), on data from the sim_ecu plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fluxtrack.estimators.im import model as M
from fluxtrack.estimators.im.filters import ImStf, ImStfPso
from fluxtrack.estimators.im.pso import C_DISC, Swarm, fitted_vdt
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.inverter import dead_time_error
from fluxtrack.sim_ecu.scenario import load_scenario
from fluxtrack.tools.closed_loop import run_closed_loop
from fluxtrack.tools.metrics import rms, speed_error

shape = M.dead_time_shape.py_func


def test_dead_time_shape_is_the_plants_inverter_error_per_volt():
    rng = np.random.default_rng(1)
    for band in (0.0, 0.2, 0.5):
        for _ in range(200):
            i_a, i_b = rng.normal(0.0, 3.0, 2) * rng.choice([0.02, 1.0])
            e_a, e_b = dead_time_error(i_a, i_b, 1.0, band)
            s_a, s_b = shape(i_a, i_b, band)
            assert (s_a, s_b) == pytest.approx((-e_a, -e_b), abs=1e-12)
    # the six-step pattern: 4/3 along a phase axis and across its sector; where a phase current
    # crosses zero (30 degrees: phase b) that phase is in its linear zone
    assert shape(5.0, 0.0, 0.0) == pytest.approx((4.0 / 3.0, 0.0))
    assert shape(5.0 * math.cos(0.2), 5.0 * math.sin(0.2), 0.0) == pytest.approx((4.0 / 3.0, 0.0))
    c30, s30 = 5.0 * math.cos(math.pi / 6), 5.0 * math.sin(math.pi / 6)
    assert shape(c30, s30, 0.2) == pytest.approx((1.0, 1.0 / math.sqrt(3)), abs=1e-9)
    assert shape(-c30, -s30, 0.2) == pytest.approx((-1.0, -1.0 / math.sqrt(3)), abs=1e-9)  # odd


@pytest.fixture(scope="module")
def loaded():
    """im-load-step (3 V dead time per phase): 50 rad/s with 20 N m from 1.5 s."""
    return run(load_scenario("im-load-step").shortened(2.8), seed=3)


def test_the_fitness_finds_the_dead_time_voltage_and_R_s_stops_absorbing_it(loaded, pso_window):
    """On a loaded window: the closed-form V_dt at the true parameters is the plant's 3 V, and
    the swarm's R_s is the plant's; without the fit, R_s takes the voltage error (> 10 % high)."""
    tr = loaded
    pr = tr.scenario.params
    k0 = int(2.5 / tr.T_s)
    win, p = pso_window(tr, k0, 1000)
    th = np.array([pr.R_s, pr.L_s, pr.J])
    # R_r pinned at the filter's (the plant's here): the question is R_s against the voltage error
    base = dataclasses.replace(default_im_tuning(pr, tr.T_s).pso, track_r_r=False)
    sw = Swarm(dataclasses.replace(base, prior_std=0.0))
    sw.cfg[C_DISC] = 2.0
    v = fitted_vdt(th, p, win, win.shape[0], sw.cfg, th, sw.nom)
    assert v == pytest.approx(tr.scenario.noise.dead_time_voltage, rel=0.1)
    r_s = {}
    for fit in (True, False):
        for moves in ("leakage", "main"):
            s = dataclasses.replace(base, n_particles=30, iter_max=60, prior_std=0.0, fit_vdt=fit, l_s_moves=moves)
            r_s[fit, moves] = Swarm(s).round(win, p, th, 2)[0][0] / pr.R_s
    # the paper's reading of L_s (the leakage moves): R_s within 5 %
    assert r_s[True, "leakage"] == pytest.approx(1.0, abs=0.05)
    for moves in ("leakage", "main"):
        assert r_s[False, moves] > 1.10
        # L_s as the main flux (the default): on this window R_s and L_m^2 / L_r trade off along a
        # flat valley (measured: R_s 1.064x with L_s 0.989x, the paper's 50 x 200 swarm alike), so
        # the unguarded swarm's R_s is judged against the error without the fit: at most half of it
        assert abs(r_s[True, moves] - 1.0) < 0.5 * abs(r_s[False, moves] - 1.0)


def test_stf_pso_tracks_the_voltage_error_through_a_loaded_reversal():
    """im-low-speed-reversal (8 N m, 3 V dead time), sensorless loop, to 2.4 s (through zero at
    ~2 s): stf-pso's V_dt reaches the plant's within 10 % and its speed error through the
    reversal is below half the STF's with nominal parameters (which has no voltage error model)."""
    sc = load_scenario("im-low-speed-reversal").shortened(2.4)
    pr = sc.estimator_params
    tun = with_changes(default_im_tuning(pr, float(sc.T_s)), pso={"preset": "realtime"})
    res = {}
    for name, est in (("stf", ImStf(pr, float(sc.T_s), realtime=False)),
                      ("stf-pso", ImStfPso(pr, float(sc.T_s), tun, realtime=False))):
        r = run_closed_loop(sc, name, "sensorless", estimator=est)
        m = (r.t >= 1.0) & (r.t < 2.4)
        res[name] = rms(speed_error(r.est.w_M[m], r.truth["w_M"][m]))
        if name == "stf-pso":
            assert est.v_dt == pytest.approx(sc.noise.dead_time_voltage, rel=0.1)
            assert est.tracker_status["rounds"] > 50
        else:
            assert est.v_dt == 0.0
    assert res["stf-pso"] < 0.5 * res["stf"]
