"""PMSM EKF on trajectories of the sim_ecu plant (never the estimator's own model)."""

import math

import numpy as np
import pytest

from fluxtrack.core.signals import EstimatorState, Sample, SampleBatch
from fluxtrack.estimators.pmsm.ekf import PmsmEkf, PmsmEkfMech
from fluxtrack.core.transforms import wrap_angle
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import ImParams, PmsmParams, Rating
from fluxtrack.sim_ecu.foc import Feedback, FocController
from fluxtrack.sim_ecu.plants.pmsm import PmsmPlant

P = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.175, J=0.003,
               rating=Rating(i_n=6.0, u_n=179.0, w_M_n=314.0, tau_n=3.15))
T_S = 1e-4
SIGMA_I = 0.02  # A, current-sensor noise added to the plant's currents


def sensored_run(t_end, w_ref, t_load=None, tau_L=0.0, seed=0, sigma_i=SIGMA_I):
    """Sensored FOC on the plant; sample k = (current at t_k, voltage over [t_k - T_s, t_k))."""
    rng = np.random.default_rng(seed)
    plant = PmsmPlant(P, T_S)
    foc = FocController(P, T_S)
    n = int(round(t_end / T_S))
    i_ab, u_ab = np.zeros((n, 2)), np.zeros((n, 2))
    w_M, th_e, tau_M, load = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    u = (0.0, 0.0)
    for k in range(n):
        tl = tau_L if (t_load is not None and k * T_S >= t_load) else 0.0
        plant.step(u, tl)
        o = plant.outputs()
        i = (o[0] + sigma_i * rng.standard_normal(), o[1] + sigma_i * rng.standard_normal())
        i_ab[k], u_ab[k] = i, u
        w_M[k], th_e[k], tau_M[k], load[k] = o[4], o[6], o[7], tl
        u = foc.step(i, Feedback(o[4], o[6]), w_ref, 310.0 / math.sqrt(3))
    t = (np.arange(n) + 1) * T_S
    return dict(t=t, i_ab=i_ab, u_ab=u_ab, w_M=w_M, theta_e=th_e, tau_M=tau_M, tau_L=load)


@pytest.fixture(scope="module")
def fast_run():
    # 1500 r/min: theta_e crosses +-pi 50 times per second
    return sensored_run(0.25, 1500 * 2 * math.pi / 60)


def _batch(run, sl=slice(None)):
    return SampleBatch(t=run["t"][sl], i_s_ab=run["i_ab"][sl], u_s_ab=run["u_ab"][sl])


def test_tracks_speed_and_angle_across_the_wrap(fast_run):
    est = PmsmEkf(P, T_S)
    out = est.run_batch(_batch(fast_run))
    t = fast_run["t"]
    assert np.all((out.theta_e > -math.pi) & (out.theta_e <= math.pi))
    late = t > 0.1
    th_err = np.array([wrap_angle(a) for a in out.theta_e - fast_run["theta_e"]])
    crossings = np.count_nonzero(np.abs(np.diff(fast_run["theta_e"][late])) > math.pi)
    assert crossings > 5
    assert np.abs(th_err[late]).max() < 0.05
    w_ref = 1500 * 2 * math.pi / 60
    steady = t > 0.15  # the speed estimate lags during the start-up acceleration
    assert np.abs(out.w_M[steady] - fast_run["w_M"][steady]).max() < 0.02 * w_ref
    assert np.all(out.state[late] == EstimatorState.VALID)
    # psi_r_ab is the (adapted) magnet flux on the estimated rotor axis: the true one at speed
    np.testing.assert_allclose(np.hypot(*out.psi_r_ab[steady].T), P.psi_f, rtol=0.02)
    np.testing.assert_allclose(np.arctan2(out.psi_r_ab[:, 1], out.psi_r_ab[:, 0]), out.theta_e, atol=1e-12)


@pytest.mark.parametrize("dw, dth", [(0.4, 0.0), (-0.3, 0.8), (0.0, -1.2), (0.25, 1.3)])
def test_converges_at_speed_from_a_wrong_speed_and_angle(fast_run, dw, dth):
    k0 = int(0.1 / T_S)
    w_e0 = P.n_p * fast_run["w_M"][k0 - 1] * (1 + dw)
    th0 = wrap_angle(fast_run["theta_e"][k0 - 1] + dth)
    est = PmsmEkf(P, T_S, {"P0": (1e-3, 1e-3, (0.5 * w_e0) ** 2, 1.5**2)})
    est.reset([*fast_run["i_ab"][k0 - 1], w_e0, th0])
    out = est.run_batch(_batch(fast_run, slice(k0, None)))
    t = fast_run["t"][k0:] - fast_run["t"][k0]
    th_err = np.array([wrap_angle(a) for a in out.theta_e - fast_run["theta_e"][k0:]])
    w_err = out.w_M - fast_run["w_M"][k0:]
    assert abs(th_err[0]) > 0.5 * abs(dth) - 0.05 or abs(w_err[0]) > 0.5 * abs(dw) * 100
    after = t > 0.05
    assert np.abs(th_err[after]).max() < 0.05
    assert np.abs(w_err[after]).max() < 3.0  # rad/s at 157 rad/s


