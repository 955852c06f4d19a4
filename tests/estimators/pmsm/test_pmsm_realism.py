"""PMSM EKF on a realistic scenario (issue 11 item 5): with the parameter file's psi_f 8 % low
and R_s 15 % high, sensorless in the loop, the published speed is the rate of the published
angle (the magnet-flux state takes the back-EMF error, not the speed), and the angle error is
at most half the plain EKF's (no magnet-flux state) with the same wrong file."""

from __future__ import annotations

import numpy as np
import pytest

from fluxtrack.estimators import base as est_base
from fluxtrack.sim_ecu.scenario import load_scenario
from fluxtrack.tools.closed_loop import run_closed_loop

PLAIN = {"q_psi": 0.0, "P0_psi": 0.0}


@pytest.fixture(scope="module")
def runs():
    sc = load_scenario("pmsm-real-thermal").shortened(4.0)  # unloaded, rated load on, R_s warming
    out = {}
    for label, tun in (("default", None), ("plain", PLAIN)):
        est = est_base.create("pmsm-ekf", sc.estimator_params, sc.T_s, tun, realtime=False)
        out[label] = run_closed_loop(sc, "pmsm-ekf", "sensorless", encoder=False, estimator=est)
    return sc, out


def _angle_err(r):
    return np.angle(np.exp(1j * (r.est.theta_e - r.truth["theta_e"])))


def test_published_speed_is_the_rate_of_the_published_angle(runs):
    sc, out = runs
    n = int(round(0.02 / sc.T_s))
    for label, r in out.items():
        th = np.unwrap(r.est.theta_e)
        rate = (th[n:] - th[:-n]) / (n * sc.T_s) / sc.params.n_p  # mechanical rad/s, 20 ms mean
        m = (r.t[n:] >= 2.5) & (r.t[n:] < 4.0)  # rated load, steady
        w_pub = np.convolve(r.est.w_M, np.ones(n) / n, "valid")[1:]  # same 20 ms windows
        rel = np.mean(w_pub[m] - rate[m]) / np.mean(rate[m])
        if label == "default":
            assert abs(rel) < 0.005, rel
        else:  # the plain EKF reads high by about psi_f_true / psi_f_file - 1 (shown: it can fail)
            assert rel > 0.02, rel
    # the default's magnet flux converges near the plant's at speed
    r = out["default"]
    m = r.t >= 2.5
    assert np.hypot(*r.est.psi_r_ab[m].T).mean() == pytest.approx(sc.params.psi_f, rel=0.03)


def test_angle_error_at_most_half_the_plain_ekf(runs):
    _, out = runs
    m = out["default"].t >= 0.8
    rms = {k: float(np.sqrt(np.mean(_angle_err(r)[m] ** 2))) for k, r in out.items()}
    assert rms["default"] <= 0.5 * rms["plain"], rms


def test_flux_state_stays_out_of_a_sensorless_start_at_1khz():
    """The HIL tier's PMSM drive offline (pmsm-load-step cut to 0.3 s at T_s = 1 ms, sensorless,
    CAN path modelled): the 0 -> 100 rad/s ramp must not leak into dpsi_f and from there into the
    speed (with P0_psi = (10 % psi_f)^2 the error after the ramp reached 3.95 rad/s)."""
    import argparse

    from fluxtrack.tools import demo

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    plan = demo._plan(parser.parse_args(["--scenario", "pmsm-load-step", "--duration", "0.3", "--T-s", "0.001",
                                         "--algorithm", "pmsm-ekf", "--clock", "lockstep", "--out", "unused"]))
    r = demo.can_path_run(plan.scenario, "pmsm-ekf")
    late = r.t >= 0.1
    err = np.asarray(r.est.w_M)[late] - r.truth["w_M"][late]
    assert np.all(np.isfinite(err)) and np.max(np.abs(err)) <= 2.0, np.max(np.abs(err))
