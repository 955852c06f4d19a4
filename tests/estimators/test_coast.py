"""Estimator.coast: prediction only over missing samples, on sim_ecu plant trajectories."""

import dataclasses
import math

import numpy as np
import pytest

from fluxtrack.estimators.im import kernels as K
from fluxtrack.core.signals import EstimatorState, Sample, SampleBatch
from fluxtrack.estimators.im.filters import ImEkf, ImStf, ImStfPso
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.estimators.pmsm.ekf import PmsmEkf, PmsmEkfMech
from fluxtrack.core.transforms import wrap_angle
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario

GAP = 10  # samples: the service's default supervision.coast_cycles


@pytest.fixture(scope="module")
def im_traj():
    """im-stf-paper to 2.5 s: 2 rad/s until 2 s, then 80 rad/s (mechanical, n_p = 2)."""
    return run(load_scenario("im-stf-paper").shortened(2.5), seed=1)


@pytest.fixture(scope="module")
def pm_traj():
    """pmsm-load-step to 0.4 s: start to 100 rad/s, steady from ~0.3 s."""
    return run(load_scenario("pmsm-load-step").shortened(0.4), seed=1)


def _S(tr, k):
    return Sample(float(tr.t[k]), k, tuple(tr.i_s_ab[k]), tuple(tr.u_s_ab[k]), float(tr.w_M_enc[k]))


def _upto(f, tr, k0):
    sl = slice(0, k0)
    f.run_batch(SampleBatch(t=tr.t[sl], i_s_ab=tr.i_s_ab[sl], u_s_ab=tr.u_s_ab[sl], w_M_meas=tr.w_M_enc[sl]))


def _im_angle(tr, k):
    return math.atan2(tr.psi_r_ab[k, 1], tr.psi_r_ab[k, 0])


def _theta_var(f, e):
    if isinstance(f, (PmsmEkf, PmsmEkfMech)):
        return f.P[3, 3]
    P = f.covariance
    pa, pb = e.psi_r_ab
    r2 = pa * pa + pb * pb
    return (pb * pb * P[2, 2] - 2 * pa * pb * P[2, 3] + pa * pa * P[3, 3]) / r2**2


def _w_var(f):
    return f.P[2, 2] if isinstance(f, (PmsmEkf, PmsmEkfMech)) else f.covariance[4, 4]


def _make_im(cls, pr, T_s, nx):
    tun = default_im_tuning(pr, T_s, tau_L_state=nx == 6)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=8, iter_max=5))
    return cls(pr, T_s, tun)


IM_CASES = [(c, nx) for c in (ImEkf, ImStf, ImStfPso) for nx in (5, 6)]


@pytest.mark.parametrize("cls,nx", IM_CASES, ids=[f"{c.name}-{nx}" for c, nx in IM_CASES])
@pytest.mark.parametrize("t_gap", [1.0, 2.4], ids=["2rad/s", "80rad/s"])
def test_im_coast_bridges_a_gap_and_reconverges(im_traj, cls, nx, t_gap):
    tr = im_traj
    pr, T_s = tr.scenario.params, tr.T_s
    k0 = int(t_gap / T_s)
    ref, f, skip = (_make_im(cls, pr, T_s, nx) for _ in range(3))
    for g in (ref, f, skip):
        _upto(g, tr, k0)
    for k in range(k0, k0 + GAP):
        er = ref.step(_S(tr, k))
    u_last = tuple(tr.u_s_ab[k0 - 1])
    v_w, v_th = [_w_var(f)], []
    for j in range(GAP):
        e = f.coast(1, u_last)
        v_w.append(_w_var(f))
        v_th.append(_theta_var(f, e))
    k = k0 + GAP - 1
    assert e.t == pytest.approx(tr.t[k]) and e.seq == k
    # covariance grows monotonically while coasting (speed and flux angle)
    assert np.all(np.diff(v_w) > 0) and np.all(np.diff(v_th) > 0)
    # the coasted estimate stays close to the one that saw the samples
    assert abs(e.w_M - er.w_M) < 0.3
    d_coast = abs(wrap_angle(e.theta_e - er.theta_e))
    assert d_coast < 0.02
    # ... and far closer than ignoring the gap (the next sample stepped as if contiguous)
    es = skip.step(_S(tr, k0 + GAP))
    ef = f.step(_S(tr, k0 + GAP))
    er = ref.step(_S(tr, k0 + GAP))
    th = _im_angle(tr, k0 + GAP)
    if t_gap > 2.0:  # at 80 rad/s the flux turns 0.16 rad over the gap
        # against the truth, and against the filter that saw the samples (without its own bias:
        # stf-pso's tracked parameters leave ~0.03 rad here, coasted or not)
        assert abs(wrap_angle(ef.theta_e - th)) < 0.25 * abs(wrap_angle(es.theta_e - th))
        assert abs(wrap_angle(ef.theta_e - er.theta_e)) < 0.2 * abs(wrap_angle(es.theta_e - er.theta_e))
    # the updates re-converge onto the uninterrupted filter
    for k in range(k0 + GAP + 1, k0 + GAP + 500):
        er, ef = ref.step(_S(tr, k)), f.step(_S(tr, k))
    # (stf-pso: its rounds restart after the gap, so its parameters differ a little for a while)
    assert abs(ef.w_M - er.w_M) < (0.1 if cls is ImStfPso else 0.05)
    assert abs(wrap_angle(ef.theta_e - er.theta_e)) < 0.01
    assert ef.state == er.state == EstimatorState.VALID
    assert f.coasted == GAP and f.rejected == 0
    f.close(), ref.close(), skip.close()


