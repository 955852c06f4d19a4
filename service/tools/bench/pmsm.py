"""Benchmarks of the PMSM estimators (called by `service/tools/bench/suite.py`; medians of repeats).

- ekf_pmsm_step_us: one EKF + observer step called from Python, kernel call only (target <= 2 us)
- pmsm_api_step_us: `Estimator.step(Sample)` including the `Estimate` it builds (the service's call)
- ekf_pmsm_batch_samples_per_s: `pmsm_run` over a recorded-like batch (target >= 1e6 /s)
"""

from __future__ import annotations

import math
import time

import numpy as np

from fluxtrack.estimators.pmsm import kernels as kn
from fluxtrack.core.signals import Sample
from fluxtrack.estimators.pmsm.ekf import PmsmEkf
from fluxtrack.core.machines import PmsmParams, Rating

BENCH_PARAMS = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.175, J=0.003,
                          rating=Rating(i_n=6.0, u_n=179.0, w_M_n=314.0, tau_n=3.15))
BENCH_T_S = 1e-4


def _signals(n: int, T_s: float, p: PmsmParams) -> tuple[np.ndarray, np.ndarray]:
    """Currents and voltages of a machine turning at 100 rad/s mechanical with 2 A of i_q."""
    t = np.arange(n) * T_s
    w_e = p.n_p * 100.0
    th = w_e * t
    i_q = 2.0
    i_ab = np.column_stack((-i_q * np.sin(th), i_q * np.cos(th)))
    u_q = p.R_s * i_q + w_e * p.psi_f
    u_d = -w_e * p.L_s * i_q
    u_ab = np.column_stack((u_d * np.cos(th) - u_q * np.sin(th), u_d * np.sin(th) + u_q * np.cos(th)))
    return np.ascontiguousarray(i_ab), np.ascontiguousarray(u_ab)


def bench_pmsm(n_step: int = 20000, n_batch: int = 200000, repeats: int = 5) -> dict[str, float]:
    p, T_s = BENCH_PARAMS, BENCH_T_S
    i_ab, u_ab = _signals(max(n_step, n_batch), T_s, p)
    est = PmsmEkf(p, T_s)
    est.reset([0.0, 0.0, p.n_p * 100.0, 0.0])
    mem = est.mem
    step = kn.pmsm_step
    ia, ib, ua, ub = (i_ab[:n_step, 0].tolist(), i_ab[:n_step, 1].tolist(),
                      u_ab[:n_step, 0].tolist(), u_ab[:n_step, 1].tolist())
    step(mem, ia[0], ib[0], ua[0], ub[0])  # compile / load cache
    kernel_us = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(n_step):
            step(mem, ia[k], ib[k], ua[k], ub[k])
        kernel_us.append((time.perf_counter() - t0) / n_step * 1e6)
    samples = [Sample(k * T_s, k, (ia[k], ib[k]), (ua[k], ub[k])) for k in range(n_step)]
    api_us = []
    for _ in range(repeats):
        est.reset([0.0, 0.0, p.n_p * 100.0, 0.0])
        t0 = time.perf_counter()
        for s in samples:
            est.step(s)
        api_us.append((time.perf_counter() - t0) / n_step * 1e6)
    out = np.empty((n_batch, kn.N_OUT))
    kn.pmsm_run(mem, i_ab[:10], u_ab[:10], out[:10])
    rates = []
    for _ in range(repeats):
        est.reset([0.0, 0.0, p.n_p * 100.0, 0.0])
        t0 = time.perf_counter()
        kn.pmsm_run(mem, i_ab[:n_batch], u_ab[:n_batch], out)
        rates.append(n_batch / (time.perf_counter() - t0))
    if not math.isfinite(out[-1, kn.O_W_E]):
        raise RuntimeError("PMSM benchmark diverged")
    return {
        "ekf_pmsm_step_us": float(np.median(kernel_us)),
        "pmsm_api_step_us": float(np.median(api_us)),
        "ekf_pmsm_batch_samples_per_s": float(np.median(rates)),
    }


if __name__ == "__main__":
    for k, v in bench_pmsm().items():
        print(f"{k}: {v:.4g}")
