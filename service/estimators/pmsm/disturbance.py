"""Load-disturbance observers of the PMSM drive (the paper's "inertia compensation").

Both take the electrical torque tau_M = 1.5 n_p psi_f i_q (N m; i_q on the estimated angle) and
the ESTIMATED mechanical speed w_M (rad/s) of the EKF, once per sample T_s (s).

1. Disturbance observer (the paper's, `pmsm-ekf`)::

       Delta_hat = F(s) tau_M - J s F(s) w_M,      F(s) = 1 / (T_i s + 1)

   The derivative is the filtered derivative s / (T_i s + 1), discretised by backward Euler
   (y_k (T_i + T_s) = T_i y_{k-1} + w_k - w_{k-1}). tau_M passes the same F so that both terms
   stay time-aligned: then Delta_hat = F(s) Delta exactly for the rigid-body model (with B = 0),
   a first-order lag of time constant T_i after a load step. (`filter_tau=False` is the paper's
   literal form with raw tau_M.) Delta_hat contains everything that is not J dw/dt: the load
   and the friction B w_M; it is what the service publishes as TAU_L.

2. Mechanical observer (`pmsm-ekf-mech`): Luenberger observer of the rigid-body model, states
   z = [w_M, tau_L], tau_L a random walk::

       predict   w- = w + T_s / J (tau_M - tau_L - B w),   tau- = tau_L
       correct   w = w- + l_1 (w_M - w-),   tau_L = tau- + l_2 (w_M - w-)

   With A = [[a, -T_s/J], [0, 1]], a = 1 - B T_s / J, C = [1, 0], the error matrix of this
   current-estimator form is A - L C A; its characteristic polynomial placed at (z - p)^2,
   p = exp(-w_o T_s), gives l_1 = 1 - p^2 / a and l_2 = -(1 - p)^2 J / T_s.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# disturbance-observer state layout: [w_prev, dw_f, tau_f, delta]
DOB_W_PREV, DOB_DW_F, DOB_TAU_F, DOB_DELTA = 0, 1, 2, 3
DOB_SIZE = 4
# mechanical-observer state layout: [w_M, tau_L]
MECH_W, MECH_TAU = 0, 1
MECH_SIZE = 2


def mech_observer_gains(J: float, B: float, T_s: float, w_o: float) -> tuple[float, float]:
    """(l_1, l_2) placing both error poles of the mechanical observer at exp(-w_o T_s)."""
    p = math.exp(-w_o * T_s)
    a = 1.0 - B * T_s / J
    return 1.0 - p * p / a, -((1.0 - p) ** 2) * J / T_s


@njit(cache=True, nogil=True)
def dob_reset(d: np.ndarray, w_M: float) -> None:
    d[DOB_W_PREV] = w_M
    d[DOB_DW_F] = 0.0
    d[DOB_TAU_F] = 0.0
    d[DOB_DELTA] = 0.0


@njit(cache=True, nogil=True)
def dob_step(d: np.ndarray, w_M: float, tau_M: float, J: float, T_i: float, T_s: float,
             filter_tau: bool) -> float:
    """Advance the disturbance observer by one sample; returns Delta_hat (N m)."""
    den = T_i + T_s
    d[DOB_DW_F] = (T_i * d[DOB_DW_F] + (w_M - d[DOB_W_PREV])) / den
    d[DOB_W_PREV] = w_M
    if filter_tau:
        d[DOB_TAU_F] = (T_i * d[DOB_TAU_F] + T_s * tau_M) / den
    else:
        d[DOB_TAU_F] = tau_M
    d[DOB_DELTA] = d[DOB_TAU_F] - J * d[DOB_DW_F]
    return d[DOB_DELTA]


@njit(cache=True, nogil=True)
def mech_reset(m: np.ndarray, w_M: float) -> None:
    m[MECH_W] = w_M
    m[MECH_TAU] = 0.0


@njit(cache=True, nogil=True)
def mech_step(m: np.ndarray, w_M: float, tau_M: float, J: float, B: float, T_s: float,
              l_1: float, l_2: float) -> float:
    """Advance the mechanical observer by one sample; returns tau_L_hat (N m)."""
    w_pred = m[MECH_W] + T_s / J * (tau_M - m[MECH_TAU] - B * m[MECH_W])
    e = w_M - w_pred
    m[MECH_W] = w_pred + l_1 * e
    m[MECH_TAU] = m[MECH_TAU] + l_2 * e
    return m[MECH_TAU]


@njit(cache=True, nogil=True)
def _dob_run(d, w_M, tau_M, J, T_i, T_s, filter_tau, out):
    for k in range(w_M.shape[0]):
        out[k] = dob_step(d, w_M[k], tau_M[k], J, T_i, T_s, filter_tau)


@njit(cache=True, nogil=True)
def _mech_run(m, w_M, tau_M, J, B, T_s, l_1, l_2, out, w_out):
    for k in range(w_M.shape[0]):
        out[k] = mech_step(m, w_M[k], tau_M[k], J, B, T_s, l_1, l_2)
        w_out[k] = m[MECH_W]


class DisturbanceObserver:
    """Stand-alone disturbance observer (the EKF kernels run the same `dob_step`)."""

    def __init__(self, J: float, T_s: float, T_i: float, filter_tau: bool = True, w_M0: float = 0.0):
        self.J, self.T_s, self.T_i, self.filter_tau = float(J), float(T_s), float(T_i), bool(filter_tau)
        self.d = np.zeros(DOB_SIZE)
        dob_reset(self.d, w_M0)

    def step(self, w_M: float, tau_M: float) -> float:
        return dob_step(self.d, w_M, tau_M, self.J, self.T_i, self.T_s, self.filter_tau)

    def run(self, w_M: np.ndarray, tau_M: np.ndarray) -> np.ndarray:
        out = np.empty(len(w_M))
        _dob_run(self.d, np.ascontiguousarray(w_M, dtype=np.float64),
                 np.ascontiguousarray(tau_M, dtype=np.float64), self.J, self.T_i, self.T_s,
                 self.filter_tau, out)
        return out


class MechanicalObserver:
    """Stand-alone mechanical observer (the EKF kernels run the same `mech_step`)."""

    def __init__(self, J: float, B: float, T_s: float, w_o: float, w_M0: float = 0.0):
        self.J, self.B, self.T_s = float(J), float(B), float(T_s)
        self.l_1, self.l_2 = mech_observer_gains(self.J, self.B, self.T_s, w_o)
        self.m = np.zeros(MECH_SIZE)
        mech_reset(self.m, w_M0)

    def step(self, w_M: float, tau_M: float) -> float:
        return mech_step(self.m, w_M, tau_M, self.J, self.B, self.T_s, self.l_1, self.l_2)

    def run(self, w_M: np.ndarray, tau_M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tau_L_hat, w_M_hat) per sample."""
        out = np.empty(len(w_M))
        w_out = np.empty(len(w_M))
        _mech_run(self.m, np.ascontiguousarray(w_M, dtype=np.float64),
                  np.ascontiguousarray(tau_M, dtype=np.float64), self.J, self.B, self.T_s,
                  self.l_1, self.l_2, out, w_out)
        return out, w_out
