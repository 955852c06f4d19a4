"""Compiled hot path of the PMSM estimators: EKF step, load-disturbance observers, batch loop.

Everything an estimator instance owns lives in ONE preallocated float64 array `mem` (config,
state, covariance, observer states, health, workspace), so that a step from Python is a
single cheap numba call with one array and four floats, and the kernels allocate nothing.
The layout is given by the index constants below; `fluxtrack.estimators.pmsm.ekf` fills it.

One step (sample k: current at t_k, voltage mean over [t_k - T_s, t_k)):
  1. reject if any input is non-finite (counted, state and covariance untouched);
  2. EKF predict k-1 -> k with u_k (`pmsm_model.transition`), P = F P F^T + Q;
  3. EKF correct with i_k, H = [I_2 0]; Joseph form; P symmetrised, diagonal floored;
     NIS = nu^T S^-1 nu (chi-square, 2 dof); theta wrapped to (-pi, pi];
  4. both load observers advance on the corrected estimate (disturbance.py documents them);
  5. health: CONVERGING while fewer than CONV_N samples or var(theta) > TH_VAR_MAX,
     DEGRADED while the averaged NIS exceeds NIS_HI, else VALID.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fluxtrack.estimators.pmsm.disturbance import (DOB_DELTA, DOB_SIZE, MECH_SIZE, MECH_TAU, dob_reset,
                                                   dob_step, mech_reset, mech_step)
from fluxtrack.core.transforms import wrap_angle_jit as wrap_angle
from fluxtrack.estimators.pmsm.model import N_X, transition

# --- config ---------------------------------------------------------------------------------
C_R_S, C_L_S, C_PSI_F, C_N_P, C_J, C_B, C_T_S, C_METHOD = 0, 1, 2, 3, 4, 5, 6, 7
C_R_I = 8  # measurement noise variance per current component (A^2)
C_NIS_ALPHA = 9  # exponential averaging weight of the NIS
C_NIS_HI = 10  # averaged NIS above this -> DEGRADED
C_CONV_N = 11  # samples after reset before VALID can be reported
C_TH_VAR_MAX = 12  # theta variance (rad^2) above which the angle counts as not converged
C_T_I = 13  # disturbance-observer filter time constant (s)
C_MECH_L1 = 14  # mechanical observer gains (current-estimator form)
C_MECH_L2 = 15
C_P_FLOOR = 16  # smallest allowed covariance diagonal
C_DOB_FILTER_TAU = 17  # 1.0: low-pass tau_M with the same filter as the derivative
C_R_MIN = 18  # smallest R_s + dR_s the model may use (ohm)
C_R_MAX = 19  # largest (ohm)
C_PSI_MIN = 20  # smallest psi_f + dpsi_f the model may use (Wb)
C_PSI_MAX = 21  # largest (Wb)
C_W_PSI = 22  # |w_e| below which dpsi_f is held (electrical rad/s): the back-EMF carries no psi_f
NX = N_X  # state size (pmsm_model.N_X)
NXX = N_X * N_X
Q0 = 23  # Q (NX x NX, row-major)
P00 = Q0 + NXX  # P(0)
X00 = P00 + NXX  # x(0)
# --- state ----------------------------------------------------------------------------------
X0 = X00 + NX  # x = [i_alpha, i_beta, w_e, theta_e, dR_s, dpsi_f]
P0 = X0 + NX  # P (NX x NX)
S_NIS = P0 + NXX
S_NIS_AVG = S_NIS + 1
S_N_OK = S_NIS + 2
S_REJ = S_NIS + 3
S_HEALTH = S_NIS + 4
D_W_PREV = S_NIS + 5  # disturbance observer state (disturbance.DOB_* layout)
D_DELTA = D_W_PREV + DOB_DELTA  # Delta_hat (N m)
D_TAU_M = D_W_PREV + DOB_SIZE  # electrical torque from the estimate (N m)
M_W = D_TAU_M + 1  # mechanical observer state (disturbance.MECH_* layout)
M_TAU = M_W + MECH_TAU  # its tau_L_hat (N m)
# --- workspace ------------------------------------------------------------------------------
W_XP = M_W + MECH_SIZE
W_F = W_XP + NX
W_FP = W_F + NXX
W_M = W_FP + NXX
W_BX = W_M + NXX
W_BP = W_BX + NX
W_K = W_BP + NXX
C_COAST_W2 = W_K + 2 * NX  # VALID bound of a coasted estimate: var(w_e) ((electrical rad/s)^2)
S_COAST_N = C_COAST_W2 + 1  # samples bridged by pmsm_coast
S_COAST_PHI = S_COAST_N + 1  # rotor angle advanced by coasting since the last measurement
S_U_PREV = S_COAST_N + 2  # 2 values: voltage of the last accepted sample
S_DU2 = S_COAST_N + 4  # average |u_k - u_{k-1}|^2 (V^2): how far a held voltage is off per sample
MEM_SIZE = S_COAST_N + 5

# output columns of the batch kernel
O_W_E, O_TH, O_TAU_DOB, O_TAU_MECH, O_W_MECH, O_NIS, O_STATE, O_TAU_M, O_I_A, O_I_B, O_DR, O_DPSI = range(12)
N_OUT = 12

ST_INIT, ST_CONVERGING, ST_VALID, ST_DEGRADED = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def pmsm_reset(mem: np.ndarray) -> None:
    """Initial state and covariance from the X00/P00 config; observers and health cleared."""
    for i in range(NX):
        mem[X0 + i] = mem[X00 + i]
    mem[X0 + 3] = wrap_angle(mem[X0 + 3])
    for i in range(NXX):
        mem[P0 + i] = mem[P00 + i]
    mem[S_NIS] = 0.0
    mem[S_NIS_AVG] = 0.0
    mem[S_N_OK] = 0.0
    mem[S_HEALTH] = ST_INIT
    mem[D_TAU_M] = 0.0
    dob_reset(mem[D_W_PREV:D_W_PREV + DOB_SIZE], mem[X0 + 2] / mem[C_N_P])
    mech_reset(mem[M_W:M_W + MECH_SIZE], mem[X0 + 2] / mem[C_N_P])


@njit(cache=True, nogil=True)
def _observers(mem: np.ndarray) -> None:
    """Advance both load observers (disturbance.py) on the corrected EKF state."""
    n_p = mem[C_N_P]
    th = mem[X0 + 3]
    i_q = -mem[X0] * math.sin(th) + mem[X0 + 1] * math.cos(th)
    tau_M = 1.5 * n_p * (mem[C_PSI_F] + mem[X0 + 5]) * i_q
    mem[D_TAU_M] = tau_M
    w_M = mem[X0 + 2] / n_p
    dob_step(mem[D_W_PREV:D_W_PREV + DOB_SIZE], w_M, tau_M, mem[C_J], mem[C_T_I], mem[C_T_S],
             mem[C_DOB_FILTER_TAU] > 0.5)
    mech_step(mem[M_W:M_W + MECH_SIZE], w_M, tau_M, mem[C_J], mem[C_B], mem[C_T_S],
              mem[C_MECH_L1], mem[C_MECH_L2])


# --- shared pieces of step and coast (inlined: the step is ~1 us) -------------------------------
@njit(cache=True, nogil=True, inline="always")
def _views(mem: np.ndarray):
    """(x, P, xp, F, FP, M, Q, K): the state, covariance, Q and workspace as arrays on `mem`."""
    x = mem[X0:X0 + NX]
    P = mem[P0:P0 + NXX].reshape((NX, NX))
    xp = mem[W_XP:W_XP + NX]
    F = mem[W_F:W_F + NXX].reshape((NX, NX))
    FP = mem[W_FP:W_FP + NXX].reshape((NX, NX))
    M = mem[W_M:W_M + NXX].reshape((NX, NX))
    Q = mem[Q0:Q0 + NXX].reshape((NX, NX))
    K = mem[W_K:W_K + 2 * NX].reshape((NX, 2))
    return x, P, xp, F, FP, M, Q, K


@njit(cache=True, nogil=True, inline="always")
def _n_active(P: np.ndarray, Q: np.ndarray) -> int:
    """States the products run over: dR_s and dpsi_f frozen (no process noise, no variance)
    keep their rows and columns of P at 0, so then only the first 4 (the paper's 4-state EKF,
    at its cost); dpsi_f frozen alone: the first 5."""
    if Q[5, 5] > 0.0 or P[5, 5] > 0.0:
        return NX
    return NX - 1 if (Q[4, 4] > 0.0 or P[4, 4] > 0.0) else NX - 2


@njit(cache=True, nogil=True, inline="always")
def _hold_psi(mem: np.ndarray, x: np.ndarray, P: np.ndarray, nx: int) -> int:
    """dpsi_f only where the back-EMF carries it (|w_e| >= C_W_PSI): below, it is a known
    constant for this step (its cross-covariances cleared, its variance kept; the products run
    over the other states). Returns the number of states the step runs over."""
    if nx == NX and abs(x[2]) < mem[C_W_PSI]:
        for j in range(NX - 1):
            P[5, j] = 0.0
            P[j, 5] = 0.0
        return NX - 1
    return nx


@njit(cache=True, nogil=True, inline="always")
def _save(mem: np.ndarray) -> None:
    """Keep x and P (W_BX, W_BP) so that a rejected step or coast can put them back."""
    for i in range(NX):
        mem[W_BX + i] = mem[X0 + i]
    for i in range(NXX):
        mem[W_BP + i] = mem[P0 + i]


@njit(cache=True, nogil=True, inline="always")
def _reject(mem: np.ndarray, n_x: int) -> None:
    """Put back the first n_x states and P as `_save` kept them; count the rejection."""
    for i in range(n_x):
        mem[X0 + i] = mem[W_BX + i]
    for i in range(NXX):
        mem[P0 + i] = mem[W_BP + i]
    mem[S_REJ] += 1.0


@njit(cache=True, nogil=True, inline="always")
def _predict_state(mem: np.ndarray, x: np.ndarray, u_a: float, u_b: float, xp: np.ndarray,
                   F: np.ndarray) -> None:
    """xp = phi(x, u) and its Jacobian F (`pmsm_model.transition`) with the configured model."""
    transition(x, u_a, u_b, mem[C_R_S], mem[C_L_S], mem[C_PSI_F], mem[C_T_S], int(mem[C_METHOD]),
               mem[C_R_MIN], mem[C_R_MAX], xp, F)


@njit(cache=True, nogil=True, inline="always")
def _matmul_into(A: np.ndarray, B: np.ndarray, C: np.ndarray, n: int) -> None:
    """C = A B over the leading n x n blocks."""
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * B[k, j]
            C[i, j] = acc


@njit(cache=True, nogil=True)
def pmsm_step(mem: np.ndarray, i_a: float, i_b: float, u_a: float, u_b: float) -> int:
    """One EKF + observer step in place. Returns 0 (accepted) or 1 (rejected, state kept)."""
    if not (math.isfinite(i_a) and math.isfinite(i_b) and math.isfinite(u_a) and math.isfinite(u_b)):
        mem[S_REJ] += 1.0
        return 1
    _save(mem)
    x, P, xp, F, FP, M, Q, K = _views(mem)
    nx = _hold_psi(mem, x, P, _n_active(P, Q))
    # predict
    _predict_state(mem, x, u_a, u_b, xp, F)
    _matmul_into(F, P, FP, nx)
    for i in range(nx):
        for j in range(nx):
            acc = Q[i, j]
            for k in range(nx):
                acc += FP[i, k] * F[j, k]
            P[i, j] = acc
    for i in range(nx):
        x[i] = xp[i]
    # correct: S = P[:2,:2] + R, K = P[:, :2] S^-1
    r = mem[C_R_I]
    s00 = P[0, 0] + r
    s01 = 0.5 * (P[0, 1] + P[1, 0])
    s11 = P[1, 1] + r
    det = s00 * s11 - s01 * s01
    if not (det > 0.0):
        _reject(mem, nx)
        return 1
    inv00 = s11 / det
    inv01 = -s01 / det
    inv11 = s00 / det
    n0 = i_a - x[0]
    n1 = i_b - x[1]
    nis = n0 * (inv00 * n0 + inv01 * n1) + n1 * (inv01 * n0 + inv11 * n1)
    for i in range(nx):
        K[i, 0] = P[i, 0] * inv00 + P[i, 1] * inv01
        K[i, 1] = P[i, 0] * inv01 + P[i, 1] * inv11
    for i in range(nx):
        x[i] += K[i, 0] * n0 + K[i, 1] * n1
    x[3] = wrap_angle(x[3])
    # keep R_s + dR_s physical (dR_s wanders where the current is too small to observe it)
    x[4] = min(max(x[4], mem[C_R_MIN] - mem[C_R_S]), mem[C_R_MAX] - mem[C_R_S])
    x[5] = min(max(x[5], mem[C_PSI_MIN] - mem[C_PSI_F]), mem[C_PSI_MAX] - mem[C_PSI_F])
    # Joseph form: P = (I - K H) P (I - K H)^T + K R K^T, M = I - K H
    for i in range(nx):
        for j in range(nx):
            M[i, j] = 1.0 if i == j else 0.0
        M[i, 0] -= K[i, 0]
        M[i, 1] -= K[i, 1]
    _matmul_into(M, P, FP, nx)
    for i in range(nx):
        for j in range(i + 1):
            acc = r * (K[i, 0] * K[j, 0] + K[i, 1] * K[j, 1])
            for k in range(nx):
                acc += FP[i, k] * M[j, k]
            F[i, j] = acc  # F is free after the predict; M is still read
    floor = mem[C_P_FLOOR]
    ok = True
    for i in range(nx):
        for j in range(i + 1):
            v = F[i, j]
            P[i, j] = v
            P[j, i] = v
        if not (P[i, i] > floor) and Q[i, i] > 0.0:
            P[i, i] = floor  # states without process noise (dR_s frozen) may sit at 0
        if not math.isfinite(x[i]):
            ok = False
    if not (ok and math.isfinite(nis) and math.isfinite(P[0, 0] + P[1, 1] + P[2, 2] + P[3, 3] + P[4, 4] + P[5, 5])):
        _reject(mem, nx)
        return 1
    # voltage statistics for coasting (held-voltage error)
    if mem[S_N_OK] > 0.0:
        dua = u_a - mem[S_U_PREV]
        dub = u_b - mem[S_U_PREV + 1]
        mem[S_DU2] += mem[C_NIS_ALPHA] * (dua * dua + dub * dub - mem[S_DU2])
    mem[S_U_PREV] = u_a
    mem[S_U_PREV + 1] = u_b
    mem[S_COAST_PHI] = 0.0
    # health
    n_ok = mem[S_N_OK] + 1.0
    mem[S_N_OK] = n_ok
    mem[S_NIS] = nis
    if n_ok == 1.0:
        mem[S_NIS_AVG] = nis
    else:
        a = mem[C_NIS_ALPHA]
        mem[S_NIS_AVG] = (1.0 - a) * mem[S_NIS_AVG] + a * nis
    if n_ok < mem[C_CONV_N] or P[3, 3] > mem[C_TH_VAR_MAX]:
        mem[S_HEALTH] = ST_CONVERGING
    elif mem[S_NIS_AVG] > mem[C_NIS_HI]:
        mem[S_HEALTH] = ST_DEGRADED
    else:
        mem[S_HEALTH] = ST_VALID
    _observers(mem)
    return 0


@njit(cache=True, nogil=True)
def pmsm_coast(mem: np.ndarray, n: int, u_a: float, u_b: float) -> int:
    """Prediction only over n sample periods with (u_a, u_b) held in the rotor frame (turned by
    the predicted angle advance since the last measurement): x = phi(x, u), P = F P F^T + Q +
    the held voltage's current noise (T_s du / L_s)^2 per period, the load observers advanced on the predicted estimate (keeps their time
    alignment for the next derivative). Returns the reported state: VALID only if the health
    was VALID and afterwards var(theta_e) <= C_TH_VAR_MAX and var(w_e) <= C_COAST_W2, else
    DEGRADED (INIT/CONVERGING as they were); -1 for a non-finite voltage or result (nothing
    changed, counted as rejected). n <= 0: nothing changes. The health itself is left to the next
    measurement."""
    h = int(mem[S_HEALTH])
    if n <= 0:
        return h
    if not (math.isfinite(u_a) and math.isfinite(u_b)):
        mem[S_REJ] += 1.0
        return -1
    _save(mem)
    x, P, xp, F, FP, _, Q, _ = _views(mem)
    nx = _hold_psi(mem, x, P, _n_active(P, Q))
    n_obs = W_XP - D_W_PREV  # both observers' states (contiguous); W_K is free while coasting
    for i in range(n_obs):
        mem[W_K + i] = mem[D_W_PREV + i]
    T = mem[C_T_S]
    # held-voltage error, per axis du2 / 2, through L_s: extra current process noise per sample
    q_hold = 0.5 * mem[S_DU2] * (T / mem[C_L_S]) ** 2
    phi = mem[S_COAST_PHI]
    for _ in range(n):
        # the drive's voltage turns with the rotor: hold it in the rotor frame
        phi += x[2] * T
        c, sn = math.cos(phi), math.sin(phi)
        ua = c * u_a - sn * u_b
        ub = sn * u_a + c * u_b
        _predict_state(mem, x, ua, ub, xp, F)
        _matmul_into(F, P, FP, nx)
        for i in range(nx):
            for j in range(i + 1):
                acc = Q[i, j]
                for k in range(nx):
                    acc += FP[i, k] * F[j, k]
                if i == j and i < 2:
                    acc += q_hold
                P[i, j] = acc
                P[j, i] = acc
        for i in range(nx):
            x[i] = xp[i]
        _observers(mem)
    ok = True
    for i in range(NX):
        if not math.isfinite(x[i]):
            ok = False
    for i in range(NXX):
        if not math.isfinite(mem[P0 + i]):
            ok = False
    if not ok:
        _reject(mem, NX)
        for i in range(n_obs):
            mem[D_W_PREV + i] = mem[W_K + i]
        return -1
    mem[S_COAST_N] += n
    mem[S_COAST_PHI] = phi
    if h == ST_VALID or h == ST_DEGRADED:
        if h == ST_VALID and P[3, 3] <= mem[C_TH_VAR_MAX] and P[2, 2] <= mem[C_COAST_W2]:
            return ST_VALID
        return ST_DEGRADED
    return h


@njit(cache=True, nogil=True)
def pmsm_run(mem: np.ndarray, i_ab: np.ndarray, u_ab: np.ndarray, out: np.ndarray) -> int:
    """Run `pmsm_step` over N samples; one row of `out` (N x N_OUT) per sample. Returns #rejected."""
    n_rej = 0
    for k in range(i_ab.shape[0]):
        rc = pmsm_step(mem, i_ab[k, 0], i_ab[k, 1], u_ab[k, 0], u_ab[k, 1])
        n_rej += rc
        out[k, O_W_E] = mem[X0 + 2]
        out[k, O_TH] = mem[X0 + 3]
        out[k, O_TAU_DOB] = mem[D_DELTA]
        out[k, O_TAU_MECH] = mem[M_TAU]
        out[k, O_W_MECH] = mem[M_W]
        out[k, O_NIS] = mem[S_NIS]
        out[k, O_STATE] = ST_DEGRADED if rc != 0 else mem[S_HEALTH]
        out[k, O_TAU_M] = mem[D_TAU_M]
        out[k, O_I_A] = mem[X0]
        out[k, O_I_B] = mem[X0 + 1]
        out[k, O_DR] = mem[X0 + 4]
        out[k, O_DPSI] = mem[X0 + 5]
    return n_rej