@pytest.mark.parametrize("nx", [5, 6])
def test_im_coast_n_equals_n_single_periods_and_zero_is_a_no_op(im_traj, nx):
    tr = im_traj
    pr, T_s = tr.scenario.params, tr.T_s
    k0 = int(2.4 / T_s)
    a, b = _make_im(ImStf, pr, T_s, nx), _make_im(ImStf, pr, T_s, nx)
    _upto(a, tr, k0), _upto(b, tr, k0)
    u = tuple(tr.u_s_ab[k0 - 1])
    x, P, e0 = a.state_vector, a.covariance, a.step(_S(tr, k0))
    b.step(_S(tr, k0))
    x, P = a.state_vector, a.covariance
    e = a.coast(0, u)
    np.testing.assert_array_equal(a.state_vector, x)
    np.testing.assert_array_equal(a.covariance, P)
    assert e.state == e0.state and e.w_m == e0.w_m and e.t == e0.t and a.coasted == 0
    ea = a.coast(GAP, u)
    for _ in range(GAP):
        eb = b.coast(1, u)
    np.testing.assert_allclose(a.state_vector, b.state_vector, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-12, atol=1e-18)
    assert ea.seq == eb.seq == k0 + GAP and ea.state == eb.state


def test_im_coasted_estimate_never_valid_beyond_the_bound(im_traj):
    """6-state: the load random walk makes sigma(w_m) grow without limit while coasting; the
    estimate turns DEGRADED exactly when it passes coast_w_frac * w_m_n."""
    tr = im_traj
    pr, T_s = tr.scenario.params, tr.T_s
    k0 = int(1.0 / T_s)
    f = _make_im(ImStf, pr, T_s, 6)
    _upto(f, tr, k0)
    w_bound = f.tuning.coast_w_frac * pr.nominal().w_M_n * pr.n_p
    th_bound = f.tuning.coast_theta_sigma
    u = tuple(tr.u_s_ab[k0 - 1])
    states = []
    for _ in range(3000):
        e = f.coast(1, u)
        inside = math.sqrt(_w_var(f)) <= w_bound and math.sqrt(_theta_var(f, e)) <= th_bound
        assert (e.state == EstimatorState.VALID) == inside
        states.append(int(e.state))
        if e.state != EstimatorState.VALID:
            break
    assert states[0] == EstimatorState.VALID and states[-1] == EstimatorState.DEGRADED
    # a tight bound: DEGRADED from the first coasted sample on
    g = ImStf(pr, T_s, with_changes(default_im_tuning(pr, T_s), coast_w_frac=1e-4))
    _upto(g, tr, k0)
    assert g.step(_S(tr, k0)).state == EstimatorState.VALID
    assert g.coast(1, u).state == EstimatorState.DEGRADED
    # the next measurement decides again (the internal health was not touched)
    assert g.step(_S(tr, k0 + 2)).state == EstimatorState.VALID


