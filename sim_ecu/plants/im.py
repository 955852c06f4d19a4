"""Induction machine plant: T-model with mechanics, continuous time, stationary frame.

State (flux formulation, chosen so that magnetic saturation stays algebraic later)::

    x = [psi_s_alpha, psi_s_beta, psi_r_alpha, psi_r_beta, w_M, theta_M]

    Wb (stator and rotor flux linkages), mechanical rad/s, mechanical rad in (-pi, pi].

Equations (stator frame, rotor quantities referred to the stator)::

    d psi_s/dt = u_s - R_s i_s
    d psi_r/dt = -R_r i_r + j w_m psi_r                w_m = n_p w_M
    [psi_s; psi_r] = [[L_s, L_m], [L_m, L_r]] [i_s; i_r]
    tau_M = 1.5 n_p (psi_s_alpha i_s_beta - psi_s_beta i_s_alpha)
    J d w_M/dt = tau_M - tau_L - (B + k_w) w_M         k_w: speed-proportional load (N m s/rad)

The estimators use the current/rotor-flux form of the same physics, written separately, and
discretise it by Euler/Heun; here it is integrated by RK4 with sub-steps, so the plant is the
better model. `_currents` is the one place where inductances enter.

Main-flux saturation (optional, sat_a > 0): the magnetising inductance falls with the
magnetising flux |psi_m| along

    L_m(|psi_m|) = L_m0 / (1 + (sat_a |psi_m|)^sat_b)

the form motulator uses for its saturated 2.2 kW machine (Gamma model, L_s(psi_s) =
0.34 / (1 + (0.84 psi_s)^7), after Qu, Ranta, Hinkkanen, Luomi, "Loss-minimizing flux level
control of induction motor drives", IEEE Trans. Ind. Appl. 48(3), 2012; Slemon 1989 for the
Gamma model's saturation). Here it acts on the T model's L_m with the leakage inductances
L_ls = L_s - L_m0 and L_lr = L_r - L_m0 constant. With psi_m = L_m(|psi_m|) (i_s + i_r),
psi_s = L_ls i_s + psi_m and psi_r = L_lr i_r + psi_m, psi_m is parallel to
v = psi_s / L_ls + psi_r / L_lr and its magnitude m solves the monotone scalar equation

    m (1/L_m0 + 1/L_ls + 1/L_lr) + sat_a^sat_b m^(sat_b + 1) / L_m0 = |v|

(Newton, from the unsaturated solution, which bounds it from above).

Parameter vector layout (`param_vector`): [n_p, R_s, L_s, R_r, L_r, L_m, J, B, sat_a, sat_b]
(sat_a in 1/Wb; sat_a = 0: linear magnetics, the closed-form currents).
Input vector layout: [u_alpha (V), u_beta (V), tau_L (N m), k_w (N m s/rad)].
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit

from fluxtrack.core.machines import ImParams
from fluxtrack.core.transforms import wrap_angle_jit
from fluxtrack.sim_ecu.plants.rk4 import make_rk4_step
from fluxtrack.sim_ecu.plants.wrapper import PlantWrapper

P_N_P, P_R_S, P_L_S, P_R_R, P_L_R, P_L_M, P_J, P_B, P_SAT_A, P_SAT_B = range(10)
N_PARAMS = 10
X_PSI_S_A, X_PSI_S_B, X_PSI_R_A, X_PSI_R_B, X_W_M, X_THETA_M = range(6)
N_STATES = 6
U_A, U_B, U_TAU_L, U_K_W = range(4)
N_INPUTS = 4
# observe() output layout
O_I_A, O_I_B, O_PSI_R_A, O_PSI_R_B, O_W_M, O_THETA_M, O_THETA_E, O_TAU_M = range(8)
N_OUTPUTS = 8

PARAM_INDEX = {"R_s": P_R_S, "L_s": P_L_S, "R_r": P_R_R, "L_r": P_L_R, "L_m": P_L_M, "J": P_J, "B": P_B}


def param_vector(params: ImParams, sat_a: float = 0.0, sat_b: float = 0.0) -> np.ndarray:
    """The kernel parameter vector of a parameter set; sat_a (1/Wb), sat_b: main-flux saturation
    (module docstring; sat_a = 0: none)."""
    return np.array(
        [params.n_p, params.R_s, params.L_s, params.R_r, params.L_r, params.L_m, params.J, params.B,
         sat_a, sat_b],
        dtype=np.float64,
    )


@njit(cache=True)
def magnetising_inductance(psi_m, p):
    """L_m (H) at the magnetising-flux magnitude psi_m (Wb): the saturation curve."""
    a = p[P_SAT_A]
    if a <= 0.0:
        return p[P_L_M]
    return p[P_L_M] / (1.0 + (a * psi_m) ** p[P_SAT_B])


def state_from_currents(
    params: ImParams, i_s_ab: tuple[float, float], psi_r_ab: tuple[float, float],
    w_M: float = 0.0, theta_M: float = 0.0,
) -> np.ndarray:
    """Plant state for a given stator current (A) and rotor flux (Wb)."""
    L_s, L_r, L_m = params.L_s, params.L_r, params.L_m
    i_r = [(psi_r_ab[j] - L_m * i_s_ab[j]) / L_r for j in range(2)]
    psi_s = [L_s * i_s_ab[j] + L_m * i_r[j] for j in range(2)]
    return np.array([psi_s[0], psi_s[1], psi_r_ab[0], psi_r_ab[1], w_M, theta_M], dtype=np.float64)


@njit(cache=True)
def _magnetising(x, p):
    """(|psi_m|, v_a, v_b, |v|): the saturated solution for |psi_m| (Wb; module docstring) and
    the flux sum v = psi_s / L_ls + psi_r / L_lr whose direction psi_m has."""
    L_m0 = p[P_L_M]
    L_ls = p[P_L_S] - L_m0
    L_lr = p[P_L_R] - L_m0
    va = x[X_PSI_S_A] / L_ls + x[X_PSI_R_A] / L_lr
    vb = x[X_PSI_S_B] / L_ls + x[X_PSI_R_B] / L_lr
    v = math.sqrt(va * va + vb * vb)
    c0 = 1.0 / L_m0 + 1.0 / L_ls + 1.0 / L_lr
    m = v / c0
    a = p[P_SAT_A]
    if a <= 0.0 or v == 0.0:
        return m, va, vb, v
    b = p[P_SAT_B]
    k = a ** b / L_m0
    for _ in range(50):
        g = m * c0 + k * m ** (b + 1.0) - v
        dg = c0 + (b + 1.0) * k * m ** b
        dm = g / dg
        m -= dm
        if abs(dm) <= 1e-13 * m:
            break
    return m, va, vb, v


@njit(cache=True)
def magnetising_flux(x, p):
    """|psi_m| (Wb) of the state (the saturated solution; module docstring)."""
    return _magnetising(x, p)[0]


@njit(cache=True)
def _currents(x, p):
    """(i_s_alpha, i_s_beta, i_r_alpha, i_r_beta) from the fluxes (saturated when sat_a > 0)."""
    if p[P_SAT_A] > 0.0:
        L_ls = p[P_L_S] - p[P_L_M]
        L_lr = p[P_L_R] - p[P_L_M]
        m, va, vb, v = _magnetising(x, p)
        k = m / v if v > 0.0 else 0.0
        pma = k * va
        pmb = k * vb
        return ((x[X_PSI_S_A] - pma) / L_ls, (x[X_PSI_S_B] - pmb) / L_ls,
                (x[X_PSI_R_A] - pma) / L_lr, (x[X_PSI_R_B] - pmb) / L_lr)
    L_s = p[P_L_S]
    L_r = p[P_L_R]
    L_m = p[P_L_M]
    inv_det = 1.0 / (L_s * L_r - L_m * L_m)
    i_sa = (L_r * x[X_PSI_S_A] - L_m * x[X_PSI_R_A]) * inv_det
    i_sb = (L_r * x[X_PSI_S_B] - L_m * x[X_PSI_R_B]) * inv_det
    i_ra = (L_s * x[X_PSI_R_A] - L_m * x[X_PSI_S_A]) * inv_det
    i_rb = (L_s * x[X_PSI_R_B] - L_m * x[X_PSI_S_B]) * inv_det
    return i_sa, i_sb, i_ra, i_rb


@njit(cache=True)
def torque(x, p):
    """Electromagnetic torque tau_M (N m)."""
    i_sa, i_sb, _, _ = _currents(x, p)
    return 1.5 * p[P_N_P] * (x[X_PSI_S_A] * i_sb - x[X_PSI_S_B] * i_sa)


@njit(cache=True)
def derivative(x, u, p, imposed, dx):
    """dx/dt into `dx`. imposed: speed held (mechanics bypassed, d w_M/dt = 0)."""
    i_sa, i_sb, i_ra, i_rb = _currents(x, p)
    w_m = p[P_N_P] * x[X_W_M]
    dx[X_PSI_S_A] = u[U_A] - p[P_R_S] * i_sa
    dx[X_PSI_S_B] = u[U_B] - p[P_R_S] * i_sb
    dx[X_PSI_R_A] = -p[P_R_R] * i_ra - w_m * x[X_PSI_R_B]
    dx[X_PSI_R_B] = -p[P_R_R] * i_rb + w_m * x[X_PSI_R_A]
    if imposed:
        dx[X_W_M] = 0.0
    else:
        tau_M = 1.5 * p[P_N_P] * (x[X_PSI_S_A] * i_sb - x[X_PSI_S_B] * i_sa)
        dx[X_W_M] = (tau_M - u[U_TAU_L] - (p[P_B] + u[U_K_W]) * x[X_W_M]) / p[P_J]
    dx[X_THETA_M] = x[X_W_M]


_rk4 = make_rk4_step(derivative)


@njit(cache=True)
def step(x, u, p, T_s, n_sub, imposed, work):
    """Advance x in place over T_s with input u held, RK4 with n_sub sub-steps (plants.rk4).

    work: preallocated (5, N_STATES) scratch array (no allocation here).
    """
    _rk4(x, u, p, T_s, n_sub, imposed, work)
    x[X_THETA_M] = wrap_angle_jit(x[X_THETA_M])


@njit(cache=True)
def observe(x, p, out):
    """Outputs into `out`: [i_s_alpha, i_s_beta, psi_r_alpha, psi_r_beta, w_M, theta_M,
    theta_e (rotor-flux angle), tau_M]."""
    i_sa, i_sb, _, _ = _currents(x, p)
    out[O_I_A] = i_sa
    out[O_I_B] = i_sb
    out[O_PSI_R_A] = x[X_PSI_R_A]
    out[O_PSI_R_B] = x[X_PSI_R_B]
    out[O_W_M] = x[X_W_M]
    out[O_THETA_M] = x[X_THETA_M]
    out[O_THETA_E] = math.atan2(x[X_PSI_R_B], x[X_PSI_R_A])
    out[O_TAU_M] = 1.5 * p[P_N_P] * (x[X_PSI_S_A] * i_sb - x[X_PSI_S_B] * i_sa)


@njit(cache=True)
def magnetic_energy(x, p):
    """Stored magnetic energy (J), amplitude-invariant scaling (factor 1.5)."""
    i_sa, i_sb, i_ra, i_rb = _currents(x, p)
    return 0.75 * (x[X_PSI_S_A] * i_sa + x[X_PSI_S_B] * i_sb + x[X_PSI_R_A] * i_ra + x[X_PSI_R_B] * i_rb)


@njit(cache=True)
def copper_losses(x, p):
    """Stator + rotor copper losses (W)."""
    i_sa, i_sb, i_ra, i_rb = _currents(x, p)
    return 1.5 * (p[P_R_S] * (i_sa * i_sa + i_sb * i_sb) + p[P_R_R] * (i_ra * i_ra + i_rb * i_rb))


class ImPlant(PlantWrapper):
    """Convenience wrapper (tests, notebooks): holds state, parameters and scratch arrays."""

    machine_type = "induction"
    kernels = sys.modules[__name__]  # this module: param_vector, step, observe, N_*
