"""IM EKF/STF on trajectories of the sim_ecu plant (its own RK4 model, FOC, inverter, noise)."""

import math

import numpy as np
import pytest

from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.base import _REGISTRY
from fluxtrack.core.signals import EstimatorState, Sample, SampleBatch
from fluxtrack.tools.bench.im import NumpyImEkf
from fluxtrack.estimators.im.filters import ImEkf, ImStf, ImStfPso
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.core.errors import ConfigError
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario
from reference_stf import ReferenceImStf


@pytest.fixture(scope="module")
def traj():
    """im-stf-paper up to 3 s: 2 rad/s, the step to 80 rad/s at 2 s (mechanical, n_p = 2)."""
    return run(load_scenario("im-stf-paper").shortened(3.0), seed=1)


def _batch(tr, n=None, enc=False):
    sl = slice(0, n)
    return SampleBatch(t=tr.t[sl], i_s_ab=tr.i_s_ab[sl], u_s_ab=tr.u_s_ab[sl],
                       w_M_meas=tr.w_M_enc[sl] if enc else None)


def test_registered_names():
    assert _REGISTRY["ekf"] is ImEkf and _REGISTRY["stf"] is ImStf and _REGISTRY["stf-pso"] is ImStfPso


def test_default_for_induction_machines_is_stf_pso_and_holds_without_an_encoder(traj):
    """The default (best in every segment of the IM scenarios once its rounds are guarded): without
    an encoder speed as PSO reference its rounds are held, and it estimates as the STF does."""
    from fluxtrack.estimators.base import create, default_name

    assert default_name("induction") == "stf-pso"
    pr, T_s = traj.scenario.params, traj.T_s
    est = create(None, pr, T_s, realtime=False)
    b = _batch(traj, 8000)
    try:
        assert isinstance(est, ImStfPso)
        e = est.run_batch(b)
        assert est.tracker.swarm.rounds == 0 and est.skipped_rounds > 0
        np.testing.assert_array_equal(e.w_m, ImStf(pr, T_s).run_batch(b).w_m)
    finally:
        est.close()


def _reference_run(ref, traj, n, gate_states, start=0):
    """Run ReferenceImStf over samples start..start+n; fading allowed at sample k when the
    filter had converged after k-1 (`gate_states`: the published states, VALID or DEGRADED)."""
    xs, lam = np.empty((n, ref.nx)), np.empty(n)
    for j in range(n):
        k = start + j
        prev = gate_states[j - 1] if j > 0 else gate_states[-1] if start else int(EstimatorState.INIT)
        xs[j] = ref.step(traj.i_s_ab[k], traj.u_s_ab[k], fade_allowed=prev >= int(EstimatorState.VALID))
        lam[j] = ref.lam
    return xs, lam


