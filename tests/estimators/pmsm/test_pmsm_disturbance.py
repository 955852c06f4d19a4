"""Load observers: step recovery on plant trajectories, designed dynamics, closed-loop effect."""

import dataclasses
import math

import numpy as np
import pytest

from fluxtrack.core.signals import SampleBatch
from fluxtrack.estimators.pmsm.disturbance import DisturbanceObserver, MechanicalObserver, mech_observer_gains
from fluxtrack.estimators.pmsm.ekf import PmsmEkf, PmsmEkfMech
from fluxtrack.tools.pmsm_figures import figures_of_run, load_estimate_figures
from fluxtrack.estimators.pmsm.tuning import derive_tuning
from fluxtrack.core.machines import PmsmParams, Rating
from fluxtrack.tools.closed_loop import run_closed_loop
from fluxtrack.sim_ecu.foc import Feedback, FocController
from fluxtrack.sim_ecu.plants.pmsm import PmsmPlant
from fluxtrack.sim_ecu.scenario import load_scenario

P = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.175, J=0.003,
               rating=Rating(i_n=6.0, u_n=179.0, w_M_n=314.0, tau_n=3.15))
T_S = 1e-4
T_LOAD, TAU_STEP = 0.15, 1.2


@pytest.fixture(scope="module")
def load_run():
    """Sensored FOC on the sim_ecu plant at 600 r/min, 1.2 N m load step at 0.15 s."""
    rng = np.random.default_rng(3)
    plant, foc = PmsmPlant(P, T_S), FocController(P, T_S)
    n = int(0.3 / T_S)
    rec = {k: np.zeros(n) for k in ("w_M", "tau_M", "tau_L")}
    i_ab, u_ab = np.zeros((n, 2)), np.zeros((n, 2))
    u = (0.0, 0.0)
    for k in range(n):
        tl = TAU_STEP if k * T_S >= T_LOAD else 0.0
        plant.step(u, tl)
        o = plant.outputs()
        i = (o[0] + 0.02 * rng.standard_normal(), o[1] + 0.02 * rng.standard_normal())
        i_ab[k], u_ab[k] = i, u
        rec["w_M"][k], rec["tau_M"][k], rec["tau_L"][k] = o[4], o[7], tl
        u = foc.step(i, Feedback(o[4], o[6]), 600 * 2 * math.pi / 60, 310 / math.sqrt(3))
    rec["t"] = (np.arange(n) + 1) * T_S
    rec["i_ab"], rec["u_ab"] = i_ab, u_ab
    return rec


def test_dob_on_true_signals_is_a_first_order_lag_of_T_i(load_run):
    T_i = derive_tuning(P, T_S).T_i
    dob = DisturbanceObserver(P.J, T_S, T_i, w_M0=load_run["w_M"][0])
    d = dob.run(load_run["w_M"], load_run["tau_M"])
    t = load_run["t"]
    k0 = int(np.searchsorted(t, T_LOAD))
    ideal = TAU_STEP * (1 - np.exp(-(t[k0:] - t[k0]) / T_i))
    assert np.abs(d[k0:k0 + int(10 * T_i / T_S)] - ideal[: int(10 * T_i / T_S)]).max() < 0.1 * TAU_STEP
    assert np.mean(d[t > T_LOAD + 10 * T_i]) == pytest.approx(TAU_STEP, rel=0.01)
    assert abs(np.mean(d[(t > 0.1) & (t < T_LOAD)])) < 0.01 * TAU_STEP


def test_mech_observer_poles_are_where_designed():
    w_o = 400.0
    for B in (0.0, 0.002):
        l_1, l_2 = mech_observer_gains(P.J, B, T_S, w_o)
        A = np.array([[1 - B * T_S / P.J, -T_S / P.J], [0.0, 1.0]])
        L = np.array([[l_1], [l_2]])
        E = A - L @ np.array([[1.0, 0.0]]) @ A
        np.testing.assert_allclose(np.linalg.eigvals(E), math.exp(-w_o * T_S), atol=2e-4)


def test_mech_observer_on_true_signals_follows_its_designed_error_dynamics(load_run):
    tun = derive_tuning(P, T_S)
    obs = MechanicalObserver(P.J, P.B, T_S, tun.w_o_mech, w_M0=load_run["w_M"][0])
    tau, _ = obs.run(load_run["w_M"], load_run["tau_M"])
    t = load_run["t"]
    k0 = int(np.searchsorted(t, T_LOAD))
    A = np.array([[1.0, -T_S / P.J], [0.0, 1.0]])
    L = np.array([[obs.l_1], [obs.l_2]])
    E = A - L @ np.array([[1.0, 0.0]]) @ A
    e = np.array([0.0, TAU_STEP])
    n = int(10 / tun.w_o_mech / T_S)
    ideal = np.empty(n)
    for j in range(n):
        e = E @ e
        ideal[j] = TAU_STEP - e[1]
    assert np.abs(tau[k0 + 1:k0 + 1 + n] - ideal).max() < 0.1 * TAU_STEP
    assert np.mean(tau[t > T_LOAD + 0.05]) == pytest.approx(TAU_STEP, rel=0.01)


@pytest.mark.parametrize("cls", [PmsmEkf, PmsmEkfMech])
def test_observers_on_the_ekf_estimate_recover_the_load_step(load_run, cls):
    out = cls(P, T_S).run_batch(SampleBatch(t=load_run["t"], i_s_ab=load_run["i_ab"], u_s_ab=load_run["u_ab"]))
    t = load_run["t"]
    after = t > T_LOAD + 0.05
    assert np.mean(out.tau_L[after]) == pytest.approx(TAU_STEP, rel=0.03)
    assert abs(np.mean(out.tau_L[(t > 0.1) & (t < T_LOAD)])) < 0.05 * TAU_STEP
    assert np.std(out.tau_L[after]) < 0.25 * TAU_STEP


def test_feed_forward_cuts_the_speed_dip_in_closed_loop():
    no_ff = run_closed_loop("pmsm-inertia-paper", "pmsm-ekf", "sensorless", duration=0.5)
    ff = run_closed_loop("pmsm-inertia-paper", "pmsm-ekf", "sensorless-comp", duration=0.5)
    assert figures_of_run(ff)["speed_dip_rpm"] < 0.8 * figures_of_run(no_ff)["speed_dip_rpm"]
    # the feed-forward is the published load estimate: it tracks the step (within 10 %)
    assert abs(load_estimate_figures(ff, settle=0.05)["tau_L_err_pct"]) < 10.0


def test_feed_forward_brings_the_speed_back_sooner_without_dead_time():
    # with the scenario's 1 V dead time the EKF's speed is biased under load (the report says
    # so); the recovery claim is checked on the same scenario with an ideal inverter
    sc = load_scenario("pmsm-inertia-paper")
    sc = dataclasses.replace(sc, noise=dataclasses.replace(sc.noise, dead_time_voltage=0.0))
    no_ff = figures_of_run(run_closed_loop(sc, "pmsm-ekf", "sensorless"))
    ff = figures_of_run(run_closed_loop(sc, "pmsm-ekf", "sensorless-comp"))
    assert ff["speed_dip_rpm"] < 0.6 * no_ff["speed_dip_rpm"]
    assert ff["back_at_rated_s"] < no_ff["back_at_rated_s"]
    assert ff["load_step_recovery_s"] < no_ff["load_step_recovery_s"]
