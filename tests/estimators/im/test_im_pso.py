"""PSO parameter tracking on data from the sim_ecu plant (not the estimator's own model)."""

import dataclasses
import math

import numpy as np
import pytest

from fluxtrack.core.signals import Sample, SampleBatch, SpeedReference
from fluxtrack.estimators.im.filters import ImStfPso
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.estimators.im.model import P_VDT
from fluxtrack.estimators.im.pso import Swarm
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario


@pytest.fixture(scope="module")
def traj():
    """im-stf-paper to 3 s (ideal inverter): R_s and J jump to 1.2x at 1.5 s (2 rad/s), the speed
    steps to 80 rad/s at 2 s."""
    return run(load_scenario("im-stf-paper").shortened(3.0), seed=2)


def _settings(tr, **kw):
    """The default swarm with R_r pinned at the filter's (the plant's here), unless kw says: these
    tests are of the stator parameters and J (R_r's own test: test_im_rotor_resistance.py)."""
    pr = tr.scenario.params
    s = default_im_tuning(pr, tr.T_s).pso
    return dataclasses.replace(s, **{"track_r_r": False, **kw})


def test_recovers_stator_parameters_from_a_wrong_start(traj, pso_window):
    pr = traj.scenario.params
    k0 = int(2.7 / traj.T_s)
    win, p = pso_window(traj, k0, 1000)
    sw = Swarm(_settings(traj, n_particles=30, iter_max=60, prior_std=0.0))
    theta, _ = sw.round(win, p, np.array([1.6 * pr.R_s, 0.7 * pr.L_s, traj.J[k0]]), 1)
    assert theta[0] == pytest.approx(traj.R_s[k0], rel=0.05)  # 1.2x the nominal since 1.5 s
    assert theta[1] == pytest.approx(pr.L_s, rel=0.02)


def test_recovers_inertia_across_a_speed_step(traj, pso_window):
    """J shows only where the torque changes: a window across the 2 s step to 80 rad/s."""
    pr = traj.scenario.params
    k0 = int(2.05 / traj.T_s)
    win, p = pso_window(traj, k0, 3000)
    sw = Swarm(_settings(traj, n_particles=30, iter_max=60, prior_std=0.0))
    theta, _ = sw.round(win, p, np.array([traj.R_s[k0], pr.L_s, 1.8 * pr.J]), 1)
    assert theta[2] == pytest.approx(traj.J[k0], rel=0.05)  # 1.2x the nominal since 1.5 s


def test_deterministic_given_seed(traj, pso_window):
    pr = traj.scenario.params
    win, p = pso_window(traj, int(2.7 / traj.T_s), 1000)
    a0 = np.array([1.3 * pr.R_s, pr.L_s, pr.J])
    r = [Swarm(_settings(traj, n_particles=10, iter_max=10, seed=s)).round(win, p, a0, 1) for s in (5, 5, 6)]
    np.testing.assert_array_equal(r[0][0], r[1][0])
    assert r[0][1] == r[1][1]
    assert not np.array_equal(r[0][0], r[2][0])


def test_stf_pso_follows_the_R_s_and_J_jumps_and_batch_equals_step(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=16, iter_max=25))
    b = SampleBatch(t=traj.t, i_s_ab=traj.i_s_ab, u_s_ab=traj.u_s_ab, w_M_meas=traj.w_M_enc)
    f = ImStfPso(pr, T_s, tun)
    eb = f.run_batch(b)
    t = traj.t
    before = (t > 1.0) & (t < 1.5)
    assert np.abs(eb.R_s[before] / pr.R_s - 1.0).max() < 0.05
    # R_s within 5 % of its new value within 0.3 s of the jump (a tracker that lags fails),
    # J within 5 % once the 2 -> 80 rad/s step has shown it (J is invisible at constant speed)
    after = t > 1.8
    assert np.abs(eb.R_s[after] / traj.R_s[after] - 1.0).max() < 0.05
    late = t > 2.5
    assert np.abs(eb.J[late] / traj.J[late] - 1.0).max() < 0.05
    assert eb.J[(t > 1.5) & (t < 1.99)] == pytest.approx(pr.J)  # constant speed: J held
    assert np.all(eb.extra["speed_ref"] == SpeedReference.ENCODER)
    # per-sample step in sync mode gives the same estimates (from 0.4 s: warm-up + 4 rounds)
    g = ImStfPso(pr, T_s, tun)
    n = 6000
    for k in range(n):
        e = g.step(Sample(b.t[k], k, tuple(b.i_s_ab[k]), tuple(b.u_s_ab[k]), float(b.w_M_meas[k])))
        assert e.w_m == eb.w_m[k] and e.R_s == eb.R_s[k]
    assert g.tracker.swarm.rounds >= 4
    assert e.speed_ref == SpeedReference.ENCODER
    f.close()
    g.close()