def test_stf_with_lambda_one_is_the_ekf(traj):
    """STF(lambda = 1) and the EKF against the independent numpy filter with lambda held at 1
    (the plain EKF), 4000 plant samples; and the kernel's two paths are the same bits. Heun
    discretisation (the reference's; the exact one is tested against its own definition)."""
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s, discretisation="heun")
    n = 4000
    b = _batch(traj, n)
    ekf = ImEkf(pr, T_s, tun).run_batch(b)
    stf1 = ImStf(pr, T_s, with_changes(tun, lam_max=1.0)).run_batch(b)
    xs, lam = _reference_run(ReferenceImStf(pr, T_s, with_changes(tun, lam_max=1.0)), traj, n, stf1.state)
    assert np.all(lam == 1.0) and np.all(stf1.lam == 1.0) and np.all(ekf.lam == 1.0)
    np.testing.assert_allclose(stf1.w_m, xs[:, 4], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(stf1.psi_r_ab, xs[:, 2:4], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(ekf.w_m, stf1.w_m)
    np.testing.assert_array_equal(ekf.psi_r_ab, stf1.psi_r_ab)


def test_stf_fading_equals_the_reference_stf(traj):
    """The compiled STF against the independent numpy STF through a fading episode: converge,
    reverse the rotor-flux estimate (a jump the covariance does not explain), go on. Every
    sample's speed, flux and fading factor agree, and the factor really left 1."""
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s, discretisation="heun")
    n0, n1 = 5000, 1500
    stf, ref = ImStf(pr, T_s, tun), ReferenceImStf(pr, T_s, tun)
    first = stf.run_batch(_batch(traj, n0))
    xs0, lam0 = _reference_run(ref, traj, n0, first.state)
    stf.st[K.ST_X + 2:K.ST_X + 4] *= -1.0
    ref.x[2:4] *= -1.0
    rest = stf.run_batch(SampleBatch(t=traj.t[n0:n0 + n1], i_s_ab=traj.i_s_ab[n0:n0 + n1],
                                     u_s_ab=traj.u_s_ab[n0:n0 + n1]))
    gate = np.concatenate([rest.state, first.state[-1:]])  # [-1]: the state before sample n0
    xs1, lam1 = _reference_run(ref, traj, n1, gate, start=n0)
    lam = np.concatenate([first.lam, rest.lam])
    lam_ref = np.concatenate([lam0, lam1])
    xs = np.vstack([xs0, xs1])
    # the STF path, not the EKF's: the jump fades (measured: two samples, lambda 9.7 and 4.0)
    assert np.sum(lam_ref > 1.0) >= 2 and lam_ref.max() > 3.0
    np.testing.assert_array_equal(lam > 1.0, lam_ref > 1.0)
    np.testing.assert_allclose(lam, lam_ref, rtol=1e-7)
    np.testing.assert_allclose(np.concatenate([first.w_m, rest.w_m]), xs[:, 4], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(np.vstack([first.psi_r_ab, rest.psi_r_ab]), xs[:, 2:4], rtol=1e-7, atol=1e-10)


def test_stf_fades_on_a_jump_only_once_converged(traj):
    """No fading in the start-up transient (the residual there is the initial-state error P0
    carries: fading it sent the sensorless loop to the mirror low-speed solution); once VALID,
    an abrupt jump the covariance does not explain (the rotor-flux estimate reversed) makes the
    STF fade."""
    pr, T_s = traj.scenario.params, traj.T_s
    n0 = 5000
    stf = ImStf(pr, T_s)
    first = stf.run_batch(_batch(traj, n0))
    conv = np.nonzero(first.state == int(EstimatorState.VALID))[0]
    assert conv.size and np.all(first.lam[: conv[0] + 1] == 1.0)
    stf.st[K.ST_X + 2:K.ST_X + 4] *= -1.0
    rest = stf.run_batch(SampleBatch(t=traj.t[n0:n0 + 1000], i_s_ab=traj.i_s_ab[n0:n0 + 1000],
                                     u_s_ab=traj.u_s_ab[n0:n0 + 1000]))
    assert rest.lam.max() > 1.5


@pytest.mark.parametrize("disc", ["euler", "heun"])
def test_kernel_ekf_equals_plain_numpy_ekf(traj, disc):
    """The compiled EKF against an independent numpy implementation, 3000 plant samples."""
    pr, T_s = traj.scenario.params, traj.T_s
    tun = default_im_tuning(pr, T_s, tau_L_state=True, discretisation=disc)
    f = ImEkf(pr, T_s, tun)
    ref = NumpyImEkf(pr, T_s, tun.Q, tun.R, tun.P0, discretisation=disc)
    n = 3000
    xs = np.empty((n, 6))
    for k in range(n):
        f.step(Sample(traj.t[k], k, tuple(traj.i_s_ab[k]), tuple(traj.u_s_ab[k])))
        xs[k] = ref.step(traj.i_s_ab[k], traj.u_s_ab[k])
    np.testing.assert_allclose(f.state_vector, xs[-1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(f.covariance, ref.P, rtol=1e-8, atol=1e-14)


def test_run_batch_equals_step(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    b = _batch(traj, 3000)
    b.i_s_ab = b.i_s_ab.copy()
    b.i_s_ab[1000] = np.nan  # a rejected sample inside the batch
    batch = ImStf(pr, T_s).run_batch(b)
    f = ImStf(pr, T_s)
    for k in range(len(b)):
        e = f.step(Sample(b.t[k], k, tuple(b.i_s_ab[k]), tuple(b.u_s_ab[k])))
        assert e.w_m == batch.w_m[k] and e.psi_r_ab == tuple(batch.psi_r_ab[k])
        assert e.lam == batch.lam[k] and int(e.state) == batch.state[k]
    assert f.rejected == 1


def test_nonfinite_samples_rejected_state_kept(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    f = ImStf(pr, T_s)
    for k in range(2000):
        f.step(Sample(traj.t[k], k, tuple(traj.i_s_ab[k]), tuple(traj.u_s_ab[k])))
    x, P = f.state_vector, f.covariance
    assert f.step(Sample(0.2, 2000, (0.0, 0.0), (0.0, 0.0))).state == EstimatorState.VALID
    x, P = f.state_vector, f.covariance
    for bad in [(math.nan, 1.0), (1.0, math.inf)]:
        e = f.step(Sample(0.2, 2001, bad, (10.0, 0.0)))
        assert e.state == EstimatorState.DEGRADED  # a stale value is never reported VALID
        e = f.step(Sample(0.2, 2002, (1.0, 1.0), (-math.inf, 0.0)))
    np.testing.assert_array_equal(f.state_vector, x)
    np.testing.assert_array_equal(f.covariance, P)
    assert f.rejected == 4
    assert math.isfinite(e.w_M)
    # a result that would go non-finite (absurd input) is undone, counted, the state kept
    e = f.step(Sample(0.2, 2003, (1e300, -1e300), (1e300, 1e300)))
    assert f.rejected == 5 and np.all(np.isfinite(f.state_vector))
    np.testing.assert_array_equal(f.state_vector, x)


def test_covariance_symmetric_positive_definite(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    tun = with_changes(default_im_tuning(pr, T_s), alphas=(1, 1, 2, 2, 4, 4))  # multiple factors
    for sym in ("sqrt", "paper"):
        f = ImStf(pr, T_s, with_changes(tun, sym=sym))
        f.run_batch(_batch(traj, 25000))
        P = f.covariance
        assert np.array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0


def test_converges_from_wrong_initial_speed_and_flux(traj):
    """Start at 2 s into the run (speed stepping to 80 rad/s) with speed and flux wrong."""
    pr, T_s = traj.scenario.params, traj.T_s
    k0 = int(1.9 / T_s)
    f = ImStf(pr, T_s)
    f.reset(x0=(0.0, 0.0, -0.4, 0.3, 150.0, 0.0))  # true: psi ~0.84 Wb, w_m = 4 rad/s
    sl = slice(k0, None)
    b = SampleBatch(t=traj.t[sl], i_s_ab=traj.i_s_ab[sl], u_s_ab=traj.u_s_ab[sl])
    eb = f.run_batch(b)
    assert abs(eb.w_M[0] - traj.w_M[k0]) > 30.0
    late = traj.t[sl] > 2.7  # steady at 80 rad/s
    assert np.sqrt(np.mean((eb.w_M[late] - traj.w_M[sl][late]) ** 2)) < 1.0
    psi_err = np.hypot(*eb.psi_r_ab[late].T) / np.hypot(*traj.psi_r_ab[sl][late].T) - 1.0
    assert abs(psi_err.mean()) < 0.03
    assert eb.state[-1] == EstimatorState.VALID


def test_heun_less_biased_than_euler_at_high_speed(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    m = traj.t > 2.6
    bias = {}
    for disc in ("euler", "heun"):
        eb = ImEkf(pr, T_s, default_im_tuning(pr, T_s, discretisation=disc)).run_batch(_batch(traj))
        bias[disc] = abs(np.mean(eb.w_M[m] - traj.w_M[m]))
    assert bias["heun"] < 0.5 * bias["euler"]


def test_bad_construction_errors(traj):
    pr = traj.scenario.params
    with pytest.raises(ConfigError, match="T_s"):
        ImStf(pr, 0.0)
    with pytest.raises(ConfigError, match="Q needs 6"):
        ImStf(pr, 1e-4, with_changes(default_im_tuning(pr, 1e-4), Q=(1e-3,) * 5))
