"""Dynamic particle-swarm tracking of R_s, L_s, J for the induction-machine STF (``stf-pso``).

The swarm (the paper's: 50 particles, 200 iterations, inertia w 0.9 -> 0.4, c1 = c2 = 2.05,
constriction chi = 2/|2 - phi - sqrt(phi^2 - 4 phi)| = 0.7298, penalty gamma = 0.2) searches
theta = (R_s, L_s, J) inside bounds derived from the nominal values (0.5x .. 2x)::

    v = chi (w v + c1 r1 (p_i - x) + c2 r2 (p_g - x)),  v clamped to [-v_max, v_max],
    x = clamp(x + v, lo, hi)

Fitness over a moving window of N samples (rows 0..N-1 of the filter's history: voltage,
measured current, speed reference, the filter's posterior state)::

    f(theta) = sum_k |i_s(k) - i_s_hat(k)|^2 / s_i^2
             + gamma * min_tau sum_k (w_ref(k) - w_hat(k; tau))^2 / s_w^2
             + sum_j ((theta_j - theta_now_j) / (prior_std theta_nom_j))^2

- i_s_hat: the adjustable electrical model (currents and rotor flux) with the candidate R_s,
  L_s, simulated open loop on the recorded voltages from the filter's posterior current and
  flux at the window start, driven by the speed reference (encoder speed where the samples
  carry one, else the filter's estimate; ``Estimate.speed_ref`` says which). Feeding the
  reference speed, not a simulated one, keeps the electrical fit free of J.
- w_hat: the mechanical model with the candidate J on the simulated torque,
  w_hat(k) = w_ref(0) + T n_p / J sum_{j<k} (tau_M_hat(j) - tau - B w_ref(j)/n_p); the constant
  load tau over the window is estimated jointly in closed form (linear least squares), so J is
  judged only on how the speed follows *changes* of the torque (acceleration against a known
  load is the only place J shows; a constant-torque ramp fits any J with a matching tau).
- s_i (the current-sensor noise std) and s_w (speed-reference scale) make both terms
  dimensionless, so gamma keeps the paper's meaning of a relative weight.
- The prior keeps the estimate where it is when the window does not inform a parameter (J at
  constant speed): its weight is ~1 for a 10 % move, negligible against an informative window
  (a 1 % R_s error costs ~10^2 in the current term at rated current).

Dynamic: each round first re-evaluates every personal best and the global best on the new
window, then iterates; the swarm's positions and velocities carry over between rounds. The
current parameters are particle 0's memory (a round never returns a worse point than them),
and 20 % of the swarm restarts at random points each round (random immigrants: a swarm that
has converged onto one point cannot see a jump otherwise).
Deterministic for a seed: the random numbers come from one seeded numpy Generator.

Runs beside the filter: ``ImParamTracker`` in ``mode="thread"`` hands window snapshots to a
worker thread (the numba kernel releases the GIL) and the filter polls for results between
samples; ``mode="sync"`` runs the round inline every ``period`` samples (deterministic, used by
tests, replay and the offline runner).
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from service.estimators.im_model import P_B, P_J, P_LM, P_LR, P_LS, P_NP, P_RR, P_RS, P_TS
from service.machines import ConfigError, InductionMachineParams


@dataclass(frozen=True)
class PsoSettings:
    """Swarm and window settings (the paper's defaults). Parameter order (R_s, L_s, J).

    window, period: samples in the fitness window and between rounds; lo, hi: bounds (ohm,
    H, kg m^2); v_frac: v_max as a fraction of (hi - lo); i_scale (A), w_scale (electrical
    rad/s): normalisation of the two fitness terms; prior_std: relative prior width per
    round; immigrants: fraction of the swarm restarted at random points each round; fit_psi0:
    fit the window's initial rotor flux (closed form) instead of trusting the filter's; j_min_dw:
    J is taken up only from windows whose speed reference spans at least this much (electrical
    rad/s; 0: always); estimate_ref: without an encoder speed the reference is the filter's own
    estimate, which depends on the tracked parameters (R_s and speed are jointly unobservable
    near standstill): "hold" skips those rounds (measured: "track" diverges on im-stf-paper),
    "track" runs them anyway; mode: "sync" (rounds inline: deterministic, blocks the sample
    loop ~0.17 s per round), "thread" (a worker thread: the real-time choice) or "auto" (thread
    for an estimator created for real time, sync otherwise: ``base.create(..., realtime=)``);
    parallel: prange over the particles.
    """

    n_particles: int = 50
    iter_max: int = 200
    w_max: float = 0.9
    w_min: float = 0.4
    c1: float = 2.05
    c2: float = 2.05
    gamma: float = 0.2
    window: int = 1000
    period: int = 250
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hi: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nominal: tuple[float, float, float] = (1.0, 1.0, 1.0)
    v_frac: float = 0.2
    i_scale: float = 1.0
    w_scale: float = 1.0
    prior_std: float = 0.1
    immigrants: float = 0.2
    fit_psi0: bool = True
    j_min_dw: float = 0.0
    estimate_ref: str = "hold"
    seed: int = 0
    mode: str = "auto"
    parallel: bool = False

    @property
    def chi(self) -> float:
        phi = self.c1 + self.c2
        return 2.0 / abs(2.0 - phi - math.sqrt(phi * phi - 4.0 * phi))

    def validate(self) -> None:
        if self.n_particles < 2 or self.iter_max < 1:
            raise ConfigError("pso: need at least 2 particles and 1 iteration")
        if self.c1 + self.c2 <= 4.0:
            raise ConfigError("pso: c1 + c2 must exceed 4 for the constriction factor")
        if self.window < 10 or self.period < 1:
            raise ConfigError("pso: window must be >= 10 samples and period >= 1")
        if self.estimate_ref not in ("hold", "track"):
            raise ConfigError(f"pso.estimate_ref must be 'hold' or 'track', got {self.estimate_ref!r}")
        if self.mode not in ("auto", "sync", "thread"):
            raise ConfigError(f"pso.mode must be 'auto', 'sync' or 'thread', got {self.mode!r}")
        for a, b in zip(self.lo, self.hi):
            if not 0.0 < a < b:
                raise ConfigError("pso: bounds must satisfy 0 < lo < hi")


def default_pso_settings(params: InductionMachineParams | None, T_s: float, sig_i: float) -> PsoSettings:
    """The paper's swarm, bounds 0.5x..2x the nominal (R_s, L_s, J) (L_s: at least the value where
    sigma is half the nominal), window N = 1000 samples,
    a round every N/4 samples (overlapping windows: a parameter jump is seen 4x sooner than with
    one round per window; measured on im-stf-paper: R_s settles in 0.10 s instead of 0.17 s), s_i = the current-sensor noise std (A), s_w = 1 % of the rated
    electrical speed (rad/s)."""
    if params is None:
        return PsoSettings()
    nom = (params.R_s, params.L_s, params.J)
    r = params.nominal()
    w_m_n = r.w_M_n * params.n_p
    s = PsoSettings()
    # J shows only where the drive accelerates the rotor: a window must see at least the speed
    # change the rated torque makes over a quarter of it (load steps under speed control move the
    # speed far less, and a constant-load fit would read them as inertia)
    j_min_dw = params.n_p * r.tau_n * s.window * T_s / (4.0 * params.J)
    # with L_m and L_r fixed, L_s < L_m^2 / L_r would make sigma negative (no machine): the lower
    # L_s bound keeps at least half the nominal leakage, sigma >= sigma_n / 2
    lo = [0.5 * v for v in nom]
    lo[1] = max(lo[1], params.L_m**2 / (params.L_r * (1.0 - 0.5 * params.sigma)))
    return PsoSettings(
        lo=tuple(lo), hi=tuple(2.0 * v for v in nom), nominal=nom,
        i_scale=float(sig_i), w_scale=0.01 * w_m_n, j_min_dw=float(j_min_dw),
    )


# --- compiled fitness and round ---------------------------------------------------------------
# cfg vector of the round
C_GAMMA, C_IS2, C_WS2, C_PRIOR, C_DISC, C_CHI, C_WMAX, C_WMIN, C_C1, C_C2 = range(10)
C_PSI0 = 10  # 1: fit the window's initial rotor flux (closed form, see fitness)
C_IT0, C_ITN = 11, 12  # first iteration of this call, iterations of the whole round (inertia schedule)
N_C = 13


@njit(cache=True, nogil=True)
def fitness(th0: float, th1: float, th2: float, pfix: np.ndarray, win: np.ndarray, n: int,
            cfg: np.ndarray, anchor: np.ndarray, nom: np.ndarray) -> float:
    """Fitness of (R_s, L_s, J) = (th0, th1, th2) on the window rows win[0:n] (im_kernels.H_*
    columns: u_a u_b i_a i_b w_ref x0..x5). Allocation-free.

    With cfg[C_PSI0] the window's initial rotor flux is fitted too, in closed form: with the
    speed sequence given the electrical model is linear in (i, psi), so the simulated current is
    i_hat(k) + G(k) d for a start-flux correction d, G(k) = d i_hat(k) / d psi_r_ab(0) propagated
    beside the model (forward Euler: a sensitivity needs no second-order accuracy). The best d
    leaves the residual sum |e|^2 - b^T A^-1 b, A = sum G^T G, b = sum G^T e."""
    R_s, L_s, J = th0, th1, th2
    R_r, L_r, L_m, n_p, B, T = pfix[P_RR], pfix[P_LR], pfix[P_LM], pfix[P_NP], pfix[P_B], pfix[P_TS]
    sig = 1.0 - L_m * L_m / (L_s * L_r)
    sLs = sig * L_s
    eta = L_m / (sLs * L_r)
    xi = (R_s * L_r * L_r + R_r * L_m * L_m) / (sLs * L_r * L_r)
    itr = R_r / L_r
    etr = eta * itr
    lmtr = L_m * itr
    isl = 1.0 / sLs
    kt = 1.5 * n_p * L_m / L_r
    heun = cfg[C_DISC] != 0.0
    ia, ib, pa, pb = win[0, 5], win[0, 6], win[0, 7], win[0, 8]
    w0 = win[0, 4]
    e_i = 0.0
    S = 0.0  # torque integral
    srr = 0.0
    srb = 0.0
    sbb = 0.0
    g = T * n_p / J
    h = 0.5 * T
    fit_psi0 = cfg[C_PSI0] != 0.0
    b0 = 0.0  # b = sum_k G_k^T e_k, A = sum_k G_k^T G_k (initial-flux projection)
    b1 = 0.0
    a00 = 0.0
    a01 = 0.0
    a11 = 0.0
    # sensitivity states to psi_a(0) (x*) and psi_b(0) (y*)
    xia, xib, xpa, xpb = 0.0, 0.0, 1.0, 0.0
    yia, yib, ypa, ypb = 0.0, 0.0, 0.0, 1.0
    for k in range(1, n):
        w = win[k - 1, 4]
        S += kt * (pa * ib - pb * ia) - B * w / n_p
        ua, ub = win[k, 0], win[k, 1]
        d0 = -xi * ia + etr * pa + eta * w * pb + isl * ua
        d1 = -xi * ib + etr * pb - eta * w * pa + isl * ub
        d2 = lmtr * ia - itr * pa - w * pb
        d3 = lmtr * ib - itr * pb + w * pa
        if heun:
            ja, jb, qa, qb = ia + T * d0, ib + T * d1, pa + T * d2, pb + T * d3
            e0 = -xi * ja + etr * qa + eta * w * qb + isl * ua
            e1 = -xi * jb + etr * qb - eta * w * qa + isl * ub
            e2 = lmtr * ja - itr * qa - w * qb
            e3 = lmtr * jb - itr * qb + w * qa
            ia += h * (d0 + e0)
            ib += h * (d1 + e1)
            pa += h * (d2 + e2)
            pb += h * (d3 + e3)
        else:
            ia += T * d0
            ib += T * d1
            pa += T * d2
            pb += T * d3
        ea = win[k, 2] - ia
        eb = win[k, 3] - ib
        e_i += ea * ea + eb * eb
        if fit_psi0:
            wp = win[k - 1, 4]
            q0 = -xi * xia + etr * xpa + eta * wp * xpb
            q1 = -xi * xib + etr * xpb - eta * wp * xpa
            q2 = lmtr * xia - itr * xpa - wp * xpb
            q3 = lmtr * xib - itr * xpb + wp * xpa
            xia += T * q0
            xib += T * q1
            xpa += T * q2
            xpb += T * q3
            q0 = -xi * yia + etr * ypa + eta * wp * ypb
            q1 = -xi * yib + etr * ypb - eta * wp * ypa
            q2 = lmtr * yia - itr * ypa - wp * ypb
            q3 = lmtr * yib - itr * ypb + wp * ypa
            yia += T * q0
            yib += T * q1
            ypa += T * q2
            ypb += T * q3
            b0 += xia * ea + xib * eb
            b1 += yia * ea + yib * eb
            a00 += xia * xia + xib * xib
            a01 += xia * yia + xib * yib
            a11 += yia * yia + yib * yib
        r = win[k, 4] - (w0 + g * S)
        b = g * k
        srr += r * r
        srb += r * b
        sbb += b * b
    e_w = srr - srb * srb / sbb if sbb > 0.0 else srr
    if fit_psi0:
        det = a00 * a11 - a01 * a01
        if det > 1e-12 * a00 * a11:
            # least-squares initial-flux correction: the residual left after the best psi_r(0)
            e_i -= (a11 * b0 * b0 - 2.0 * a01 * b0 * b1 + a00 * b1 * b1) / det
    if not math.isfinite(e_i) or not math.isfinite(e_w):
        return 1e300
    f = e_i / cfg[C_IS2] + cfg[C_GAMMA] * e_w / cfg[C_WS2]
    ps = cfg[C_PRIOR]
    if ps > 0.0:
        d = (th0 - anchor[0]) / (ps * nom[0])
        f += d * d
        d = (th1 - anchor[1]) / (ps * nom[1])
        f += d * d
        d = (th2 - anchor[2]) / (ps * nom[2])
        f += d * d
    return f


def _pso_round_impl(pos, vel, pbest, pbest_f, gbest, fbuf, r1, r2, lo, hi, vmax, cfg, pfix, win, n,
                    anchor, nom):
    S = pos.shape[0]
    iters = r1.shape[0]
    # re-evaluate the remembered bests on the new window (dynamic optimisation)
    for i in prange(S):
        pbest_f[i] = fitness(pbest[i, 0], pbest[i, 1], pbest[i, 2], pfix, win, n, cfg, anchor, nom)
    gi = 0
    for i in range(S):
        if pbest_f[i] < pbest_f[gi]:
            gi = i
    gf = pbest_f[gi]
    for d in range(3):
        gbest[d] = pbest[gi, d]
    chi, c1, c2 = cfg[C_CHI], cfg[C_C1], cfg[C_C2]
    wmax, wmin = cfg[C_WMAX], cfg[C_WMIN]
    it0, itn = cfg[C_IT0], cfg[C_ITN]
    for it in range(iters):
        w = wmax - (wmax - wmin) * (it0 + it) / itn
        for i in prange(S):
            for d in range(3):
                v = chi * (w * vel[i, d] + c1 * r1[it, i, d] * (pbest[i, d] - pos[i, d])
                           + c2 * r2[it, i, d] * (gbest[d] - pos[i, d]))
                if v > vmax[d]:
                    v = vmax[d]
                elif v < -vmax[d]:
                    v = -vmax[d]
                vel[i, d] = v
                x = pos[i, d] + v
                if x > hi[d]:
                    x = hi[d]
                elif x < lo[d]:
                    x = lo[d]
                pos[i, d] = x
            fbuf[i] = fitness(pos[i, 0], pos[i, 1], pos[i, 2], pfix, win, n, cfg, anchor, nom)
        # synchronous best update after the particle loop: deterministic with prange
        for i in range(S):
            if fbuf[i] < pbest_f[i]:
                pbest_f[i] = fbuf[i]
                for d in range(3):
                    pbest[i, d] = pos[i, d]
                if fbuf[i] < gf:
                    gf = fbuf[i]
                    for d in range(3):
                        gbest[d] = pos[i, d]
    return gf


pso_round = njit(cache=True, nogil=True)(_pso_round_impl)
pso_round_parallel = njit(cache=True, nogil=True, parallel=True)(_pso_round_impl)


class Swarm:
    """Swarm state and one seeded Generator; ``round(win, pfix, anchor)`` -> (theta, fitness)."""

    def __init__(self, s: PsoSettings, seed: int | None = None) -> None:
        s.validate()
        self.s = s
        self.rng = np.random.default_rng(s.seed if seed is None else seed)
        S = s.n_particles
        self.lo = np.array(s.lo, float)
        self.hi = np.array(s.hi, float)
        self.nom = np.array(s.nominal, float)
        self.vmax = s.v_frac * (self.hi - self.lo)
        self.pos = np.empty((S, 3))
        self.vel = np.empty((S, 3))
        self.pbest = np.empty((S, 3))
        self.pbest_f = np.full(S, np.inf)
        self.gbest = np.empty(3)
        self.fbuf = np.empty(S)
        self.r1 = np.empty((s.iter_max, S, 3))
        self.r2 = np.empty((s.iter_max, S, 3))
        self.cfg = np.zeros(N_C)
        self.cfg[C_GAMMA] = s.gamma
        self.cfg[C_IS2] = s.i_scale**2
        self.cfg[C_WS2] = s.w_scale**2
        self.cfg[C_PRIOR] = s.prior_std
        self.cfg[C_CHI] = s.chi
        self.cfg[C_WMAX], self.cfg[C_WMIN] = s.w_max, s.w_min
        self.cfg[C_C1], self.cfg[C_C2] = s.c1, s.c2
        self.cfg[C_PSI0] = 1.0 if s.fit_psi0 else 0.0
        self.started = False
        self.rounds = 0

    def _start(self, anchor: np.ndarray) -> None:
        S = self.s.n_particles
        self.pos[:] = self.lo + (self.hi - self.lo) * self.rng.random((S, 3))
        self.pos[0] = np.clip(anchor, self.lo, self.hi)  # one particle at the current estimate
        self.vel[:] = self.vmax * (2.0 * self.rng.random((S, 3)) - 1.0) * 0.1
        self.pbest[:] = self.pos
        self.started = True

    def round(self, win: np.ndarray, pfix: np.ndarray, anchor: np.ndarray, disc: int) -> tuple[np.ndarray, float]:
        """One dynamic round on the window rows ``win`` (N x N_H); anchor: current (R_s, L_s, J)."""
        anchor = np.ascontiguousarray(anchor, dtype=float)
        if not self.started:
            self._start(anchor)
        # the current parameters compete as particle 0's memory: a round never returns a
        # point worse than them on this window (the filter keeps its parameters if nothing fits better)
        self.pbest[0] = np.clip(anchor, self.lo, self.hi)
        # random immigrants: a converged swarm has collapsed onto one point and would never see
        # a parameter jump, so a fraction of it restarts at random points every round
        n_imm = int(round(self.s.immigrants * self.s.n_particles))
        if self.rounds > 0 and n_imm > 0:
            S = self.s.n_particles
            idx = 1 + (np.arange(n_imm) + self.rounds * n_imm) % (S - 1)
            self.pos[idx] = self.lo + (self.hi - self.lo) * self.rng.random((n_imm, 3))
            self.vel[idx] = 0.0
            self.pbest[idx] = self.pos[idx]
        self.rng.random(out=self.r1)
        self.rng.random(out=self.r2)
        self.cfg[C_DISC] = float(disc)
        n = win.shape[0]
        fn = pso_round_parallel if self.s.parallel else pso_round
        self.cfg[C_IT0], self.cfg[C_ITN] = 0.0, float(self.s.iter_max)
        gf = fn(self.pos, self.vel, self.pbest, self.pbest_f, self.gbest, self.fbuf, self.r1, self.r2,
                self.lo, self.hi, self.vmax, self.cfg, pfix, win, n, anchor, self.nom)
        self.rounds += 1
        theta = self.gbest.copy()
        if self.s.j_min_dw > 0.0 and np.ptp(win[:, 4]) < self.s.j_min_dw:
            theta[2] = anchor[2]  # J is not observable in this window: keep it
        return theta, float(gf)


class ImParamTracker:
    """Runs swarm rounds on window snapshots, inline (``sync``) or in a worker thread.

    ``submit(win, pfix, anchor, disc)`` starts a round (thread mode: if the worker is idle,
    else the snapshot is dropped and counted in ``dropped``; sync mode: runs now). ``poll()`` returns the newest finished
    (theta, fitness) once, or None. Results are handed over through a one-slot mailbox; the
    filter applies them between samples.
    """

    def __init__(self, s: PsoSettings, mode: str | None = None) -> None:
        self.s = s
        self.swarm = Swarm(s)
        mode = s.mode if mode is None else mode
        self.mode = "sync" if mode == "auto" else mode  # a tracker on its own: deterministic
        self._result: tuple[np.ndarray, float] | None = None
        self._lock = threading.Lock()
        self._busy = threading.Event()
        self._job: tuple | None = None
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.dropped = 0
        self.last_fitness = math.nan

    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._worker, name="im-pso", daemon=True)
            self._thread.start()

    def _worker(self) -> None:
        # the sample loop must win any competition for a core: the worker runs at the lowest
        # priority (Linux: setpriority on the thread id affects this thread only; no privilege
        # needed to lower it). A round then takes longer when the machine is busy, never a sample.
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except (AttributeError, OSError):  # pragma: no cover - not Linux
            pass
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._stop:
                return
            job = self._job
            self._job = None
            if job is not None:
                res = self.swarm.round(*job)
                with self._lock:
                    self._result = res
            self._busy.clear()

    @property
    def busy(self) -> bool:
        return self._busy.is_set()

    def submit(self, win: np.ndarray, pfix: np.ndarray, anchor: np.ndarray, disc: int) -> bool:
        if self.mode == "sync":
            self._result = self.swarm.round(win, pfix, anchor, disc)
            return True
        if self._busy.is_set():
            self.dropped += 1
            return False
        self._ensure_thread()
        self._busy.set()
        self._job = (win.copy(), pfix.copy(), np.array(anchor, float), disc)
        self._wake.set()
        return True

    def poll(self) -> tuple[np.ndarray, float] | None:
        if self._result is None:
            return None
        with self._lock:
            res, self._result = self._result, None
        if res is not None:
            self.last_fitness = res[1]
        return res

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Thread mode: wait until the worker has finished its round (bounded)."""
        import time

        deadline = time.monotonic() + timeout
        while self._busy.is_set():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
