"""Surface PMSM plant (L_d = L_q = L_s) with mechanics, continuous time, stationary frame.

State::

    x = [i_alpha, i_beta, w_M, theta_M]      A, A, mechanical rad/s, mechanical rad in (-pi, pi]

Equations (theta_e = n_p theta_M, w_e = n_p w_M)::

    L_s d i_alpha/dt = -R_s i_alpha + w_e psi_f sin(theta_e) + u_alpha
    L_s d i_beta/dt  = -R_s i_beta  - w_e psi_f cos(theta_e) + u_beta
    tau_M = 1.5 n_p psi_f (-i_alpha sin(theta_e) + i_beta cos(theta_e))
    J d w_M/dt = tau_M - tau_L - (B + k_w) w_M

Integrated by RK4 with sub-steps (the estimators use their own Euler-discretised model).
Parameter vector: [n_p, R_s, L_s, psi_f, J, B]; input vector: [u_alpha, u_beta, tau_L, k_w].
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit

from fluxtrack.core.machines import PmsmParams
from fluxtrack.core.transforms import wrap_angle_jit
from fluxtrack.sim_ecu.plants.rk4 import make_rk4_step
from fluxtrack.sim_ecu.plants.wrapper import PlantWrapper

P_N_P, P_R_S, P_L_S, P_PSI_F, P_J, P_B = range(6)
N_PARAMS = 6
X_I_A, X_I_B, X_W_M, X_THETA_M = range(4)
N_STATES = 4
U_A, U_B, U_TAU_L, U_K_W = range(4)
N_INPUTS = 4
# observe() output layout, the same as the induction plant's
O_I_A, O_I_B, O_PSI_R_A, O_PSI_R_B, O_W_M, O_THETA_M, O_THETA_E, O_TAU_M = range(8)
N_OUTPUTS = 8

PARAM_INDEX = {"R_s": P_R_S, "L_s": P_L_S, "psi_f": P_PSI_F, "J": P_J, "B": P_B}


def param_vector(params: PmsmParams) -> np.ndarray:
    """The kernel parameter vector of a parameter set."""
    return np.array([params.n_p, params.R_s, params.L_s, params.psi_f, params.J, params.B], dtype=np.float64)


@njit(cache=True)
def derivative(x, u, p, imposed, dx):
    """dx/dt into `dx`. imposed: speed held (mechanics bypassed)."""
    n_p = p[P_N_P]
    th = n_p * x[X_THETA_M]
    w_e = n_p * x[X_W_M]
    s = math.sin(th)
    c = math.cos(th)
    psi_f = p[P_PSI_F]
    dx[X_I_A] = (-p[P_R_S] * x[X_I_A] + w_e * psi_f * s + u[U_A]) / p[P_L_S]
    dx[X_I_B] = (-p[P_R_S] * x[X_I_B] - w_e * psi_f * c + u[U_B]) / p[P_L_S]
    if imposed:
        dx[X_W_M] = 0.0
    else:
        tau_M = 1.5 * n_p * psi_f * (-x[X_I_A] * s + x[X_I_B] * c)
        dx[X_W_M] = (tau_M - u[U_TAU_L] - (p[P_B] + u[U_K_W]) * x[X_W_M]) / p[P_J]
    dx[X_THETA_M] = x[X_W_M]


@njit(cache=True)
def torque(x, p):
    th = p[P_N_P] * x[X_THETA_M]
    return 1.5 * p[P_N_P] * p[P_PSI_F] * (-x[X_I_A] * math.sin(th) + x[X_I_B] * math.cos(th))


_rk4 = make_rk4_step(derivative)


@njit(cache=True)
def step(x, u, p, T_s, n_sub, imposed, work):
    """Advance x in place over T_s with u held: RK4 (plants.rk4), n_sub sub-steps; work is (5, N_STATES)."""
    _rk4(x, u, p, T_s, n_sub, imposed, work)
    x[X_THETA_M] = wrap_angle_jit(x[X_THETA_M])


@njit(cache=True)
def observe(x, p, out):
    """Outputs: [i_alpha, i_beta, psi_alpha, psi_beta (magnet flux psi_f on the rotor axis),
    w_M, theta_M, theta_e, tau_M]."""
    th = wrap_angle_jit(p[P_N_P] * x[X_THETA_M])
    s = math.sin(th)
    c = math.cos(th)
    out[O_I_A] = x[X_I_A]
    out[O_I_B] = x[X_I_B]
    out[O_PSI_R_A] = p[P_PSI_F] * c
    out[O_PSI_R_B] = p[P_PSI_F] * s
    out[O_W_M] = x[X_W_M]
    out[O_THETA_M] = x[X_THETA_M]
    out[O_THETA_E] = th
    out[O_TAU_M] = 1.5 * p[P_N_P] * p[P_PSI_F] * (-x[X_I_A] * s + x[X_I_B] * c)


@njit(cache=True)
def magnetic_energy(x, p):
    """Current-dependent stored magnetic energy (J); the magnet's own energy is constant."""
    return 0.75 * p[P_L_S] * (x[X_I_A] * x[X_I_A] + x[X_I_B] * x[X_I_B])


@njit(cache=True)
def copper_losses(x, p):
    return 1.5 * p[P_R_S] * (x[X_I_A] * x[X_I_A] + x[X_I_B] * x[X_I_B])


class PmsmPlant(PlantWrapper):
    """Convenience wrapper (tests, notebooks): holds state, parameters and scratch arrays."""

    machine_type = "pmsm"
    kernels = sys.modules[__name__]  # this module: param_vector, step, observe, N_*
