"""Benchmarks of the induction-machine estimators (called by ``service/tools/bench/suite.py``).

``bench_im()`` returns medians: ``stf_step_us`` (one 5-state STF kernel call from Python on the
filter's single ``mem`` array, as ``ImFilter.step`` makes it; ``stf_step_6args_us`` the same step
with the six arrays passed separately), ``stf_api_step_us`` (``Estimator.step(Sample)`` of the
default 6-state STF, as the service calls it, the ``Estimate`` included) beside ``stf6_step_us``
(the kernel call of that same 6-state filter),
``replay_samples_per_s`` (``filter_run`` over a batch), ``pso_round_s`` (one 50 x 200 round on
a 1000-sample window, the "paper" preset's, serial and ``pso_round_parallel_s`` with prange),
``pso_round_warm_s`` (a warm round of the default "realtime" preset, 50 x iter_warm), and the reference
points ``numpy_ekf_step_us`` (a plain numpy EKF step on the same model, ``NumpyImEkf``) and
``filterpy_ekf_step_us`` (filterpy's ExtendedKalmanFilter on the same model), with ratios.
"""

from __future__ import annotations

import math
import time

import numpy as np

from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.im import model as M
from fluxtrack.core.machines import ImParams

# the model's equations as plain Python (the numpy reference stays numba-free)
_coefficients = M.coefficients.py_func
_electrical = M.electrical.py_func
_speed_rate = M.speed_rate.py_func
_jacobian = M.jacobian.py_func


def _paper_machine() -> ImParams:
    return ImParams(n_p=2, R_s=1.54, L_s=0.1004, R_r=1.294, L_r=0.0969, L_m=0.0915, J=0.15)


class NumpyImEkf:
    """A plain numpy EKF on the same 5/6-state model (Euler or Heun, Joseph update).

    An independent, readable implementation of the filter (the compiled kernel's step, Heun
    chain rule and Joseph update are tested against it), and the "what plain Python costs" point
    of the benchmark. The model equations are the one source's (``estimators/im/model.py``),
    called as plain Python (``.py_func``: no numba on this path).
    """

    def __init__(self, params: ImParams, T_s: float, Q, R, P0, x0=None,
                 discretisation: str = "heun") -> None:
        self.pr, self.T = params, T_s
        self.nx = len(Q)
        self.Q, self.R = np.diag(Q), np.diag(R)
        self.P = np.diag(P0).astype(float)
        self.x = np.zeros(self.nx) if x0 is None else np.array(x0[: self.nx], float)
        self.heun = discretisation == "heun"
        self.H = np.zeros((2, self.nx))
        self.H[0, 0] = self.H[1, 1] = 1.0
        self.R_s, self.L_s, self.J = params.R_s, params.L_s, params.J

    def _c(self):
        pr = self.pr
        return _coefficients(self.R_s, self.L_s, pr.R_r, pr.L_r, pr.L_m, pr.n_p, self.J, pr.B)

    def f(self, x, u):
        xi, etr, eta, lmtr, itr, isl, zeta, bj, npj = self._c()
        ia, ib, pa, pb, w = x[:5]
        tl = x[5] if self.nx == 6 else 0.0
        d = np.zeros(6)
        d[:4] = _electrical(ia, ib, pa, pb, w, u[0], u[1], xi, etr, eta, lmtr, itr, isl)
        d[4] = _speed_rate(ia, ib, pa, pb, w, tl, zeta, bj, npj)
        return d[: self.nx]

    def A(self, x):
        xi, etr, eta, lmtr, itr, isl, zeta, bj, npj = self._c()
        A = np.zeros((6, 6))
        _jacobian(x[0], x[1], x[2], x[3], x[4], A, xi, etr, eta, lmtr, itr, zeta, bj, npj)
        return A[: self.nx, : self.nx]

    def fx(self, x, u):
        k1 = self.f(x, u)
        x1 = x + self.T * k1
        if not self.heun:
            return x1
        return x + 0.5 * self.T * (k1 + self.f(x1, u))

    def F(self, x, u):
        I = np.eye(self.nx)
        A1 = self.A(x)
        if not self.heun:
            return I + self.T * A1
        x1 = x + self.T * self.f(x, u)
        return I + 0.5 * self.T * (A1 + self.A(x1) @ (I + self.T * A1))

    def step(self, i_s, u_s) -> np.ndarray:
        u = np.asarray(u_s, float)
        F = self.F(self.x, u)
        x = self.fx(self.x, u)
        P = F @ self.P @ F.T + self.Q
        S = self.H @ P @ self.H.T + self.R
        Kg = P @ self.H.T @ np.linalg.inv(S)
        self.x = x + Kg @ (np.asarray(i_s, float) - self.H @ x)
        IKH = np.eye(self.nx) - Kg @ self.H
        P = IKH @ P @ IKH.T + Kg @ self.R @ Kg.T
        self.P = 0.5 * (P + P.T)
        return self.x


