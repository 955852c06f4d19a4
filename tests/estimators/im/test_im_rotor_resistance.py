"""stf-pso's optional fourth tracked parameter, the rotor resistance R_R = R_r (L_m / L_r)^2
(``pso.PsoTuning.track_r_r``, off by default: README "R_R tracked"). Data from the sim_ecu plant,
never from the estimator's own model; that a T and a Gamma file track R_R alike is in
test_im_main_flux.py."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fluxtrack.estimators import base as est_base
from fluxtrack.estimators.im.model import P_LM, P_LR, P_RR
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.scenario import load_scenario
from fluxtrack.tools.closed_loop import run_closed_loop


def _tuning(p, T_s, **kw):
    tun = default_im_tuning(p, T_s)
    return with_changes(tun, pso=dataclasses.replace(tun.pso, **kw))


def test_r_r_from_a_file_20_percent_low_to_the_plant_and_a_better_estimate():
    """im-real-start (the file's R_r x0.8, saturation, sensors, dead time), sensorless loop, the
    rounds on the encoder: with R_R tracked the rotor resistance in use ends within 3 % of the
    plant's and the speed RMS over the run is below the default's (measured: R_r 0.996x, 0.448
    against 0.607 rad/s)."""
    sc = load_scenario("im-real-start")
    ep = sc.estimator_params
    assert ep.R_r / sc.params.R_r < 0.85  # the file is wrong to begin with
    rms, r_end, R_R_end = {}, {}, {}
    for on in (True, False):
        est = est_base.create("stf-pso", ep, sc.T_s, _tuning(ep, sc.T_s, track_r_r=on), realtime=False)
        try:
            r = run_closed_loop(sc, "stf-pso", "sensorless", estimator=est)
            rms[on] = math.sqrt(float(np.mean((r.est.w_M - r.truth["w_M"]) ** 2)))
            r_end[on] = est.p[P_RR] / sc.params.R_r  # the R_r in use
            R_R_end[on] = est.p[P_RR] * (est.p[P_LM] / est.p[P_LR]) ** 2
            assert (est.tracker_status["held_R_r"] < est.tracker_status["rounds"]) == on
        finally:
            est.close()
    assert abs(r_end[True] - 1.0) < 0.03, r_end
    # not tracked: the file's R_R (R_r itself moves with a main-flux L_s step, R_R does not)
    assert R_R_end[False] == pytest.approx(ep.R_r * (ep.L_m / ep.L_r) ** 2, rel=1e-9)
    assert rms[True] < rms[False], rms