def test_exact_discretisation_removes_euler_angle_bias(fast_run):
    late = fast_run["t"] > 0.1
    bias = {}
    for method in ("euler", "exact"):
        out = PmsmEkf(P, T_S, {"method": method}).run_batch(_batch(fast_run))
        err = np.array([wrap_angle(a) for a in out.theta_e - fast_run["theta_e"]])
        bias[method] = abs(err[late].mean())
    # Euler takes the back-EMF at the start of each period: bias about w_e T_s / 2
    w_e = P.n_p * 1500 * 2 * math.pi / 60
    assert bias["euler"] > 0.5 * w_e * T_S / 2
    assert bias["exact"] < 0.3 * bias["euler"]


def test_run_batch_equals_step_including_rejected_samples(fast_run):
    sl = slice(0, 600)
    i_ab = fast_run["i_ab"][sl].copy()
    u_ab = fast_run["u_ab"][sl].copy()
    i_ab[100, 0] = np.nan
    u_ab[300, 1] = np.inf
    batch = SampleBatch(t=fast_run["t"][sl], i_s_ab=i_ab, u_s_ab=u_ab)
    for cls in (PmsmEkf, PmsmEkfMech):
        a, b = cls(P, T_S), cls(P, T_S)
        out = a.run_batch(batch)
        per = [b.step(Sample(float(t), k, tuple(i), tuple(u))) for k, (t, i, u) in enumerate(zip(batch.t, i_ab, u_ab))]
        np.testing.assert_array_equal(out.w_M, [e.w_M for e in per])
        np.testing.assert_array_equal(out.theta_e, [e.theta_e for e in per])
        np.testing.assert_array_equal(out.tau_L, [e.tau_L for e in per])
        np.testing.assert_array_equal(out.nis, [e.nis for e in per])
        np.testing.assert_array_equal(out.state, [int(e.state) for e in per])
        assert a.rejected == b.rejected == 2


def test_non_finite_samples_are_rejected_and_state_kept(fast_run):
    est = PmsmEkf(P, T_S)
    for k in range(500):
        est.step(Sample(fast_run["t"][k], k, tuple(fast_run["i_ab"][k]), tuple(fast_run["u_ab"][k])))
    x, Pc = est.x, est.P
    bad = [((math.nan, 0.0), (0.0, 0.0)), ((0.0, 0.0), (math.inf, 1.0)), ((0.0, -math.inf), (1.0, 1.0)),
           (("x", 0.0), (0.0, 0.0)), ((0.0,), (0.0, 0.0))]
    for j, (i, u) in enumerate(bad):
        e = est.step(Sample(0.0, 500 + j, i, u))
        assert e.state == EstimatorState.DEGRADED
        assert math.isfinite(e.w_M) and math.isfinite(e.theta_e)
    assert est.rejected == len(bad)
    np.testing.assert_array_equal(est.x, x)
    np.testing.assert_array_equal(est.P, Pc)
    # and it carries on with good samples
    e = est.step(Sample(fast_run["t"][500], 500, tuple(fast_run["i_ab"][500]), tuple(fast_run["u_ab"][500])))
    assert e.state == EstimatorState.VALID


def test_covariance_stays_symmetric_positive_definite(fast_run):
    est = PmsmEkf(P, T_S)
    for k in range(0, 2500):
        est.step(Sample(fast_run["t"][k], k, tuple(fast_run["i_ab"][k]), tuple(fast_run["u_ab"][k])))
        if k % 250 == 0:
            Pc = est.P
            np.testing.assert_array_equal(Pc, Pc.T)
            assert np.linalg.eigvalsh(Pc[:4, :4]).min() > 0  # dR_s is frozen (variance 0) by default
            assert np.all(Pc[4] == 0.0)
            assert np.linalg.eigvalsh(Pc[np.ix_([0, 1, 2, 3, 5], [0, 1, 2, 3, 5])]).min() > 0


