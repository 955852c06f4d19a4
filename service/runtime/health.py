"""Estimator health supervision, on the service loop (never inside the filter maths).

Checks, run every `check_every` samples (the per-sample cost is two additions):
- NIS: the mean of the last `window` NIS values against the chi-square band of the mean of
  `window` independent chi-square(2) values, chi2.ppf(a/2, 2N)/N .. chi2.ppf(1 - a/2, 2N)/N
  (a = nis_alpha). Above the band: the model no longer explains the currents (alarm). Below
  the band is reported (counter `nis_low`), not an alarm: it means a conservative tuning (R
  larger than the sensor noise), not divergence -- the shipped IM and PMSM tunings sit there.
- Covariance (of the active states: a state with zero variance, e.g. the PMSM's frozen dR_s, is
  left out): finite, symmetric (|P - P^T| <= sym_tol max|P|), smallest eigenvalue > 0,
  condition number <= cond_max.
- Speed plausibility, when samples carry an encoder speed: the mean |w_M - w_M_meas| over the
  window <= max(speed_tol_abs, speed_tol_frac w_M_n). This is the only check that sees a wrong
  pole-pair count: n_p does not enter the electrical model, the filter estimates w_m exactly and
  reports w_M = w_m / n_p wrong, with a perfectly white innovation.
- Convergence: after a reset, not VALID within t_retry counts as an alarm.

Left out of the windows (`skip()`, counter `skipped_after_gap`): the estimate of the measurement
that ends a gap the loop bridged (a coast over missing or shed samples), and those in
supervision's `recover_samples` hold after a long gap. The coast predicts with the voltage held;
the first measurement after it carries that hold's error, which the covariance models only
roughly, so its NIS is not chi-square(2) under the filter's own model (measured in `serve` at
5 kHz realtime under CPU contention: mean NIS 19 on the sample after a coast, 2.2 on the next
four, 1.2 elsewhere). Judged, every shed run added to the window mean; with a few per window
the healthy filter was reset, switched to its fallback and faulted, for data the loop never
gave it. Missing data is counted by supervision, not held against the estimator.

An alarm is a check failing for t_detect (consecutive checks). Policy (state machine):

    OK --alarm--> DEGRADED (action RESET: the loop resets the filter)
    DEGRADED --clear for t_clear, filter VALID--> OK
    DEGRADED --alarm again--> FALLBACK (action FALLBACK: the loop switches to fallback[algorithm])
                              or FAULT when there is no fallback for the algorithm
    FALLBACK --clear--> OK (on the fallback algorithm)       FALLBACK --alarm--> FAULT
    FAULT: every t_fault_retry, action RESET (the service never gives up); clear -> OK.

Published state: OK passes the estimator's own state; DEGRADED/FALLBACK make it at least
DEGRADED; FAULT makes it FAULT. So no estimate is published as VALID from the first alarm on.

    mon = HealthMonitor(HealthConfig(), T_s, "stf-pso", w_M_n, covariance=covariance_of(est))
    act = mon.observe(e, sample.w_M_meas)   # NONE / RESET / FALLBACK (then mon.switched(...));
                                            # mon.last_action: what the last action asked for
    state = mon.publish_state(e.state)      # only needed while mon.state (Health.OK is 0)
    mon.status()                            # {"health", "reason", "algorithm", counters...}

`fluxtrack serve` runs one monitor per drive (service/runtime/pipeline.py DrivePipe, `[supervision.health]` in
the config): observed on every estimate, classic and FD-batched; RESET resets the filter,
FALLBACK switches the algorithm through the drive's command path (source "health"); an
operator's reset or switch starts a fresh monitor.

`HealthGuard(est, params, T_s, algorithm, settings)` wraps an estimator with the monitor and
carries out the actions itself (step -> Estimate with the published state); the fault
experiments (service/tools/faults/health_faults.py) use it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping

import numpy as np
from numba import njit

from fluxtrack.core.signals import Estimate, EstimatorState, Sample
from fluxtrack.estimators.base import Estimator

NONE, RESET, FALLBACK = 0, 1, 2

DEFAULT_FALLBACK: Mapping[str, str] = {"stf-pso": "stf", "stf": "ekf", "pmsm-ekf-mech": "pmsm-ekf"}


class Health(enum.IntEnum):
    OK = 0
    DEGRADED = 1
    FALLBACK = 2
    FAULT = 3


_OK = Health.OK

@dataclass(frozen=True)
class HealthConfig:
    """Health checks and fallback policy. Times in s, rates as fractions.

    check_every: samples between checks; window: samples in the NIS / speed means (a multiple
    of check_every); cov_every: the covariance is checked every cov_every-th check; nis_alpha: two-sided tail probability of the chi-square band of the mean;
    sym_tol: relative asymmetry allowed in P; cond_max: largest condition number of P;
    speed_tol_frac / speed_tol_abs: encoder plausibility bound (fraction of w_M_n / rad/s);
    t_detect: a check must fail this long to raise an alarm; t_clear: alarm-free time (filter
    VALID) to return to OK; t_retry: after an action, an alarm or no VALID within this time
    escalates; t_fault_retry: period of the reset retries in FAULT; fallback: algorithm ->
    the algorithm to switch to."""

    check_every: int = 50
    window: int = 200
    cov_every: int = 4
    nis_alpha: float = 1e-3
    sym_tol: float = 1e-6
    cond_max: float = 1e12
    speed_tol_frac: float = 0.05
    speed_tol_abs: float = 2.0
    t_detect: float = 0.02
    t_clear: float = 0.2
    t_retry: float = 0.5
    t_fault_retry: float = 5.0
    fallback: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_FALLBACK))

    def validate(self, where: str = "health") -> None:
        """One-line ConfigError naming `where`.key for a value out of range."""
        from fluxtrack.core.errors import ConfigError

        if not (isinstance(self.check_every, int) and self.check_every >= 1):
            raise ConfigError(f"{where}.check_every must be an integer >= 1, got {self.check_every!r}")
        if not (isinstance(self.window, int) and self.window >= self.check_every and self.window % self.check_every == 0):
            raise ConfigError(f"{where}.window must be a multiple of check_every ({self.check_every}), got {self.window!r}")
        if not (isinstance(self.cov_every, int) and self.cov_every >= 1):
            raise ConfigError(f"{where}.cov_every must be an integer >= 1, got {self.cov_every!r}")
        if not (isinstance(self.nis_alpha, (int, float)) and 0.0 < self.nis_alpha < 1.0):
            raise ConfigError(f"{where}.nis_alpha must lie in (0, 1), got {self.nis_alpha!r}")
        for name in ("sym_tol", "cond_max", "speed_tol_frac", "speed_tol_abs", "t_detect", "t_clear", "t_retry", "t_fault_retry"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{where}.{name} must be a positive number, got {v!r}")


def nis_band(window: int, alpha: float = 1e-3, dof: int = 2) -> tuple[float, float]:
    """Two-sided band of the mean of `window` independent chi-square(dof) values."""
    # scipy.special, not scipy.stats: the same quantiles (chdtri(k, q) = chi2.ppf(1 - q, k)) at a
    # third of the import time, which every serve process pays at start-up
    from scipy.special import chdtri

    k = dof * window
    return float(chdtri(k, 1 - alpha / 2) / window), float(chdtri(k, alpha / 2) / window)


def covariance_of(est: Any) -> Callable[[], np.ndarray] | None:
    """A getter of the estimator's current covariance (IM filters: `.covariance`, PMSM: `.P`)."""
    if hasattr(type(est), "covariance"):
        return lambda: est.covariance
    if hasattr(type(est), "P") and isinstance(getattr(type(est), "P"), property):
        return lambda: est.P
    return None


