"""Field-oriented control: PI current loops in the rotating frame, PI speed loop.

Induction machine: rotor-flux orientation. d axis on the feedback angle theta_e (the rotor-flux
angle: from the true plant when sensored, from the estimator's EST_STATE otherwise); flux
reference psi_ref set by i_d (feed-forward psi_ref / L_m plus a flux PI when a flux magnitude
is fed back); i_q from the speed PI. PMSM: rotor frame, i_d = 0.

Every integrator has anti-windup by clamping (conditional integration: the integrator holds
while the output is saturated and the error would push it further), and the current reference
is limited to |i_dq| <= i_max (d first: the flux current has priority). Voltage decoupling
(IM, flux frame, from the current/rotor-flux model)::

    u_d = PI(e_d) - w_s sigma L_s i_q - (L_m / (L_r T_r)) psi_r
    u_q = PI(e_q) + w_s sigma L_s i_d + w_m (L_m / L_r) psi_r,       w_s = w_m + L_m i_q / (T_r psi_r)

PMSM: u_d = PI(e_d) - w_e L_s i_q, u_q = PI(e_q) + w_e (L_s i_d + psi_f).

Gains are derived from the (nominal) machine parameters and T_s, IMC style, and can be
overridden from the scenario's [controller] table (`derive_gains`):

    current loop: w_c = 0.05 * 2 pi / T_s (rad/s); K_p_i = w_c L', K_i_i = w_c R'
                  (IM: L' = sigma L_s, R' = R_s + R_r L_m^2 / L_r^2; PMSM: L_s, R_s)
    speed loop:   w_w = w_c / 30; K_p_w = w_w J / K_t, K_i_w = K_p_w w_w / 4  (PI zero below crossover)
    flux loop:    w_psi = min(5 / T_r, w_w); K_p_psi = w_psi T_r / L_m, K_i_psi = w_psi / L_m
    i_max = 1.5 rating.i_n; psi_ref = min(0.9, 0.85 u_n / (n_p w_M_n L_s / L_m)) Wb

The controller's output voltage is rotated back at the mean angle of the coming period
(theta_e + w_s T_s / 2), since it is applied over [t_k, t_k + T_s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

import numpy as np
from numba import njit

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import ImParams, MachineParams, PmsmParams
from fluxtrack.core.transforms import inverse_park_jit, park_jit
from fluxtrack.sim_ecu.inverter import limit_circular


@dataclass(frozen=True, slots=True)
class Feedback:
    """What the controller is fed: w_M mechanical speed (rad/s), theta_e rotor-flux angle (IM)
    or rotor angle (PMSM) (rad), tau_L_ff torque feed-forward (N m, e.g. the disturbance
    observer's estimate), psi_r rotor-flux magnitude (Wb, IM; None: the controller's own
    current-model flux is used)."""

    w_M: float
    theta_e: float
    tau_L_ff: float = 0.0
    psi_r: float | None = None


@dataclass(frozen=True)
class FocGains:
    """Controller tuning, SI: bandwidths in rad/s, K_p_i V/A, K_i_i V/(A s), K_p_w A/(rad/s),
    K_i_w A/rad, K_p_psi A/Wb, K_i_psi A/(Wb s), i_max A (peak), psi_ref Wb (IM only)."""

    w_c: float
    K_p_i: float
    K_i_i: float
    w_w: float
    K_p_w: float
    K_i_w: float
    i_max: float
    psi_ref: float = 0.0
    w_psi: float = 0.0
    K_p_psi: float = 0.0
    K_i_psi: float = 0.0
    anti_windup: bool = True


OVERRIDABLE = tuple(f.name for f in fields(FocGains))


def torque_constant(params: MachineParams, psi_r: float = 0.0) -> float:
    """tau_M / i_q (N m/A): PMSM 1.5 n_p psi_f, IM 1.5 n_p (L_m / L_r) psi_r."""
    if isinstance(params, PmsmParams):
        return params.K_t
    return 1.5 * params.n_p * params.L_m / params.L_r * psi_r


def default_psi_ref(params: ImParams) -> float:
    rating = params.nominal()
    return min(0.9, 0.85 * rating.u_n / (params.n_p * rating.w_M_n * params.L_s / params.L_m))


def derive_gains(params: MachineParams, T_s: float, overrides: Mapping[str, Any] | None = None) -> FocGains:
    """Gains from the parameters and T_s; `overrides` (names of FocGains) win, and a
    bandwidth override re-derives the gains that depend on it unless those are given too."""
    o = dict(overrides or {})
    unknown = sorted(set(o) - set(OVERRIDABLE))
    if unknown:
        raise ConfigError(f"controller: unknown key {unknown[0]!r} (known: {', '.join(OVERRIDABLE)})")
    w_c = float(o.get("w_c", 0.05 * 2.0 * math.pi / T_s))
    if isinstance(params, ImParams):
        L_i = params.sigma * params.L_s
        R_i = params.R_s + params.R_r * (params.L_m / params.L_r) ** 2
        psi_ref = float(o.get("psi_ref", default_psi_ref(params)))
        K_t = torque_constant(params, psi_ref)
    else:
        L_i, R_i = params.L_s, params.R_s
        psi_ref = 0.0
        K_t = params.K_t
    w_w = float(o.get("w_w", w_c / 30.0))
    K_p_w = float(o.get("K_p_w", w_w * params.J / K_t))
    gains = FocGains(
        w_c=w_c,
        K_p_i=float(o.get("K_p_i", w_c * L_i)),
        K_i_i=float(o.get("K_i_i", w_c * R_i)),
        w_w=w_w,
        K_p_w=K_p_w,
        K_i_w=float(o.get("K_i_w", K_p_w * w_w / 4.0)),
        i_max=float(o.get("i_max", 1.5 * params.nominal().i_n)),
        psi_ref=psi_ref,
        anti_windup=bool(o.get("anti_windup", True)),
    )
    if isinstance(params, ImParams):
        w_psi = float(o.get("w_psi", min(5.0 / params.T_r, w_w)))
        gains = replace(
            gains,
            w_psi=w_psi,
            K_p_psi=float(o.get("K_p_psi", w_psi * params.T_r / params.L_m)),
            K_i_psi=float(o.get("K_i_psi", w_psi / params.L_m)),
        )
    for f in fields(FocGains):
        v = getattr(gains, f.name)
        if f.name != "anti_windup" and not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"controller.{f.name} must be a finite number >= 0, got {v!r}")
    if gains.K_p_i <= 0 or gains.K_p_w <= 0 or gains.i_max <= 0:
        raise ConfigError("controller: K_p_i, K_p_w and i_max must be > 0")
    if isinstance(params, ImParams) and not gains.psi_ref > 0:
        raise ConfigError("controller.psi_ref must be > 0 for an induction machine")
    return gains


# Kernel gain vector layout
(G_T_S, G_N_P, G_KP_I, G_KI_I, G_KP_W, G_KI_W, G_I_MAX, G_PSI_REF, G_KP_PSI, G_KI_PSI, G_AW,
 G_L_I, G_L_M, G_L_R, G_T_R, G_PSI_F) = range(16)
N_GAINS = 16
# Kernel controller-state layout (integrators first, then diagnostics of the last step)
(S_I_W, S_I_D, S_I_Q, S_I_PSI, S_PSI_HAT, S_ID_REF, S_IQ_REF, S_ID, S_IQ, S_UD, S_UQ, S_SAT_U,
 S_SAT_I) = range(13)
N_CTL_STATES = 13


def gain_vector(params: MachineParams, T_s: float, g: FocGains) -> np.ndarray:
    v = np.zeros(N_GAINS)
    v[G_T_S] = T_s
    v[G_N_P] = params.n_p
    v[G_KP_I], v[G_KI_I] = g.K_p_i, g.K_i_i
    v[G_KP_W], v[G_KI_W] = g.K_p_w, g.K_i_w
    v[G_I_MAX] = g.i_max
    v[G_AW] = 1.0 if g.anti_windup else 0.0
    if isinstance(params, ImParams):
        v[G_PSI_REF], v[G_KP_PSI], v[G_KI_PSI] = g.psi_ref, g.K_p_psi, g.K_i_psi
        v[G_L_I] = params.sigma * params.L_s
        v[G_L_M], v[G_L_R], v[G_T_R] = params.L_m, params.L_r, params.T_r
    else:
        v[G_L_I] = params.L_s
        v[G_PSI_F] = params.psi_f
    return v


@njit(cache=True)
def _pi_clamped(integ, kp, ki, e, lo, hi, T_s, aw):
    """PI with clamping anti-windup: returns (output, new integrator, saturated)."""
    unsat = kp * e + integ
    out = min(max(unsat, lo), hi)
    sat = out != unsat
    # integrate unless saturated and the error pushes further into the limit
    if not (aw and sat and e * (unsat - out) > 0.0):
        integ += ki * T_s * e
        if aw:
            integ = min(max(integ, lo), hi)
    return out, integ, sat


@njit(cache=True)
def _current_loops(s, g, i_d, i_q, i_d_ref, i_q_ref, ff_d, ff_q, u_max):
    """dq PI current loops with decoupling ff_d/ff_q; circular voltage limit; returns (u_d, u_q)."""
    T_s = g[G_T_S]
    kp = g[G_KP_I]
    ki = g[G_KI_I]
    aw = g[G_AW] > 0.0
    e_d = i_d_ref - i_d
    e_q = i_q_ref - i_q
    u_d0 = kp * e_d + s[S_I_D] + ff_d
    u_q0 = kp * e_q + s[S_I_Q] + ff_q
    u_d, u_q, sat = limit_circular(u_d0, u_q0, u_max)
    # clamping, per axis: hold the integrator pushing the vector further out
    if not (aw and sat and e_d * u_d0 > 0.0):
        s[S_I_D] += ki * T_s * e_d
    if not (aw and sat and e_q * u_q0 > 0.0):
        s[S_I_Q] += ki * T_s * e_q
    if aw:
        lim = 2.0 * u_max
        s[S_I_D] = min(max(s[S_I_D], -lim), lim)
        s[S_I_Q] = min(max(s[S_I_Q], -lim), lim)
    s[S_ID_REF] = i_d_ref
    s[S_IQ_REF] = i_q_ref
    s[S_ID] = i_d
    s[S_IQ] = i_q
    s[S_UD] = u_d
    s[S_UQ] = u_q
    s[S_SAT_U] = 1.0 if sat else 0.0
    return u_d, u_q


@njit(cache=True, inline="always")
def _speed_loop(s, g, w_M, w_ref, tau_ff, K_t, i_q_max, torque_mode, tau_ref):
    """Speed PI -> i_q reference (A), limited to +-i_q_max, with the torque feed-forward tau_ff
    (N m) through K_t (N m/A). torque_mode: no speed loop, i_q_ref = tau_ref / K_t."""
    if torque_mode:
        s[S_SAT_I] = 0.0
        return min(max(tau_ref / K_t, -i_q_max), i_q_max)
    e_w = w_ref - w_M
    # the feed-forward enters inside the clamp: it is part of the saturating output
    integ = s[S_I_W] + tau_ff / K_t
    i_q_ref, integ, sat_i = _pi_clamped(integ, g[G_KP_W], g[G_KI_W], e_w, -i_q_max, i_q_max, g[G_T_S],
                                        g[G_AW] > 0.0)
    s[S_I_W] = integ - tau_ff / K_t
    s[S_SAT_I] = 1.0 if sat_i else 0.0
    return i_q_ref


@njit(cache=True)
def im_foc_step(s, g, i_a, i_b, w_M, theta, psi_fb, w_ref, tau_ff, u_max, torque_mode, tau_ref, out):
    """One IM control step. psi_fb < 0: no flux feedback (the internal current-model flux is
    used). torque_mode: skip the speed loop, i_q_ref = tau_ref / K_t (speed-imposed runs).
    Writes (u_alpha, u_beta) for the coming period into out[0:2]."""
    T_s = g[G_T_S]
    n_p = g[G_N_P]
    L_m = g[G_L_M]
    L_r = g[G_L_R]
    T_r = g[G_T_R]
    L_i = g[G_L_I]
    psi_ref = g[G_PSI_REF]
    i_max = g[G_I_MAX]
    aw = g[G_AW] > 0.0
    i_d, i_q = park_jit(i_a, i_b, theta)
    # current-model flux magnitude in the flux frame (used without flux feedback)
    s[S_PSI_HAT] += T_s / T_r * (L_m * i_d - s[S_PSI_HAT])
    psi = psi_fb if psi_fb >= 0.0 else s[S_PSI_HAT]
    psi_div = max(psi, 0.05 * psi_ref)
    # flux loop -> i_d reference (priority over i_q)
    i_d_ff = psi_ref / L_m
    if psi_fb >= 0.0:
        corr, s[S_I_PSI], _ = _pi_clamped(s[S_I_PSI], g[G_KP_PSI], g[G_KI_PSI], psi_ref - psi_fb,
                                          -i_d_ff, i_max - i_d_ff, T_s, aw)
        i_d_ref = i_d_ff + corr
    else:
        i_d_ref = i_d_ff
    i_d_ref = min(max(i_d_ref, 0.0), 0.95 * i_max)
    i_q_max = math.sqrt(max(i_max * i_max - i_d_ref * i_d_ref, 0.0))
    K_t = 1.5 * n_p * L_m / L_r * psi_div
    i_q_ref = _speed_loop(s, g, w_M, w_ref, tau_ff, K_t, i_q_max, torque_mode, tau_ref)
    w_m = n_p * w_M
    w_s = w_m + L_m * i_q / (T_r * psi_div)
    ff_d = -w_s * L_i * i_q - L_m / (L_r * T_r) * psi
    ff_q = w_s * L_i * i_d + w_m * L_m / L_r * psi
    u_d, u_q = _current_loops(s, g, i_d, i_q, i_d_ref, i_q_ref, ff_d, ff_q, u_max)
    out[0], out[1] = inverse_park_jit(u_d, u_q, theta + 0.5 * w_s * T_s)


@njit(cache=True)
def pmsm_foc_step(s, g, i_a, i_b, w_M, theta, w_ref, tau_ff, u_max, torque_mode, tau_ref, out):
    """One PMSM control step, i_d = 0 in the rotor frame (theta = theta_e)."""
    T_s = g[G_T_S]
    n_p = g[G_N_P]
    L_s = g[G_L_I]
    psi_f = g[G_PSI_F]
    i_max = g[G_I_MAX]
    i_d, i_q = park_jit(i_a, i_b, theta)
    K_t = 1.5 * n_p * psi_f
    i_q_ref = _speed_loop(s, g, w_M, w_ref, tau_ff, K_t, i_max, torque_mode, tau_ref)
    w_e = n_p * w_M
    ff_d = -w_e * L_s * i_q
    ff_q = w_e * (L_s * i_d + psi_f)
    u_d, u_q = _current_loops(s, g, i_d, i_q, 0.0, i_q_ref, ff_d, ff_q, u_max)
    out[0], out[1] = inverse_park_jit(u_d, u_q, theta + 0.5 * w_e * T_s)


class FocController:
    """Python face of the controller kernels (the drive calls the kernels directly).

    step(i_s_ab, feedback, w_ref, u_max) -> (u_alpha, u_beta) for the coming period.
    """

    def __init__(self, params: MachineParams, T_s: float, gains: FocGains | None = None):
        self.params = params
        self.T_s = float(T_s)
        self.gains = gains if gains is not None else derive_gains(params, T_s)
        self.g = gain_vector(params, T_s, self.gains)
        self.s = np.zeros(N_CTL_STATES)
        self._out = np.zeros(2)
        self.is_im = isinstance(params, ImParams)

    def reset(self) -> None:
        self.s[:] = 0.0

    def step(
        self, i_s_ab: tuple[float, float], feedback: Feedback, w_ref: float, u_max: float,
        tau_ref: float | None = None,
    ) -> tuple[float, float]:
        tm = tau_ref is not None
        tr = 0.0 if tau_ref is None else float(tau_ref)
        if self.is_im:
            psi = -1.0 if feedback.psi_r is None else float(feedback.psi_r)
            im_foc_step(self.s, self.g, i_s_ab[0], i_s_ab[1], feedback.w_M, feedback.theta_e, psi,
                        w_ref, feedback.tau_L_ff, u_max, tm, tr, self._out)
        else:
            pmsm_foc_step(self.s, self.g, i_s_ab[0], i_s_ab[1], feedback.w_M, feedback.theta_e,
                          w_ref, feedback.tau_L_ff, u_max, tm, tr, self._out)
        return float(self._out[0]), float(self._out[1])

    @property
    def i_dq_ref(self) -> tuple[float, float]:
        return float(self.s[S_ID_REF]), float(self.s[S_IQ_REF])

    @property
    def i_dq(self) -> tuple[float, float]:
        return float(self.s[S_ID]), float(self.s[S_IQ])

    @property
    def speed_integrator(self) -> float:
        return float(self.s[S_I_W])