def test_im_coast_bad_input(im_traj):
    tr = im_traj
    pr, T_s = tr.scenario.params, tr.T_s
    f = _make_im(ImStf, pr, T_s, 6)
    _upto(f, tr, 5000)
    x, P = f.state_vector, f.covariance
    e = f.coast(3, (math.nan, 1.0))
    assert e.state == EstimatorState.DEGRADED and f.rejected == 1
    np.testing.assert_array_equal(f.state_vector, x)
    np.testing.assert_array_equal(f.covariance, P)
    with pytest.raises(ValueError, match="n must be >= 0"):
        f.coast(-1, (0.0, 0.0))


def test_stf_pso_no_round_on_a_window_spanning_the_gap(im_traj):
    tr = im_traj
    pr, T_s = tr.scenario.params, tr.T_s
    f = _make_im(ImStfPso, pr, T_s, 6)
    k0 = int(1.0 / T_s)
    _upto(f, tr, k0)
    rounds0 = f.tracker.swarm.rounds
    assert rounds0 > 0
    hcnt = int(f.st[K.ST_HCNT])
    f.coast(GAP, tuple(tr.u_s_ab[k0 - 1]))
    window = f.tuning.pso.window
    k = k0 + GAP
    while int(f.st[K.ST_HCNT]) < hcnt + window - 1:
        f.step(_S(tr, k))
        k += 1
    assert f.tracker.swarm.rounds == rounds0  # every window so far spans the gap
    for _ in range(2):  # the first window after the gap
        f.step(_S(tr, k))
        k += 1
    assert f.tracker.swarm.rounds == rounds0 + 1


@pytest.mark.parametrize("cls", [PmsmEkf, PmsmEkfMech])
def test_pmsm_coast_bridges_a_gap_and_reconverges(pm_traj, cls):
    tr = pm_traj
    pr, T_s = tr.scenario.params, tr.T_s
    k0 = int(0.32 / T_s)
    ref, f, skip = cls(pr, T_s), cls(pr, T_s), cls(pr, T_s)
    for g in (ref, f, skip):
        _upto(g, tr, k0)
    for k in range(k0, k0 + GAP):
        er = ref.step(_S(tr, k))
    x, P = f.x, f.P
    e0 = f.coast(0, (1.0, 2.0))
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, P)
    u_last = tuple(tr.u_s_ab[k0 - 1])
    v_w, v_th = [f.P[2, 2]], [f.P[3, 3]]
    for _ in range(GAP):
        e = f.coast(1, u_last)
        v_w.append(f.P[2, 2])
        v_th.append(f.P[3, 3])
    assert np.all(np.diff(v_w) > 0) and np.all(np.diff(v_th) > 0)
    assert e.seq == k0 + GAP - 1 and e0.seq == k0 - 1
    assert e.state == EstimatorState.VALID  # 1 ms: well inside the bound
    assert abs(e.w_M - er.w_M) < 0.5
    assert abs(wrap_angle(e.theta_e - er.theta_e)) < 0.01
    es, ef = skip.step(_S(tr, k0 + GAP)), f.step(_S(tr, k0 + GAP))
    th = tr.theta_e[k0 + GAP]
    assert abs(wrap_angle(ef.theta_e - th)) < 0.2 * abs(wrap_angle(es.theta_e - th))
    for k in range(k0 + GAP + 1, k0 + GAP + 300):
        er, ef = ref.step(_S(tr, k)), f.step(_S(tr, k))
    assert abs(ef.w_M - er.w_M) < 0.2 and abs(wrap_angle(ef.theta_e - er.theta_e)) < 0.002
    assert abs(ef.tau_L - er.tau_L) < 0.05 * pr.nominal().tau_n
    assert f.coasted == GAP


def test_pmsm_coasted_estimate_never_valid_beyond_the_bound(pm_traj):
    tr = pm_traj
    pr, T_s = tr.scenario.params, tr.T_s
    f = PmsmEkf(pr, T_s)
    _upto(f, tr, 1000)
    w_bound = f.tuning.coast_w_frac * pr.n_p * pr.nominal().w_M_n
    u = tuple(tr.u_s_ab[999])
    for _ in range(5000):
        e = f.coast(1, u)
        inside = f.P[2, 2] <= w_bound**2 and f.P[3, 3] <= f.tuning.theta_sigma_max**2
        assert (e.state == EstimatorState.VALID) == inside
        if not inside:
            break
    assert e.state == EstimatorState.DEGRADED
    x = f.x
    e = f.coast(2, (math.inf, 0.0))
    assert e.state == EstimatorState.DEGRADED and f.rejected == 1
    np.testing.assert_array_equal(f.x, x)
