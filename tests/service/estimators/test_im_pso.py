"""PSO parameter tracking on data from the sim_ecu plant (not the estimator's own model)."""

import dataclasses

import numpy as np
import pytest

from service.estimators import im_kernels as K
from service.estimators.base import Sample, SampleBatch, SpeedReference
from service.estimators.im_filters import ImStf, ImStfPso
from service.estimators.im_tuning import default_im_tuning, with_changes
from service.estimators.pso import Swarm
from sim_ecu.drive import run
from sim_ecu.scenario import load_scenario


def _no_dead_time(sc):
    # the inverter's dead-time error acts on the currents like extra resistance; without it the
    # true R_s is the value to recover
    return dataclasses.replace(sc, noise=dataclasses.replace(sc.noise, dead_time_voltage=0.0))


@pytest.fixture(scope="module")
def traj():
    """im-stf-paper to 4.5 s without dead time: R_s jumps to 1.2x at 3 s (steady 80 rad/s)."""
    return run(_no_dead_time(load_scenario("im-stf-paper").shortened(4.5)), seed=2)


def _window(tr, k0, N, ref_params=None):
    """A 1000-sample window recorded by an STF run with the true parameters."""
    pr = tr.scenario.params if ref_params is None else ref_params
    f = ImStf(pr, tr.T_s)
    sl = slice(0, k0 + N)
    eb = f.run_batch(SampleBatch(t=tr.t[sl], i_s_ab=tr.i_s_ab[sl], u_s_ab=tr.u_s_ab[sl]))
    w = np.zeros((N, K.N_H))
    s = slice(k0, k0 + N)
    w[:, 0:2], w[:, 2:4], w[:, 4] = tr.u_s_ab[s], tr.i_s_ab[s], tr.w_M_enc[s] * pr.n_p
    w[:, 5:7], w[:, 7:9], w[:, 9] = eb.extra["i_s_ab_hat"][s], eb.psi_r_ab[s], eb.w_m[s]
    return w, f.p


def _settings(tr, **kw):
    pr = tr.scenario.params
    s = default_im_tuning(pr, tr.T_s).pso
    return dataclasses.replace(s, **kw)


def test_recovers_stator_parameters_from_a_wrong_start(traj):
    pr = traj.scenario.params
    k0 = int(2.7 / traj.T_s)
    win, p = _window(traj, k0, 1000)
    sw = Swarm(_settings(traj, n_particles=30, iter_max=60, prior_std=0.0))
    theta, _ = sw.round(win, p, np.array([1.6 * pr.R_s, 0.7 * pr.L_s, pr.J]), 1)
    assert theta[0] == pytest.approx(pr.R_s, rel=0.05)
    assert theta[1] == pytest.approx(pr.L_s, rel=0.02)


def test_recovers_inertia_across_a_speed_step(traj):
    """J shows only where the torque changes: a window across the 2 s step to 80 rad/s."""
    pr = traj.scenario.params
    k0 = int(2.05 / traj.T_s)
    win, p = _window(traj, k0, 3000)
    sw = Swarm(_settings(traj, n_particles=30, iter_max=60, prior_std=0.0))
    theta, _ = sw.round(win, p, np.array([pr.R_s, pr.L_s, 1.8 * pr.J]), 1)
    assert theta[2] == pytest.approx(pr.J, rel=0.05)


def test_deterministic_given_seed(traj):
    pr = traj.scenario.params
    win, p = _window(traj, int(2.7 / traj.T_s), 1000)
    a0 = np.array([1.3 * pr.R_s, pr.L_s, pr.J])
    r = [Swarm(_settings(traj, n_particles=10, iter_max=10, seed=s)).round(win, p, a0, 1) for s in (5, 5, 6)]
    np.testing.assert_array_equal(r[0][0], r[1][0])
    assert r[0][1] == r[1][1]
    assert not np.array_equal(r[0][0], r[2][0])


def test_stf_pso_follows_the_R_s_jump_and_batch_equals_step(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=16, iter_max=25))
    k0 = int(2.6 / T_s)
    sl = slice(k0, None)
    b = SampleBatch(t=traj.t[sl], i_s_ab=traj.i_s_ab[sl], u_s_ab=traj.u_s_ab[sl], w_M_meas=traj.w_M_enc[sl])
    f = ImStfPso(pr, T_s, tun)
    eb = f.run_batch(b)
    t = traj.t[sl]
    after = t > 4.0  # within 1 s of the 3 s jump
    err = eb.R_s[after] / traj.R_s[sl][after] - 1.0
    assert np.abs(err).max() < 0.05
    assert eb.R_s[t < 3.0][-1] == pytest.approx(pr.R_s, rel=0.05)
    assert np.all(eb.extra["speed_ref"] == SpeedReference.ENCODER)
    # per-sample step in sync mode gives the same estimates (first 5000 samples: 2 rounds)
    g = ImStfPso(pr, T_s, tun)
    n = 5000
    for k in range(n):
        e = g.step(Sample(b.t[k], k, tuple(b.i_s_ab[k]), tuple(b.u_s_ab[k]), float(b.w_M_meas[k])))
        assert e.w_m == eb.w_m[k] and e.R_s == eb.R_s[k]
    assert e.speed_ref == SpeedReference.ENCODER
    f.close()
    g.close()


def test_thread_mode_runs_beside_the_filter(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=10, iter_max=10, mode="thread"))
    f = ImStfPso(pr, T_s, tun)
    k0 = int(2.6 / T_s)
    try:
        for k in range(k0, k0 + 6000):
            e = f.step(Sample(traj.t[k], k, tuple(traj.i_s_ab[k]), tuple(traj.u_s_ab[k])))
        assert f.tracker.wait_idle(10.0)
        e = f.step(Sample(traj.t[k0 + 6000], 0, tuple(traj.i_s_ab[k0 + 6000]), tuple(traj.u_s_ab[k0 + 6000])))
        assert f.tracker.swarm.rounds >= 1
        assert e.speed_ref == SpeedReference.ESTIMATE
        assert e.R_s != pr.R_s or e.L_s != pr.L_s  # a result was taken up
    finally:
        f.close()
