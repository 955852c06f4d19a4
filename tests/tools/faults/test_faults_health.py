"""Estimator health: the chi-square band, covariance checks, the fallback policy, and detection
of wrong machine parameters in the closed loop (plant truth, estimator fed a wrong TOML)."""

from __future__ import annotations

import numpy as np
import pytest

from fluxtrack.core.signals import Estimate, EstimatorState
from fluxtrack.tools.faults import health_faults as H
from fluxtrack.runtime.health import (FALLBACK, NONE, RESET, Health, HealthMonitor, HealthConfig,
                                      check_covariance, nis_band)
from fluxtrack.core.errors import ConfigError

T_S = 1e-4


def _est(nis: float, state=EstimatorState.VALID, w_M: float = 50.0) -> Estimate:
    return Estimate(t=0.0, seq=0, w_M=w_M, w_m=2 * w_M, theta_e=0.0, psi_r_ab=(0.8, 0.0), tau_L=0.0, R_s=1.0,
                    L_s=0.1, J=0.1, lam=1.0, nis=nis, state=state)


def _feed(mon, nis_values, state=EstimatorState.VALID, w_meas=None):
    acts = []
    for k, v in enumerate(nis_values):
        a = mon.observe(_est(float(v), state), w_meas)
        if a != NONE:
            acts.append((k, a))
    return acts


def _until_action(mon, make, limit=100_000, state=EstimatorState.VALID):
    """Feed estimates with NIS from make() until the monitor asks for an action: (samples, action)."""
    for k in range(limit):
        a = mon.observe(_est(float(make()), state))
        if a != NONE:
            return k + 1, a
    return None, NONE


def test_nis_band_is_the_chi_square_band_of_the_mean():
    lo, hi = nis_band(200, 1e-3)
    rng = np.random.default_rng(0)
    means = rng.chisquare(2, size=(20000, 200)).mean(axis=1)
    assert 0.0003 < np.mean(means > hi) < 0.003 and 0.0003 < np.mean(means < lo) < 0.003
    assert lo < 2.0 < hi


def test_chi_square_nis_raises_no_alarm():
    mon = HealthMonitor(HealthConfig(), T_S, "stf", 150.0)
    acts = _feed(mon, np.random.default_rng(1).chisquare(2, 50_000))
    assert acts == [] and mon.state == Health.OK and mon.alarms == 0


def test_fallback_policy_transitions():
    s = HealthConfig()
    mon = HealthMonitor(s, T_S, "stf-pso", 150.0)
    rng = np.random.default_rng(2)
    good = lambda: rng.chisquare(2)  # noqa: E731
    bad = lambda: 3.0 * rng.chisquare(2)  # noqa: E731  NIS 3x: the model does not fit
    _feed(mon, [good() for _ in range(2000)])
    k, a = _until_action(mon, bad)
    assert a == RESET and mon.state == Health.DEGRADED
    # a full window of bad NIS plus t_detect of failing checks (+ one check period of phase)
    assert k <= s.window + int(round(s.t_detect / T_S)) + s.check_every
    assert mon.publish_state(EstimatorState.VALID) == EstimatorState.DEGRADED
    assert mon.publish_state(EstimatorState.FAULT) == EstimatorState.FAULT
    assert mon.reason.startswith("mean NIS")
    k, a = _until_action(mon, bad)
    assert a == FALLBACK and mon.state == Health.FALLBACK and mon.fallback_algorithm == "stf"
    mon.switched("stf", None)
    k, a = _until_action(mon, bad)
    assert a == RESET and mon.state == Health.FAULT
    assert mon.publish_state(EstimatorState.VALID) == EstimatorState.FAULT
    # in FAULT the service keeps retrying (a reset every t_fault_retry), never gives up
    acts = _feed(mon, [bad() for _ in range(int(2.2 * s.t_fault_retry / T_S))])
    assert [a for _, a in acts] == [RESET, RESET]
    # good data again: back to OK after t_clear
    _feed(mon, [good() for _ in range(int(2 * s.t_clear / T_S) + s.window)])
    assert mon.state == Health.OK and mon.recoveries == 1
    assert mon.publish_state(EstimatorState.VALID) == EstimatorState.VALID
    st = mon.status()
    assert st["health"] == "ok" and st["resets"] == 4 and st["fallbacks"] == 1 and st["faults"] == 1


