"""Accuracy metrics for estimates against truth: defined once, used by the scenario runner,
replay, the HIL demo and the bench.

Pure numpy on arrays; no I/O. Units: speeds are *mechanical* rad/s (`w_M`), angles rad,
flux and parameter errors in percent of the true value, times in s.

Signal dictionaries (`est`, `truth`) use the motor-control names of `Estimate`:
``w_M`` [N], ``theta_e`` [N] (rad), ``psi_r_ab`` [N, 2] (Wb), ``R_s``, ``L_s``, ``J`` [N].
Any key may be missing; the metrics that need it are then NaN (written as empty cells).

Definitions
- speed error ``e_w = w_M_hat - w_M``: RMS and max |e_w| per segment.
- flux magnitude error ``e_psi = 100 (|psi_hat| - |psi|) / |psi|`` (%), only where
  ``|psi| >= psi_floor`` (the flux is still building up at start).
- angle error ``wrap(theta_hat - theta)`` to (-pi, pi].
- convergence time: the first time t_c such that |e(t)| < threshold for every t >= t_c
  (NaN when the error is still above the threshold at the last sample).
- step delay (time to 50 %): for a step of the reference at t_step from level a to level b,
  the time the estimate first crosses (a + b) / 2 minus the time the truth first does
  (positive: the estimate lags). The levels are the truth's values just before the step and
  at the end of the window. The least-squares alignment lag (``alignment_lag``, the shift
  that best lays the estimate over the truth around the step) is reported beside it.
- parameter tracking error ``100 (p_hat - p) / p`` (%): RMS per segment; settling time after
  a jump of the true parameter: first time after the jump from which |error| <= 5 % for good.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from fluxtrack.core.transforms import wrap_angle

PARAM_NAMES = ("R_s", "L_s", "J")


@dataclass(frozen=True)
class MetricConfig:
    """Thresholds of the event metrics (SI).

    speed_tol: convergence band of the speed error (rad/s, mechanical);
    angle_tol: convergence band of the angle error (rad);
    flux_tol_pct: convergence band of the flux error (%);
    psi_floor: true flux magnitude below which the relative flux error is not computed (Wb);
    param_tol: settling band of parameter tracking (fraction, 0.05 = 5 %);
    step_min: smallest reference jump counted as a speed step (rad/s).
    """

    speed_tol: float = 1.0
    angle_tol: float = 0.1
    flux_tol_pct: float = 2.0
    psi_floor: float = 0.05
    param_tol: float = 0.05
    step_min: float = 1.0


# ---------------------------------------------------------------------------------------
# Elementary metrics
# ---------------------------------------------------------------------------------------

def rms(e: np.ndarray) -> float:
    """Root mean square over the finite entries (NaN when there are none)."""
    e = np.asarray(e, dtype=float)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def max_abs(e: np.ndarray) -> float:
    """Largest |e| over the finite entries (NaN when there are none)."""
    e = np.asarray(e, dtype=float)
    e = e[np.isfinite(e)]
    return float(np.max(np.abs(e))) if e.size else math.nan


def speed_error(w_M_hat: np.ndarray, w_M: np.ndarray) -> np.ndarray:
    """Estimated minus true mechanical speed (rad/s)."""
    return np.asarray(w_M_hat, dtype=float) - np.asarray(w_M, dtype=float)


def angle_error(theta_hat: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Estimated minus true angle, wrapped to (-pi, pi] (rad)."""
    return wrap_angle(np.asarray(theta_hat, dtype=float) - np.asarray(theta, dtype=float))


def flux_error_pct(psi_hat_ab: np.ndarray, psi_ab: np.ndarray, psi_floor: float = 0.05) -> np.ndarray:
    """Rotor-flux magnitude error 100 (|psi_hat| - |psi|) / |psi| (%); NaN where |psi| < psi_floor."""
    psi_hat_ab = np.asarray(psi_hat_ab, dtype=float)
    psi_ab = np.asarray(psi_ab, dtype=float)
    mag_hat = np.hypot(psi_hat_ab[:, 0], psi_hat_ab[:, 1])
    mag = np.hypot(psi_ab[:, 0], psi_ab[:, 1])
    out = np.full(mag.shape, np.nan)
    ok = mag >= psi_floor
    out[ok] = 100.0 * (mag_hat[ok] - mag[ok]) / mag[ok]
    return out