@njit(cache=True)
def _cov_kernel(P: np.ndarray, sym_tol: float) -> tuple[int, float, float]:
    """(code, a, b) for check_covariance: 0 ok (a, b = smallest, largest eigenvalue), 1 not
    finite, 2 empty, 3 asymmetric (a = relative asymmetry). Compiled, no LAPACK: numpy's eigvalsh
    on a cold cache cost ~170 us every 200 samples in the service loop (~0.85 us per sample),
    this ~1-2 us. Cyclic Jacobi on the symmetric part of the active states (nonzero variance),
    to relative accuracy (converged when |a_pq| <= 1e-15 sqrt|a_pp a_qq|)."""
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            if not np.isfinite(P[i, j]):
                return 1, 0.0, 0.0
    idx = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        if P[i, i] != 0.0:
            idx[m] = i
            m += 1
    if m == 0:
        return 2, 0.0, 0.0
    A = np.empty((m, m))
    scale = 0.0
    asym = 0.0
    for a in range(m):
        for b in range(m):
            v = P[idx[a], idx[b]]
            w = P[idx[b], idx[a]]
            scale = max(scale, abs(v))
            asym = max(asym, abs(v - w))
            A[a, b] = 0.5 * (v + w)
    if asym > sym_tol * scale:
        return 3, asym / scale, 0.0
    for _sweep in range(60):
        done = True
        for p in range(m - 1):
            for q in range(p + 1, m):
                apq = A[p, q]
                if abs(apq) <= 1e-15 * math.sqrt(abs(A[p, p] * A[q, q])):
                    continue
                done = False
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s_ = t * c
                for k in range(m):
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s_ * akq
                    A[k, q] = s_ * akp + c * akq
                for k in range(m):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s_ * aqk
                    A[q, k] = s_ * apk + c * aqk
        if done:
            break
    lo = A[0, 0]
    hi = A[0, 0]
    for i in range(1, m):
        lo = min(lo, A[i, i])
        hi = max(hi, A[i, i])
    return 0, lo, hi