def test_nis_is_consistent_then_degrades_with_a_wrong_model(fast_run):
    late = fast_run["t"] > 0.1
    good = PmsmEkf(P, T_S).run_batch(_batch(fast_run))
    # the derived R is an upper bound of this sensor noise (1 % of i_n = 0.06 A > 0.02 A)
    assert np.mean(good.nis[late]) < 2.0
    assert np.all(good.state[late] == EstimatorState.VALID)
    weak_magnet = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.7 * 0.175, J=0.003, rating=P.rating)
    # without the magnet-flux state (the paper's EKF) a wrong psi_f or voltage is a model error
    fixed = {"q_psi": 0.0, "P0_psi": 0.0}
    bad_psi = PmsmEkf(weak_magnet, T_S, fixed).run_batch(_batch(fast_run))
    bad_u = PmsmEkf(P, T_S, fixed).run_batch(
        SampleBatch(t=fast_run["t"], i_s_ab=fast_run["i_ab"], u_s_ab=0.8 * fast_run["u_ab"]))
    for bad in (bad_psi, bad_u):
        assert np.mean(bad.nis[late]) > 5 * np.mean(good.nis[late])
        assert np.count_nonzero(bad.state[late] == EstimatorState.DEGRADED) > 0.9 * np.count_nonzero(late)
    # the default adapts psi_f at speed: the file's 30 % low magnet is found, the NIS stays
    # consistent and the speed is the true one (not 1/0.7 high)
    adapted = PmsmEkf(weak_magnet, T_S).run_batch(_batch(fast_run))
    end = fast_run["t"] > 0.2
    assert np.hypot(*adapted.psi_r_ab[end].T).mean() == pytest.approx(0.175, rel=0.02)
    assert np.mean(adapted.nis[end]) < 2.0
    assert np.abs(adapted.w_M[end] - fast_run["w_M"][end]).max() < 0.02 * fast_run["w_M"][end].mean()


def test_starts_in_init_then_converging():
    est = PmsmEkf(P, T_S)
    e = est.step(Sample(0.0, 0, (math.nan, 0.0), (0.0, 0.0)))
    assert e.state == EstimatorState.INIT
    e = est.step(Sample(1e-4, 1, (0.0, 0.0), (0.0, 0.0)))
    assert e.state == EstimatorState.CONVERGING


def test_estimate_fields_and_set_params(fast_run):
    est = PmsmEkf(P, T_S)
    out = est.run_batch(_batch(fast_run, slice(0, 1000)))
    e = est.step(Sample(fast_run["t"][1000], 1000, tuple(fast_run["i_ab"][1000]), tuple(fast_run["u_ab"][1000])))
    assert e.w_m == pytest.approx(P.n_p * e.w_M)
    assert (e.R_s, e.L_s, e.J, e.lam) == (P.R_s, P.L_s, P.J, 1.0)
    assert out.w_M[-1] == pytest.approx(e.w_M, rel=0.05)
    x = est.x
    est.set_params(PmsmParams(n_p=2, R_s=3.0, L_s=0.0085, psi_f=0.175, J=0.004))
    np.testing.assert_array_equal(est.x, x)
    assert est.step(Sample(0.1, 1001, (0.0, 0.0), (0.0, 0.0))).R_s == 3.0
    with pytest.raises(ConfigError):
        est.set_params(ImParams(n_p=2, R_s=1.5, L_s=0.1, R_r=1.3, L_r=0.1, L_m=0.09, J=0.1))
    with pytest.raises(ConfigError):
        PmsmEkf(P, T_S, {"no_such_key": 1.0})
    with pytest.raises(ConfigError):
        PmsmEkf(P, 0.0)


def test_registered_by_name_with_the_paper_default():
    from fluxtrack.core.signals import ALGORITHM_IDS
    from fluxtrack.estimators.base import create, default_name, names

    assert {"pmsm-ekf", "pmsm-ekf-mech"} <= set(names("pmsm"))
    assert default_name("pmsm") == "pmsm-ekf"
    assert ALGORITHM_IDS["pmsm-ekf"] == 4 and ALGORITHM_IDS["pmsm-ekf-mech"] == 5
    assert isinstance(create(None, P, T_S), PmsmEkf)
    paper = create("pmsm-ekf", P, T_S, "paper")
    assert paper.tuning.method == "euler" and paper.tuning.T_i == 2e-3 and paper.tuning.q_R == 0.0


def test_resistance_state_removes_the_dead_time_speed_bias():
    # sensored run of the paper scenario with a 1 V dead-time error added (the paper's own
    # scenario has an ideal inverter); loaded steady state at 300 r/min
    from dataclasses import replace

    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    sc = load_scenario("pmsm-inertia-paper")
    traj = run(replace(sc, noise=replace(sc.noise, dead_time_voltage=1.0)))
    batch = traj.to_sample_batch()
    late = batch.t > 0.6
    Rs = P.R_s
    plain = PmsmEkf(P, T_S).run_batch(batch)
    with_r = PmsmEkf(P, T_S, {"q_R": (0.3 * Rs) ** 2 * T_S / 0.1, "P0_R": (0.3 * Rs) ** 2}).run_batch(batch)
    bias_plain = abs(np.mean(plain.w_M[late] - traj.w_M[late]))
    bias_r = abs(np.mean(with_r.w_M[late] - traj.w_M[late]))
    assert bias_plain > 1.0  # rad/s: dead time read as back-EMF
    assert bias_r < 0.3 * bias_plain
    assert np.mean(with_r.R_s[late]) > Rs  # the dead-time error looks like extra resistance
