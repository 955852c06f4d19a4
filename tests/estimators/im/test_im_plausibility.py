"""The IM filters' physical range: a state beyond plaus_frac x the rated speed or torque is never
VALID (measured before: a filter whose flux had collapsed after a parameter step at zero speed
ran its speed to -2 pi / T_s electrical and stayed VALID, the NIS in band). Data from the sim_ecu
plant (im-load-step at 50 rad/s mechanical), not from the estimator's own model."""

from __future__ import annotations

import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.signals import EstimatorState, Sample
from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.im.filters import ImStf
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario


@pytest.fixture(scope="module")
def traj():
    return run(load_scenario("im-load-step").shortened(1.2), seed=3)


def _states_after_kick(traj, w_lim_on: bool, kick_w: float) -> list[EstimatorState]:
    pr, T_s = traj.scenario.estimator_params, traj.T_s
    est = ImStf(pr, T_s, default_im_tuning(pr, T_s), realtime=False)
    if not w_lim_on:
        est.cfg[K.CF_W_LIM] = 0.0  # the filter as it was: no range check
    k0 = int(0.8 / T_s)
    for k in range(k0):
        e = est.step(Sample(traj.t[k], k, tuple(traj.i_s_ab[k]), tuple(traj.u_s_ab[k])))
    assert e.state is EstimatorState.VALID
    est.st[K.ST_X + 4] = kick_w  # the speed state thrown far off (electrical rad/s)
    out = []
    for k in range(k0, k0 + 30):
        out.append(est.step(Sample(traj.t[k], k, tuple(traj.i_s_ab[k]), tuple(traj.u_s_ab[k]))).state)
    return out


def test_a_speed_state_beyond_the_machines_range_is_never_valid(traj):
    pr = traj.scenario.estimator_params
    w_m_n = pr.nominal().w_M_n * pr.n_p
    kick = 5.0 * w_m_n  # beyond the 4x range
    with_check = _states_after_kick(traj, True, kick)
    without = _states_after_kick(traj, False, kick)
    # without the check the averaged NIS needs tens of samples to leave its band: VALID meanwhile
    assert without[0] is EstimatorState.VALID
    assert with_check[0] is EstimatorState.DEGRADED
    # and it does not come back VALID before t_valid in band has passed again
    assert EstimatorState.VALID not in with_check


def test_inside_the_range_the_check_changes_nothing(traj):
    pr = traj.scenario.estimator_params
    kick = 2.0 * pr.nominal().w_M_n * pr.n_p  # far off, but a speed the machine can run at
    assert _states_after_kick(traj, True, kick) == _states_after_kick(traj, False, kick)


def test_the_range_is_derived_from_the_rating_and_below_aliasing(traj):
    pr, T_s = traj.scenario.estimator_params, traj.T_s
    est = ImStf(pr, T_s, default_im_tuning(pr, T_s), realtime=False)
    r = pr.nominal()
    assert est.cfg[K.CF_W_LIM] == pytest.approx(min(4.0 * r.w_M_n * pr.n_p, 0.5 * 3.141592653589793 / T_s))
    with pytest.raises(ConfigError, match="tuning.plaus_frac"):
        with_changes(default_im_tuning(pr, T_s), plaus_frac=0.0)
