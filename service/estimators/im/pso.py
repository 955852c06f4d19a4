"""Dynamic particle-swarm tracking of R_s, L_s, J (and the inverter's voltage error V_dt) for the
induction-machine STF (``stf-pso``).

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
- the window's initial rotor flux and the inverter's voltage error V_dt are fitted in closed
  form inside every evaluation (``fit_batch``): the simulated currents are linear in both, so R_s, L_s
  are judged with them profiled out (V_dt held where the current turns less than a 60 degree
  sector, and tied to the filter's by a ridge); each round hands its V_dt to the filter.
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

Adoption is guarded (``ImParamTracker.run_round``): a change test restarts the window at a
parameter change (no round fits one parameter set to data from both sides of a jump), a trust
region limits each round's step, a round's answer is taken up only once the next round has
found it significantly better on samples it had not seen, and the filter takes up with the new
parameters the state it would have had with them since the window start (re-filtered). Measured
on im-stf-paper before the guard: a round across the R_s/J jump returned R_s +33 %, L_s +16 %
(sigma L_s +100 %), a 1.2 rad/s speed spike sensored, divergence sensorless.

Runs beside the filter: ``ImParamTracker`` in ``mode="thread"`` hands window snapshots to a
worker thread (the numba kernel releases the GIL) and the filter polls for results between
samples; ``mode="sync"`` runs the round inline every ``period`` samples (deterministic, used by
tests, replay and the offline runner).
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from fluxtrack.core.cpus import worker_placement
from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.im import model as M
from fluxtrack.estimators.im.model import (P_B, P_IBAND, P_J, P_LM, P_LR, P_LS, P_NP, P_RR, P_RS, P_TS,
                                           P_VDT)
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import ImParams


# named settings of the swarm's effort: "realtime" (default) = 50 x iter_cold in the first round,
# then 50 x iter_warm from the warm swarm (a round's CPU time ~1/18th: it fits the period between
# rounds at 10 kHz, see README "Real time"); "paper" = the paper's 50 x 200 in every round
PSO_PRESETS = ("realtime", "paper")


@dataclass(frozen=True)
class PsoTuning:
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
    loop ~0.17 s per round), "thread" (a worker thread), "process" (a worker process on the other
    core, the window handed over in shared memory: no GIL shared with the sample loop; the
    real-time choice) or "auto" (process for an estimator created for real time, sync otherwise:
    ``base.create(..., realtime=)``); parallel: prange over the particles; preset: "realtime"
    (default: the first round runs iter_cold iterations, every later one iter_warm (each at most
    iter_max), the swarm warm-started from the last round: positions, velocities and personal bests
    carried over, the current parameters as particle 0's memory) or "paper" (iter_max every round,
    the paper's 50 x 200). The first round needs no more than a few warm rounds' work: the trust
    region takes at most step_frac of a scale per round whatever the swarm found, and the later
    rounds go on from its swarm (measured: iter_cold 40 and 200 agree to 3 digits on im-stf-paper,
    im-load-step and im-low-speed-reversal, seeds 1-3; 40 costs 1/5th, and the worker loads its
    kernels before the first round: `_warm_up`). Measured with the voltage-error fit, seeds 1-3: the
    two presets agree to 3-4 digits on im-stf-paper, im-load-step and im-low-speed-reversal, at
    1/17th of the CPU (22 vs 360 ms a round then; 6.5 vs 116 ms with the batch fitness). Before it,
    one seed had made "paper" look 3.2x better through the loaded reversal; over five seeds both
    diverged there in some (R_s absorbing the dead time).

    fit_vdt: fit the inverter's voltage error V_dt in closed form in every fitness evaluation
    (profiled out, so that R_s does not absorb it) and hand the round's V_dt to the filter, which
    subtracts V_dt ``model.dead_time_shape(i)`` from the reported voltage; vdt_max (V): the largest
    |V_dt| taken up (default_pso_tuning: 5x the voltage-error scale of the filter's Q, 5 % of the
    rated peak voltage); vdt_prior (V): the width of the ridge that ties a round's V_dt to the
    filter's (``_fit``; default_pso_tuning: prior_std x that scale; 0: none). V_dt is held (not
    fitted: the ridge made stiff) in a round whose window turns the current vector by less than
    one 60 degree sector: there each phase keeps its sign, the error is a constant vector like an
    R_s i of a near-DC current, and the two cannot be told apart (``held_V_dt``).

    l_s_moves: what a tracked L_s step is, ``model.moved_inductances``: "main" (default) the main
    flux's, the magnetising inductance L_m^2 / L_r taking it with the leakage sigma L_s kept (what
    saturation and a wrong L_m in the file do: the realistic scenarios' errors); "leakage" the
    paper's reading, L_m, L_r, R_r fixed and the leakage sigma L_s taking the whole step. Measured on im-real-low-speed with the
    rounds on the encoder (offline closed loop, sensorless filter): "leakage" took L_s to 0.93x
    in a few rounds, which halves the leakage, and the speed estimate ran to the aliasing limit;
    the filter with that same L_s through L_m instead stays on the machine (README "Accuracy").

    track_r_r: also track the rotor resistance, as R_R = R_r (L_m / L_r)^2 (the inverse-Gamma
    circuit's: the same in every equivalent circuit, and kept by a main-flux L_s step), theta's
    fourth column, judged with R_s and L_s on the current term, trust-region scale ``R_R_STEP``
    R_R. Off by default: offline it took the file's R_r x0.8 to the plant's within 1 % and cut the
    realistic scenarios' speed error (im-real-start 0.45-0.55 against 0.61-0.64 rad/s RMS, seeds
    1-3), but in serve over CAN one run each of im-real-start and im-real-start-reversal got worse
    (0.531 against 0.466, 1.49 against 0.73), and one offline seed of im-real-start-reversal
    diverged (9.0 rad/s RMS) (README "R_R tracked"). Off, the swarm searches (R_s, L_s, J) with
    the filter's R_r exactly as before.

    Adoption guard (``ImParamTracker.run_round``; all three derived, none per scenario):
    scale: the parameters' own scales (R_s, L_s, J, R_R; 0: nominal): L_s's is the leakage sigma L_s
    (what an L_s step moves in the paper's reading; with l_s_moves "main" a cautious step of
    1.4 % of L_s per round: measured with L_m^2 / L_r as the scale, L_s ran to its lower bound at
    6 rad/s and a sensorless start-up spiked, and im-stf-paper's R_s jump was half taken by L_s);
    step_frac: trust region, the largest step of one round per scale (the whole step vector is
    shortened, keeping its direction); accept_alpha: a round's R_s, L_s are taken up only if they
    explain the newest ``period`` samples better than the current ones with this significance
    (likelihood ratio, chi-square with 2 dof, on the residual level of the new fit); change_alpha:
    false-alarm probability of the change test: the current parameters' per-sample residual on
    the newest ``period`` samples against the older part of the window (an F test); on a change
    the window restarts at the change point (located to ``period / 5`` samples) and no round
    runs before ``period`` samples after it are recorded.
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
    lo: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    hi: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    nominal: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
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
    scale: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    step_frac: float = 0.1
    accept_alpha: float = 0.01
    change_alpha: float = 1e-6
    preset: str = "realtime"
    iter_warm: int = 10
    iter_cold: int = 40
    fit_vdt: bool = True
    vdt_max: float = math.inf
    vdt_prior: float = 0.0
    l_s_moves: str = "main"
    track_r_r: bool = False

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
        if self.mode not in ("auto", "sync", "thread", "process"):
            raise ConfigError(f"pso.mode must be 'auto', 'sync', 'thread' or 'process', got {self.mode!r}")
        for name in ("iter_warm", "iter_cold"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(f"pso.{name} must be a positive integer, got {v!r}")
        for name in ("vdt_max", "vdt_prior"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0.0 and not math.isnan(v)):
                raise ConfigError(f"pso.{name} must be a non-negative number of volts, got {v!r}")
        if self.l_s_moves not in ("main", "leakage"):
            raise ConfigError(f"pso.l_s_moves must be 'main' or 'leakage', got {self.l_s_moves!r}")
        if self.preset not in PSO_PRESETS:
            raise ConfigError(f"pso.preset must be one of {', '.join(PSO_PRESETS)}, got {self.preset!r}")
        for a, b in zip(self.lo, self.hi):
            if not 0.0 < a < b:
                raise ConfigError("pso: bounds must satisfy 0 < lo < hi")
        if not (math.isfinite(self.step_frac) and self.step_frac > 0.0):
            raise ConfigError(f"pso.step_frac must be a positive number, got {self.step_frac!r}")
        for name in ("accept_alpha", "change_alpha"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 < v < 1.0):
                raise ConfigError(f"pso.{name} must be a probability in (0, 1), got {v!r}")
        for name in ("lo", "hi", "nominal", "scale"):
            if len(getattr(self, name)) != N_TH:
                raise ConfigError(f"pso.{name} needs {N_TH} values (R_s, L_s, J, R_R), got {len(getattr(self, name))}")
        if min(self.scale) < 0.0:
            raise ConfigError("pso.scale needs non-negative values (R_s, L_s, J, R_R)")

    @property
    def step_scale(self) -> tuple[float, ...]:
        """Scales of the trust region (ohm, H, kg m^2, ohm: R_s, L_s, J, R_R): ``scale``, or the
        nominal values."""
        return tuple(c if c > 0.0 else n for c, n in zip(self.scale, self.nominal))


R_R_STEP = 0.2
"""R_R's trust-region scale as a fraction of R_R (a round moves it at most step_frac x this: 2 %).
One round's R_R is the least certain of the four: it shows only under load, through the slip, and
trades off against L_m^2 / L_r (T_r = L_M / R_R) and J in a transient. 2 % a round still follows
any rotor heating (80 % a second at 10 kHz). Chosen from a measurement (README "R_R tracked"),
offline closed loop with the rounds on the encoder, seeds 1-3, made while the tracked quantity
was still the file's R_r: 0.2 against 0.14, 0.5 and 1.0 (R_r's own scale, as R_s has): the loaded
reversal of im-real-start-reversal 0.54-0.65 rad/s RMS at 0.2, 0.69-1.87 at 0.5, 1.54-1.70 at
1.0; im-stf-paper's 2 -> 80 rad/s transition 0.09-0.11 at 0.2 and 0.5, 0.09-0.39 at 1.0. With R_R
at 0.2: im-real-start-reversal 0.81-0.99 in two seeds and 9.0 (diverged) in the third. A tuned
constant of the option, the same for every machine and scenario."""


def default_pso_tuning(params: ImParams | None, T_s: float, sig_i: float) -> PsoTuning:
    """The paper's swarm, bounds 0.5x..2x the nominal (R_s, L_s, J) (L_s: at least the value where
    the magnetising inductance L_m^2 / L_r is half the nominal, an L_s step being the main flux's:
    ``PsoTuning.l_s_moves``), window N = 1000 samples,
    a round every N/4 samples (overlapping windows: a parameter jump is seen 4x sooner than with
    one round per window; measured on im-stf-paper: R_s settles in 0.10 s instead of 0.17 s),
    s_i = the current-sensor noise std (A), s_w = 1 % of the rated electrical speed (rad/s);
    trust-region scales R_s, sigma L_s, J, R_R_STEP R_R, a step of at most 10 % of them per round (R_s 20 % off, its temperature range
    in the filter tuning, is followed in two rounds)."""
    if params is None:
        return PsoTuning()
    R_R = M.inverse_gamma_R_R.py_func(params.R_r, params.L_m, params.L_r)
    nom = (params.R_s, params.L_s, params.J, R_R)
    r = params.nominal()
    w_m_n = r.w_M_n * params.n_p
    s = PsoTuning()
    # J shows only where the drive accelerates the rotor: a window must see at least the speed
    # change the rated torque makes over a quarter of it (load steps under speed control move the
    # speed far less, and a constant-load fit would read them as inertia)
    j_min_dw = params.n_p * r.tau_n * s.window * T_s / (4.0 * params.J)
    # an L_s step moves the magnetising inductance L_M = L_m^2 / L_r, the leakage kept
    # (l_s_moves "main"): L_M stays above half its nominal value
    L_M = params.L_m**2 / params.L_r
    lo = [0.5 * v for v in nom]
    lo[1] = max(lo[1], params.L_s - 0.5 * L_M)
    return PsoTuning(
        lo=tuple(lo), hi=tuple(2.0 * v for v in nom), nominal=nom,
        i_scale=float(sig_i), w_scale=0.01 * w_m_n, j_min_dw=float(j_min_dw),
        # the voltage-error scale of the filter's Q (tuning.DEAD_TIME_VOLT_FRAC: 1 % of u_n)
        vdt_max=5.0 * 0.01 * r.u_n, vdt_prior=s.prior_std * 0.01 * r.u_n,
        scale=(params.R_s, params.sigma * params.L_s, params.J, R_R_STEP * R_R),
    )


# --- compiled fitness and round ---------------------------------------------------------------
# the tracked parameters, in this order in every theta: R_s (ohm), L_s (H), J (kg m^2) and the
# rotor resistance as the inverse-Gamma circuit has it, R_R = R_r (L_m / L_r)^2 (ohm): the same in
# every equivalent circuit of the machine and kept by a main-flux L_s step (model.moved_inductances),
# so a particle's R_R means the same before and after a take-up; the file's R_r follows from it
TH_RS, TH_LS, TH_J, TH_RR = range(4)
N_TH = 4
TH_ELECTRICAL = (TH_RS, TH_LS, TH_RR)  # judged on the current term; J on the speed term
# cfg vector of the round
C_GAMMA, C_IS2, C_WS2, C_PRIOR, C_DISC, C_CHI, C_WMAX, C_WMIN, C_C1, C_C2 = range(10)
C_PSI0 = 10  # 1: fit the window's initial rotor flux (closed form, see fitness)
C_IT0, C_ITN = 11, 12  # first iteration of this call, iterations of the whole round (inertia schedule)
C_VDT = 13  # 1: fit the inverter's voltage error V_dt (closed form, see fitness)
C_VLAM = 14  # ridge weight of V_dt - V_dt(now) in the current residual (A^2 / V^2; 0: none)
C_LMAIN = 15  # 1: an L_s step is the main flux's (L_m, L_r, R_r move with it: model.moved_inductances)
C_TRR = 16  # 1: R_R is searched (theta's last column); 0: the filter's R_r as it is
N_C = 17


@njit(cache=True, nogil=True, inline="always")
def _euler(ia, ib, pa, pb, w, ua, ub, T, xi, etr, eta, lmtr, itr, isl):
    """One forward-Euler step of the electrical model (the fitness's sensitivities)."""
    d0, d1, d2, d3 = M.electrical(ia, ib, pa, pb, w, ua, ub, xi, etr, eta, lmtr, itr, isl)
    return ia + T * d0, ib + T * d1, pa + T * d2, pb + T * d3


# rows of the batch fitness's scratch (N_Z x particles, one row per quantity: the particle loop
# runs over contiguous rows, which the compiler vectorises)
(Z_XI, Z_ETR, Z_ETA, Z_LMTR, Z_ITR, Z_ISL, Z_G,  # model coefficients, T n_p / J
 Z_IA, Z_IB, Z_PA, Z_PB,  # simulated current and rotor flux
 Z_XIA, Z_XIB, Z_XPA, Z_XPB,  # sensitivity to psi_a(0) (to psi_b(0): its quarter turn)
 Z_VIA, Z_VIB, Z_VPA, Z_VPB,  # sensitivity to V_dt
 Z_S, Z_EI, Z_B0, Z_B1, Z_B2, Z_A00, Z_A02, Z_A12, Z_A22, Z_SRR, Z_SRK,
 Z_LM, Z_LR) = range(32)  # the particle's L_m, L_r (the torque's; model.moved_inductances)
N_Z = 32
ZW = 64  # particles per chunk: the scratch's row length, a compile-time constant (the compiler
# then proves the rows apart and vectorises the particle loop)


@njit(cache=True, nogil=True, inline="always", fastmath={'contract'})
def _advance(z, s, heun, w, ua, ub, ma, mb, sa, sb, bw, wr, k, T, h, n_p):
    """Particle s of ``fit_batch`` one sample on: its model, sensitivities and sums (z rows Z_*)."""
    xi, etr, eta = z[Z_XI * ZW + s], z[Z_ETR * ZW + s], z[Z_ETA * ZW + s]
    lmtr, itr, isl = z[Z_LMTR * ZW + s], z[Z_ITR * ZW + s], z[Z_ISL * ZW + s]
    ia, ib, pa, pb = z[Z_IA * ZW + s], z[Z_IB * ZW + s], z[Z_PA * ZW + s], z[Z_PB * ZW + s]
    S = z[Z_S * ZW + s] + M.torque(ia, ib, pa, pb, n_p, z[Z_LM * ZW + s], z[Z_LR * ZW + s]) - bw  # the torque integral
    d0, d1, d2, d3 = M.electrical(ia, ib, pa, pb, w, ua, ub, xi, etr, eta, lmtr, itr, isl)
    if heun:
        e0, e1, e2, e3 = M.electrical(ia + T * d0, ib + T * d1, pa + T * d2, pb + T * d3, w, ua, ub,
                                      xi, etr, eta, lmtr, itr, isl)
        ia += h * (d0 + e0)
        ib += h * (d1 + e1)
        pa += h * (d2 + e2)
        pb += h * (d3 + e3)
    else:
        ia += T * d0
        ib += T * d1
        pa += T * d2
        pb += T * d3
    z[Z_IA * ZW + s], z[Z_IB * ZW + s], z[Z_PA * ZW + s], z[Z_PB * ZW + s] = ia, ib, pa, pb
    z[Z_S * ZW + s] = S
    ea = ma - ia
    eb = mb - ib
    z[Z_EI * ZW + s] += ea * ea + eb * eb
    xa, xb, xc, xd = _euler(z[Z_XIA * ZW + s], z[Z_XIB * ZW + s], z[Z_XPA * ZW + s], z[Z_XPB * ZW + s],
                            w, 0.0, 0.0, T, xi, etr, eta, lmtr, itr, isl)
    va, vb, vc, vd = _euler(z[Z_VIA * ZW + s], z[Z_VIB * ZW + s], z[Z_VPA * ZW + s], z[Z_VPB * ZW + s],
                            w, -sa, -sb, T, xi, etr, eta, lmtr, itr, isl)
    z[Z_XIA * ZW + s], z[Z_XIB * ZW + s], z[Z_XPA * ZW + s], z[Z_XPB * ZW + s] = xa, xb, xc, xd
    z[Z_VIA * ZW + s], z[Z_VIB * ZW + s], z[Z_VPA * ZW + s], z[Z_VPB * ZW + s] = va, vb, vc, vd
    # the psi_b(0) column is (-xb, xa): orthogonal to (xa, xb), of the same norm
    z[Z_B0 * ZW + s] += xa * ea + xb * eb
    z[Z_B1 * ZW + s] += xa * eb - xb * ea
    z[Z_A00 * ZW + s] += xa * xa + xb * xb
    z[Z_B2 * ZW + s] += va * ea + vb * eb
    z[Z_A22 * ZW + s] += va * va + vb * vb
    z[Z_A02 * ZW + s] += xa * va + xb * vb
    z[Z_A12 * ZW + s] += xa * vb - xb * va
    r = wr - z[Z_G * ZW + s] * S
    z[Z_SRR * ZW + s] += r * r
    z[Z_SRK * ZW + s] += r * k


@njit(cache=True, nogil=True, fastmath={'contract'})
def _fit_chunk(th: np.ndarray, c0: int, m: int, pfix: np.ndarray, win: np.ndarray, n: int, cfg: np.ndarray,
               anchor: np.ndarray, nom: np.ndarray, f_out: np.ndarray, v_out: np.ndarray, z: np.ndarray) -> None:
    """``fit_batch`` for the particles c0 .. c0 + m - 1 (m <= ZW)."""
    L_r0, L_m0, L_s0, n_p, B, T = pfix[P_LR], pfix[P_LM], pfix[P_LS], pfix[P_NP], pfix[P_B], pfix[P_TS]
    R_r0, i_band = pfix[P_RR], pfix[P_IBAND]
    main = cfg[C_LMAIN]
    trr = cfg[C_TRR] != 0.0
    heun = cfg[C_DISC] != 0.0
    h = 0.5 * T
    for s in range(m):
        R_s, L_s, J = th[c0 + s, TH_RS], th[c0 + s, TH_LS], th[c0 + s, TH_J]
        # the particle's R_R in the file's circuit (not searched: the filter's R_r as it is)
        R_r_now = M.rotor_resistance_of(th[c0 + s, TH_RR], L_m0, L_r0) if trr else R_r0
        L_m, L_r, R_r = M.moved_inductances(L_s, L_s0, L_m0, L_r0, R_r_now, main)
        z[Z_LM * ZW + s], z[Z_LR * ZW + s] = L_m, L_r
        coef = M.coefficients(R_s, L_s, R_r, L_r, L_m, n_p, J, B)
        for j in range(6):  # xi, eta/T_r, eta, L_m/T_r, 1/T_r, 1/(sigma L_s): rows Z_XI .. Z_ISL
            z[(Z_XI + j) * ZW + s] = coef[j]
        z[Z_G * ZW + s] = T * n_p / J
        # the window's first posterior current and flux (the flux in the particle's referral:
        # (L_m / L_r) psi_r stays, as in ImParamTracker._refilter); psi_a(0)'s sensitivity
        kr = (L_m0 / L_r0) / (L_m / L_r)
        for j in range(4):
            z[(Z_IA + j) * ZW + s] = win[0, 5 + j] * (kr if j >= 2 else 1.0)
            z[(Z_XIA + j) * ZW + s] = 1.0 if j == 2 else 0.0
        for j in range(Z_VIA, Z_LM):
            z[j * ZW + s] = 0.0
    w0 = win[0, 4]
    for k in range(1, n):
        w = win[k - 1, 4]
        bw = B * w / n_p
        ua, ub = win[k, 0], win[k, 1]
        ma, mb = win[k, 2], win[k, 3]
        # the voltage error over [t_{k-1}, t_k) follows the filter's current at t_{k-1}
        sa, sb = M.dead_time_shape(win[k - 1, 5], win[k - 1, 6], i_band)
        wr = win[k, 4] - w0
        # the discretisation's branch outside the particle loop (it vectorises without it)
        if heun:
            for s in range(m):
                _advance(z, s, True, w, ua, ub, ma, mb, sa, sb, bw, wr, k, T, h, n_p)
        else:
            for s in range(m):
                _advance(z, s, False, w, ua, ub, ma, mb, sa, sb, bw, wr, k, T, h, n_p)
    # sum of k^2 for k = 1 .. n-1: the speed term's regressor of the constant load, over g^2
    skk = (n - 1) * n * (2 * n - 1) / 6.0
    fit_psi0 = cfg[C_PSI0] != 0.0
    fit_v = cfg[C_VDT] != 0.0
    lam = cfg[C_VLAM]
    v0 = pfix[P_VDT]
    ps = cfg[C_PRIOR]
    for s in range(m):
        e_i = z[Z_EI * ZW + s]
        srk = z[Z_SRK * ZW + s]
        e_w = z[Z_SRR * ZW + s] - srk * srk / skk if skk > 0.0 else z[Z_SRR * ZW + s]
        b0, b1, b2 = z[Z_B0 * ZW + s], z[Z_B1 * ZW + s], z[Z_B2 * ZW + s]
        a00, a02, a12, a22 = z[Z_A00 * ZW + s], z[Z_A02 * ZW + s], z[Z_A12 * ZW + s], z[Z_A22 * ZW + s]
        v_dt = math.nan
        solved = False
        if fit_v:
            a22 += lam
            b2 += lam * v0
            e_i += lam * v0 * v0
        if fit_psi0 and fit_v:
            # A = [[a00, 0, a02], [0, a00, a12], [a02, a12, a22]]: its Schur complement in V_dt
            sc = a22 - (a02 * a02 + a12 * a12) / a00 if a00 > 0.0 else 0.0
            if a00 > 0.0 and sc > 1e-9 * a22:
                v_dt = (b2 - (a02 * b0 + a12 * b1) / a00) / sc
                d0_ = (b0 - a02 * v_dt) / a00
                d1_ = (b1 - a12 * v_dt) / a00
                e_i -= b0 * d0_ + b1 * d1_ + b2 * v_dt
                solved = True
        elif fit_v and a22 > 0.0:
            v_dt = b2 / a22
            e_i -= b2 * v_dt
            solved = True
        if fit_psi0 and not solved and a00 > 0.0:
            # least-squares initial-flux correction: the residual left after the best psi_r(0)
            e_i -= (b0 * b0 + b1 * b1) / a00
        if not math.isfinite(e_i) or not math.isfinite(e_w):
            f_out[c0 + s] = 1e300
            v_out[c0 + s] = math.nan
            continue
        f = e_i / cfg[C_IS2] + cfg[C_GAMMA] * e_w / cfg[C_WS2]
        if ps > 0.0:
            for j in range(N_TH):
                d = (th[c0 + s, j] - anchor[j]) / (ps * nom[j])
                f += d * d
        f_out[c0 + s] = f
        v_out[c0 + s] = v_dt


@njit(cache=True, nogil=True)
def fit_batch(th: np.ndarray, m: int, pfix: np.ndarray, win: np.ndarray, n: int, cfg: np.ndarray,
              anchor: np.ndarray, nom: np.ndarray, f_out: np.ndarray, v_out: np.ndarray, z: np.ndarray) -> None:
    """(fitness, V_dt) of the first m rows of th ((R_s, L_s, J, R_R) each) on the window rows win[0:n]
    (im_kernels.H_* columns: u_a u_b i_a i_b w_ref x0..x5) into f_out[:m], v_out[:m]; z: scratch
    (N_Z * ZW). Allocation-free. The particles advance together sample by sample (the window's
    reads and the dead-time shape once per sample, the particle loop vectorised).

    With the speed sequence given, the electrical model is linear in (i, psi) and in its voltage,
    so two corrections are fitted in closed form beside the simulation: with cfg[C_PSI0] the
    window's initial rotor flux d (the simulated current is i_hat(k) + G(k) d, G(k) = d i_hat(k) /
    d psi_r_ab(0) propagated beside the model), with cfg[C_VDT] the inverter's voltage error V_dt
    (the machine sees u - V_dt s(i), s = ``model.dead_time_shape`` of the filter's current, so
    i_hat(k) + g(k) V_dt with g = d i_hat / d V_dt); forward Euler for the sensitivities (they
    need no second-order accuracy). The model commutes with a quarter turn of the stator frame
    (an isotropic machine), so the sensitivity to psi_b(0) is that to psi_a(0) turned by 90
    degrees: G's columns are orthogonal and of equal norm, and only one is propagated. The best
    corrections leave the residual sum |e|^2 - b^T A^-1 b, A = sum G^T G, b = sum G^T e over the
    stacked columns. V_dt is NaN where it is not fitted or the window does not tell it apart from
    the flux correction (A singular). V_dt carries a ridge lam (V_dt - V_now)^2 (cfg[C_VLAM] =
    s_i^2 / vdt_prior^2, V_now the filter's): it is the inverter's and drifts slowly, so where a
    window cannot tell it from R_s (near-DC currents, low speed), a change of the currents is
    R_s's (measured without: a 20 % R_s jump at 2 rad/s was half taken for a voltage error, the
    speed error after it 1.7x). Profiling V_dt out keeps R_s from absorbing it (measured before:
    R_s 1.2x with a 3 V dead time, and a sensorless reversal that diverged at the zero crossing)."""
    for c0 in range(0, m, ZW):
        _fit_chunk(th, c0, min(ZW, m - c0), pfix, win, n, cfg, anchor, nom, f_out, v_out, z)


@njit(cache=True, nogil=True)
def _fit(th, pfix, win, n, cfg, anchor, nom):
    """(fitness, V_dt) of one parameter set (``fit_batch`` with one particle). th, anchor:
    (R_s, L_s, J, R_R), or (R_s, L_s, J) with R_R the filter's (pfix)."""
    t = np.empty((1, N_TH))
    a = np.empty(N_TH)
    R_R = M.inverse_gamma_R_R(pfix[P_RR], pfix[P_LM], pfix[P_LR])
    for j in range(N_TH):
        t[0, j] = th[j] if j < th.shape[0] else R_R
        a[j] = anchor[j] if j < anchor.shape[0] else R_R
    f = np.empty(1)
    v = np.empty(1)
    fit_batch(t, 1, pfix, win, n, cfg, a, nom, f, v, np.empty(N_Z * ZW))
    return f[0], v[0]


@njit(cache=True, nogil=True)
def fitness(th: np.ndarray, pfix: np.ndarray, win: np.ndarray, n: int, cfg: np.ndarray, anchor: np.ndarray,
            nom: np.ndarray) -> float:
    """The swarm's fitness of th = (R_s, L_s, J[, R_R]) on win[0:n] (``fit_batch``: with the
    window's initial flux and the inverter's voltage error fitted in closed form where cfg says
    so; without R_R, the filter's)."""
    return _fit(th, pfix, win, n, cfg, anchor, nom)[0]


@njit(cache=True, nogil=True)
def fitted_vdt(th: np.ndarray, pfix: np.ndarray, win: np.ndarray, n: int, cfg: np.ndarray, anchor: np.ndarray,
               nom: np.ndarray) -> float:
    """The inverter voltage error V_dt (V per phase) that best explains win[0:n] with th = (R_s,
    L_s, J[, R_R]) (``fit_batch``); NaN where it is not fitted or not told apart."""
    return _fit(th, pfix, win, n, cfg, anchor, nom)[1]


def _pso_round_impl(pos, vel, pbest, pbest_f, gbest, fbuf, vbuf, zc, r1, r2, lo, hi, vmax, cfg, pfix, win, n,
                    anchor, nom):
    """Re-evaluate the personal bests on the window, then r1.shape[0] iterations; the global best's
    fitness. The particles are evaluated in zc.shape[0] equal chunks (``fit_batch``, a scratch row each; one
    chunk serially, one per thread with prange)."""
    S = pos.shape[0]
    iters = r1.shape[0]
    nc = zc.shape[0]
    cs = (S + nc - 1) // nc
    # re-evaluate the remembered bests on the new window (dynamic optimisation)
    for c in prange(nc):
        c0 = c * cs
        c1 = min(S, c0 + cs)
        if c1 > c0:
            fit_batch(pbest[c0:c1], c1 - c0, pfix, win, n, cfg, anchor, nom, pbest_f[c0:c1], vbuf[c0:c1], zc[c])
    gi = 0
    for i in range(S):
        if pbest_f[i] < pbest_f[gi]:
            gi = i
    gf = pbest_f[gi]
    for d in range(N_TH):
        gbest[d] = pbest[gi, d]
    chi, c1_, c2_ = cfg[C_CHI], cfg[C_C1], cfg[C_C2]
    wmax, wmin = cfg[C_WMAX], cfg[C_WMIN]
    it0, itn = cfg[C_IT0], cfg[C_ITN]
    for it in range(iters):
        w = wmax - (wmax - wmin) * (it0 + it) / itn
        for i in range(S):
            for d in range(N_TH):
                v = chi * (w * vel[i, d] + c1_ * r1[it, i, d] * (pbest[i, d] - pos[i, d])
                           + c2_ * r2[it, i, d] * (gbest[d] - pos[i, d]))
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
        for c in prange(nc):
            c0 = c * cs
            c1 = min(S, c0 + cs)
            if c1 > c0:
                fit_batch(pos[c0:c1], c1 - c0, pfix, win, n, cfg, anchor, nom, fbuf[c0:c1], vbuf[c0:c1], zc[c])
        # synchronous best update after the particle loop: deterministic with prange
        for i in range(S):
            if fbuf[i] < pbest_f[i]:
                pbest_f[i] = fbuf[i]
                for d in range(N_TH):
                    pbest[i, d] = pos[i, d]
                if fbuf[i] < gf:
                    gf = fbuf[i]
                    for d in range(N_TH):
                        gbest[d] = pos[i, d]
    return gf


pso_round = njit(cache=True, nogil=True)(_pso_round_impl)
pso_round_parallel = njit(cache=True, nogil=True, parallel=True)(_pso_round_impl)


class Swarm:
    """Swarm state and one seeded Generator; ``round(win, pfix, anchor)`` -> (theta, fitness)."""

    def __init__(self, s: PsoTuning, seed: int | None = None) -> None:
        s.validate()
        self.s = s
        self.rng = np.random.default_rng(s.seed if seed is None else seed)
        S = s.n_particles
        self.lo = np.array(s.lo, float)
        self.hi = np.array(s.hi, float)
        self.nom = np.array(s.nominal, float)
        self.vmax = s.v_frac * (self.hi - self.lo)
        self.pos = np.empty((S, N_TH))
        self.vel = np.empty((S, N_TH))
        self.pbest = np.empty((S, N_TH))
        self.pbest_f = np.full(S, np.inf)
        self.gbest = np.empty(N_TH)
        self.fbuf = np.empty(S)
        self.vbuf = np.empty(S)
        # fitness scratch per chunk of particles: one chunk serially, one per numba thread with prange
        nc = max(1, min(S, numba.get_num_threads())) if s.parallel else 1
        self.zc = np.empty((nc, N_Z * ZW))
        self.r1 = np.empty((s.iter_max, S, N_TH))
        self.r2 = np.empty((s.iter_max, S, N_TH))
        self.cfg = np.zeros(N_C)
        self.cfg[C_GAMMA] = s.gamma
        self.cfg[C_IS2] = s.i_scale**2
        self.cfg[C_WS2] = s.w_scale**2
        self.cfg[C_PRIOR] = s.prior_std
        self.cfg[C_CHI] = s.chi
        self.cfg[C_WMAX], self.cfg[C_WMIN] = s.w_max, s.w_min
        self.cfg[C_C1], self.cfg[C_C2] = s.c1, s.c2
        self.cfg[C_PSI0] = 1.0 if s.fit_psi0 else 0.0
        self.cfg[C_VDT] = 1.0 if s.fit_vdt else 0.0
        self.cfg[C_VLAM] = (s.i_scale / s.vdt_prior) ** 2 if s.vdt_prior > 0.0 else 0.0
        self.cfg[C_LMAIN] = 1.0 if s.l_s_moves == "main" else 0.0
        self.cfg[C_TRR] = 1.0 if s.track_r_r else 0.0
        self._n_free = N_TH if s.track_r_r else TH_RR  # R_R is the last column
        self.started = False
        self.rounds = 0

    def _uniform(self, shape: tuple[int, ...]) -> np.ndarray:
        """Uniforms for the searched parameters (shape + (N_TH,)); a pinned R_R's column is 0.5 and
        draws nothing, so that the generator's stream is that of the three-parameter swarm."""
        if self._n_free == N_TH:
            return self.rng.random(shape + (N_TH,))
        u = np.full(shape + (N_TH,), 0.5)
        u[..., :self._n_free] = self.rng.random(shape + (self._n_free,))
        return u

    def _start(self, anchor: np.ndarray) -> None:
        S = self.s.n_particles
        self.pos[:] = self.lo + (self.hi - self.lo) * self._uniform((S,))
        self.pos[0] = np.clip(anchor, self.lo, self.hi)  # one particle at the current estimate
        self.vel[:] = self.vmax * (2.0 * self._uniform((S,)) - 1.0) * 0.1
        self.pbest[:] = self.pos
        self.started = True

    def round(self, win: np.ndarray, pfix: np.ndarray, anchor: np.ndarray, disc: int) -> tuple[np.ndarray, float]:
        """One dynamic round on the window rows ``win`` (N x N_H); anchor: current (R_s, L_s, J[, R_R])."""
        anchor = with_r_r(anchor, pfix)
        if not self.s.track_r_r:
            # R_R not tracked: the swarm searches the other three with the filter's R_r
            self.lo[TH_RR] = self.hi[TH_RR] = anchor[TH_RR]
            self.vmax[TH_RR] = 0.0
            self.pos[:, TH_RR] = self.pbest[:, TH_RR] = anchor[TH_RR]
            self.vel[:, TH_RR] = 0.0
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
            self.pos[idx] = self.lo + (self.hi - self.lo) * self._uniform((n_imm,))
            self.vel[idx] = 0.0
            self.pbest[idx] = self.pos[idx]
        # "realtime": the cold first round iter_cold iterations, the warm ones (the swarm carried
        # over from the last round) iter_warm; "paper": iter_max every round
        if self.s.preset == "paper":
            iters = self.s.iter_max
        else:
            iters = min(self.s.iter_cold if self.rounds == 0 else self.s.iter_warm, self.s.iter_max)
        r1, r2 = self.r1[:iters], self.r2[:iters]
        if self._n_free == N_TH:
            self.rng.random(out=r1)
            self.rng.random(out=r2)
        else:
            r1[:] = self._uniform(r1.shape[:-1])
            r2[:] = self._uniform(r2.shape[:-1])
        self.cfg[C_DISC] = float(disc)
        n = win.shape[0]
        fn = pso_round_parallel if self.s.parallel else pso_round
        self.cfg[C_IT0], self.cfg[C_ITN] = 0.0, float(iters)
        gf = fn(self.pos, self.vel, self.pbest, self.pbest_f, self.gbest, self.fbuf, self.vbuf, self.zc, r1, r2,
                self.lo, self.hi, self.vmax, self.cfg, pfix, win, n, anchor, self.nom)
        self.rounds += 1
        theta = self.gbest.copy()
        if self.s.j_min_dw > 0.0 and np.ptp(win[:, 4]) < self.s.j_min_dw:
            theta[TH_J] = anchor[TH_J]  # J is not observable in this window: keep it
        return theta, float(gf)


def rotor_resistance_R(p: np.ndarray) -> float:
    """R_R = R_r (L_m / L_r)^2 (ohm) of a kernel parameter vector: the tracked rotor resistance."""
    return float(M.inverse_gamma_R_R.py_func(p[P_RR], p[P_LM], p[P_LR]))


def with_r_r(theta: np.ndarray, pfix: np.ndarray) -> np.ndarray:
    """theta as (R_s, L_s, J, R_R): a three-value (R_s, L_s, J) gets the filter's R_R (pfix)."""
    theta = np.asarray(theta, dtype=float)
    if theta.shape[0] == N_TH:
        return np.ascontiguousarray(theta)
    return np.concatenate([theta, [rotor_resistance_R(pfix)]])


VDT_HELD = 1e12  # ridge weight (A^2 / V^2) that holds V_dt at the filter's value


def _current_turn(w: np.ndarray) -> float:
    """How far (rad) the filter's current vector turns over the window rows w (H_X columns)."""
    return abs(float(np.sum(M.vector_turns(w[:, K.H_X] + 1j * w[:, K.H_X + 1]))))


RATIO_HISTORY = 8  # rounds whose residual ratios calibrate the change test (~ window / period x 2)
CHANGE_SIGMAS = 3.0  # a change is a ratio this many robust sigmas beyond the recent ones


def _mem_views(m: np.ndarray):
    """numpy views (st, P, scr, cfg, p, hist) of a filter memory array (im_kernels.M_* layout)."""
    n_hist = (m.shape[0] - K.M_HIST) // K.N_H
    return (m[K.M_ST:K.M_P], m[K.M_P:K.M_SCR].reshape(6, 6), m[K.M_SCR:K.M_CF].reshape(K.N_SCR, 6, 6),
            m[K.M_CF:K.M_PAR], m[K.M_PAR:K.M_HIST], m[K.M_HIST:K.M_HIST + n_hist * K.N_H].reshape(n_hist, K.N_H))


@dataclass(frozen=True)
class RoundResult:
    """What one guarded round hands to the filter.

    theta: the parameters to take up (R_s ohm, L_s H, J kg m^2; the current ones where the round
    was rejected); theta_pso: the swarm's best before the guard; accepted: R_s, L_s passed the
    acceptance test; limited: the trust region shortened the step; rows: samples in the window
    the swarm saw (after a change point: only those after it); change_at: absolute sample count
    of a change point found by this round (None: none). Where theta differs from the current
    parameters and the filter's memory came with the snapshot: x_new, P_new are the state and
    covariance at the window's last row (absolute count hcnt - 1) of the filter re-run with
    theta (and v_dt) from the last change point (else the window start), x_old the recorded
    state there. v_dt: the voltage error fitted with theta on the window (``fitted_vdt``)."""

    theta: np.ndarray
    theta_pso: np.ndarray
    fitness: float
    accepted: bool
    limited: bool
    rows: int
    change_at: int | None = None
    hcnt: int = 0
    x_old: np.ndarray | None = None
    x_new: np.ndarray | None = None
    P_new: np.ndarray | None = None
    v_dt: float = math.nan  # the inverter voltage error to take up (V per phase); NaN: keep


class ImParamTracker:
    """Runs guarded swarm rounds on window snapshots: inline (``sync``), in a worker thread, or
    in a worker process.

    ``submit(win, pfix, anchor, disc, hcnt)`` starts a round (thread mode: if the worker is
    idle, else the snapshot is dropped and counted in ``dropped``; sync mode: runs now); hcnt is
    the absolute count of samples recorded up to the window's last row. ``poll()`` returns the
    newest finished `RoundResult` once, or None. Results are handed over through a one-slot
    mailbox; the filter applies them between samples. ``run_round`` is the guarded round:

    1. change test: the remembered best (the previous round's answer) is simulated open loop
       over the window since the last change point, as the fitness does; over a parameter
       change the simulation drifts off the measurement from the change point on. The residual
       per sample of the newest ``period`` samples against that of the older rows must exceed
       the F quantile at ``change_alpha`` and be an outlier among the last ``RATIO_HISTORY``
       rounds' ratios (``CHANGE_SIGMAS`` robust sigmas: the residual is not white, model errors
       such as dead time move the ratio); prefix residuals locate the change to ``period / 5``
       samples. The window then restarts there, so no round fits one parameter set to data from
       both sides of a jump; fewer than ``period`` samples since the change point defer the
       round (``rounds_deferred``), and the previous round's candidate is dropped.
    2. acceptance: the previous round's candidate is judged on the newest ``period`` samples,
       which it has not seen: taken up only if they are explained significantly better than by
       the current R_s, L_s (likelihood ratio on their share of the window's current residual,
       chi-square 2 dof at ``accept_alpha``, on the candidate's residual level); otherwise the
       current ones are kept (``rounds_rejected``). J is judged the same way on the speed term
       of the whole window (the newest block alone rarely accelerates the rotor; the swarm moves
       J only on windows that show it: ``j_min_dw``).
    3. the swarm round on the window since the last change point, from the parameters taken up.
    4. trust region: the swarm's step is shortened (direction kept) until no parameter moves
       more than ``step_frac`` of its scale (R_s, sigma L_s, J) (``rounds_limited``): that is
       the next candidate.
    5. with ``mem`` (the filter's memory), when the parameters change: the filter re-run over
       the window with them (``RoundResult.x_new``): the state to take up with them.
    """

    def __init__(self, s: PsoTuning, mode: str | None = None) -> None:
        self.s = s
        self.swarm = Swarm(s)
        mode = s.mode if mode is None else mode
        self.mode = "sync" if mode == "auto" else mode  # a tracker on its own: deterministic
        self._result: RoundResult | None = None
        self._lock = threading.Lock()
        self._busy = threading.Event()
        self._job: tuple | None = None
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.dropped = 0
        self.last_fitness = math.nan
        self.rounds_rejected = 0
        self.rounds_implausible = 0  # rounds whose re-filter left the machine's range: not taken up
        self.rounds_limited = 0
        self.rounds_deferred = 0
        self.changes = 0
        self.change_at: int | None = None  # absolute sample count of the last change point
        # residual-only fitness (no prior, no speed term) for the change and acceptance tests
        self._cfg_i = self.swarm.cfg.copy()
        self._cfg_i[C_GAMMA] = 0.0
        self._cfg_i[C_PRIOR] = 0.0
        self._step = s.step_frac * np.array(s.step_scale, float)
        self._sub = max(10, s.period // 5)
        self._thr_cache: dict[tuple[int, int], float] = {}
        self._ratio_hist: list[float] = []  # log residual ratios of the last rounds
        self._last_ratio = math.nan
        from scipy.special import chdtri  # = chi2.ppf(1 - q, k); lighter import than scipy.stats

        # chi-square at accept_alpha with as many dof as electrical parameters a candidate moves,
        # at least 2 (R_s and L_s judged together, as before R_r was tracked)
        self._chi2_accept_dof = {k: -2.0 * math.log(s.accept_alpha) if k <= 2 else float(chdtri(k, s.accept_alpha))
                                 for k in range(1, len(TH_ELECTRICAL) + 1)}

        self._chi2_accept_j = float(chdtri(1, s.accept_alpha))
        # speed term only (the current term scaled away), no prior: J's acceptance
        self._cfg_w = self.swarm.cfg.copy()
        self._cfg_w[C_IS2] = math.inf
        self._cfg_w[C_PRIOR] = 0.0
        self._pending: np.ndarray | None = None  # the last round's candidate, judged next round
        self.rounds_held = [0] * N_TH  # rounds whose window did not excite R_s, L_s, J, R_r (held)
        self.vdt_held = 0  # rounds whose window turned the current by less than a sector: V_dt held
        self._vlam = self.swarm.cfg[C_VLAM]
        self.log: list[dict] | None = None  # set to [] to record every round's decision
        self._proc: _ProcessWorker | None = None  # process mode: the worker holding the tracker
        self._closed_status: dict[str, int] | None = None  # process mode: the worker's last counters, after close()
        self.round_cpu_s: list[float] = []  # CPU time of each finished round (worker thread/process)

    # --- the guarded round ---------------------------------------------------------------
    def _cost(self, th: np.ndarray, pfix: np.ndarray, w: np.ndarray, disc: int) -> float:
        """Current residual sum / s_i^2 of th on the rows w (from the posterior at w[0])."""
        self._cfg_i[C_DISC] = float(disc)
        return fitness(th, pfix, w, w.shape[0], self._cfg_i, th, self.swarm.nom)

    def _per_sample(self, th, pfix, w, disc) -> float:
        return self._cost(th, pfix, w, disc) / max(1, w.shape[0] - 1)

    def _find_change(self, win, n0, pfix, anchor, disc) -> int | None:
        """Row of a change point within the newest ``period`` rows of win[n0:], or None.

        The current parameters are simulated open loop over the window from its first row (as
        the fitness does): over a parameter change the simulation drifts off the measurement
        from the change point on, so the residual per sample of the newest block, against that
        of the older rows, tells a change (an F test), and the prefix residuals locate it."""
        B = self.s.period
        w = win[n0:]
        N = w.shape[0]
        if N < 2 * B:
            return None  # no older block since the last change point to compare with
        c_old = self._cost(anchor, pfix, w[:N - B], disc)
        c_all = self._cost(anchor, pfix, w, disc)
        ref = c_old / (N - B - 1)
        new = (c_all - c_old) / B
        if not (ref > 0.0 and new > 0.0):
            return None
        ratio = new / ref
        self._last_ratio = ratio
        # the residual is not white (model errors: dead time, an operating point moving through
        # the window), so the ratio wanders from round to round even without a change: beyond the
        # F quantile it must also be an outlier, CHANGE_SIGMAS robust sigmas (1.4826 MAD) above
        # the median of the last rounds' log ratios
        h = self._ratio_hist
        calibrated = len(h) >= RATIO_HISTORY // 2
        usual = 1.0
        if calibrated:
            lr = np.array(h)
            med = float(np.median(lr))
            mad = 1.4826 * float(np.median(np.abs(lr - med)))
            usual = math.exp(max(0.0, med) + CHANGE_SIGMAS * mad)
        thr = usual * self._thr(B, N - B)
        h.append(math.log(ratio))
        if len(h) > RATIO_HISTORY:
            h.pop(0)
        if not calibrated or ratio <= thr:
            return None
        L = self._sub
        prev = c_old
        for r in range(N - B, N - L + 1, L):
            c = self._cost(anchor, pfix, w[:r + L], disc)
            if (c - prev) / L > usual * self._thr(L, N - B) * ref:
                return n0 + r
            prev = c
        return n0 + N - B

    def _thr(self, n_new: int, n_old: int) -> float:
        """F quantile at change_alpha for the residual-per-sample ratio of n_new against n_old
        samples (two axes each)."""
        key = (n_new, n_old)
        v = self._thr_cache.get(key)
        if v is None:
            from scipy.special import fdtri  # = scipy.stats.f.ppf

            v = float(fdtri(2 * n_new, 2 * max(1, n_old - 2), 1.0 - self.s.change_alpha))
            self._thr_cache[key] = v
        return v

    def run_round(self, win: np.ndarray, pfix: np.ndarray, anchor: np.ndarray, disc: int,
                  hcnt: int | None = None, mem: np.ndarray | None = None) -> RoundResult | None:
        """One guarded round on the window ``win`` (N x N_H, oldest row first) whose last row is
        absolute sample ``hcnt - 1``; anchor: the filter's current (R_s, L_s, J); mem: the
        filter's memory (``im_kernels`` layout, at least its head up to ``M_HIST``; not modified)
        to re-filter the window with the new parameters. None: deferred (too few samples since a change point)."""
        s = self.s
        anchor = with_r_r(anchor, pfix).copy()
        N = win.shape[0]
        hcnt = N if hcnt is None else int(hcnt)
        first = hcnt - N  # absolute count of row 0
        n0 = 0
        if self.change_at is not None:
            n0 = min(N, max(0, self.change_at - first))
        # the remembered best (the previous round's answer, re-evaluated on the moved window)
        # tells a change; the current parameters may still be on their way to it
        ref = self.swarm.gbest.copy() if self.swarm.rounds > 0 else anchor
        r = self._find_change(win, n0, pfix, ref, disc)
        if r is not None:
            self.change_at = first + r
            self.changes += 1
            n0 = r
        entry = {"hcnt": hcnt, "n0": n0, "change": r, "ratio": self._last_ratio}
        self._last_ratio = math.nan
        if N - n0 < s.period:
            self.rounds_deferred += 1
            if self.log is not None:
                self.log.append({**entry, "deferred": True})
            return None
        w = win[n0:]
        sector = False
        if s.fit_vdt:
            # V_dt only where the window tells it from R_s: a turn of the current of a sector or more
            sector = _current_turn(w) >= math.pi / 3.0
            if not sector:
                self.vdt_held += 1
            lam = self._vlam if sector else VDT_HELD
            self.swarm.cfg[C_VLAM] = self._cfg_i[C_VLAM] = self._cfg_w[C_VLAM] = lam
        # 1. the candidate of the previous round, judged on the samples it has not seen (the
        # newest period): taken up only if it explains them significantly better
        out = anchor.copy()
        accepted = False
        stat = math.nan
        cand = self._pending
        self._pending = None
        if cand is not None and r is None:
            el = list(TH_ELECTRICAL) if s.track_r_r else [TH_RS, TH_LS]
            # R_R's anchor is recomputed from the filter's R_r, L_m, L_r after each take-up: a
            # rounding difference is no move
            moved = int(np.count_nonzero(np.abs(cand[el] - anchor[el]) > 1e-12 * np.abs(anchor[el])))
            if moved:
                ec = anchor.copy()
                ec[el] = cand[el]
                stat = self._lr_stat(anchor, ec, pfix, w, disc, self._cfg_i)
                if stat > self._chi2_accept_dof[moved]:
                    out[el] = cand[el]
                    accepted = True
                else:
                    self.rounds_rejected += 1
            if cand[TH_J] != anchor[TH_J]:
                # J: on the speed term of the whole window (the newest block alone rarely
                # accelerates the rotor)
                jc = out.copy()
                jc[TH_J] = cand[TH_J]
                self._cfg_w[C_DISC] = float(disc)
                c_a = fitness(out, pfix, w, w.shape[0], self._cfg_w, out, self.swarm.nom)
                c_j = fitness(jc, pfix, w, w.shape[0], self._cfg_w, jc, self.swarm.nom)
                if c_j > 0.0 and (c_a - c_j) * w.shape[0] / c_j > self._chi2_accept_j:
                    out[TH_J] = cand[TH_J]
        # 2. the swarm on the window since the last change point, from the parameters now taken up
        theta, gf = self.swarm.round(w, pfix, out, disc)
        theta_pso = theta.copy()
        # 2b. excitation test: a parameter the window does not inform is held
        excited = self.excitation(out, pfix, w, disc)
        for j in range(N_TH):
            if not excited[j]:
                theta[j] = out[j]
                self.rounds_held[j] += 1
        # 3. trust region: shorten the whole step (its direction is the swarm's answer)
        d = theta - out
        ad = np.abs(d)
        k = float(np.min(np.where(ad > 0.0, self._step / np.where(ad > 0.0, ad, 1.0), np.inf)))
        limited = k < 1.0
        if limited:
            self.rounds_limited += 1
        if np.any(d != 0.0):
            self._pending = out + min(1.0, k) * d
        if self.log is not None:
            self.log.append({**entry, "deferred": False, "theta_pso": theta_pso, "theta": out.copy(), "excited": excited,
                             "limited": limited, "accepted": accepted, "stat": stat, "rows": w.shape[0]})
        # the inverter's voltage error with the parameters taken up (closed form, every round)
        v_dt = math.nan
        v_now = float(pfix[P_VDT])
        if s.fit_vdt and sector:
            self._cfg_i[C_DISC] = float(disc)
            v = fitted_vdt(out, pfix, w, w.shape[0], self._cfg_i, out, self.swarm.nom)
            if math.isfinite(v) and abs(v) <= s.vdt_max:
                v_dt = v
        # a voltage step worth re-filtering for: 1 % of the ridge's width (below, the state
        # taken up would differ from the running one by the re-filter's start only)
        v_moved = math.isfinite(v_dt) and abs(v_dt - v_now) > 0.01 * s.vdt_prior
        x_new = P_new = x_old = None
        if mem is not None and (np.any(out != anchor) or v_moved):
            x_new, P_new = self._refilter(mem, win, n0, out, v_now if math.isnan(v_dt) else v_dt)
            x_old = win[N - 1, K.H_X:K.H_X + 6].copy()
            if x_new is None:
                # with these parameters the filter leaves the machine's range over the window
                # (im_kernels ST_IMPLAUSIBLE): nothing of this round is taken up
                self.rounds_implausible += 1
                out = anchor.copy()
                accepted = False
                self._pending = None
                x_old = None
                v_dt = math.nan
        return RoundResult(theta=out, theta_pso=theta_pso, fitness=float(gf), accepted=accepted, limited=limited,
                           rows=int(w.shape[0]), change_at=None if r is None else first + r, hcnt=hcnt,
                           x_old=x_old, x_new=x_new, P_new=P_new, v_dt=v_dt)

    def excitation(self, th: np.ndarray, pfix: np.ndarray, w: np.ndarray, disc: int) -> tuple[bool, ...]:
        """Which of (R_s, L_s, J, R_r) the window ``w`` informs, at the parameters th.

        Fisher information per parameter from the fitness's curvature: with the residual sum c
        in units of the noise variance (c = -2 log L + const), I_j = (1/2) d^2 c / d theta_j^2,
        by central differences over one trust-region step h_j. The residual is not white (model
        errors), so I_j is divided by the residual level c0 / (2 (n - 1)) where that exceeds 1
        (the per-sample residual against the sensor noise: fewer independent samples). R_s and
        L_s and R_r on the current term (R_r: held without ``track_r_r``); J on the speed term (s_w as its noise, the electrical fit is
        driven by the speed reference and does not see J). A parameter is excited when the
        window tells a change of one trust-region step apart at the acceptance significance:
        I_j h_j^2 >= chi-square_1 quantile at accept_alpha (6.6 for 0.01). The others are held
        this round (``rounds_held`` counts them per parameter)."""
        th = with_r_r(th, pfix)
        n = w.shape[0]
        h = self._step
        out = []
        self._cfg_w[C_DISC] = float(disc)
        for j in range(N_TH):
            if j == TH_RR and not self.s.track_r_r:
                out.append(False)
                continue
            if j != TH_J:
                cost = lambda t: self._cost(t, pfix, w, disc)  # noqa: E731
            else:
                g = max(self.s.gamma, 1e-300)
                cost = lambda t: fitness(t, pfix, w, n, self._cfg_w, t, self.swarm.nom) / g  # noqa: E731
            c0 = cost(th)
            tp, tm = th.copy(), th.copy()
            tp[j] += h[j]
            tm[j] = max(tm[j] - h[j], 0.5 * tm[j])
            hm = th[j] - tm[j]
            cp, cm = cost(tp), cost(tm)
            # second difference on the (possibly uneven) stencil
            curv = 2.0 * (hm * cp + h[j] * cm - (h[j] + hm) * c0) / (h[j] * hm * (h[j] + hm))
            level = max(1.0, c0 / (2.0 * max(1, n - 1)))
            info = 0.5 * curv / level
            out.append(bool(math.isfinite(info) and info * h[j] ** 2 >= self._chi2_accept_j))
        return tuple(out)

    def _refilter(self, mem: np.ndarray, win: np.ndarray, j0: int, theta: np.ndarray, v_dt: float):
        """The filter (its settings and covariance from ``mem``) re-run over win[j0+1:] with theta
        and the voltage error v_dt, from the recorded state at row j0: its state and covariance
        at the last row (None, None: the state left the machine's range on the way)."""
        m = np.zeros(K.mem_size(1))  # a one-row history: the window comes from win
        m[:K.M_HIST] = mem[:K.M_HIST]
        st, P, _, cfg, p, _ = _mem_views(m)
        p[P_RS], p[P_J] = theta[TH_RS], theta[TH_J]
        if self.s.track_r_r:
            # R_R in the file's circuit, before the L_s step
            p[P_RR] = M.rotor_resistance_of.py_func(theta[TH_RR], p[P_LM], p[P_LR])
        k_old = p[P_LM] / p[P_LR]
        M.take_up_inductance(p, float(theta[TH_LS]), self.s.l_s_moves == "main")
        p[P_VDT] = v_dt
        # no standstill identification in the re-run: it is of theta, and the DC-run sums in st
        # belong to the window's end, not to row j0
        cfg[K.CF_DC_IMIN2] = 0.0
        st[K.ST_X:K.ST_X + 6] = win[j0, K.H_X:K.H_X + 6]
        # the rotor flux in the new parameters' referral: the flux behind the leakage,
        # (L_m / L_r) psi_r, is the machine's and stays (model.moved_inductances; as
        # ImFilter.set_tracked does to the live filter)
        kr = k_old / (p[P_LM] / p[P_LR])
        st[K.ST_X + 2:K.ST_X + 4] *= kr
        P[2:4, :] *= kr
        P[:, 2:4] *= kr
        cfg[K.CF_Q + 2:K.CF_Q + 4] *= kr * kr
        st[K.ST_HIDX] = 0.0  # the ring write index of the one-row history
        n = win.shape[0]
        i_s = np.ascontiguousarray(win[:, K.H_I:K.H_I + 2])
        u_s = np.ascontiguousarray(win[:, K.H_U:K.H_U + 2])
        w_ref = np.ascontiguousarray(win[:, K.H_WREF])
        out = np.empty((n, K.N_O))
        K.mem_run(m, i_s, u_s, w_ref, j0 + 1, n, out)
        if st[K.ST_IMPLAUSIBLE] > mem[K.M_ST + K.ST_IMPLAUSIBLE]:
            return None, None  # the state left the machine's range on the way
        return st[K.ST_X:K.ST_X + 6].copy(), P.copy()

    def _lr_stat(self, th_a, th_b, pfix, w, disc, cfg) -> float:
        """Likelihood-ratio statistic of th_b against th_a on the newest ``period`` rows of w,
        in the window's own open-loop simulation (their share of the residual, where a parameter
        error has drifted furthest), on the residual level of th_b: ~chi-square (2 dof) if th_b
        is no better."""
        B = self.s.period
        n_old = w.shape[0] - B
        c_a = self._cost(th_a, pfix, w, disc)
        c_b = self._cost(th_b, pfix, w, disc)
        M = w.shape[0] - 1
        if n_old >= B:
            c_a -= self._cost(th_a, pfix, w[:n_old], disc)
            c_b -= self._cost(th_b, pfix, w[:n_old], disc)
            M = B
        if not (c_b > 0.0 and math.isfinite(c_a)):
            return -math.inf
        return (c_a - c_b) * 2.0 * M / c_b

    def status(self) -> dict[str, int]:
        """Counters of the rounds (for the tracker status); process mode: the worker's, as of
        its last finished round."""
        if self.mode == "process" and (self._proc is not None or self._closed_status is not None):
            st = self._proc.status if self._proc is not None else self._closed_status
            return {**st, "rounds_dropped": self.dropped}
        return {"rounds": self.swarm.rounds, "rounds_rejected": self.rounds_rejected,
                "rounds_limited": self.rounds_limited, "rounds_deferred": self.rounds_deferred,
                "changes": self.changes, "rounds_dropped": self.dropped,
                "rounds_implausible": self.rounds_implausible,
                "held_R_s": self.rounds_held[0], "held_L_s": self.rounds_held[1], "held_J": self.rounds_held[2],
                "held_R_r": self.rounds_held[TH_RR],
                "held_V_dt": self.vdt_held}

    @property
    def rounds(self) -> int:
        """Rounds run (process mode: finished in the worker)."""
        return int(self.status()["rounds"])

    # --- running beside the filter ---------------------------------------------------------
    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._worker, name="im-pso", daemon=True)
            self._thread.start()

    def _worker(self) -> None:
        _lowest_priority()
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._stop:
                return
            job = self._job
            self._job = None
            if job is not None:
                c0 = time.thread_time()
                res = self.run_round(*job)
                self.round_cpu_s.append(time.thread_time() - c0)
                if res is not None:
                    with self._lock:
                        self._result = res
            self._busy.clear()

    @property
    def busy(self) -> bool:
        if self.mode == "process":
            return self._proc is not None and self._proc.busy
        return self._busy.is_set()

    def submit(self, win: np.ndarray, pfix: np.ndarray, anchor: np.ndarray, disc: int,
               hcnt: int | None = None, mem: np.ndarray | None = None) -> bool:
        if self.mode == "sync":
            self._result = self.run_round(win, pfix, anchor, disc, hcnt, mem)
            return True
        if self.mode == "process":
            self.start()
            if self._proc.busy:
                self.dropped += 1
                return False
            self._proc.submit(win, pfix, anchor, disc, hcnt, mem)
            return True
        if self._busy.is_set():
            self.dropped += 1
            return False
        self._ensure_thread()
        self._busy.set()
        # of the filter's memory the refilter needs the head only (state, covariance, settings)
        self._job = (win.copy(), pfix.copy(), np.array(anchor, float), disc, hcnt,
                     None if mem is None else mem[:K.M_HIST].copy())
        self._wake.set()
        return True

    def poll(self) -> RoundResult | None:
        if self.mode == "process":
            res = self._proc.poll() if self._proc is not None else None
            if res is not None:
                self.round_cpu_s.append(self._proc.last_cpu_s)
                self.last_fitness = res.fitness
            return res
        if self._result is None:
            return None
        with self._lock:
            res, self._result = self._result, None
        if res is not None:
            self.last_fitness = res.fitness
        return res

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Thread mode: wait until the worker has finished its round (bounded)."""
        deadline = time.monotonic() + timeout
        while self.busy:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Process mode: wait (bounded) until the worker has started and loaded its kernels, so
        that the first round due finds it ready; True at once in the other modes."""
        if self.mode != "process" or self._proc is None:
            return True
        return self._proc.wait_warm(timeout)

    def start(self, pfix: np.ndarray | None = None, disc: int = 0, mem: np.ndarray | None = None) -> None:
        """Process mode: start the worker now (a fresh interpreter takes ~1 s to be ready), not at
        the first round's sample; with the filter's pfix, discretisation and memory it also warms
        up (`_warm_up`). The other modes need nothing."""
        if self.mode == "process" and self._proc is None:
            self._proc = _ProcessWorker(self.s, self.s.window)
            if pfix is not None:
                self._proc.warm_up(pfix, disc, mem)

    def reset(self) -> None:
        """Forget every round (a filter reset): a fresh tracker; process mode keeps its worker
        process (no new start-up) and tells it to start afresh."""
        if self.mode == "process" and self._proc is not None:
            self._proc.reset()
            proc, self._proc = self._proc, None
            self.__init__(self.s, "process")
            self._proc = proc
            return
        mode = self.mode
        self.close()
        self.__init__(self.s, mode)

    def close(self) -> None:
        if self._proc is not None:
            # the worker's counters outlive it: serve writes its summary after closing
            self._closed_status = dict(self._proc.status)
            self._proc.close()
            self._proc = None
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


def _lowest_priority(idle: bool = False) -> None:
    """The sample loop must win any competition for a core: a worker (thread or process) runs at
    the lowest priority (Linux: setpriority on the thread id affects this thread only; no
    privilege needed to lower it). A round then takes longer when the machine is busy, never a
    sample.

    idle (the worker process): SCHED_IDLE, below nice 19: any task that wakes on its CPU takes
    it at once, with no wakeup granularity to wait out. Measured (`bench --only serve-pso`, five
    runs each, alternating, load average 0.6-1.8): the loop's p99 with stf-pso 913 us at nice 19
    against 155 us at SCHED_IDLE (medians; the rounds done 0.997 in every run). A thread stays at
    nice 19: it shares the GIL with the loop, and a starved GIL holder would stall it."""
    tid = threading.get_native_id()
    worker_placement()  # off the sample loop's CPU, where serve gave the loop one (fluxtrack.core.cpus)
    try:
        # a real-time service (systemd CPUSchedulingPolicy=fifo, chrt) hands its policy to new
        # threads and processes, and nice means nothing under SCHED_FIFO: back to the normal policy
        policy = os.SCHED_IDLE if idle else os.SCHED_OTHER
        if os.sched_getscheduler(tid) != policy:
            os.sched_setscheduler(tid, policy, os.sched_param(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux, or not allowed
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, tid, 19)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass


# --- process mode: the tracker in a worker process, the window in shared memory --------------
_HDR = 3  # shared header: [rounds submitted (parent), rounds finished (worker), warmed up (worker: 1)]


def _shm_arrays(buf, n_rows: int):
    off = 8 * _HDR
    hdr = np.ndarray((_HDR,), np.float64, buf, 0)
    win = np.ndarray((n_rows, K.N_H), np.float64, buf, off)
    off += 8 * n_rows * K.N_H
    mem = np.ndarray((K.M_HIST,), np.float64, buf, off)
    return hdr, win, mem


def _shm_size(n_rows: int) -> int:
    return 8 * (_HDR + n_rows * K.N_H + K.M_HIST)


def _synthetic_window(n_rows: int, pfix: np.ndarray) -> np.ndarray:
    """A window of a current vector turning at 10 Hz (H_* columns), for `_warm_up`: its values
    only have to keep every step of a round finite."""
    k = np.arange(n_rows)
    th = 2.0 * math.pi * 10.0 * pfix[P_TS] * k
    c, sn = np.cos(th), np.sin(th)
    win = np.zeros((n_rows, K.N_H))
    win[:, K.H_U], win[:, K.H_U + 1] = 10.0 * c, 10.0 * sn
    win[:, K.H_I], win[:, K.H_I + 1] = c, sn
    win[:, K.H_WREF] = 2.0 * math.pi * 10.0
    win[:, K.H_X], win[:, K.H_X + 1] = c, sn
    win[:, K.H_X + 2], win[:, K.H_X + 3] = 0.5 * sn, -0.5 * c
    return win


def _warm_up(s: PsoTuning, pfix: np.ndarray, disc: int, mem: np.ndarray | None, n_rows: int) -> None:
    """Load (or compile) every kernel of a round before the first one is due: a throwaway round of
    a two-particle swarm on a synthetic window, with a parameter change so that the re-filter runs
    too. Measured in the worker without it: the first round took 525 ms of CPU (the kernels'
    caches loaded on first use) against ~15 ms, and 20 due rounds at 10 kHz waited behind it."""
    import dataclasses
    import warnings

    tiny = dataclasses.replace(s, n_particles=2, iter_max=1, iter_cold=1, iter_warm=1, mode="sync")
    tr = ImParamTracker(tiny, "sync")
    win = _synthetic_window(n_rows, pfix)
    anchor = np.array(s.nominal, float)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        tr.run_round(win, pfix, anchor, disc, n_rows, mem)
        if mem is not None:
            tr._refilter(mem, win, 0, 1.05 * anchor, float(pfix[P_VDT]))  # noqa: SLF001


def worker_main(argv: list[str] | None = None) -> None:
    """Entry of the worker process (``python -c``, argv: socket fd, shared-memory name, rows):
    started by `_ProcessWorker` with ``subprocess`` (not multiprocessing's spawn, which would
    re-run the parent's main script)."""
    import sys
    from multiprocessing.connection import Connection

    a = sys.argv[1:] if argv is None else argv
    conn = Connection(int(a[0]))
    s = conn.recv()
    _process_main(conn, a[1], int(a[2]), s)


def _process_main(conn, shm_name: str, n_rows: int, s: PsoTuning) -> None:
    """The worker process: one sync-mode tracker running each round it is handed on the window
    the parent wrote into shared memory; answers (result, status, CPU s) on the socket, then marks
    the round finished in the shared header (the parent reads it without a system call)."""
    from multiprocessing import resource_tracker, shared_memory

    _lowest_priority(idle=True)
    shm = shared_memory.SharedMemory(name=shm_name)
    try:  # the parent owns (and unlinks) the segment
        resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
    except Exception:  # pragma: no cover
        pass
    hdr, win, mem = _shm_arrays(shm.buf, n_rows)
    tr = ImParamTracker(s, "sync")
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg[0] == "stop":
                return
            if msg[0] == "reset":
                tr = ImParamTracker(s, "sync")
                continue
            if msg[0] == "warm":
                _, pfix, disc, has_mem = msg
                try:
                    _warm_up(s, pfix, disc, mem.copy() if has_mem else None, n_rows)
                except Exception:  # pragma: no cover - a warm-up is an optimisation, never a failure
                    pass
                hdr[2] = 1.0
                continue
            _, pfix, anchor, disc, hcnt, has_mem = msg
            c0 = time.thread_time()
            res = tr.run_round(win, pfix, anchor, disc, hcnt, mem if has_mem else None)
            cpu = time.thread_time() - c0
            conn.send((res, tr.status(), cpu))
            hdr[1] += 1.0
    finally:
        del hdr, win, mem
        shm.close()


_ZERO_STATUS = {"rounds": 0, "rounds_rejected": 0, "rounds_limited": 0, "rounds_deferred": 0, "changes": 0,
                "rounds_implausible": 0,
                "held_R_s": 0, "held_L_s": 0, "held_J": 0, "held_R_r": 0, "held_V_dt": 0}


class _ProcessWorker:
    """The parent's side of a worker process (spawned once, kept over filter resets)."""

    def __init__(self, s: PsoTuning, n_rows: int) -> None:
        import socket
        import subprocess
        import sys
        from multiprocessing import shared_memory
        from multiprocessing.connection import Connection

        self.n_rows = n_rows
        self.shm = shared_memory.SharedMemory(create=True, size=_shm_size(n_rows))
        self.hdr, self.win, self.mem = _shm_arrays(self.shm.buf, n_rows)
        self.hdr[:] = 0.0
        # a fresh interpreter (never fork a process that runs zenoh and bus threads), started
        # like any command: multiprocessing's spawn would re-import the parent's main script
        mine, theirs = socket.socketpair()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from fluxtrack.estimators.im.pso import worker_main; worker_main()",
             str(theirs.fileno()), self.shm.name, str(n_rows)],
            pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        theirs.close()
        self.conn = Connection(mine.detach())
        self.conn.send(s)
        self.status = dict(_ZERO_STATUS)
        self.last_cpu_s = math.nan
        self._received = 0
        self._warming = False  # a warm-up asked for (hdr[2] says when it is done)

    @property
    def busy(self) -> bool:
        return self.hdr[1] < self.hdr[0]  # a round handed over and not finished

    def submit(self, win, pfix, anchor, disc, hcnt, mem) -> None:
        self.win[:] = win
        if mem is not None:
            self.mem[:] = mem[:K.M_HIST]
        self.hdr[0] += 1.0
        self.conn.send(("round", np.array(pfix, float), np.array(anchor, float), int(disc), hcnt,
                        mem is not None))

    def warm_up(self, pfix, disc, mem) -> None:
        """Let the worker load its kernels now (`_warm_up`), not in the first round."""
        if mem is not None:
            self.mem[:] = mem[:K.M_HIST]
        self._warming = True
        self.conn.send(("warm", np.array(pfix, float), int(disc), mem is not None))

    def wait_warm(self, timeout: float) -> bool:
        """Wait (bounded) until the worker has finished its warm-up (the shared header says so);
        True at once when none was asked for. False: timed out, or the worker is gone."""
        deadline = time.monotonic() + timeout
        while self._warming and self.hdr[2] < 1.0:
            if self.proc.poll() is not None or time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def poll(self) -> RoundResult | None:
        if self._received >= self.hdr[1]:
            return None  # nothing finished: a memory read, no system call
        res, self.status, self.last_cpu_s = self.conn.recv()
        self._received += 1
        return res

    def reset(self) -> None:
        while self.busy and self.proc.poll() is None:  # let a round in flight finish (bounded by the round)
            if self.hdr[1] > self._received:
                self.poll()
            else:
                time.sleep(0.001)
        self.conn.send(("reset",))
        self.status = dict(_ZERO_STATUS)

    def close(self) -> None:
        try:
            self.conn.send(("stop",))
        except (BrokenPipeError, OSError):
            pass
        try:
            self.proc.wait(timeout=5.0)
        except Exception:  # pragma: no cover - a round far beyond its budget
            self.proc.kill()
            self.proc.wait(timeout=5.0)
        self.conn.close()
        del self.hdr, self.win, self.mem
        self.shm.close()
        self.shm.unlink()