def param_error_pct(p_hat: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Parameter tracking error 100 (p_hat - p) / p (%)."""
    p = np.asarray(p, dtype=float)
    return 100.0 * (np.asarray(p_hat, dtype=float) - p) / p


def convergence_time(t: np.ndarray, e: np.ndarray, threshold: float, t_from: float | None = None) -> float:
    """First time after which |e| stays below `threshold` to the end (NaN if it never does).

    With `t_from`, only samples at t >= t_from are considered and the result is >= t_from.
    A NaN error counts as not converged.
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    if t_from is not None:
        keep = t >= t_from
        t, e = t[keep], e[keep]
    if t.size == 0:
        return math.nan
    bad = ~(np.abs(e) < threshold)  # NaN -> bad
    if not bad.any():
        return float(t[0])
    last_bad = int(np.flatnonzero(bad)[-1])
    if last_bad == t.size - 1:
        return math.nan
    return float(t[last_bad + 1])


def first_crossing(t: np.ndarray, x: np.ndarray, level: float, rising: bool) -> float:
    """Time x first reaches `level` (linear interpolation between samples; NaN if never)."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    hit = x >= level if rising else x <= level
    idx = np.flatnonzero(hit)
    if idx.size == 0:
        return math.nan
    k = int(idx[0])
    if k == 0:
        return float(t[0])
    x0, x1 = x[k - 1], x[k]
    if x1 == x0:
        return float(t[k])
    return float(t[k - 1] + (level - x0) / (x1 - x0) * (t[k] - t[k - 1]))


def step_delay_50(t: np.ndarray, est: np.ndarray, truth: np.ndarray, t_step: float, t_end: float) -> float:
    """Delay of the estimate behind the truth across a step at t_step (s), time-to-50 % method.

    Levels: truth just before t_step (a) and at t_end (b); delay = t_50(est) - t_50(truth).
    """
    t = np.asarray(t, dtype=float)
    w = (t >= t_step) & (t <= t_end)
    before = np.flatnonzero(t < t_step)
    if not w.any() or before.size == 0:
        return math.nan
    a = float(truth[before[-1]])
    tw, ew, xw = t[w], np.asarray(est, dtype=float)[w], np.asarray(truth, dtype=float)[w]
    b = float(xw[-1])
    if a == b:
        return math.nan
    level = 0.5 * (a + b)
    rising = b > a
    return first_crossing(tw, ew, level, rising) - first_crossing(tw, xw, level, rising)


def alignment_lag(t: np.ndarray, est: np.ndarray, truth: np.ndarray, max_lag: float) -> float:
    """Lag (s) that best aligns the estimate with the truth, |lag| <= max_lag.

    Least-squares alignment: the shift k T minimising the mean of (est[i + k] - truth[i])^2
    over the overlap (for signals of equal energy this is the cross-correlation peak, but it
    is not biased by the window's edges or offsets). Positive: the estimate lags the truth.
    Resolution one sample; uniform sampling assumed.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(truth, dtype=float)
    y = np.asarray(est, dtype=float)
    n = x.size
    if n < 2:
        return math.nan
    T = float(np.median(np.diff(t)))
    K = min(int(round(max_lag / T)), n // 2)
    best_k, best = 0, np.inf
    for k in range(-K, K + 1):
        d = y[k:] - x[: n - k] if k >= 0 else y[: n + k] - x[-k:]
        c = float(np.mean(d * d))
        if c < best:
            best, best_k = c, k
    return best_k * T


def settling_time(t: np.ndarray, p_hat: np.ndarray, p: np.ndarray, t_jump: float, tol: float = 0.05,
                  t_end: float | None = None) -> float:
    """Time from t_jump until the relative error |p_hat - p| / |p| stays <= tol (s; NaN if never).

    Measured over [t_jump, t_end] (t_end: the end of the data by default).
    """
    t = np.asarray(t, dtype=float)
    keep = t >= t_jump
    if t_end is not None:
        keep &= t <= t_end
    rel = np.abs(np.asarray(p_hat, dtype=float)[keep] - np.asarray(p, dtype=float)[keep]) / np.abs(
        np.asarray(p, dtype=float)[keep])
    # tolerance band slightly widened against float rounding of exactly-on-the-band values
    tc = convergence_time(t[keep], rel, tol * (1.0 + 1e-9))
    return tc - t_jump if math.isfinite(tc) else math.nan


def find_steps(t: np.ndarray, ref: np.ndarray, min_jump: float) -> list[tuple[float, float, float]]:
    """Jumps of a piecewise-constant reference: [(t_step, before, after)] for |jump| >= min_jump.

    Ramps are not steps: only sample-to-sample changes count.
    """
    ref = np.asarray(ref, dtype=float)
    d = np.diff(ref)
    idx = np.flatnonzero(np.abs(d) >= min_jump)
    return [(float(t[k + 1]), float(ref[k]), float(ref[k + 1])) for k in idx]


# ---------------------------------------------------------------------------------------
# Per-segment table and run events
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SegmentMetrics:
    """Errors over one time window [t0, t1) (NaN where a signal is missing).

    Speeds rad/s (mechanical), angles rad, flux and parameters %.
    """

    segment: str
    t0: float
    t1: float
    n: int
    w_M_rms: float = math.nan
    w_M_max: float = math.nan
    psi_r_rms_pct: float = math.nan
    psi_r_max_pct: float = math.nan
    theta_e_rms: float = math.nan
    theta_e_max: float = math.nan
    R_s_rms_pct: float = math.nan
    L_s_rms_pct: float = math.nan
    J_rms_pct: float = math.nan

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class StepDelay:
    """Delay of the speed estimate across one reference step (s)."""

    t_step: float
    w_from: float
    w_to: float
    delay_50: float
    lag: float


@dataclass(frozen=True)
class ParamSettling:
    """Settling of one tracked parameter after a jump of its true value (s after the jump)."""

    name: str
    t_jump: float
    p_from: float
    p_to: float
    settling: float


@dataclass(frozen=True)
class RunEvents:
    """Whole-run metrics: convergence times (s), step delays, parameter settling."""

    conv_w_M: float = math.nan
    conv_theta_e: float = math.nan
    conv_psi_r: float = math.nan
    steps: tuple[StepDelay, ...] = ()
    settling: tuple[ParamSettling, ...] = ()

    def as_dict(self) -> dict:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return v
        return clean(asdict(self))


def errors(est: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray],
           settings: MetricConfig = MetricConfig()) -> dict[str, np.ndarray]:
    """Error signals for whatever both sides have: w_M (rad/s), theta_e (rad), psi_r (%), R_s/L_s/J (%)."""
    out: dict[str, np.ndarray] = {}
    if "w_M" in est and "w_M" in truth:
        out["w_M"] = speed_error(est["w_M"], truth["w_M"])
    if "theta_e" in est and "theta_e" in truth:
        out["theta_e"] = angle_error(est["theta_e"], truth["theta_e"])
    if "psi_r_ab" in est and "psi_r_ab" in truth:
        out["psi_r"] = flux_error_pct(est["psi_r_ab"], truth["psi_r_ab"], settings.psi_floor)
    for p in PARAM_NAMES:
        if p in est and p in truth:
            out[p] = param_error_pct(est[p], truth[p])
    return out


def segment_metrics(t: np.ndarray, est: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray],
                    segments: Mapping[str, tuple[float, float]] | None = None,
                    settings: MetricConfig = MetricConfig()) -> list[SegmentMetrics]:
    """Per-segment errors; the first row is always the whole run ("all").

    segments: name -> (t0, t1), the window [t0, t1) in s; windows without samples are left out.
    """
    t = np.asarray(t, dtype=float)
    err = errors(est, truth, settings)
    windows: list[tuple[str, float, float]] = [("all", float(t[0]), math.inf)] if t.size else []
    for name, (t0, t1) in (segments or {}).items():
        windows.append((name, float(t0), float(t1)))
    rows = []
    for name, t0, t1 in windows:
        m = (t >= t0) & (t < t1)
        if name != "all" and not m.any():
            continue  # a window beyond the data (a shortened run)
        vals: dict[str, float] = {}
        if "w_M" in err:
            vals["w_M_rms"] = rms(err["w_M"][m])
            vals["w_M_max"] = max_abs(err["w_M"][m])
        if "psi_r" in err:
            vals["psi_r_rms_pct"] = rms(err["psi_r"][m])
            vals["psi_r_max_pct"] = max_abs(err["psi_r"][m])
        if "theta_e" in err:
            vals["theta_e_rms"] = rms(err["theta_e"][m])
            vals["theta_e_max"] = max_abs(err["theta_e"][m])
        for p in PARAM_NAMES:
            if p in err:
                vals[f"{p}_rms_pct"] = rms(err[p][m])
        t1_shown = float(t[-1]) if math.isinf(t1) and t.size else t1
        rows.append(SegmentMetrics(name, t0, t1_shown, int(m.sum()), **vals))
    return rows


def run_events(t: np.ndarray, est: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray],
               w_M_ref: np.ndarray | None = None, settings: MetricConfig = MetricConfig()) -> RunEvents:
    """Convergence times, delays across the steps of `w_M_ref` (or of the truth's parameters)."""
    t = np.asarray(t, dtype=float)
    err = errors(est, truth, settings)
    conv = {
        "conv_w_M": convergence_time(t, err["w_M"], settings.speed_tol) if "w_M" in err else math.nan,
        "conv_theta_e": convergence_time(t, err["theta_e"], settings.angle_tol) if "theta_e" in err else math.nan,
        "conv_psi_r": convergence_time(t, err["psi_r"], settings.flux_tol_pct) if "psi_r" in err else math.nan,
    }
    steps: list[StepDelay] = []
    if w_M_ref is not None and "w_M" in est and "w_M" in truth:
        jumps = find_steps(t, w_M_ref, settings.step_min)
        for i, (ts, a, b) in enumerate(jumps):
            te = jumps[i + 1][0] if i + 1 < len(jumps) else float(t[-1])
            prev = jumps[i - 1][0] if i else float(t[0])
            max_lag = 0.25 * (te - ts)
            # the window starts before the step so that the alignment sees the edge
            w = (t >= max(prev, ts - max_lag)) & (t < te)
            d50 = step_delay_50(t, est["w_M"], truth["w_M"], ts, te)
            lag = alignment_lag(t[w], est["w_M"][w], truth["w_M"][w], max_lag) if w.sum() > 2 else math.nan
            steps.append(StepDelay(ts, a, b, d50, lag))
    settling: list[ParamSettling] = []
    for p in PARAM_NAMES:
        if p in est and p in truth:
            jumps = [j for j in find_steps(t, truth[p], 0.0) if abs(j[2] - j[1]) > settings.param_tol * 0.1 * abs(j[1])]
            for i, (tj, a, b) in enumerate(jumps):
                te = jumps[i + 1][0] if i + 1 < len(jumps) else None
                settling.append(ParamSettling(p, tj, a, b, settling_time(t, est[p], truth[p], tj, settings.param_tol, te)))
    return RunEvents(steps=tuple(steps), settling=tuple(settling), **conv)