_kernel_loaded = False


def _load_kernel() -> None:
    """Compile / load the covariance kernel once per process, before the first sample needs it."""
    global _kernel_loaded
    if not _kernel_loaded:
        _cov_kernel(np.eye(2), 1e-6)
        _kernel_loaded = True


def check_covariance(P: np.ndarray, sym_tol: float = 1e-6, cond_max: float = 1e12) -> str | None:
    """None when P is healthy, else a one-line reason. States with zero variance are left out."""
    code, a, b = _cov_kernel(np.asarray(P, dtype=np.float64), float(sym_tol))
    if code == 1:
        return "covariance not finite"
    if code == 2:
        return "covariance empty"
    if code == 3:
        return f"covariance asymmetric ({a:.1e} relative)"
    if not a > 0.0:
        return f"covariance not positive definite (smallest eigenvalue {a:.2e})"
    cond = b / a
    if cond > cond_max:
        return f"covariance ill-conditioned (condition number {cond:.1e} > {cond_max:.0e})"
    return None


class HealthMonitor:
    """Health checks and the fallback policy of one estimator (see the module docstring)."""

    COUNTERS = ("checks", "alarms", "resets", "fallbacks", "faults", "nis_high", "nis_low", "cov_bad",
                "speed_mismatch", "not_converged", "recoveries", "skipped_after_gap")

    def __init__(self, settings: HealthConfig, T_s: float, algorithm: str, w_M_n: float,
                 covariance: Callable[[], np.ndarray] | None = None) -> None:
        settings.validate()
        _load_kernel()
        self.settings = s = settings
        self.T_s = float(T_s)
        self.algorithm = algorithm
        self.covariance = covariance
        self.nis_lo, self.nis_hi = nis_band(s.window, s.nis_alpha)
        self.speed_tol = max(s.speed_tol_abs, s.speed_tol_frac * w_M_n)
        self.every = s.check_every
        self._blocks = s.window // s.check_every
        self._n_detect = max(1, math.ceil(s.t_detect / (s.check_every * self.T_s) - 1e-9))
        self._nis_ring = [0.0] * self._blocks  # plain floats: cheaper than numpy at this size
        self._err_ring = [math.nan] * self._blocks
        self._ring_i = 0
        self._ring_n = 0
        # hot-path accumulators
        self.k = 0
        self._n = 0
        self._nis_acc = 0.0
        self._err_acc = 0.0
        self._err_n = 0
        for c in self.COUNTERS:
            setattr(self, c, 0)
        self.state = Health.OK
        self.reason = ""
        self.last_problem = ""
        self._fail_run = 0
        self._ok_since = 0  # sample index since which no check failed and the filter was VALID
        self._action_at = -1  # sample index of the last action
        self.last_action = NONE  # what the last action asked for (RESET / FALLBACK)
        self._valid_since_action = False
        self.nis_mean = math.nan
        self.speed_err = math.nan

    # ---- hot path ----------------------------------------------------------------------------
    def observe(self, e: Estimate, w_M_meas: float | None = None) -> int:
        """Account for one estimate; returns NONE, RESET or FALLBACK (what the loop must do)."""
        self._n = n = self._n + 1
        self._nis_acc += e.nis
        if w_M_meas is not None:
            self._err_acc += abs(e.w_M - w_M_meas)
            self._err_n += 1
        if n < self.every:
            return NONE
        self.k += n
        return self._check(e)

    def skip(self) -> None:
        """An estimate left out of the windows (see the module docstring): the measurement that
        ends a gap the loop bridged, or one in supervision's recovery hold after a long gap.
        Time runs on for the policy's timers."""
        self.k += 1
        self.skipped_after_gap += 1

    # ---- decimated -----------------------------------------------------------------------------
    def _check(self, e: Estimate) -> int:
        s = self.settings
        self.checks += 1
        i = self._ring_i
        self._nis_ring[i] = self._nis_acc / self._n
        self._err_ring[i] = self._err_acc / self._err_n if self._err_n == self._n else math.nan
        self._ring_i = (i + 1) % self._blocks
        self._ring_n = min(self._ring_n + 1, self._blocks)
        self._n = 0
        self._nis_acc = self._err_acc = 0.0
        self._err_n = 0
        problem = None
        validish = e.state in (EstimatorState.VALID, EstimatorState.DEGRADED)
        if not validish:
            # INIT/CONVERGING: the NIS and P are not meaningful yet; only time can fail
            if self._action_at >= 0 and not self._valid_since_action and \
                    (self.k - self._action_at) * self.T_s > s.t_retry:
                problem = "not converged within t_retry after the last action"
                self.not_converged += 1
            self._ring_n = 0  # the window restarts once the filter is valid
        else:
            if self._action_at >= 0:
                self._valid_since_action = True
            if self._ring_n == self._blocks:
                self.nis_mean = sum(self._nis_ring) / self._blocks
                if self.nis_mean > self.nis_hi:
                    problem = f"mean NIS {self.nis_mean:.2f} over {s.window} samples above the chi-square band ({self.nis_hi:.2f})"
                    self.nis_high += 1
                elif self.nis_mean < self.nis_lo:
                    self.nis_low += 1
                err = sum(self._err_ring) / self._blocks  # NaN when a block had no encoder speed
                if problem is None and err == err:
                    self.speed_err = err
                    if self.speed_err > self.speed_tol:
                        problem = (f"speed {self.speed_err:.1f} rad/s off the encoder "
                                   f"(mean over {s.window} samples, limit {self.speed_tol:.1f})")
                        self.speed_mismatch += 1
            if problem is None and self.covariance is not None and self.checks % s.cov_every == 0:
                problem = check_covariance(self.covariance(), s.sym_tol, s.cond_max)
                if problem is not None:
                    self.cov_bad += 1
        return self._policy(problem, e.state is EstimatorState.VALID)

    def _policy(self, problem: str | None, valid: bool) -> int:
        s = self.settings
        if problem is not None:
            self._fail_run += 1
            self.last_problem = problem
        else:
            self._fail_run = 0
        if problem is not None or not valid:
            self._ok_since = self.k
        alarm = self._fail_run >= self._n_detect
        st = self.state
        if st == Health.OK:
            if alarm:
                self.alarms += 1
                return self._act(Health.DEGRADED, RESET, problem)
            return NONE
        if st == Health.FAULT:
            if not alarm and valid and (self.k - self._ok_since) * self.T_s >= s.t_clear:
                self.recoveries += 1
                self.state, self.reason = Health.OK, ""
                return NONE
            if (self.k - self._action_at) * self.T_s >= s.t_fault_retry:
                return self._act(Health.FAULT, RESET, self.reason)
            return NONE
        # DEGRADED or FALLBACK: the last action is being judged
        if alarm:
            self.alarms += 1
            if st == Health.DEGRADED and s.fallback.get(self.algorithm):
                return self._act(Health.FALLBACK, FALLBACK, problem)
            self.faults += 1
            return self._act(Health.FAULT, RESET, problem)
        if valid and (self.k - self._ok_since) * self.T_s >= s.t_clear:
            self.recoveries += 1
            self.state, self.reason = Health.OK, ""
        return NONE

    def _act(self, state: Health, action: int, problem: str | None) -> int:
        self.state = state
        if problem:
            self.reason = problem
        self._fail_run = 0
        self._action_at = self.k
        self._valid_since_action = False
        self._ring_n = 0
        self._ok_since = self.k
        self.last_action = action
        if action == RESET:
            self.resets += 1
        elif action == FALLBACK:
            self.fallbacks += 1
        return action

    # ---- loop side ------------------------------------------------------------------------------
    @property
    def fallback_algorithm(self) -> str | None:
        return self.settings.fallback.get(self.algorithm)

    def switched(self, algorithm: str, covariance: Callable[[], np.ndarray] | None) -> None:
        """The loop carried out FALLBACK (or an operator switched the algorithm)."""
        self.algorithm = algorithm
        self.covariance = covariance

    def publish_state(self, est_state: EstimatorState) -> EstimatorState:
        st = self.state
        if st == Health.OK:
            return est_state
        if st == Health.FAULT:
            return EstimatorState.FAULT
        return est_state if est_state >= EstimatorState.DEGRADED else EstimatorState.DEGRADED

    def counters(self) -> dict[str, int]:
        return {c: int(getattr(self, c)) for c in self.COUNTERS}

    def status(self) -> dict[str, Any]:
        """For EST_STATUS / zenoh / logs: state, one-line reason, algorithm, figures, counters."""
        return {"health": self.state.name.lower(), "reason": self.reason, "algorithm": self.algorithm,
                "nis_mean": None if math.isnan(self.nis_mean) else round(self.nis_mean, 3),
                "nis_band": [round(self.nis_lo, 3), round(self.nis_hi, 3)],
                "speed_err": None if math.isnan(self.speed_err) else round(self.speed_err, 3),
                **self.counters()}


