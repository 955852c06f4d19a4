"""Surface-PMSM model in the stationary frame, as the PMSM EKF sees it.

State x = [i_alpha, i_beta, w_e, theta_e, dR_s, dpsi_f] (A, A, electrical rad/s, electrical rad,
ohm, Wb), input
u = [u_alpha, u_beta] (V), output y = [i_alpha, i_beta]. The physics (the seed paper's eqs. (1),
(9), (13) carry sign typos; these are the corrected forms, see shared/notes/models.md)::

    d i_alpha/dt = (-R_s i_alpha + w_e psi_f sin(theta_e) + u_alpha) / L_s
    d i_beta/dt  = (-R_s i_beta  - w_e psi_f cos(theta_e) + u_beta ) / L_s
    d w_e/dt     = 0                      (random walk, as the paper models it)
    d theta_e/dt = w_e
    d dR_s/dt    = 0                      (random walk; R_s + dR_s is used above)
    d dpsi_f/dt  = 0                      (random walk; psi_f + dpsi_f is used above)

dpsi_f is our extension too: a magnet flux off in the parameter file (tolerance, temperature)
scales the back-EMF; without it the only state that can scale the back-EMF is w_e, which then
reads high by psi_f_true / psi_f_file while the angle stays locked (its rate is the true speed).
With dpsi_f the speed state keeps the rate of the angle.

dR_s is our extension (off in the paper's tuning: zero process noise and zero initial variance,
which makes the filter exactly the paper's 4-state EKF). It absorbs voltage errors proportional
to the current - the inverter's dead time above all, whose fundamental acts like an extra
resistance - that otherwise bias the speed and angle at low speed.

Two discretisations over one sample period T_s, the voltage held at its period mean:

- ``EULER`` (the paper's eq. (14)): x+ = x + T_s f(x, u), F = I + A(x) T_s with the
  continuous Jacobian A. The back-EMF is taken at the angle at the *start* of the period,
  which biases the angle estimate by about w_e T_s / 2.
- ``EXACT`` (default): the speed is constant over the step, so theta advances by w_e T_s
  exactly and the current ODE is linear with a rotating back-EMF; in complex notation
  (i = i_alpha + j i_beta, back-EMF = -j w_e psi_f e^{j theta}) its solution is

      i+ = e^{-aT} i + (1 - e^{-aT}) u / (a L_s) - j e^{j theta} g(w_e),
      g(w) = (w psi_f / L_s) (e^{j w T} - e^{-aT}) / (a + j w),   a = R_s / L_s.

  F is its exact Jacobian. No bias at any speed; costs a few complex exponentials.

All functions are numba-compiled, allocation-free and write into caller-provided arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fluxtrack.core.transforms import wrap_angle_jit

EULER = 0
EXACT = 1
METHODS: dict[str, int] = {"euler": EULER, "exact": EXACT}

N_X = 6  # state size
I_A, I_B, W_E, TH_E, D_R, D_PSI = 0, 1, 2, 3, 4, 5


@njit(cache=True, nogil=True)
def transition(x: np.ndarray, u_a: float, u_b: float, R_s: float, L_s: float, psi_f: float,
               T_s: float, method: int, R_min: float, R_max: float, x_out: np.ndarray,
               F: np.ndarray) -> None:
    """One step k-1 -> k: x_out = phi(x, u) and F = d phi / dx (6x6). theta is wrapped.

    The model resistance is R_s + dR_s, limited to [R_min, R_max] (ohm; the derivative
    column of dR_s is zero where the limit acts); the magnet flux psi_f + dpsi_f (the caller
    keeps dpsi_f in its limits). `x_out` may not alias `x`.
    """
    i_a, i_b, w, th = x[I_A], x[I_B], x[W_E], x[TH_E]
    psi_f = psi_f + x[D_PSI]
    R = R_s + x[D_R]
    limited = False
    if R < R_min:
        R, limited = R_min, True
    elif R > R_max:
        R, limited = R_max, True
    a = R / L_s
    for i in range(N_X):
        for j in range(N_X):
            F[i, j] = 0.0
    F[2, 2] = 1.0
    F[3, 2] = T_s
    F[3, 3] = 1.0
    F[4, 4] = 1.0
    F[5, 5] = 1.0
    x_out[W_E] = w
    x_out[TH_E] = wrap_angle_jit(th + w * T_s)
    x_out[D_R] = x[D_R]
    x_out[D_PSI] = x[D_PSI]
    if method == EULER:
        c = psi_f / L_s
        s, co = math.sin(th), math.cos(th)
        x_out[I_A] = i_a + T_s * (-a * i_a + c * w * s + u_a / L_s)
        x_out[I_B] = i_b + T_s * (-a * i_b - c * w * co + u_b / L_s)
        F[0, 0] = 1.0 - a * T_s
        F[0, 2] = T_s * c * s
        F[0, 3] = T_s * c * w * co
        F[1, 1] = 1.0 - a * T_s
        F[1, 2] = -T_s * c * co
        F[1, 3] = T_s * c * w * s
        d_R_a = -T_s * i_a / L_s
        d_R_b = -T_s * i_b / L_s
        F[0, 5] = T_s * w * s / L_s
        F[1, 5] = -T_s * w * co / L_s
    else:
        ed = math.exp(-a * T_s)
        gain_u = (1.0 - ed) / (a * L_s)
        rot = complex(math.cos(th), math.sin(th))  # e^{j theta}
        ewt = complex(math.cos(w * T_s), math.sin(w * T_s))  # e^{j w T}
        den = complex(a, w)
        num = ewt - ed
        k = psi_f / L_s
        g = k * w * num / den
        # dg/dw = k [num/den + w (jT e^{jwT}/den - j num/den^2)]
        dg = k * (num / den + w * (1j * T_s * ewt / den - 1j * num / (den * den)))
        emf = -1j * rot * g
        x_out[I_A] = ed * i_a + gain_u * u_a + emf.real
        x_out[I_B] = ed * i_b + gain_u * u_b + emf.imag
        d_th = rot * g  # d/dtheta of -j e^{j theta} g
        d_w = -1j * rot * dg
        F[0, 0] = ed
        F[1, 1] = ed
        F[0, 2] = d_w.real
        F[1, 2] = d_w.imag
        F[0, 3] = d_th.real
        F[1, 3] = d_th.imag
        # d/dR = (1/L_s) d/da of all three terms
        dgu = (T_s * ed / a - (1.0 - ed) / (a * a)) / L_s
        dga = k * w * (T_s * ed / den - num / (den * den))
        d_emf = -1j * rot * dga
        d_R_a = (-T_s * ed * i_a + dgu * u_a + d_emf.real) / L_s
        d_R_b = (-T_s * ed * i_b + dgu * u_b + d_emf.imag) / L_s
        # the back-EMF term is linear in psi_f: d/dpsi_f = -j e^{j theta} g / psi_f
        d_psi = -1j * rot * (w * num / den) / L_s
        F[0, 5] = d_psi.real
        F[1, 5] = d_psi.imag
    if not limited:
        F[0, 4] = d_R_a
        F[1, 4] = d_R_b