def _median_time(fn, n: int, repeats: int = 5) -> float:
    """Median over repeats of the mean time per call (s)."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        out.append((time.perf_counter() - t0) / n)
    return float(np.median(out))


def _signals(n: int, T_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A rotating voltage and a plausible current (the numbers only need to stay finite)."""
    t = np.arange(n) * T_s
    u = np.column_stack([100.0 * np.cos(100.0 * t), 100.0 * np.sin(100.0 * t)])
    i = np.column_stack([8.0 * np.cos(100.0 * t - 0.5), 8.0 * np.sin(100.0 * t - 0.5)])
    return i, u


def bench_im(quick: bool = False) -> dict[str, float]:
    """Medians of the IM estimator timings (see the module docstring). quick: fewer samples."""
    from fluxtrack.estimators.im.filters import ImStf
    from fluxtrack.estimators.im.tuning import default_im_tuning
    from fluxtrack.estimators.im.pso import PsoTuning, Swarm

    pr = _paper_machine()
    T_s = 1e-4
    tun5 = default_im_tuning(pr, T_s, tau_L_state=False)
    f = ImStf(pr, T_s, tun5)
    n_step = 2000 if quick else 20000
    i_s, u_s = _signals(max(n_step, 100000), T_s)
    st, P, scr, cfg, p, hist = f.st, f.P, f.scr, f.cfg, f.p, f.hist
    step = K.filter_step
    step(st, P, scr, cfg, p, hist, 0.0, 0.0, 0.0, 0.0, math.nan)  # compile / load cache
    ia, ib, ua, ub = (i_s[:n_step, 0].tolist(), i_s[:n_step, 1].tolist(), u_s[:n_step, 0].tolist(),
                      u_s[:n_step, 1].tolist())
    nan = math.nan

    def run_steps(n):
        for k in range(n):
            step(st, P, scr, cfg, p, hist, ia[k], ib[k], ua[k], ub[k], nan)

    mem = f.mem
    mstep = K.mem_step
    mstep(mem, 0.0, 0.0, 0.0, 0.0, nan)

    def run_mem_steps(n):
        for k in range(n):
            mstep(mem, ia[k], ib[k], ua[k], ub[k], nan)

    res: dict[str, float] = {}
    f.reset()
    res["stf_step_us"] = _median_time(run_mem_steps, n_step) * 1e6
    f.reset()
    res["stf_step_6args_us"] = _median_time(run_steps, n_step) * 1e6

    # the default form as the service calls it: 6 states (tau_L), Estimator.step(Sample) with the
    # Estimate it returns, beside the kernel call on the same 6-state filter
    from fluxtrack.core.signals import Sample

    f6 = ImStf(pr, T_s, default_im_tuning(pr, T_s))
    samples = [Sample(k * T_s, k, (ia[k], ib[k]), (ua[k], ub[k])) for k in range(n_step)]
    f6.step(samples[0])
    mem6 = f6.mem

    def run_api_steps(n):
        est_step = f6.step
        for s in samples[:n]:
            est_step(s)

    def run_mem6_steps(n):
        for k in range(n):
            mstep(mem6, ia[k], ib[k], ua[k], ub[k], nan)

    f6.reset()
    res["stf_api_step_us"] = _median_time(run_api_steps, n_step) * 1e6
    f6.reset()
    res["stf6_step_us"] = _median_time(run_mem6_steps, n_step) * 1e6

    n_rep = 20000 if quick else 100000
    out = np.empty((n_rep, K.N_O))
    w = np.full(n_rep, np.nan)
    isb, usb = np.ascontiguousarray(i_s[:n_rep]), np.ascontiguousarray(u_s[:n_rep])
    K.filter_run(st, P, scr, cfg, p, hist, isb, usb, w, 0, 10, out)

    def run_batch(n):
        f.reset()
        K.filter_run(st, P, scr, cfg, p, hist, isb, usb, w, 0, n, out)

    res["replay_samples_per_s"] = 1.0 / _median_time(run_batch, n_rep)
    tun6 = default_im_tuning(pr, T_s, tau_L_state=True)
    f6 = ImStf(pr, T_s, tun6)

    def run_batch6(n):
        f6.reset()
        K.filter_run(f6.st, f6.P, f6.scr, f6.cfg, f6.p, f6.hist, isb, usb, w, 0, n, out)

    run_batch6(10)
    res["replay6_samples_per_s"] = 1.0 / _median_time(run_batch6, n_rep)

    # PSO round on a 1000-sample window recorded by the filter
    N = 1000
    win = np.zeros((N, K.N_H))
    win[:, 0:2] = u_s[:N]
    win[:, 2:4] = i_s[:N]
    win[:, 4] = 100.0
    win[:, 5:7] = i_s[:N]
    win[:, 7] = 0.8
    s = tun5.pso
    # the paper's round (50 x 200, every round of the "paper" preset) serially and with prange,
    # and a warm round of the default "realtime" preset (50 x iter_warm from the last round's swarm)
    for key, par, preset in (("pso_round_s", False, "paper"), ("pso_round_parallel_s", True, "paper"),
                             ("pso_round_warm_s", False, "realtime")):
        sw = Swarm(PsoTuning(**{**s.__dict__, "parallel": par, "preset": preset}))
        anchor = np.array(s.nominal)
        sw.round(win, p, anchor, 1)  # compile / warm; realtime: the cold first round
        times = []
        for _ in range(1 if quick else (15 if preset == "realtime" else 3)):
            t0 = time.perf_counter()
            sw.round(win, p, anchor, 1)
            times.append(time.perf_counter() - t0)
        res[key] = float(np.median(times))
    res["pso_model_step_ns"] = res["pso_round_s"] / (s.n_particles * (s.iter_max + 1) * N) * 1e9

    # plain numpy EKF on the same model
    ne = NumpyImEkf(pr, T_s, tun5.Q, tun5.R, tun5.P0)
    n_np = 300 if quick else 3000

    def run_np(n):
        for k in range(n):
            ne.step(i_s[k], u_s[k])

    res["numpy_ekf_step_us"] = _median_time(run_np, n_np, 3) * 1e6
    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:  # pragma: no cover - filterpy is a test dependency
        res["filterpy_ekf_step_us"] = math.nan
    else:
        ekf = ExtendedKalmanFilter(dim_x=5, dim_z=2, dim_u=2)
        ekf.x = np.zeros(5)
        ekf.P = np.diag(tun5.P0)
        ekf.Q = np.diag(tun5.Q)
        ekf.R = np.diag(tun5.R)
        H = ne.H

        def run_fp(n):
            for k in range(n):
                u = u_s[k]
                ekf.F = ne.F(ekf.x, u)
                ekf.x = ne.fx(ekf.x, u)
                ekf.P = ekf.F @ ekf.P @ ekf.F.T + ekf.Q
                ekf.update(i_s[k], HJacobian=lambda x: H, Hx=lambda x: H @ x)

        res["filterpy_ekf_step_us"] = _median_time(run_fp, n_np, 3) * 1e6
    res["numpy_vs_kernel_step"] = res["numpy_ekf_step_us"] / res["stf_step_us"]
    res["filterpy_vs_kernel_step"] = res["filterpy_ekf_step_us"] / res["stf_step_us"]
    res["replay_vs_numpy"] = res["replay_samples_per_s"] * res["numpy_ekf_step_us"] * 1e-6
    return res


