"""An L_s step tracked as the main flux's (``pso.PsoTuning.l_s_moves = "main"``, the default):
``model.moved_inductances`` keeps the machine's invariants, and stf-pso with its rounds on the
encoder stays on the machine on a realistic start where the paper's reading (the leakage takes
the step) ran the speed estimate to the aliasing limit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fluxtrack.core.machines import im_circuit
from fluxtrack.estimators import base as est_base
from fluxtrack.estimators.im.model import coefficients, moved_inductances
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.scenario import load_machine, load_scenario
from fluxtrack.tools.closed_loop import run_closed_loop


def _invariants(L_s, L_m, L_r, R_r):
    """(sigma L_s, T_r, L_m^2 / L_r): what the terminal currents depend on beside R_s, L_s."""
    return L_s - L_m * L_m / L_r, L_r / R_r, L_m * L_m / L_r


@pytest.mark.parametrize("step", [0.9, 0.97, 1.08])
def test_a_main_flux_step_keeps_the_leakage_and_the_rotor_resistance_behind_it(step):
    p = load_machine("im-paper").params
    L_s = step * p.L_s
    L_m, L_r, R_r = moved_inductances.py_func(L_s, p.L_s, p.L_m, p.L_r, p.R_r, 1.0)
    s0, T0, M0 = _invariants(p.L_s, p.L_m, p.L_r, p.R_r)
    s1, T1, M1 = _invariants(L_s, L_m, L_r, R_r)
    assert s1 == pytest.approx(s0, rel=1e-12)  # the leakage stays
    assert M1 == pytest.approx(M0 + (L_s - p.L_s), rel=1e-12)  # the magnetising inductance takes it
    assert R_r * (L_m / L_r) ** 2 == pytest.approx(p.R_r * (p.L_m / p.L_r) ** 2, rel=1e-12)  # R_R stays
    assert L_s - L_m == pytest.approx(p.L_s - p.L_m, rel=1e-12)  # the file's stator leakage
    assert T1 / T0 == pytest.approx(M1 / M0, rel=1e-12)  # T_r = L_M / R_R: shorter when saturated
    # the paper's reading moves nothing but L_s (its leakage)
    assert moved_inductances.py_func(L_s, p.L_s, p.L_m, p.L_r, p.R_r, 0.0) == (p.L_m, p.L_r, p.R_r)


def test_a_main_flux_step_is_the_same_machine_in_every_circuit():
    """A Gamma and an inverse-Gamma file of the machine move to the same currents: their model
    coefficients that the currents see (xi, 1/T_r, 1/(sigma L_s)) agree with the T-model's, and
    each file keeps its form (no stator / no rotor leakage)."""
    p = load_machine("im-paper").params
    L_s = 0.94 * p.L_s
    ref = coefficients.py_func(p.R_s, L_s, *_moved_T(p, L_s, p), p.n_p, p.J, p.B)
    for model in ("gamma", "inverse-gamma"):
        c = im_circuit(p, model)
        if model == "gamma":  # T-model values of the Gamma form: L_m = L_s, L_r = L_s + L_l
            L_m0, L_r0, R_r0 = c["L_M"], c["L_M"] + c["L_l"], c["R_R"]
        else:  # L_m = L_r = L_M, L_s = L_sgm + L_M
            L_m0, L_r0, R_r0 = c["L_M"], c["L_M"], c["R_R"]
        L_m, L_r, R_r = moved_inductances.py_func(L_s, p.L_s, L_m0, L_r0, R_r0, 1.0)
        if model == "gamma":
            assert L_m == pytest.approx(L_s, rel=1e-12)
        else:
            assert L_r == pytest.approx(L_m, rel=1e-12)
        q = coefficients.py_func(p.R_s, L_s, R_r, L_r, L_m, p.n_p, p.J, p.B)
        for j in (0, 4, 5):
            assert q[j] == pytest.approx(ref[j], rel=1e-12), (model, j)


@pytest.mark.parametrize("track_r_r", [False, True])
def test_stf_pso_moving_l_s_runs_the_same_in_a_gamma_file(track_r_r):
    """stf-pso with a trust region wide enough that L_s moves (scale L_m^2 / L_r: the rounds take
    up L_s steps here) on the same record, once with the T-model file and once with its Gamma
    form: the same speeds and parameters to float rounding, the published flux in each file's own
    referral (the rotor flux behind the leakage, (L_m / L_r) psi_r, the same). With R_R tracked
    too (``track_r_r``): R_R is the same in every equivalent circuit and a main-flux step keeps
    it, so the swarm's R_R means the same before and after a take-up."""
    from fluxtrack.core.signals import SampleBatch
    from fluxtrack.sim_ecu.drive import run

    drive = run(load_scenario("im-stf-paper").shortened(2.4), seed=1)
    b = SampleBatch(t=drive.t, i_s_ab=drive.i_s_ab, u_s_ab=drive.u_s_ab, w_M_meas=drive.w_M_enc)
    p = load_machine("im-paper").params
    c = im_circuit(p, "gamma")
    g = dataclasses.replace(p, L_m=c["L_M"], L_r=c["L_M"] + c["L_l"], R_r=c["R_R"])
    res = {}
    for name, q in (("T", p), ("gamma", g)):
        tun = default_im_tuning(q, drive.T_s)
        wide = (q.R_s, q.L_m**2 / q.L_r, q.J, 0.0)  # R_r at its own scale (0: nominal)
        tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=16, iter_max=25, scale=wide,
                                                        track_r_r=track_r_r))
        est = est_base.create("stf-pso", q, drive.T_s, tun, realtime=False)
        try:
            res[name] = (est.run_batch(b), q)
        finally:
            est.close()
    (t, _), (e, _) = res["T"], res["gamma"]
    assert np.ptp(t.L_s) > 0.005 * p.L_s  # L_s moved
    if track_r_r:
        R_R = {n: eb.extra["R_r"] * np.array([_referral_ratio(q, v) for v in eb.L_s]) ** 2 for n, (eb, q) in res.items()}
        assert np.ptp(R_R["T"]) > 0.0  # R_R moved
        np.testing.assert_allclose(R_R["gamma"], R_R["T"], rtol=1e-9)
    np.testing.assert_allclose(e.R_s, t.R_s, rtol=1e-9)
    np.testing.assert_allclose(e.L_s, t.L_s, rtol=1e-9)
    np.testing.assert_allclose(e.w_M, t.w_M, rtol=0, atol=1e-8)
    k = {}
    for name, (eb, q) in res.items():
        mv = np.array([moved_inductances.py_func(float(v), q.L_s, q.L_m, q.L_r, q.R_r, 1.0) for v in eb.L_s])
        k[name] = mv[:, 0] / mv[:, 1]  # L_m / L_r in use
    ok = np.hypot(*t.psi_r_ab.T) > 0.05
    np.testing.assert_allclose((k["gamma"][:, None] * e.psi_r_ab)[ok], (k["T"][:, None] * t.psi_r_ab)[ok],
                               rtol=1e-7, atol=1e-9)


