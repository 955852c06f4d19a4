"""The IM filters' torque-balance check (kernels step 6, tuning.conflict_frac): a speed state the
update holds against the filter's own mechanics is DEGRADED, never VALID.

Measured before the check: sensorless at 4 % of rated speed with the drive's R_s 25 % high
(im-real-low-speed), the estimate ran to ~22 rad/s over a machine near standstill within
0.1 s of start-up and stayed there, VALID, with tau_L at -3.8 tau_n: the currents were
tracked (NIS in band) while the model's torque said the speed should move at ~1.4 tau_n and
the update held it. Data from the sim_ecu plant in the closed loop, not from the filter's model.
"""

from __future__ import annotations

import numpy as np
import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.signals import EstimatorState
from fluxtrack.estimators import base as est_base
from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.tools.closed_loop import load, run_closed_loop

VALID, DEGRADED = int(EstimatorState.VALID), int(EstimatorState.DEGRADED)


def _run(name: str, algorithm: str, conflict_frac: float | None, duration: float, encoder: bool = False):
    sc = load(name)
    p = sc.estimator_params
    t = default_im_tuning(p, sc.T_s)
    if conflict_frac is not None:
        t = with_changes(t, conflict_frac=conflict_frac)
    est = est_base.create(algorithm, p, sc.T_s, t, realtime=False)
    try:
        r = run_closed_loop(sc, algorithm, "sensorless", encoder=encoder, estimator=est, duration=duration)
        return r, est.torque_conflicts
    finally:
        est.close()


@pytest.fixture(scope="module")
def trapped():
    """im-real-low-speed, 1.2 s: with and without the check (the same closed loop: the
    controller takes the estimate whatever its state, offline)."""
    return _run("im-real-low-speed", "ekf", None, 1.2), _run("im-real-low-speed", "ekf", 0.0, 1.2)


def test_a_speed_held_against_the_torque_balance_is_not_valid(trapped):
    (r, conflicts), (r0, conflicts0) = trapped
    after = r.t >= 0.45  # the trap forms at ~0.26 s; averaging (20 ms) and t_degraded (50 ms) follow
    err = np.abs(r.est.w_M - r.truth["w_M"])
    # the estimate is far off the plant's speed: a real failure, not a nuisance alarm
    assert np.all(err[after] > 10.0)
    # without the check it was published VALID all along; with it, never after the trap formed
    assert np.all(r0.est.state[after] == VALID) and conflicts0 == 0
    assert np.all(r.est.state[after] == DEGRADED)
    assert conflicts >= int(np.sum(after)) - 1
    # before the trap nothing changed: same loop, same estimates, VALID from the same sample
    before = r.t < 0.25
    assert np.array_equal(r.est.state[before], r0.est.state[before])
    assert np.array_equal(r.est.w_M[before], r0.est.w_M[before])
    assert np.any(r.est.state[before] == VALID)


@pytest.mark.parametrize("name,algorithm,duration,encoder", [
    ("im-load-step", "ekf", 2.0, False),              # start-up, rated load step at speed
    ("im-stf-paper", "stf", 2.6, False),              # R_s and J +20 % jump, then 2 -> 80 rad/s at the current limit
    ("im-low-speed-reversal", "stf-pso", 4.0, True),  # loaded reversal through zero, dead time, tracking on
])
def test_a_consistent_filter_is_not_touched(name, algorithm, duration, encoder):
    """Where the filter follows the plant, the check never fires: every state and estimate equal
    to the run without it (the J jump during a current-limited acceleration is the largest
    legitimate disagreement measured: 1.05 tau_n for 42 ms, the realised increment inside 1/2..2x)."""
    r, conflicts = _run(name, algorithm, None, duration, encoder)
    r0, _ = _run(name, algorithm, 0.0, duration, encoder)
    assert conflicts == 0
    assert np.array_equal(r.est.state, r0.est.state)
    assert np.array_equal(r.est.w_M, r0.est.w_M)
    assert np.mean(r.est.state == VALID) > 0.9
    err = np.abs(r.est.w_M - r.truth["w_M"])[r.est.state == VALID]
    assert np.median(err) < 1.0  # and it follows the plant: these are the runs to leave alone


def test_the_floor_is_derived_from_the_rating_and_off_without_a_load_state():
    sc = load("im-load-step")
    p, T_s = sc.estimator_params, sc.T_s
    r = p.nominal()
    est = est_base.create("ekf", p, T_s, realtime=False)
    try:
        assert est.cfg[K.CF_TQ_FLOOR] == pytest.approx(0.5 * r.tau_n * T_s * p.n_p / p.J)
    finally:
        est.close()
    five = est_base.create("ekf", p, T_s, default_im_tuning(p, T_s, tau_L_state=False), realtime=False)
    try:
        assert five.cfg[K.CF_TQ_FLOOR] == 0.0  # the load is process noise on the speed row there
    finally:
        five.close()
    with pytest.raises(ConfigError, match="tuning.conflict_frac"):
        with_changes(default_im_tuning(p, T_s), conflict_frac=-0.1)