def test_initial_flux_fit_makes_the_fitness_blind_to_a_wrong_start_flux(traj, pso_window):
    """The window's currents are linear in its initial flux: with fit_psi0 the fitness hardly
    changes when the recorded start flux is off by 0.05 Wb; without it, it grows many times."""
    from fluxtrack.estimators.im.pso import C_DISC, fitness

    pr = traj.scenario.params
    win, p = pso_window(traj, int(2.7 / traj.T_s), 1000)
    th = np.array([traj.R_s[-1], pr.L_s, traj.J[-1]])
    f = {}
    for fit in (True, False):
        sw = Swarm(_settings(traj, fit_psi0=fit, prior_std=0.0))
        sw.cfg[C_DISC] = 1.0  # Heun, as the filter
        for off in (0.0, 0.05):
            w = win.copy()
            w[0, 7] += off
            w[0, 8] -= off
            f[fit, off] = fitness(th, p, w, w.shape[0], sw.cfg, th, sw.nom)
    assert f[True, 0.05] == pytest.approx(f[True, 0.0], rel=0.02)
    assert f[False, 0.05] > 10.0 * f[False, 0.0]
    assert f[True, 0.0] <= f[False, 0.0]


def test_batch_fitness_equals_each_particle_alone_and_profiles_out_either_flux_axis(traj, pso_window):
    """The swarm evaluates its particles together (``fit_batch``): each gets what it gets alone,
    whatever the others are. The flux correction propagates one sensitivity and turns it by 90
    degrees for the other axis (the model is isotropic): a start flux off along beta only is
    profiled out as well as one along alpha (a wrong second column would leave it in)."""
    from fluxtrack.estimators.im.pso import C_DISC, N_Z, ZW, fit_batch, fitness, fitted_vdt

    pr = traj.scenario.params
    win, p = pso_window(traj, int(2.7 / traj.T_s), 1000)
    p[P_VDT] = 0.5  # the ridge pulls V_dt towards it: a non-trivial fit
    sw = Swarm(_settings(traj))
    sw.cfg[C_DISC] = 1.0
    rng = np.random.default_rng(4)
    m = ZW + 9  # more particles than one chunk of the scratch holds
    th = np.array(sw.s.lo) + (np.array(sw.s.hi) - np.array(sw.s.lo)) * rng.random((m, 4))
    anchor = np.array([pr.R_s, pr.L_s, pr.J, pr.R_r])
    f, v = np.empty(m), np.empty(m)
    fit_batch(th, m, p, win, win.shape[0], sw.cfg, anchor, sw.nom, f, v, np.empty(N_Z * ZW))
    for j in (0, 7, ZW - 1, ZW, m - 1):
        assert f[j] == pytest.approx(fitness(th[j], p, win, win.shape[0], sw.cfg, anchor, sw.nom), rel=1e-12)
        assert v[j] == pytest.approx(fitted_vdt(th[j], p, win, win.shape[0], sw.cfg, anchor, sw.nom), rel=1e-9)
    assert len(set(np.round(f, 6))) == m  # different particles, different fitness
    th0 = np.array([traj.R_s[-1], pr.L_s, traj.J[-1]])
    base = fitness(th0, p, win, win.shape[0], sw.cfg, th0, sw.nom)
    for col in (7, 8):
        w = win.copy()
        w[0, col] += 0.05
        assert fitness(th0, p, w, w.shape[0], sw.cfg, th0, sw.nom) == pytest.approx(base, rel=0.02)


def test_stator_parameters_from_a_window_recorded_with_the_wrong_R_s(traj, pso_window):
    """The filter that recorded the window ran with the nominal R_s (true: 1.2x): its start flux
    is off, and without the initial-flux fit the estimate lands far from the truth."""
    pr = traj.scenario.params
    k0 = int(2.7 / traj.T_s)
    win, p = pso_window(traj, k0, 1000)
    anchor = np.array([pr.R_s, pr.L_s, traj.J[k0]])
    # the initial-flux fit alone (no voltage-error fit: an ideal inverter here; with both, this one
    # window gives R_s 2.3 % high, the tracker's rounds within 5 %: test_stf_pso_follows_...)
    est = {fit: Swarm(_settings(traj, n_particles=30, iter_max=60, prior_std=0.0, fit_psi0=fit, fit_vdt=False)).round(
        win, p, anchor, 1)[0] for fit in (True, False)}
    assert est[True][0] == pytest.approx(traj.R_s[k0], rel=0.02)
    assert abs(est[False][0] / traj.R_s[k0] - 1.0) > 0.05