def _referral_ratio(q, L_s: float) -> float:
    """L_m / L_r of the file q with its L_s moved to L_s (a main-flux step)."""
    L_m, L_r, _ = moved_inductances.py_func(float(L_s), q.L_s, q.L_m, q.L_r, q.R_r, 1.0)
    return L_m / L_r


def _moved_T(p, L_s, _):
    L_m, L_r, R_r = moved_inductances.py_func(L_s, p.L_s, p.L_m, p.L_r, p.R_r, 1.0)
    return R_r, L_r, L_m


def _rms(r) -> dict[str, float]:
    err = r.est.w_M - r.truth["w_M"]
    seg = {k: math.sqrt(np.mean(err[(r.t >= a) & (r.t < b)] ** 2)) for k, (a, b) in r.segments.items()}
    seg["all"] = math.sqrt(np.mean(err**2))
    return seg


def test_stf_pso_on_the_encoder_stays_on_a_realistic_start_and_beats_the_untracked_stf():
    """im-real-start (wrong file, saturation, sensors, dead time; a DC magnetisation first),
    sensorless loop, stf-pso's rounds on the encoder (sync, deterministic): with L_s as the main
    flux the estimate follows the plant, below the untracked STF's error over the run and in
    every segment (measured: 0.61 against 1.72 rad/s RMS; 0.30 / 0.77 / 0.68 against 0.48 / 2.30
    / 2.29 per segment; with R_R tracked too, the default since, 0.55). The paper's reading
    without R_R on the same run: the speed estimate runs off (measured: ~2e5 rad/s RMS over the
    run), run here as the contrast."""
    sc = load_scenario("im-real-start")
    ep = sc.estimator_params
    runs = {}
    for name in ("stf", "stf-pso"):
        est = est_base.create(name, ep, sc.T_s, default_im_tuning(ep, sc.T_s), realtime=False)
        try:
            runs[name] = _rms(run_closed_loop(sc, name, "sensorless", estimator=est))
        finally:
            est.close()
    pso, stf = runs["stf-pso"], runs["stf"]
    assert pso["all"] < 0.5 * stf["all"], (pso, stf)
    for k in stf:
        assert pso[k] < stf[k], (k, pso, stf)
    tun = default_im_tuning(ep, sc.T_s)
    tun = with_changes(tun, pso=dataclasses.replace(tun.pso, l_s_moves="leakage", track_r_r=False))
    est = est_base.create("stf-pso", ep, sc.T_s, tun, realtime=False)
    try:
        r = run_closed_loop(sc, "stf-pso", "sensorless", estimator=est)
    finally:
        est.close()
    assert _rms(r)["all"] > 10.0 * stf["all"]
