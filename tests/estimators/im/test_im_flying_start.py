"""The IM filters' flying start: after a reset at speed the filter starts from the steady state
of the next samples (the current vector's turn, the voltage equation) instead of converging from
a standstill state -- valid again after ~t_init + t_valid, not ~0.2 s (im-load-step at 50 rad/s,
the sim_ecu plant with its own model, sensorless)."""

from __future__ import annotations

import numpy as np
import pytest

from fluxtrack.core.signals import EstimatorState, Sample, SampleBatch
from fluxtrack.estimators.im.filters import ImEkf, ImStf
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario


@pytest.fixture(scope="module")
def loaded():
    """im-load-step, 4 s: 50 rad/s (mechanical) with its load step."""
    return run(load_scenario("im-load-step"), seed=3)


def _after_reset(est, tr, k0: int, n: int = 4000) -> tuple[float | None, float | None]:
    """Run to sample k0, reset, run on: (seconds from the reset to VALID, |w_M error| there)."""
    for k in range(k0):
        est.step(Sample(tr.t[k], k, tuple(tr.i_s_ab[k]), tuple(tr.u_s_ab[k])))
    est.reset()
    for k in range(k0 + 1, min(k0 + n, len(tr.t))):
        e = est.step(Sample(tr.t[k], k, tuple(tr.i_s_ab[k]), tuple(tr.u_s_ab[k])))
        if e.state is EstimatorState.VALID:
            return (k - k0) * tr.T_s, abs(e.w_M - tr.w_M[k])
    return None, None


@pytest.mark.parametrize("cls", [ImStf, ImEkf])
def test_a_reset_at_speed_is_valid_again_after_the_health_windows_not_a_fresh_convergence(loaded, cls):
    pr, T_s = loaded.scenario.estimator_params, loaded.T_s
    tun = default_im_tuning(pr, T_s)
    floor = tun.t_init + tun.t_valid
    for k0 in (6000, 14000, 25000, 35000):  # before and after the load step, at 50 rad/s
        t_fly, err_fly = _after_reset(cls(pr, T_s, tun), loaded, k0)
        t_cold, _ = _after_reset(cls(pr, T_s, with_changes(tun, fly_window=0.0)), loaded, k0)
        assert t_fly is not None and t_fly <= floor + tun.fly_window + 0.005, (k0, t_fly)
        assert err_fly < 0.02 * pr.nominal().w_M_n, (k0, err_fly)  # valid, and right
        assert t_cold is not None and t_cold > 2.5 * t_fly, (k0, t_cold, t_fly)


def test_no_flying_start_from_a_standstill_start(loaded):
    """A filter started with the machine (magnetising, then accelerating: windows that can look
    steady and are not) and one reset at standstill are the filter without a flying start,
    sample for sample."""
    pr, T_s = loaded.scenario.estimator_params, loaded.T_s
    tun = default_im_tuning(pr, T_s)
    b = SampleBatch(t=loaded.t[:3000], i_s_ab=loaded.i_s_ab[:3000], u_s_ab=loaded.u_s_ab[:3000])
    a, off = ImStf(pr, T_s, tun), ImStf(pr, T_s, with_changes(tun, fly_window=0.0))
    np.testing.assert_array_equal(a.run_batch(b).w_m, off.run_batch(b).w_m)
    for est in (a, off):
        est.reset()  # at sample 0 of the batch below: standstill again
    np.testing.assert_array_equal(a.run_batch(b).w_m, off.run_batch(b).w_m)
    assert a.flying_starts == 0


def test_step_and_run_batch_agree_across_a_flying_start_and_a_coast_restarts_its_window(loaded):
    pr, T_s = loaded.scenario.estimator_params, loaded.T_s
    k0, n = 10000, 2000
    sl = slice(k0, k0 + n)
    b = SampleBatch(t=loaded.t[sl], i_s_ab=loaded.i_s_ab[sl], u_s_ab=loaded.u_s_ab[sl])
    one, many = ImStf(pr, T_s), ImStf(pr, T_s)
    one.reset()  # at speed: a flying start after the next window
    many.reset()
    w_one = [one.step(Sample(b.t[j], j, tuple(b.i_s_ab[j]), tuple(b.u_s_ab[j]))).w_m for j in range(n)]
    w_many = many.run_batch(b).w_m
    assert one.flying_starts == many.flying_starts == 1
    np.testing.assert_array_equal(np.array(w_one), w_many)
    # a coast inside the window: the samples around it are not consecutive, the window starts again
    est = ImStf(pr, T_s)
    est.reset()
    m = est._fly_buf.shape[0]
    for j in range(m - 2):
        est.step(Sample(b.t[j], j, tuple(b.i_s_ab[j]), tuple(b.u_s_ab[j])))
    est.coast(3, tuple(b.u_s_ab[m - 3]))
    for j in range(m + 1, 2 * m):
        est.step(Sample(b.t[j], j, tuple(b.i_s_ab[j]), tuple(b.u_s_ab[j])))
    assert est.flying_starts == 0  # m - 1 consecutive samples since the coast: not yet
    j = 2 * m
    est.step(Sample(b.t[j], j, tuple(b.i_s_ab[j]), tuple(b.u_s_ab[j])))
    assert est.flying_starts == 1
