"""Sample rate (issue 11): the IM filters hold at the rates a shared classic-CAN bus allows.

At T_s = 1 ms (w_e T_s ~ 0.33 rad at rated speed) the IM filters' sensorless speed RMS is at most
1.5x their own at 100 us on the same scenario; the IM's former Heun discretisation does not hold
there (shown, so that the check can fail). The PMSM EKF (exact discretisation since the start)
misses this ratio since its magnet-flux state: 0.60 -> 1.30 rad/s on pmsm-load-step at 157 rad/s
(without the state 1.33 -> 1.79, i.e. worse at both rates); README, issue 11."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fluxtrack.estimators import base as est_base
from fluxtrack.estimators.im.tuning import default_im_tuning
from fluxtrack.sim_ecu.scenario import Profile, load_scenario
from fluxtrack.tools.closed_loop import run_closed_loop


def _scenario(name: str, T_s: float):
    base = load_scenario(name)
    if base.params.type == "induction":
        # rated speed 150 rad/s: w_e T_s = 0.3 at 1 ms; the load step at 1.5 s is past the end
        return replace(base, T_s=T_s, speed=Profile(0.0, ramps=((0.0, 0.5, 150.0),))).shortened(1.5), 0.8
    # half rated speed 157 rad/s: w_e T_s = 0.31 at 1 ms; with the 2 N m load step at 0.5 s
    return replace(base, T_s=T_s, speed=Profile(0.0, ramps=((0.0, 0.2, 157.0),))).shortened(0.8), 0.3


def _speed_rms(name: str, algorithm: str, T_s: float, discretisation: str | None = None) -> float:
    sc, t0 = _scenario(name, T_s)
    est = None
    if discretisation is not None:
        p = sc.estimator_params
        est = est_base.create(algorithm, p, T_s, default_im_tuning(p, T_s, discretisation=discretisation),
                              realtime=False)
    r = run_closed_loop(sc, algorithm, "sensorless", encoder=False, estimator=est)
    m = r.t >= t0
    assert np.all(np.isfinite(r.est.w_M[m]))
    return float(np.sqrt(np.mean((r.est.w_M[m] - r.truth["w_M"][m]) ** 2)))


@pytest.mark.parametrize("name, algorithm", [("im-load-step", "ekf"), ("im-load-step", "stf")])
def test_speed_rms_at_1_ms_within_1_5x_of_100_us(name, algorithm):
    fast = _speed_rms(name, algorithm, 1e-4)
    slow = _speed_rms(name, algorithm, 1e-3)
    assert slow <= 1.5 * fast, (fast, slow)
    # and it really is an estimate at both rates (not a loop that lost the machine)
    assert fast < 0.02 * (150.0 if name.startswith("im") else 157.0)


def test_heun_would_not_hold_at_1_ms():
    fast = _speed_rms("im-load-step", "ekf", 1e-4, "heun")
    slow = _speed_rms("im-load-step", "ekf", 1e-3, "heun")
    assert slow > 3.0 * fast