def _reset_by_inconsistency(algorithm: str, w_M_n: float, seed: int):
    """A monitor fed 4x the expected NIS until it acts: the first action is a reset (DEGRADED)."""
    s = HealthConfig()
    mon = HealthMonitor(s, T_S, algorithm, w_M_n)
    rng = np.random.default_rng(seed)
    _, a = _until_action(mon, lambda: 4.0 * rng.chisquare(2))
    assert a == RESET and mon.state == Health.DEGRADED
    return s, mon, rng


def test_degraded_clears_when_the_reset_helped():
    s, mon, rng = _reset_by_inconsistency("stf", 150.0, 5)
    _feed(mon, [1.0] * 300, state=EstimatorState.CONVERGING)  # the reset filter converges
    acts = _feed(mon, rng.chisquare(2, int(1.5 * s.t_clear / T_S) + s.window))
    assert acts == [] and mon.state == Health.OK


def test_not_converging_after_reset_escalates():
    s, mon, rng = _reset_by_inconsistency("pmsm-ekf", 314.0, 3)
    k, a = _until_action(mon, lambda: 1.0, state=EstimatorState.CONVERGING)
    assert a == RESET and mon.state == Health.FAULT  # pmsm-ekf has no fallback
    assert "not converged" in mon.reason
    assert s.t_retry <= k * T_S <= s.t_retry + s.t_detect + 2 * s.check_every * T_S


def test_encoder_speed_mismatch_is_an_alarm():
    mon = HealthMonitor(HealthConfig(), T_S, "stf", 150.0)
    rng = np.random.default_rng(4)
    assert _feed(mon, rng.chisquare(2, 3000), w_meas=50.0 + 0.5 * 7.5) == []
    acts = _feed(mon, rng.chisquare(2, 3000), w_meas=50.0 + 2 * 7.5)
    assert acts and acts[0][1] == RESET and "encoder" in mon.reason


def test_covariance_checks():
    P = np.diag([1.0, 2.0, 3.0, 4.0, 0.0])  # a frozen state (zero variance) is left out
    assert check_covariance(P) is None
    A = P.copy()
    A[0, 1] = 1e-3
    assert "asymmetric" in check_covariance(A)
    B = np.diag([1.0, -1e-9, 1.0])
    assert "positive definite" in check_covariance(B)
    C = np.diag([1.0, 1e-13, 1.0])
    assert "ill-conditioned" in check_covariance(C)
    assert "not finite" in check_covariance(np.diag([1.0, np.nan]))


def test_settings_validation_one_line():
    with pytest.raises(ConfigError, match="window"):
        HealthConfig(window=120, check_every=50).validate()
    with pytest.raises(ConfigError, match="t_detect"):
        HealthConfig(t_detect=0.0).validate()


def _case(name, scenario, algorithm, variant, change, duration):
    return H.run_case(H.HealthCase(name, scenario, algorithm, variant, change, duration))


@pytest.mark.parametrize("variant", ["sensored", "sensorless"])
def test_pmsm_correct_parameters_no_alarm(variant):
    r = _case("ok", "pmsm-load-step", "pmsm-ekf", variant, {}, None)
    assert r.alarms == 0 and r.final == "OK" and r.valid > 0.95 and r.wrong_valid == 0