def test_inertia_held_where_the_speed_does_not_change(traj, pso_window):
    pr = traj.scenario.params
    win, p = pso_window(traj, int(1.0 / traj.T_s), 1000)  # steady 2 rad/s
    s = _settings(traj, n_particles=10, iter_max=10)
    assert s.j_min_dw > np.ptp(win[:, 4])
    theta, _ = Swarm(s).round(win, p, np.array([pr.R_s, pr.L_s, 1.7 * pr.J]), 1)
    assert theta[2] == 1.7 * pr.J
    theta, _ = Swarm(dataclasses.replace(s, j_min_dw=0.0)).round(win, p, np.array([pr.R_s, pr.L_s, 1.7 * pr.J]), 1)
    assert theta[2] != 1.7 * pr.J


def test_no_tracking_on_its_own_speed_estimate_by_default(traj):
    """Without an encoder the reference would be the filter's own speed: rounds are held."""
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=8, iter_max=5))
    n = 8000
    b = SampleBatch(t=traj.t[:n], i_s_ab=traj.i_s_ab[:n], u_s_ab=traj.u_s_ab[:n])
    f = ImStfPso(pr, T_s, tun)
    eb = f.run_batch(b)
    assert f.tracker.swarm.rounds == 0 and f.skipped_rounds > 0
    assert np.all(eb.R_s == pr.R_s) and np.all(eb.extra["speed_ref"] == SpeedReference.ESTIMATE)
    g = ImStfPso(pr, T_s, with_changes(tun, pso=dataclasses.replace(tun.pso, estimate_ref="track")))
    g.run_batch(b)
    assert g.tracker.swarm.rounds > 0
    assert math.isfinite(g.tracker.swarm.gbest[0])


def test_thread_mode_runs_beside_the_filter(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=10, iter_max=10, mode="thread"))
    # the filter starts with R_s 20 % off (right parameters are kept: nothing significant to gain)
    f = ImStfPso(dataclasses.replace(pr, R_s=1.2 * pr.R_s), T_s, tun)
    n = 6000  # warm-up (window + 5 T_r) and a few rounds

    def S(k):
        return Sample(traj.t[k], k, tuple(traj.i_s_ab[k]), tuple(traj.u_s_ab[k]), float(traj.w_M_enc[k]))

    try:
        for k in range(n):
            e = f.step(S(k))
        # a candidate is taken up once the next round has judged it on samples it has not seen:
        # let the worker finish, feed a round's worth, repeat (bounded)
        for _ in range(6):
            assert f.tracker.wait_idle(60.0)  # bounded; a loaded machine may take long
            for k in range(k + 1, k + 1 + tun.pso.period):
                e = f.step(S(k))
            if e.R_s != 1.2 * pr.R_s:
                break
        assert f.tracker.swarm.rounds >= 2
        assert e.speed_ref == SpeedReference.ENCODER
        assert e.R_s != 1.2 * pr.R_s  # a result was taken up between samples
        # towards the plant's R_s, by more than noise: measured 1.10 after the rounds (each moves
        # at most step_frac = 10 % of the scale); rounds that did nothing leave 1.2
        assert abs(e.R_s / pr.R_s - 1.0) <= 0.12
    finally:
        f.close()


def test_the_parallel_round_equals_the_serial_one(traj, pso_window):
    """``parallel = true`` splits the swarm into one chunk per numba thread (prange); the best
    update after each iteration is synchronous, so the rounds are the same, number for number."""
    pr = traj.scenario.params
    win, p = pso_window(traj, int(2.7 / traj.T_s), 1000)
    anchor = np.array([pr.R_s, pr.L_s, pr.J])
    out = {}
    for par in (False, True):
        sw = Swarm(_settings(traj, n_particles=13, iter_max=8, iter_cold=8, iter_warm=3, parallel=par))
        out[par] = [sw.round(win, p, anchor, 1) for _ in range(3)]
    for (ta, fa), (tb, fb) in zip(out[False], out[True]):
        assert np.array_equal(ta, tb) and fa == fb
    assert not np.array_equal(out[False][0][0], out[False][2][0]) or out[False][0][1] != out[False][2][1]