# ---------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------

# column -> (header, format)
COLUMNS: dict[str, tuple[str, str]] = {
    "w_M_rms": ("w_M RMS (rad/s)", "{:.3f}"),
    "w_M_max": ("w_M max (rad/s)", "{:.3f}"),
    "psi_r_rms_pct": ("|psi_r| RMS (%)", "{:.2f}"),
    "psi_r_max_pct": ("|psi_r| max (%)", "{:.2f}"),
    "theta_e_rms": ("theta_e RMS (rad)", "{:.4f}"),
    "theta_e_max": ("theta_e max (rad)", "{:.4f}"),
    "R_s_rms_pct": ("R_s RMS (%)", "{:.2f}"),
    "L_s_rms_pct": ("L_s RMS (%)", "{:.2f}"),
    "J_rms_pct": ("J RMS (%)", "{:.2f}"),
}


def fmt(value: float | None, spec: str = "{:.4g}") -> str:
    """One table cell: empty for missing/NaN."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return spec.format(value)


def segment_table(rows: Iterable[tuple[Sequence[str], SegmentMetrics]] | Iterable[SegmentMetrics],
                  key_headers: Sequence[str] = (), columns: Sequence[str] | None = None) -> str:
    """A Markdown table of segment metrics.

    rows: SegmentMetrics, or (keys, SegmentMetrics) pairs where keys (e.g. algorithm, variant)
    fill the leading `key_headers` columns. Columns that are NaN in every row are dropped
    unless named in `columns`.
    """
    pairs: list[tuple[Sequence[str], SegmentMetrics]] = [
        ((), r) if isinstance(r, SegmentMetrics) else (tuple(r[0]), r[1]) for r in rows]
    if columns is None:
        columns = [c for c in COLUMNS if any(math.isfinite(getattr(m, c)) for _, m in pairs)]
    head = [*key_headers, "segment", "t (s)", *[COLUMNS[c][0] for c in columns]]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for keys, m in pairs:
        cells = [*keys, m.segment, f"{m.t0:g}-{m.t1:g}", *[fmt(getattr(m, c), COLUMNS[c][1]) for c in columns]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
