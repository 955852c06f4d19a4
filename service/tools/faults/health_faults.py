"""Estimator health under wrong machine parameters: detection time, fallback, false alarms, cost.

Each case runs the closed loop (`fluxtrack.tools.closed_loop.run_closed_loop`: the sim ECU's plant and FOC)
with the estimator built from a WRONG machine description (R_r +50 %, J x3, n_p wrong; PMSM
psi_f +-30 %, n_p wrong) wrapped in `fluxtrack.runtime.health.HealthGuard`; truth comes from the plant.
The plant's own parameter steps (im-stf-paper: R_s and J x1.2 at 1.5 s) are a second kind of
fault onset. Figures per case:

    t_alarm      first alarm (s from the fault onset; None: never)
    t_fallback   first algorithm switch (s from onset)
    t_wrong      first time the estimate is wrong: mean |w_M - w_M_true| over the health window
                 above the speed tolerance (5 % w_M_n); None: never wrong
    wrong_valid  samples published VALID while |w_M - w_M_true| > tolerance (the unsafe number)
    valid        fraction of samples published VALID
    alarms, final health

    bench_health(n) -> {"step_us", "guarded_us", "overhead", "pipeline_us", ...}  (medians, us/sample;
        pipeline = decode DRIVE_SAMPLE -> Sample -> step -> encode EST_STATE, the service's path without I/O)
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from fluxtrack.core.transforms import clarke, inverse_clarke
from fluxtrack.runtime.health import HealthGuard, HealthConfig


@dataclass(frozen=True)
class HealthCase:
    name: str
    scenario: str
    algorithm: str
    variant: str
    change: dict            # machine-parameter changes for the ESTIMATOR: {"R_r": 1.5} factors, n_p absolute
    duration: float | None  # s (None: the scenario's)
    onset: float = 0.0      # s: when the fault starts (0: wrong TOML from the start)

    @property
    def correct(self) -> bool:
        return not self.change


@dataclass(frozen=True)
class HealthResult:
    case: HealthCase
    t_alarm: float | None
    t_fallback: float | None
    t_wrong: float | None
    wrong_valid: int
    valid: float
    alarms: int
    final: str
    events: tuple[str, ...]
    wall_s: float


def wrong_params(params, change: dict):
    kw = {}
    for k, v in change.items():
        kw[k] = int(v) if k == "n_p" else getattr(params, k) * float(v)
    return dataclasses.replace(params, **kw)


def cases(quick: bool = False) -> list[HealthCase]:
    im_d = 2.0 if quick else None
    pm_d = None
    out = [
        HealthCase("IM correct", "im-load-step", "stf", "sensorless", {}, im_d),
        HealthCase("IM correct (plant R_s, J x1.2 at 1.5 s)", "im-stf-paper", "stf", "sensorless", {}, 3.0 if quick else None, 1.5),
        HealthCase("IM R_r +50 %", "im-load-step", "stf", "sensorless", {"R_r": 1.5}, im_d),
        HealthCase("IM J x3", "im-stf-paper", "stf", "sensored", {"J": 3.0}, 1.0 if quick else None),
        HealthCase("IM n_p 3 (is 2)", "im-stf-paper", "stf", "sensored", {"n_p": 3}, 3.0 if quick else None),
        HealthCase("PMSM correct", "pmsm-load-step", "pmsm-ekf", "sensorless", {}, pm_d),
        HealthCase("PMSM correct (inertia paper)", "pmsm-inertia-paper", "pmsm-ekf", "sensorless-comp", {}, pm_d),
        HealthCase("PMSM psi_f +30 %", "pmsm-load-step", "pmsm-ekf-mech", "sensorless", {"psi_f": 1.3}, pm_d),
        HealthCase("PMSM psi_f -30 %", "pmsm-load-step", "pmsm-ekf", "sensorless", {"psi_f": 0.7}, pm_d),
        HealthCase("PMSM n_p 3 (is 2)", "pmsm-load-step", "pmsm-ekf", "sensored", {"n_p": 3}, pm_d),
    ]
    if not quick:
        out += [
            HealthCase("IM R_r +50 % (paper, sensored)", "im-stf-paper", "stf", "sensored", {"R_r": 1.5}, None),
            HealthCase("IM correct, stf-pso (plant step at 1.5 s)", "im-stf-paper", "stf-pso", "sensorless", {}, None, 1.5),
        ]
    return out


def run_case(case: HealthCase, settings: HealthConfig | None = None) -> HealthResult:
    from fluxtrack.estimators.base import create
    from fluxtrack.tools.closed_loop import load, run_closed_loop

    sc = load(case.scenario)
    T_s = float(sc.T_s)
    params = wrong_params(sc.params, case.change)
    settings = settings or HealthConfig()
    guard = HealthGuard(create(case.algorithm, params, T_s), params, T_s, case.algorithm, settings,
                        w_M_n=sc.params.nominal().w_M_n)
    wall0 = time.perf_counter()
    r = run_closed_loop(sc, case.algorithm, case.variant, estimator=guard, duration=case.duration)
    wall = time.perf_counter() - wall0
    guard.close()
    mon = guard.monitor
    t = r.t
    err = np.abs(r.est.w_M - r.truth["w_M"])
    tol = mon.speed_tol
    valid = r.est.state == 2
    win = settings.window
    mean_err = np.convolve(err, np.ones(win) / win, mode="full")[: len(err)]  # trailing mean
    i_on = int(np.searchsorted(t, case.onset - 1e-12))
    wrong_idx = np.flatnonzero(mean_err[i_on:] > tol)
    t_wrong = float(t[i_on + wrong_idx[0]] - case.onset) if wrong_idx.size else None

    def first(pred: Callable[[str], bool]) -> float | None:
        for k, what in guard.events:
            tk = k * T_s
            if tk >= case.onset - 1e-12 and pred(what):
                return tk - case.onset
        return None

    return HealthResult(
        case=case, t_alarm=first(lambda w: True), t_fallback=first(lambda w: w.startswith("fallback")),
        t_wrong=t_wrong, wrong_valid=int(np.sum(valid[i_on:] & (err[i_on:] > tol))),
        valid=float(valid.mean()), alarms=mon.alarms, final=mon.state.name,
        events=tuple(f"{k * T_s:.4f} s: {w}" for k, w in guard.events), wall_s=wall)


def run_cases(quick: bool = False, settings: HealthConfig | None = None,
              progress: Callable[[str], None] | None = None) -> list[HealthResult]:
    out = []
    for c in cases(quick):
        out.append(run_case(c, settings))
        if progress is not None:
            progress(c.name)
    return out


def bench_health(n: int = 20000, repeats: int = 5, algorithm: str = "stf") -> dict[str, float]:
    """Per-sample cost of est.step alone and under HealthGuard (same recorded samples, us), and
    the median ratio - 1 of interleaved 500-sample chunks (the hot-path overhead of health);
    the same for the pipeline decode DRIVE_SAMPLE -> Sample -> step -> encode EST_STATE."""
    from fluxtrack.core.signals import Sample
    from fluxtrack.estimators.base import create
    from fluxtrack.tools.closed_loop import load, run_closed_loop

    sc = load("im-load-step" if algorithm in ("ekf", "stf", "stf-pso") else "pmsm-load-step")
    T_s = float(sc.T_s)
    rec = run_closed_loop(sc, algorithm, "sensored", duration=n * T_s)
    samples = [Sample(float(rec.t[k]), k, (float(rec.meas["i_s_ab"][k, 0]), float(rec.meas["i_s_ab"][k, 1])),
                      (float(rec.meas["u_s_ab"][k, 0]), float(rec.meas["u_s_ab"][k, 1])),
                      float(rec.meas["w_M_enc"][k])) for k in range(len(rec.t))]
    from fluxtrack.dbc.codec import Codec

    codec = Codec.load(0)
    enc_in = codec.encoder("DRIVE_SAMPLE")
    fid = enc_in.frame_id
    frames = [enc_in.encode(*inverse_clarke(*s.i_s_ab), *s.u_s_ab) for s in samples]
    enc_out = codec.encoder("EST_STATE").encode

    def pipeline(step, decode, lo, hi):
        for k in range(lo, hi):
            v = decode(fid, frames[k], False)[1]
            e = step(Sample(k * T_s, k, clarke(v[0], v[1]), (v[2], v[3]), samples[k].w_M_meas))
            enc_out(e.w_M, e.theta_e, e.psi_r, k & 15)

    def direct(step, decode, lo, hi):
        for k in range(lo, hi):
            step(samples[k])

    out: dict[str, float] = {}
    chunk = 500
    for label, body in (("", direct), ("pipeline_", pipeline)):
        # plain and guarded interleaved chunk by chunk (the machine is shared: load drifts)
        ratios, t_plain, t_guard = [], [], []
        for _ in range(repeats):
            a = create(algorithm, sc.params, T_s)
            b = create(algorithm, sc.params, T_s)
            guard = HealthGuard(b, sc.params, T_s, algorithm)
            da, db = codec.receiver().decode, codec.receiver().decode
            for lo in range(0, len(samples), chunk):
                hi = min(len(samples), lo + chunk)
                t0 = time.perf_counter()
                body(a.step, da, lo, hi)
                t1 = time.perf_counter()
                body(guard.step, db, lo, hi)
                t2 = time.perf_counter()
                t_plain.append((t1 - t0) / (hi - lo))
                t_guard.append((t2 - t1) / (hi - lo))
                ratios.append((t2 - t1) / (t1 - t0))
            a.close()
            guard.close()
        out[f"{label}step_us" if label == "" else "pipeline_us"] = round(statistics.median(t_plain) * 1e6, 3)
        out["guarded_us" if label == "" else "pipeline_guarded_us"] = round(statistics.median(t_guard) * 1e6, 3)
        out["overhead" if label == "" else "pipeline_overhead"] = round(statistics.median(ratios) - 1.0, 4)
    return out


def results_rows(results: Sequence[HealthResult]) -> list[dict]:
    def f(v):
        return "-" if v is None else f"{v * 1e3:.0f} ms"

    rows = []
    for r in results:
        c = r.case
        rows.append({
            "case": c.name, "scenario": f"{c.scenario} {c.algorithm}/{c.variant}",
            "estimate wrong after": f(r.t_wrong), "alarm after": f(r.t_alarm), "fallback after": f(r.t_fallback),
            "wrong & VALID samples": r.wrong_valid, "VALID": f"{100 * r.valid:.1f} %", "alarms": r.alarms,
            "final": r.final.lower(),
        })
    return rows
