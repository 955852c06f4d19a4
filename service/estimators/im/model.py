"""Induction-machine model as the IM estimators see it (stator frame, T-model).

State ``x = [i_alpha, i_beta, psi_alpha, psi_beta, w_m]`` (A, A, Wb, Wb, electrical rad/s), an
optional sixth random-walk state ``tau_L`` (N m); input ``u = u_s_ab`` (V, the mean over the
period), output ``y = [i_alpha, i_beta]``. The equations (shared/notes/models.md)::

    sigma = 1 - L_m^2/(L_s L_r),  T_r = L_r/R_r,  eta = L_m/(sigma L_s L_r),
    xi = (R_s L_r^2 + R_r L_m^2)/(sigma L_s L_r^2),  zeta = 1.5 n_p^2 L_m/(J L_r)

    d i_a/dt   = -xi i_a + (eta/T_r) psi_a + eta w_m psi_b + u_a/(sigma L_s)
    d i_b/dt   = -xi i_b + (eta/T_r) psi_b - eta w_m psi_a + u_b/(sigma L_s)
    d psi_a/dt = (L_m/T_r) i_a - psi_a/T_r - w_m psi_b
    d psi_b/dt = (L_m/T_r) i_b - psi_b/T_r + w_m psi_a
    d w_m/dt   = zeta (psi_a i_b - psi_b i_a) - (B/J) w_m [- (n_p/J) tau_L]
    d tau_L/dt = 0                                    (6-state form only)

i.e. ``d w_m/dt = n_p/J (tau_M - tau_L - B w_M)``. In the paper's 5-state form the load torque is
not a state and enters as process noise on the speed row.

Discretisations (over T_s, the voltage held): ``"euler"`` (the paper's, x+ = x + T f(x)) and
``"heun"`` (default; second order: x1 = x + T f(x), x+ = x + T/2 (f(x) + f(x1))). The Jacobian
F is the exact derivative of the map used: Euler ``F = I + T A(x)``; Heun
``F = I + T/2 (A(x) + A(x1) (I + T A(x)))`` (chain rule through the predictor stage).

Runtime parameters R_s, L_s, J (tracked by the PSO) live in a small float64 vector (see
``pack_params``) that the compiled kernels read every step; R_r, L_r, L_m, n_p, B are fixed.

This module is the one source of these equations: ``coefficients``, ``electrical``, ``speed_rate``
and ``jacobian`` below are written once, compiled by numba and inlined (``inline="always"``) into
the filter kernels (``kernels.py``) and the PSO fitness (``pso.py``); plain numpy code (the bench's
reference EKF) calls the same functions' Python originals (``.py_func``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fluxtrack.core.machines import ImParams

# Layout of the parameter vector read by the kernels.
P_RS, P_LS, P_RR, P_LR, P_LM, P_NP, P_J, P_B, P_TS = range(9)
N_P = 9

EULER = 0
HEUN = 1
DISCRETISATIONS: dict[str, int] = {"euler": EULER, "heun": HEUN}

STATE_NAMES_5 = ("i_alpha", "i_beta", "psi_alpha", "psi_beta", "w_m")
STATE_NAMES_6 = STATE_NAMES_5 + ("tau_L",)


def pack_params(params: ImParams, T_s: float) -> np.ndarray:
    """The kernels' parameter vector [R_s, L_s, R_r, L_r, L_m, n_p, J, B, T_s] (SI)."""
    p = np.empty(N_P)
    p[P_RS], p[P_LS], p[P_RR] = params.R_s, params.L_s, params.R_r
    p[P_LR], p[P_LM], p[P_NP] = params.L_r, params.L_m, float(params.n_p)
    p[P_J], p[P_B], p[P_TS] = params.J, params.B, float(T_s)
    return p


def rated_flux(params: ImParams) -> float:
    """Nominal rotor flux (Wb) estimated from the rating: stator flux u_n / w_m_n scaled by
    L_m / L_s (the rotor flux seen through the magnetising branch)."""
    r = params.nominal()
    w_m_n = r.w_M_n * params.n_p
    return r.u_n / w_m_n * params.L_m / params.L_s


# --- the equations (one source; inlined by numba into the kernels and the PSO fitness) -------
_inline = njit(cache=True, nogil=True, inline="always")


@_inline
def coefficients(R_s, L_s, R_r, L_r, L_m, n_p, J, B):
    """Derived model coefficients (SI): (xi, eta/T_r, eta, L_m/T_r, 1/T_r, 1/(sigma L_s), zeta,
    B/J, n_p/J) with the names of the module docstring."""
    sig = 1.0 - L_m * L_m / (L_s * L_r)
    sLs = sig * L_s
    eta = L_m / (sLs * L_r)
    xi = (R_s * L_r * L_r + R_r * L_m * L_m) / (sLs * L_r * L_r)
    inv_Tr = R_r / L_r
    return (xi, eta * inv_Tr, eta, L_m * inv_Tr, inv_Tr, 1.0 / sLs, 1.5 * n_p * n_p * L_m / (J * L_r),
            B / J, n_p / J)


@_inline
def electrical(ia, ib, pa, pb, w, ua, ub, xi, etr, eta, lmtr, itr, isl):
    """d(i_a, i_b, psi_a, psi_b)/dt at speed w (electrical rad/s) and voltage (ua, ub)."""
    dia = -xi * ia + etr * pa + eta * w * pb + isl * ua
    dib = -xi * ib + etr * pb - eta * w * pa + isl * ub
    dpa = lmtr * ia - itr * pa - w * pb
    dpb = lmtr * ib - itr * pb + w * pa
    return dia, dib, dpa, dpb


@_inline
def speed_rate(ia, ib, pa, pb, w, tl, zeta, bj, npj):
    """d w_m/dt = n_p/J (tau_M - tau_L - B w_M), tau_M = 1.5 n_p L_m/L_r (psi_a i_b - psi_b i_a)."""
    return zeta * (pa * ib - pb * ia) - bj * w - npj * tl


@_inline
def torque(ia, ib, pa, pb, n_p, L_m, L_r):
    """Air-gap torque tau_M (N m)."""
    return 1.5 * n_p * L_m / L_r * (pa * ib - pb * ia)


@_inline
def jacobian(x0, x1, x2, x3, x4, A, xi, etr, eta, lmtr, itr, zeta, bj, npj):
    """Continuous Jacobian A = df/dx (6x6, the tau_L column/row included) into A."""
    for i in range(6):
        for j in range(6):
            A[i, j] = 0.0
    A[0, 0] = -xi
    A[0, 2] = etr
    A[0, 3] = eta * x4
    A[0, 4] = eta * x3
    A[1, 1] = -xi
    A[1, 2] = -eta * x4
    A[1, 3] = etr
    A[1, 4] = -eta * x2
    A[2, 0] = lmtr
    A[2, 2] = -itr
    A[2, 3] = -x4
    A[2, 4] = -x3
    A[3, 1] = lmtr
    A[3, 2] = x4
    A[3, 3] = -itr
    A[3, 4] = x2
    A[4, 0] = -zeta * x3
    A[4, 1] = zeta * x2
    A[4, 2] = zeta * x1
    A[4, 3] = -zeta * x0
    A[4, 4] = -bj
    A[4, 5] = -npj