if __name__ == "__main__":  # pragma: no cover
    for k, v in bench_im().items():
        print(f"{k:26s} {v:.4g}")


def bench_stf_pso_realtime(n: int = 20000, quick: bool = False) -> dict[str, float]:
    """Per-sample cost of ``Estimator.step`` (from Python, as the service calls it) while PSO
    rounds run: ``stf``, ``stf-pso`` in thread mode (the real-time default of ``create``) and in
    sync mode, fed at full speed with samples of the sim plant (im-stf-paper with the encoder
    speed, so that rounds are due every ``period`` samples once warmed up). Returns median,
    p99, mean and max (us) per variant, the rounds finished / dropped in process and thread mode,
    and ``process_vs_stf_*`` / ``thread_vs_stf_*`` (median, p99). The process- and thread-mode
    variants are paced at T_s in real time (n = 20000: 2 s), so that their rounds do run while
    they are measured."""
    from fluxtrack.core.signals import Sample
    from fluxtrack.estimators.base import create
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    if quick:
        n = min(n, 5000)
    sc = load_scenario("im-stf-paper")
    warm = 6000  # past the tracker's warm-up (window + 5 T_r)
    tr = run(sc.shortened((warm + n + 1) * sc.T_s), seed=1)
    samples = [Sample(float(tr.t[k]), k, (float(tr.i_s_ab[k, 0]), float(tr.i_s_ab[k, 1])),
                      (float(tr.u_s_ab[k, 0]), float(tr.u_s_ab[k, 1])), float(tr.w_M_enc[k]))
               for k in range(warm + n)]
    res: dict[str, float] = {}
    clock = time.perf_counter_ns
    from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes

    for key, name, realtime, mode in (("stf", "stf", True, None), ("stf_pso_process", "stf-pso", True, "process"),
                                      ("stf_pso_thread", "stf-pso", True, "thread"),
                                      ("stf_pso_sync", "stf-pso", False, "sync")):
        tun = None if mode is None else with_changes(default_im_tuning(sc.params, sc.T_s), pso={"mode": mode})
        est = create(name, sc.params, sc.T_s, tun, realtime=realtime)
        dt = np.empty(n)
        try:
            step = est.step
            for k in range(warm):
                step(samples[k])
            # thread mode is paced at T_s in real time, as serve is fed (its loop blocks in recv
            # between samples): fed at full speed the whole run is shorter than one round
            pace = realtime and name == "stf-pso"
            T_ns = sc.T_s * 1e9
            start = clock()
            for j in range(n):
                s = samples[warm + j]
                t0 = clock()
                step(s)
                t1 = clock()
                dt[j] = t1 - t0
                if pace:
                    ahead = start + (j + 1) * T_ns - t1
                    if ahead > 1e6:  # sleep (GIL released) once a millisecond ahead
                        time.sleep(ahead * 1e-9)
            if name == "stf-pso":
                if mode != "sync":
                    est.tracker.wait_idle(30.0)  # the last round in flight counts as done
                    est.tracker.poll()
                res[f"{key}_rounds"] = float(est.tracker.rounds)
                res[f"{key}_dropped"] = float(est.dropped_rounds)
        finally:
            est.close()
        dt *= 1e-3
        res[f"{key}_step_median_us"] = float(np.median(dt))
        res[f"{key}_step_p99_us"] = float(np.percentile(dt, 99))
        res[f"{key}_step_mean_us"] = float(dt.mean())
        res[f"{key}_step_max_us"] = float(dt.max())
    res["thread_vs_stf_median"] = res["stf_pso_thread_step_median_us"] / res["stf_step_median_us"]
    res["thread_vs_stf_p99"] = res["stf_pso_thread_step_p99_us"] / res["stf_step_p99_us"]
    res["process_vs_stf_median"] = res["stf_pso_process_step_median_us"] / res["stf_step_median_us"]
    res["process_vs_stf_p99"] = res["stf_pso_process_step_p99_us"] / res["stf_step_p99_us"]
    return res