class HealthGuard:
    """An estimator under a HealthMonitor that carries out RESET and FALLBACK itself.

    step(sample) -> the estimate with the published state; `events` lists (sample index, what).
    Duck-types the parts of `Estimator` the offline runner uses (step, reset, close)."""

    def __init__(self, est: Estimator, params: Any, T_s: float, algorithm: str,
                 settings: HealthConfig | None = None, w_M_n: float | None = None) -> None:
        self.est = est
        self.params = params
        self.T_s = float(T_s)
        w_M_n = w_M_n if w_M_n is not None else params.nominal().w_M_n
        self.monitor = HealthMonitor(settings or HealthConfig(), T_s, algorithm, w_M_n, covariance_of(est))
        self.events: list[tuple[int, str]] = []

    @property
    def algorithm(self) -> str:
        return self.monitor.algorithm

    def step(self, sample: Sample) -> Estimate:
        e = self.est.step(sample)
        mon = self.monitor
        # observe() inlined: the per-sample part is two additions
        mon._n = n = mon._n + 1
        mon._nis_acc += e.nis
        w = sample.w_M_meas
        if w is not None:
            mon._err_acc += abs(e.w_M - w)
            mon._err_n += 1
        if n < mon.every:
            return e if mon.state is _OK else self._published(e)
        mon.k += n
        act = mon._check(e)
        if act == RESET:
            self.est.reset()
            self.events.append((mon.k, f"reset ({mon.state.name.lower()}: {mon.reason})"))
        elif act == FALLBACK:
            from fluxtrack.estimators.base import create

            new = mon.fallback_algorithm
            self.est.close()
            self.est = create(new, self.params, self.T_s)
            mon.switched(new, covariance_of(self.est))
            self.events.append((mon.k, f"fallback to {new} ({mon.reason})"))
        return self._published(e)

    def _published(self, e: Estimate) -> Estimate:
        st = self.monitor.publish_state(e.state)
        return e if st is e.state else replace(e, state=st)

    def reset(self) -> None:
        self.est.reset()

    def close(self) -> None:
        self.est.close()