@pytest.mark.parametrize("change", [{"psi_f": 1.3}, {"psi_f": 0.7}, {"n_p": 3}])
def test_pmsm_wrong_parameters_detected_within_200ms(change):
    r = _case("wrong", "pmsm-load-step", "pmsm-ekf", "sensorless", change, 0.5)
    if "psi_f" in change:
        assert r.wrong_valid == 0  # nothing wrong is published as valid
    if "psi_f" in change and r.t_wrong is None:
        # the magnet-flux state absorbs a wrong psi_f (x1.3: within its range from the start):
        # the estimate never goes wrong, so there is nothing to detect
        assert r.alarms == 0
        return
    assert r.t_wrong is not None  # the estimate really is wrong (truth from the plant)
    assert r.t_alarm is not None and r.t_alarm < 0.2
    if "psi_f" in change:
        # below the speed where psi_f is observable the start goes wrong and is flagged; at
        # speed the magnet-flux state finds the true psi_f and the health may recover
        assert r.final in ("OK", "DEGRADED", "FALLBACK", "FAULT")
    else:
        assert r.final in ("DEGRADED", "FALLBACK", "FAULT")


def test_im_correct_parameters_no_alarm():
    r = _case("ok", "im-load-step", "stf", "sensorless", {}, 2.0)
    assert r.alarms == 0 and r.final == "OK" and r.wrong_valid == 0


def test_im_wrong_pole_pairs_detected():
    r = _case("wrong", "im-load-step", "stf", "sensored", {"n_p": 3}, 1.0)
    assert r.t_wrong is not None and r.t_alarm is not None
    assert r.t_alarm - r.t_wrong < 0.3
    assert r.final in ("DEGRADED", "FALLBACK", "FAULT")


def test_im_wrong_inertia_is_absorbed_and_raises_no_alarm():
    """J x3 in the filter: the 6-state filter's load-torque state absorbs the inertia error
    ((J_true - J_model) dw/dt appears as load), so the speed estimate stays right (measured:
    also for J x0.03 .. x30) and there is nothing to detect. Asserted as such, not branched on:
    the estimate going wrong, or any alarm on a right estimate, fails."""
    r = _case("wrong", "im-stf-paper", "stf", "sensored", {"J": 3.0}, 0.6)
    assert r.t_wrong is None  # the estimate stays within the health speed tolerance throughout
    assert r.alarms == 0 and r.final == "OK" and r.wrong_valid == 0
    right = _case("ok", "im-stf-paper", "stf", "sensored", {}, 0.6)
    assert abs(r.valid - right.valid) < 0.05  # VALID as long as with the right J


def test_fallback_switches_algorithm_in_the_loop():
    r = _case("wrong", "pmsm-load-step", "pmsm-ekf-mech", "sensorless", {"psi_f": 0.5}, 0.5)
    assert any("fallback to pmsm-ekf" in e for e in r.events)
    assert r.t_fallback is not None and r.t_alarm < r.t_fallback < 0.3


def test_the_measurement_ending_a_bridged_gap_is_not_judged():
    """chi-square(2) NIS, and every 20th sample the measurement that ends a coast, with the NIS the
    service measured there (mean 19; 2.2 on the next four, 1.2 elsewhere): judged, the window
    mean leaves the band and the healthy filter is reset; left out (`skip`), no alarm, and the
    time still runs (the policy's timers count every sample)."""
    rng = np.random.default_rng(5)
    nis = rng.chisquare(2, 40_000)
    after_gap = np.arange(len(nis)) % 20 == 0
    nis[after_gap] = 19.0
    judged = HealthMonitor(HealthConfig(), T_S, "stf", 150.0)
    assert _feed(judged, nis) and judged.alarms >= 1 and judged.reason.startswith("mean NIS")
    mon = HealthMonitor(HealthConfig(), T_S, "stf", 150.0)
    for v, gap_end in zip(nis, after_gap):
        if gap_end:
            mon.skip()
        else:
            assert mon.observe(_est(float(v))) == NONE
    assert mon.alarms == 0 and mon.state == Health.OK and mon.skipped_after_gap == after_gap.sum()
    assert mon.k == len(nis) - (len(nis) - after_gap.sum()) % mon.every  # every sample counted in time
    assert 1.5 < mon.nis_mean < 2.5
