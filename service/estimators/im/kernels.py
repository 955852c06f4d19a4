"""Compiled hot paths of the induction-machine estimators: model, Jacobian, EKF/STF step, batch.

Everything is ``njit(cache=True, nogil=True)`` and allocation-free: the caller preallocates
the state vector ``st``, covariance ``P`` (6x6), scratch ``scr`` and the history ring ``hist``;
each step writes into them. Arrays are always sized for 6 states; ``nx`` (5 or 6) says how many
are used. Layouts are defined here (ST_*, CF_*, H_*) and mirrored by ``im_filters``.

The step implements, for sample k (voltage u_k over [t_{k-1}, t_k), current i_k at t_k):
  1. reject a non-finite sample (count it, keep the state);
  2. predict x(k|k-1) = f(x(k-1|k-1), u_k), F = df/dx (exact, of the discretisation used);
  3. residual gamma = i_k - x_i(k|k-1); STF: V = gamma gamma^T (first), then
     V = (rho V + gamma gamma^T)/(1+rho); M = H F P F^T H^T; N = V - H Q H^T - beta R;
     lambda0 = tr N / tr M; single factor lambda = max(1, lambda0); multiple factors
     lambda_i = max(1, alpha_i c), c = tr N / sum_i alpha_i M_ii (M_ii the diagonal of
     F P F^T H^T H, non-zero on the two current rows only); all capped at lam_max, and held
     at 1 until the filter has converged (health VALID or DEGRADED, never in INIT/CONVERGING);
  4. P(k|k-1) = Lambda F P F^T + Q (``CF_FADE`` = 1: Lambda (F P F^T + Q), with M and N of
     step 3 then M = H (F P F^T + Q) H^T, N = V - beta R); single factor exactly lambda F P F^T; multiple factors
     either Lambda^{1/2} F P F^T Lambda^{1/2} (default, symmetric PSD by construction) or the
     paper's Lambda F P F^T followed by (P + P^T)/2 (``CF_SYM`` = 1);
  5. EKF gain K = P H^T (H P H^T + R)^-1, x += K gamma, Joseph form
     P = (I - KH) P (I - KH)^T + K R K^T, then symmetrise;
  6. if x or P went non-finite (or a variance <= 0): restore the pre-step state, count it;
     past INIT, a speed outside the machine's physical range (|w_m| > CF_W_LIM) is counted
     (ST_IMPLAUSIBLE) and makes the health DEGRADED (never VALID); with the load state, a speed
     that moves by less than half or more than twice what the model's own torque balance says
     (both averaged, while that torque exceeds CF_TQ_FLOOR) for t_degraded is DEGRADED too
     (ST_CONFLICT): the update holds the speed against the mechanics (a filter caught where the
     currents no longer show the speed, near zero stator frequency);
  7. health from the NIS gamma^T S^-1 gamma (chi-square, 2 dof), averaged exponentially;
  8. standstill resistance: over a DC run (the measured current vector constant: zero stator
     frequency, where u_s = R_s i_s + V_dt s(i) in steady state, s the inverter error's shape)
     the ratio y = <u i> / <i i> per block of CF_DC_BLOCK samples; the flux build-up adds to y a
     transient that decays exponentially (R_r (L_m / L_r)^2 e^{-t / T_r} at a magnetisation), so
     from the fourth block (the first holds the current's rise) the last three are extrapolated
     to their limit (Aitken: y3 - (y3 - y2) q / (1 - q), q = (y3 - y2) / (y2 - y1), where they
     decay monotonically by more than 1 %; else y3). One level: R_s = y - V_dt proj / |i| with
     the model's V_dt (proj = s . i / |i|). A run right after another at a level 20 % apart along
     the same direction (a flux boost): y_k = R_s + V proj / i_k for both, solved for R_s and V,
     V taken up as V_dt. Taken up into p at once (``tuning.ImTuning.dc_block``). A filter whose
     first DC run comes at its start (within INIT + two blocks: a start sequence, the rotor at
     rest) holds speed and load at zero while such runs last, once a block long (``_zero_speed``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fluxtrack.estimators.im import model as M
from fluxtrack.estimators.im.model import (P_B, P_IBAND, P_J, P_LM, P_LR, P_LS, P_NP, P_RR, P_RS, P_TS,
                                           P_VDT)

# --- st: filter state vector -------------------------------------------------------------
ST_X = 0  # 0..5 state
ST_V00, ST_V01, ST_V11 = 6, 7, 8  # residual covariance estimate V (symmetric 2x2)
ST_K = 9  # accepted samples
ST_REJ = 10  # rejected samples (non-finite input)
ST_RESTORED = 11  # steps undone because the result went non-finite
ST_NIS = 12
ST_LAM = 13  # largest fading factor of the step
ST_HEALTH = 14  # internal health (EstimatorState value)
ST_NIS_AVG = 15
ST_IN = 16  # consecutive in-band samples
ST_OUT = 17  # consecutive out-of-band samples
ST_LAM0 = 18
ST_HIDX = 19  # history ring write index
ST_HCNT = 20  # samples written to the ring
ST_OUT_STATE = 21  # health reported with this sample (DEGRADED for a rejected sample)
ST_SPEED_REF = 22  # SpeedReference of the last sample (1 encoder, 2 estimate)
ST_COAST_N = 23  # samples bridged by coast() (prediction only)
ST_LAMI = 24  # 24..29 per-state fading factors
ST_GAP_AT = 30  # ST_HCNT at the last coast: history rows before it are not contiguous with the rest
ST_COAST_PHI = 31  # flux angle advanced by coasting since the last measurement (voltage hold frame)
ST_U_PREV = 32  # 32, 33: voltage of the last accepted sample
ST_DU2 = 34  # average |u_k - u_{k-1}|^2 (V^2): how far a held voltage is off per sample
ST_IMPLAUSIBLE = 35  # samples whose speed state left the machine's physical range (CF_W_LIM)
ST_TQ_M = 36  # the model's own speed increment per sample (electrical rad/s), averaged (CF_NIS_A)
ST_TQ_C = 37  # the update's correction of the speed state per sample, averaged alike
ST_CONF_RUN = 38  # consecutive samples whose speed contradicts the torque balance (CF_TQ_FLOOR)
ST_CONFLICT = 39  # samples made DEGRADED by that contradiction
# standstill resistance (step 8): the DC run so far
ST_DC_N = 40  # samples in the run (the block in progress: the ST_DC_N - ST_DC_NB x CF_DC_BLOCK last)
ST_DC_SA, ST_DC_SB = 41, 42  # sum of the measured current over the run (A)
ST_DC_UI = 43  # sum of u . i over the block in progress (W)
ST_DC_II = 44  # sum of i . i over it (A^2)
ST_DC_BAD = 45  # consecutive samples off the run's current
ST_DC_Y1, ST_DC_Y2 = 46, 47  # <u i> / <i i> of the two blocks before (ohm)
ST_DC_NB = 48  # blocks completed in the run
ST_DC_IDS = 49  # DC runs whose resistance was taken up (since reset)
ST_DC_RS = 50  # the last resistance taken up (ohm; 0: none)
ST_DC_MOVED = 51  # 1 once the start sequence is over: no DC run for INIT + two blocks
ST_DC_RUN_Y = 52  # the run's resistance so far, the voltage as measured (ohm; 0: none yet)
ST_DC_LAST_K = 53  # ST_K at the end of the last run that gave a resistance
ST_DC_PREV_Y = 54  # that run's resistance, as measured (ohm)
ST_DC_PREV_I = 55  # ... its mean current magnitude (A)
ST_DC_PREV_A, ST_DC_PREV_B = 56, 57  # ... and direction (unit vector)
N_ST = 58

# --- cfg: filter settings ----------------------------------------------------------------
CF_NX, CF_DISC, CF_STF, CF_RHO, CF_BETA, CF_SYM, CF_LAM_MAX, CF_MULTI = range(8)
CF_ALPHA = 8  # 8..13
CF_Q = 14  # 14..19
CF_R0, CF_R1 = 20, 21
CF_NIS_LO, CF_NIS_HI, CF_NIS_A = 22, 23, 24
CF_N_INIT, CF_N_VALID, CF_N_DEGR = 25, 26, 27
CF_HIST = 28
CF_FADE = 29  # 0: the paper's (Lambda on F P F^T, N = V - H Q H^T - beta R); 1: on F P F^T + Q (N = V - beta R)
CF_COAST_W2 = 30  # VALID bound of a coasted estimate: var(w_m) ((electrical rad/s)^2)
CF_COAST_TH2 = 31  # ... and var(theta_e) of the rotor-flux angle (rad^2)
CF_W_LIM = 32  # physical range of |w_m| (electrical rad/s); 0: unchecked
CF_TQ_FLOOR = 33  # torque-balance check: the smallest model increment judged (rad/s el per sample); 0: off
CF_DC_IMIN2 = 34  # standstill resistance: the smallest |i|^2 of a DC run (A^2); 0: off
CF_DC_TOL2 = 35  # relative tolerance^2 of the current against the run's mean
CF_DC_NOISE2 = 36  # ... plus this absolute allowance (A^2: sensor noise)
CF_DC_BLOCK = 37  # samples per block of a run
CF_DC_RLO, CF_DC_RHI = 38, 39  # the plausible resistance (ohm)
CF_DC_VMAX = 40  # the largest voltage error two levels may give (V per phase)
N_CF = 41
DC_LEVEL_STEP = 0.2  # two adjacent runs are two levels when their currents differ by 20 % or more
DC_SAME_DIR = 0.9998  # ... along the same direction (cos 1.1 degrees)
DC_BREAK = 3  # consecutive samples off the run's current end it (one noise outlier does not)

# --- hist: one row per accepted sample (the PSO window) ---------------------------------------
H_U = 0  # u_a, u_b
H_I = 2  # i_a, i_b (measured)
H_WREF = 4  # speed reference (electrical rad/s): encoder if any, else the estimate
H_X = 5  # 5..10 posterior state after this sample
N_H = 11

# --- scr: scratch 6x6 slices ---------------------------------------------------------------
S_F, S_A1, S_A2, S_G, S_FP, S_PP, S_PSAVE, S_TMP, S_VEC = range(9)
N_SCR = 9

INIT, CONVERGING, VALID, DEGRADED = 0, 1, 2, 3


@njit(cache=True, nogil=True, inline="always")
def _coefs(p: np.ndarray):
    """Derived model coefficients (SI) of the parameter vector p (``model.coefficients``)."""
    return M.coefficients(p[P_RS], p[P_LS], p[P_RR], p[P_LR], p[P_LM], p[P_NP], p[P_J], p[P_B])


@njit(cache=True, nogil=True, inline="always")
def _f(ia, ib, pa, pb, w, tl, ua, ub, xi, etr, eta, lmtr, itr, isl, zeta, bj, npj):
    dia, dib, dpa, dpb = M.electrical(ia, ib, pa, pb, w, ua, ub, xi, etr, eta, lmtr, itr, isl)
    return dia, dib, dpa, dpb, M.speed_rate(ia, ib, pa, pb, w, tl, zeta, bj, npj)


@njit(cache=True, nogil=True)
def deriv(x: np.ndarray, u_a: float, u_b: float, p: np.ndarray, nx: int, out: np.ndarray) -> None:
    """Continuous dx/dt into out[0:6] (tau_L row 0; tau_L taken as 0 when nx == 5)."""
    xi, etr, eta, lmtr, itr, isl, zeta, bj, npj = _coefs(p)
    tl = x[5] if nx == 6 else 0.0
    d = _f(x[0], x[1], x[2], x[3], x[4], tl, u_a, u_b, xi, etr, eta, lmtr, itr, isl, zeta, bj, npj)
    for i in range(5):
        out[i] = d[i]
    out[5] = 0.0


@njit(cache=True, nogil=True)
def discrete_step(x: np.ndarray, u_a: float, u_b: float, p: np.ndarray, nx: int, disc: int,
                  xo: np.ndarray, F: np.ndarray, scr: np.ndarray, v: np.ndarray, want_F: bool) -> None:
    """One discrete step x -> xo (6-vectors); with want_F also F = d xo / d x into F (6x6).

    scr: (>=3, 6, 6) scratch, v: (>=2, 6) scratch. disc 0 Euler, 1 Heun, 2 exact (model.py).
    """
    _predict(x, u_a, u_b, p, nx, disc, xo, F, scr[0], scr[1], scr[2], v[0], want_F)


@njit(cache=True, nogil=True, inline="always")
def _predict(x, u_a, u_b, p, nx, disc, xo, F, A1, A2, G, x1, want_F):
    T = p[P_TS]
    xi, etr, eta, lmtr, itr, isl, zeta, bj, npj = _coefs(p)
    tl = x[5] if nx == 6 else 0.0
    if disc == 2:
        _predict_exact(x, u_a, u_b, T, nx, tl, xo, F, want_F, xi, etr, eta, lmtr, itr, isl, zeta, bj, npj)
        return
    k1 = _f(x[0], x[1], x[2], x[3], x[4], tl, u_a, u_b, xi, etr, eta, lmtr, itr, isl, zeta, bj, npj)
    if disc == 0:
        for i in range(5):
            xo[i] = x[i] + T * k1[i]
        xo[5] = tl
        if want_F:
            M.jacobian(x[0], x[1], x[2], x[3], x[4], A1, xi, etr, eta, lmtr, itr, zeta, bj, npj)
            for i in range(nx):
                for j in range(nx):
                    F[i, j] = T * A1[i, j]
                F[i, i] += 1.0
        return
    for i in range(5):
        x1[i] = x[i] + T * k1[i]
    k2 = _f(x1[0], x1[1], x1[2], x1[3], x1[4], tl, u_a, u_b, xi, etr, eta, lmtr, itr, isl, zeta, bj, npj)
    h = 0.5 * T
    for i in range(5):
        xo[i] = x[i] + h * (k1[i] + k2[i])
    xo[5] = tl
    if want_F:
        M.jacobian(x[0], x[1], x[2], x[3], x[4], A1, xi, etr, eta, lmtr, itr, zeta, bj, npj)
        M.jacobian(x1[0], x1[1], x1[2], x1[3], x1[4], A2, xi, etr, eta, lmtr, itr, zeta, bj, npj)
        # G = I + T A1 = d x1 / d x
        for i in range(nx):
            for j in range(nx):
                G[i, j] = T * A1[i, j]
            G[i, i] += 1.0
        # F = I + T/2 (A1 + A2 G); rows 0..4 only (the tau_L row of A is zero)
        for i in range(nx):
            for j in range(nx):
                s = 0.0
                for m in range(nx):
                    s += A2[i, m] * G[m, j]
                F[i, j] = h * (A1[i, j] + s)
            F[i, i] += 1.0


@njit(cache=True, nogil=True, inline="always")
def _complex_block(F, r, c, z):
    """F[r:r+2, c:c+2] = the real 2x2 of multiplying by the complex z."""
    F[r, c] = z.real
    F[r, c + 1] = -z.imag
    F[r + 1, c] = z.imag
    F[r + 1, c + 1] = z.real


@njit(cache=True, nogil=True, inline="always")
def _predict_exact(x, u_a, u_b, T, nx, tl, xo, F, want_F, xi, etr, eta, lmtr, itr, isl, zeta, bj, npj):
    """The exact discretisation (model.py docstring): electrical state by ``model.transition`` at
    the mid-period speed w_h = w + T/2 dw/dt (the speed drifts little, but holding its start
    value would leave an O(T^2) local error), speed by the torque trapezoid; F by the chain
    rule through w_h and the end-of-period torque."""
    w = x[4]
    ia0, ib0, pa0, pb0 = x[0], x[1], x[2], x[3]
    tau0 = pa0 * ib0 - pb0 * ia0
    h = 0.5 * T
    w_h = w + h * (zeta * tau0 - bj * w - npj * tl)
    p00, p01, p10, p11, g0, g1 = M.transition(w_h, T, xi, etr, eta, lmtr, itr, isl)
    ia, ib, pa, pb = M.electrical_step(ia0, ib0, pa0, pb0, u_a, u_b, p00, p01, p10, p11, g0, g1)
    tau1 = pa * ib - pb * ia
    xo[0], xo[1], xo[2], xo[3] = ia, ib, pa, pb
    xo[4] = w + T * (0.5 * zeta * (tau0 + tau1) - bj * w - npj * tl)
    xo[5] = tl
    if not want_F:
        return
    for i in range(nx):
        for j in range(nx):
            F[i, j] = 0.0
    # electrical block at fixed w_h: Phi as a real 4x4
    _complex_block(F, 0, 0, p00)
    _complex_block(F, 0, 2, p01)
    _complex_block(F, 2, 0, p10)
    _complex_block(F, 2, 2, p11)
    # d(electrical)/d w_h: central difference of the exact map (step 1e-5 / T rad/s)
    dw = 1e-5 / T
    q00, q01, q10, q11, h0, h1 = M.transition(w_h + dw, T, xi, etr, eta, lmtr, itr, isl)
    a0, a1, a2, a3 = M.electrical_step(ia0, ib0, pa0, pb0, u_a, u_b, q00, q01, q10, q11, h0, h1)
    q00, q01, q10, q11, h0, h1 = M.transition(w_h - dw, T, xi, etr, eta, lmtr, itr, isl)
    b0, b1, b2, b3 = M.electrical_step(ia0, ib0, pa0, pb0, u_a, u_b, q00, q01, q10, q11, h0, h1)
    inv = 0.5 / dw
    c0, c1, c2, c3 = (a0 - b0) * inv, (a1 - b1) * inv, (a2 - b2) * inv, (a3 - b3) * inv
    # chain rule through w_h(x): d w_h / dx = h (zeta d tau0/dx - bj e_w - npj e_tl) + e_w
    hz = h * zeta
    dwh0, dwh1, dwh2, dwh3 = -hz * pb0, hz * pa0, hz * ib0, -hz * ia0
    dwh4 = 1.0 - h * bj
    dwh5 = -h * npj
    for (k, ck) in ((0, c0), (1, c1), (2, c2), (3, c3)):
        F[k, 0] += ck * dwh0
        F[k, 1] += ck * dwh1
        F[k, 2] += ck * dwh2
        F[k, 3] += ck * dwh3
        F[k, 4] = ck * dwh4
        if nx == 6:
            F[k, 5] = ck * dwh5
    # speed row: d/dx of T zeta/2 (tau(x) + tau(xo(x)))
    for j in range(nx):
        s = -pb * F[0, j] + pa * F[1, j] + ib * F[2, j] - ia * F[3, j]
        F[4, j] = hz * s
    F[4, 0] += -hz * pb0
    F[4, 1] += hz * pa0
    F[4, 2] += hz * ib0
    F[4, 3] += -hz * ia0
    F[4, 4] += 1.0 - T * bj
    if nx == 6:
        F[4, 5] += -T * npj
        F[5, 5] = 1.0


@njit(cache=True, nogil=True, inline="always")
def _all_finite(x, P, nx):
    for i in range(nx):
        if not math.isfinite(x[i]):
            return False
        if not (P[i, i] > 0.0) or not math.isfinite(P[i, i]):
            return False
        for j in range(nx):
            if not math.isfinite(P[i, j]):
                return False
    return True


@njit(cache=True, nogil=True)
def filter_step(st: np.ndarray, P: np.ndarray, scr: np.ndarray, cfg: np.ndarray, p: np.ndarray,
                hist: np.ndarray, i_a: float, i_b: float, u_a: float, u_b: float,
                w_m_enc: float) -> int:
    """One EKF/STF sample. Returns 0 accepted, 1 rejected (non-finite input), 2 undone
    (non-finite result, pre-step state restored). w_m_enc: encoder speed (electrical rad/s)
    or NaN when the sample has none."""
    return _filter_step(st, P, scr, cfg, p, hist, i_a, i_b, u_a, u_b, w_m_enc)


@njit(cache=True, nogil=True, inline="always")
def _propagate(F, P, FP, out, nx):
    """FP = F P, out = F P F^T (symmetric: the upper triangle computed, mirrored); out may be P."""
    for i in range(nx):
        for j in range(nx):
            s = 0.0
            for m in range(nx):
                s += F[i, m] * P[m, j]
            FP[i, j] = s
    for i in range(nx):
        for j in range(i, nx):
            s = 0.0
            for m in range(nx):
                s += FP[i, m] * F[j, m]
            out[i, j] = s
            out[j, i] = s


@njit(cache=True, nogil=True)
def _dc_run(st, cfg, p, i_a, i_b, u_a, u_b):
    """Step 8: one accepted sample (u as measured, V) towards the standstill resistance (see the
    module docstring)."""
    i2 = i_a * i_a + i_b * i_b
    n = st[ST_DC_N]
    on = i2 >= cfg[CF_DC_IMIN2]
    if on and n > 0.0:
        ma = st[ST_DC_SA] / n
        mb = st[ST_DC_SB] / n
        da = i_a - ma
        db = i_b - mb
        on = da * da + db * db <= cfg[CF_DC_TOL2] * (ma * ma + mb * mb) + cfg[CF_DC_NOISE2]
    if not on:
        st[ST_DC_BAD] += 1.0
        if n == 0.0 or st[ST_DC_BAD] >= DC_BREAK:
            if st[ST_DC_RUN_Y] > 0.0:  # the run gave a resistance: the level a next one may pair with
                m = math.sqrt(st[ST_DC_SA] ** 2 + st[ST_DC_SB] ** 2) / n
                st[ST_DC_PREV_Y] = st[ST_DC_RUN_Y]
                st[ST_DC_PREV_I] = m
                st[ST_DC_PREV_A] = st[ST_DC_SA] / (n * m)
                st[ST_DC_PREV_B] = st[ST_DC_SB] / (n * m)
                st[ST_DC_LAST_K] = st[ST_K]
            _dc_clear(st)  # (what the run gave is taken up already)
        return
    st[ST_DC_BAD] = 0.0
    st[ST_DC_N] = n + 1.0
    st[ST_DC_SA] += i_a
    st[ST_DC_SB] += i_b
    st[ST_DC_UI] += u_a * i_a + u_b * i_b
    st[ST_DC_II] += i2
    if n + 1.0 - st[ST_DC_NB] * cfg[CF_DC_BLOCK] < cfg[CF_DC_BLOCK]:
        return
    y3 = st[ST_DC_UI] / st[ST_DC_II]
    nb = st[ST_DC_NB] + 1.0
    if nb >= 4.0:  # the first block holds the current's rise and the start of the build-up
        y1, y2 = st[ST_DC_Y1], st[ST_DC_Y2]
        y = y3
        d1 = y2 - y1
        d2 = y3 - y2
        if abs(d1) > 0.01 * abs(y3) and d1 * d2 > 0.0 and abs(d2) < 0.9 * abs(d1):
            q = d2 / d1
            y = y3 - d2 * q / (1.0 - q)
        _dc_take_up(st, cfg, p, y, n + 1.0)
    st[ST_DC_Y1] = st[ST_DC_Y2]
    st[ST_DC_Y2] = y3
    st[ST_DC_NB] = nb
    st[ST_DC_UI] = 0.0
    st[ST_DC_II] = 0.0


@njit(cache=True, nogil=True)
def _dc_take_up(st, cfg, p, y, n):
    """The run's resistance y as measured (R_s plus the inverter's residual V proj / |i|, proj the
    voltage-error shape along the current): one level, R_s = y - V_dt proj / |i| with the model's
    V_dt; after an adjacent run at another level along the same direction, both R_s and V from
    the two (y_k = R_s + V proj / i_k)."""
    ma = st[ST_DC_SA] / n
    mb = st[ST_DC_SB] / n
    im = math.sqrt(ma * ma + mb * mb)
    sa, sb = M.dead_time_shape(ma, mb, p[P_IBAND])
    proj = (sa * ma + sb * mb) / im
    st[ST_DC_RUN_Y] = y
    i1 = st[ST_DC_PREV_I]
    r = y - p[P_VDT] * proj / im
    v = -1.0
    if (i1 > 0.0 and proj > 0.0 and abs(im / i1 - 1.0) >= DC_LEVEL_STEP
            and (ma * st[ST_DC_PREV_A] + mb * st[ST_DC_PREV_B]) / im >= DC_SAME_DIR
            and st[ST_K] - n - st[ST_DC_LAST_K] <= cfg[CF_DC_BLOCK]):
        y1 = st[ST_DC_PREV_Y]
        r2 = (y * im - y1 * i1) / (im - i1)
        v2 = (y1 - y) * i1 * im / ((im - i1) * proj)
        if cfg[CF_DC_RLO] <= r2 <= cfg[CF_DC_RHI] and 0.0 <= v2 <= cfg[CF_DC_VMAX]:
            r, v = r2, v2
    if cfg[CF_DC_RLO] <= r <= cfg[CF_DC_RHI]:
        if st[ST_DC_NB] == 3.0 or st[ST_DC_RS] == 0.0:
            st[ST_DC_IDS] += 1.0
        p[P_RS] = r
        st[ST_DC_RS] = r
        if v >= 0.0:
            p[P_VDT] = v


@njit(cache=True, nogil=True, inline="always")
def _dc_clear(st):
    """No DC run in progress (after one ended, or over a gap: a run needs consecutive samples)."""
    for i in range(ST_DC_N, ST_DC_NB + 1):
        st[i] = 0.0
    st[ST_DC_RUN_Y] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _filter_step(st, P, scr, cfg, p, hist, i_a, i_b, u_a, u_b, w_m_enc):
    nx = int(cfg[CF_NX])
    if not (math.isfinite(i_a) and math.isfinite(i_b) and math.isfinite(u_a) and math.isfinite(u_b)):
        st[ST_REJ] += 1.0
        st[ST_OUT_STATE] = DEGRADED if st[ST_HEALTH] >= VALID else st[ST_HEALTH]
        return 1
    F = scr[S_F]
    FP = scr[S_FP]
    Pp = scr[S_PP]
    Ps = scr[S_PSAVE]
    vec = scr[S_VEC]
    xs = vec[0]  # saved state
    xp = vec[1]  # predicted state
    x1 = vec[2]  # Heun stage
    kg0 = vec[3]  # gain column 0
    kg1 = vec[4]  # gain column 1
    for i in range(nx):
        xs[i] = st[ST_X + i]
        for j in range(nx):
            Ps[i, j] = P[i, j]
    v00, v01, v11 = st[ST_V00], st[ST_V01], st[ST_V11]
    x = st[ST_X:ST_X + 6]

    # 1. predict (with the inverter's voltage error along the current, V_dt tracked by the PSO)
    ue_a, ue_b = u_a, u_b
    if p[P_VDT] != 0.0:
        sa, sb = M.dead_time_shape(x[0], x[1], p[P_IBAND])
        ue_a -= p[P_VDT] * sa
        ue_b -= p[P_VDT] * sb
    _predict(x, ue_a, ue_b, p, nx, int(cfg[CF_DISC]), xp, F, scr[S_A1], scr[S_A2], scr[S_G], x1, True)
    _propagate(F, P, FP, Pp, nx)
    g0 = i_a - xp[0]
    g1 = i_b - xp[1]

    # 2. fading factors
    lam_max = 1.0
    lami = scr[S_TMP][0]
    for i in range(nx):
        lami[i] = 1.0
    if cfg[CF_STF] != 0.0:
        rho = cfg[CF_RHO]
        if st[ST_K] == 0.0:
            v00, v01, v11 = g0 * g0, g0 * g1, g1 * g1
        else:
            inv = 1.0 / (1.0 + rho)
            v00 = (rho * v00 + g0 * g0) * inv
            v01 = (rho * v01 + g0 * g1) * inv
            v11 = (rho * v11 + g1 * g1) * inv
        fade_q = cfg[CF_FADE] != 0.0
        if fade_q:
            # fading on the whole prediction F P F^T + Q: well conditioned when Q >> F P F^T
            for i in range(nx):
                Pp[i, i] += cfg[CF_Q + i]
            trN = v00 + v11 - cfg[CF_BETA] * (cfg[CF_R0] + cfg[CF_R1])
        else:
            trN = v00 + v11 - cfg[CF_Q] - cfg[CF_Q + 1] - cfg[CF_BETA] * (cfg[CF_R0] + cfg[CF_R1])
        cap = cfg[CF_LAM_MAX]
        if st[ST_HEALTH] < VALID:
            # no fading before the filter has converged (INIT/CONVERGING): the start-up residual
            # is the initial-state error that P0 already carries, and fading it (from a V of one
            # or two samples) throws the speed onto the mirror low-speed solution (w_m -> -w_m,
            # generating) that the sensorless loop then holds; V is kept up to date meanwhile
            cap = 1.0
        if cfg[CF_MULTI] == 0.0:
            trM = Pp[0, 0] + Pp[1, 1]
            lam0 = trN / trM if trM > 0.0 else 1.0
            lam = lam0 if lam0 > 1.0 else 1.0
            if lam > cap:
                lam = cap
            st[ST_LAM0] = lam0
            for i in range(nx):
                lami[i] = lam
            lam_max = lam
        else:
            den = cfg[CF_ALPHA] * Pp[0, 0] + cfg[CF_ALPHA + 1] * Pp[1, 1]
            c = trN / den if den > 0.0 else 0.0
            st[ST_LAM0] = c
            for i in range(nx):
                li = cfg[CF_ALPHA + i] * c
                if li < 1.0:
                    li = 1.0
                if li > cap:
                    li = cap
                lami[i] = li
                if li > lam_max:
                    lam_max = li
    else:
        fade_q = False
        st[ST_LAM0] = 1.0

    # 3. P(k|k-1) = Lambda F P F^T + Q
    if cfg[CF_MULTI] == 0.0 or cfg[CF_STF] == 0.0:
        lam = lami[0]
        for i in range(nx):
            for j in range(nx):
                Pp[i, j] = lam * Pp[i, j]
    elif cfg[CF_SYM] == 0.0:
        for i in range(nx):
            si = math.sqrt(lami[i])
            for j in range(nx):
                Pp[i, j] = si * math.sqrt(lami[j]) * Pp[i, j]
    else:
        for i in range(nx):
            for j in range(nx):
                Pp[i, j] = lami[i] * Pp[i, j]
        for i in range(nx):
            for j in range(i + 1, nx):
                s = 0.5 * (Pp[i, j] + Pp[j, i])
                Pp[i, j] = s
                Pp[j, i] = s
    if not fade_q:
        for i in range(nx):
            Pp[i, i] += cfg[CF_Q + i]

    # 4. gain, update (Joseph form)
    R0, R1 = cfg[CF_R0], cfg[CF_R1]
    s00 = Pp[0, 0] + R0
    s01 = 0.5 * (Pp[0, 1] + Pp[1, 0])
    s11 = Pp[1, 1] + R1
    det = s00 * s11 - s01 * s01
    i00 = s11 / det
    i01 = -s01 / det
    i11 = s00 / det
    nis = g0 * (i00 * g0 + i01 * g1) + g1 * (i01 * g0 + i11 * g1)
    for i in range(nx):
        kg0[i] = Pp[i, 0] * i00 + Pp[i, 1] * i01
        kg1[i] = Pp[i, 0] * i01 + Pp[i, 1] * i11
    for i in range(nx):
        x[i] = xp[i] + kg0[i] * g0 + kg1[i] * g1
    # A = (I - KH) Pp  -> FP
    for i in range(nx):
        for j in range(nx):
            FP[i, j] = Pp[i, j] - kg0[i] * Pp[0, j] - kg1[i] * Pp[1, j]
    # P = A (I - KH)^T + K R K^T, symmetrised
    for i in range(nx):
        for j in range(i, nx):
            a = FP[i, j] - FP[i, 0] * kg0[j] - FP[i, 1] * kg1[j] + R0 * kg0[i] * kg0[j] + R1 * kg1[i] * kg1[j]
            b = FP[j, i] - FP[j, 0] * kg0[i] - FP[j, 1] * kg1[i] + R0 * kg0[j] * kg0[i] + R1 * kg1[j] * kg1[i]
            s = 0.5 * (a + b)
            P[i, j] = s
            P[j, i] = s

    # 5. guard
    if not (_all_finite(x, P, nx) and math.isfinite(nis)):
        for i in range(nx):
            st[ST_X + i] = xs[i]
            for j in range(nx):
                P[i, j] = Ps[i, j]
        st[ST_RESTORED] += 1.0
        st[ST_OUT_STATE] = DEGRADED if st[ST_HEALTH] >= VALID else st[ST_HEALTH]
        return 2
    st[ST_V00], st[ST_V01], st[ST_V11] = v00, v01, v11
    # the torque balance (6 states): the speed the update leaves against the speed the model's
    # own torque (tau_M - tau_L) moves it to, both averaged like the NIS. A realised increment
    # outside 1/2..2x the model's (an inertia beyond the PSO's J range) while that torque
    # matters: the speed state is held against its own mechanics -- measured in a sensorless
    # start with R_s 25 % off, the estimate stuck at 22 rad/s over a machine at standstill,
    # tau_L at -3.8 tau_n, the currents tracked, the NIS in band
    conflict = False
    floor = cfg[CF_TQ_FLOOR]
    if nx == 6 and floor > 0.0:
        a = cfg[CF_NIS_A]
        st[ST_TQ_M] += a * ((xp[4] - xs[4]) - st[ST_TQ_M])
        st[ST_TQ_C] += a * ((x[4] - xp[4]) - st[ST_TQ_C])
        m = st[ST_TQ_M]
        r = m * (m + st[ST_TQ_C])  # (realised / model increment) x m^2
        if st[ST_HEALTH] != INIT and abs(m) > floor and (r < 0.5 * m * m or r > 2.0 * m * m):
            st[ST_CONF_RUN] += 1.0
        else:
            st[ST_CONF_RUN] = 0.0
        conflict = st[ST_CONF_RUN] >= cfg[CF_N_DEGR]
    # past INIT, a speed outside the machine's physical range: the filter has diverged with its
    # currents still tracked (the flux collapsed, the speed no longer shows in them, the NIS in
    # band): DEGRADED while it lasts, and VALID again only after t_valid in band
    implausible = st[ST_HEALTH] != INIT and cfg[CF_W_LIM] > 0.0 and abs(x[4]) > cfg[CF_W_LIM]
    if implausible:
        st[ST_IMPLAUSIBLE] += 1.0
    if st[ST_K] > 0.0:
        dua = u_a - st[ST_U_PREV]
        dub = u_b - st[ST_U_PREV + 1]
        st[ST_DU2] += cfg[CF_NIS_A] * (dua * dua + dub * dub - st[ST_DU2])
    st[ST_U_PREV] = u_a
    st[ST_U_PREV + 1] = u_b
    st[ST_COAST_PHI] = 0.0
    st[ST_K] += 1.0
    st[ST_NIS] = nis
    st[ST_LAM] = lam_max
    for i in range(nx):
        st[ST_LAMI + i] = lami[i]

    # 6. health
    k = st[ST_K]
    if k == 1.0:
        st[ST_NIS_AVG] = nis
    else:
        st[ST_NIS_AVG] += cfg[CF_NIS_A] * (nis - st[ST_NIS_AVG])
    avg = st[ST_NIS_AVG]
    if cfg[CF_NIS_LO] <= avg <= cfg[CF_NIS_HI]:
        st[ST_IN] += 1.0
        st[ST_OUT] = 0.0
    else:
        st[ST_OUT] += 1.0
        st[ST_IN] = 0.0
    h = st[ST_HEALTH]
    if k < cfg[CF_N_INIT]:
        h = INIT
    elif h == INIT:
        h = CONVERGING
    if h == CONVERGING or h == DEGRADED:
        if st[ST_IN] >= cfg[CF_N_VALID]:
            h = VALID
    elif h == VALID:
        if st[ST_OUT] >= cfg[CF_N_DEGR]:
            h = DEGRADED
    if (implausible or conflict) and h != INIT:
        # DEGRADED, not CONVERGING: the tracker keeps running (its next take-up re-filters the
        # window from a state before the divergence), as for any out-of-band spell; VALID again
        # only after t_valid in band (and in range, in balance)
        h = DEGRADED
        st[ST_IN] = 0.0
        if conflict:
            st[ST_CONFLICT] += 1.0
    st[ST_HEALTH] = h
    st[ST_OUT_STATE] = h

    # 7. history for the parameter tracker
    if math.isfinite(w_m_enc):
        wref = w_m_enc
        st[ST_SPEED_REF] = 1.0
    else:
        wref = x[4]
        st[ST_SPEED_REF] = 2.0
    if cfg[CF_HIST] != 0.0:
        n = hist.shape[0]
        r = int(st[ST_HIDX])
        hist[r, H_U] = u_a
        hist[r, H_U + 1] = u_b
        hist[r, H_I] = i_a
        hist[r, H_I + 1] = i_b
        hist[r, H_WREF] = wref
        for i in range(6):
            hist[r, H_X + i] = x[i] if i < nx else 0.0
        r += 1
        if r >= n:
            r = 0
        st[ST_HIDX] = r
        st[ST_HCNT] += 1.0

    # 8. standstill resistance over a DC run (and the inverter's voltage error over two levels)
    if cfg[CF_DC_IMIN2] > 0.0:
        _dc_run(st, cfg, p, i_a, i_b, u_a, u_b)
        if st[ST_DC_MOVED] == 0.0:
            if st[ST_DC_NB] >= 1.0:
                # a run of a block or more is DC: its current turned less than a tolerance in
                # a block (below ~1 rad/s electrical at the defaults)
                _zero_speed(st, P, cfg, nx)
            elif st[ST_K] > st[ST_DC_LAST_K] + cfg[CF_N_INIT] + 2.0 * cfg[CF_DC_BLOCK]:
                # no DC run at the start, or none follows the last: no start sequence to hold
                st[ST_DC_MOVED] = 1.0
    return 0


@njit(cache=True, nogil=True, inline="always")
def _zero_speed(st, P, cfg, nx):
    """The start sequence's zero-speed update: a filter started with the machine that sees a DC
    run has the rotor at rest (a DC field gives no starting torque), and at zero stator frequency
    the currents cannot tell it otherwise. Speed (and load) are set to zero as by an exact
    measurement: their covariance rows decoupled, the speed's variance one sample's Q."""
    st[ST_X + 4] = 0.0
    if nx == 6:
        st[ST_X + 5] = 0.0
    for r in range(4, nx):
        for j in range(nx):
            if j != r:
                P[r, j] = 0.0
                P[j, r] = 0.0
    P[4, 4] = cfg[CF_Q + 4]


# --- mem: one preallocated array holding everything a filter owns (one argument per call) --
# [st N_ST | P 6x6 | scr N_SCR x 6 x 6 | cfg N_CF | p N_P | hist rows x N_H]; the Python side keeps
# numpy views of the parts (im_filters), the compiled side slices the same views
M_ST = 0
M_P = M_ST + N_ST
M_SCR = M_P + 36
M_CF = M_SCR + N_SCR * 36
M_PAR = M_CF + N_CF
M_HIST = M_PAR + M.N_P


def mem_size(hist_rows: int) -> int:
    return M_HIST + hist_rows * N_H


@njit(cache=True, nogil=True, inline="always")
def _views(mem):
    n_hist = (mem.shape[0] - M_HIST) // N_H
    st = mem[M_ST:M_P]
    P = mem[M_P:M_SCR].reshape((6, 6))
    scr = mem[M_SCR:M_CF].reshape((N_SCR, 6, 6))
    cfg = mem[M_CF:M_PAR]
    p = mem[M_PAR:M_HIST]
    hist = mem[M_HIST:M_HIST + n_hist * N_H].reshape((n_hist, N_H))
    return st, P, scr, cfg, p, hist


@njit(cache=True, nogil=True)
def mem_step(mem: np.ndarray, i_a: float, i_b: float, u_a: float, u_b: float, w_m_enc: float) -> int:
    """filter_step on the parts of one ``mem`` array (the per-sample call: one array argument
    instead of six keeps numba's argument unboxing off the hot path)."""
    st, P, scr, cfg, p, hist = _views(mem)
    return _filter_step(st, P, scr, cfg, p, hist, i_a, i_b, u_a, u_b, w_m_enc)


@njit(cache=True, nogil=True, inline="always")
def _coast(st, P, scr, cfg, p, n, u_a, u_b):
    nx = int(cfg[CF_NX])
    h = st[ST_HEALTH]
    if n <= 0:
        return 0
    if not (math.isfinite(u_a) and math.isfinite(u_b)):
        st[ST_REJ] += 1.0
        st[ST_OUT_STATE] = DEGRADED if h >= VALID else h
        return 1
    F = scr[S_F]
    FP = scr[S_FP]
    Ps = scr[S_PSAVE]
    vec = scr[S_VEC]
    xs = vec[0]
    xp = vec[1]
    x1 = vec[2]
    x = st[ST_X:ST_X + 6]
    for i in range(nx):
        xs[i] = x[i]
        for j in range(nx):
            Ps[i, j] = P[i, j]
    _dc_clear(st)  # a DC run needs consecutive samples
    disc = int(cfg[CF_DISC])
    T = p[P_TS]
    xi, etr, eta, lmtr, itr, isl, zeta, bj, npj = _coefs(p)
    phi = st[ST_COAST_PHI]
    # the held voltage is off by about the sample-to-sample voltage change (per axis du2 / 2):
    # current process noise of the hold, (T_s du / (sigma L_s))^2 per sample
    q_hold = 0.5 * st[ST_DU2] * (T * isl) ** 2
    for _ in range(n):
        # the drive's voltage turns with the field: hold it in the rotor-flux frame, i.e. turn
        # the last voltage by the flux angle advanced since (w_s from the flux equation)
        pa, pb = x[2], x[3]
        r2 = pa * pa + pb * pb
        if r2 > 0.0:
            _, _, dpa, dpb = M.electrical(x[0], x[1], pa, pb, x[4], 0.0, 0.0, xi, etr, eta, lmtr, itr, isl)
            phi += T * (pa * dpb - pb * dpa) / r2
        c, sn = math.cos(phi), math.sin(phi)
        ua = c * u_a - sn * u_b
        ub = sn * u_a + c * u_b
        if p[P_VDT] != 0.0:
            sa, sb = M.dead_time_shape(x[0], x[1], p[P_IBAND])
            ua -= p[P_VDT] * sa
            ub -= p[P_VDT] * sb
        # prediction only: x = f(x, u), P = F P F^T + Q (no fading: there is no residual)
        _predict(x, ua, ub, p, nx, disc, xp, F, scr[S_A1], scr[S_A2], scr[S_G], x1, True)
        _propagate(F, P, FP, P, nx)  # in place: FP holds F P before P is overwritten
        for i in range(nx):
            P[i, i] += cfg[CF_Q + i] + (q_hold if i < 2 else 0.0)
        for i in range(nx):
            x[i] = xp[i]
    if not _all_finite(x, P, nx):
        for i in range(nx):
            x[i] = xs[i]
            for j in range(nx):
                P[i, j] = Ps[i, j]
        st[ST_RESTORED] += 1.0
        st[ST_OUT_STATE] = DEGRADED if h >= VALID else h
        return 2
    st[ST_COAST_N] += n
    st[ST_COAST_PHI] = phi
    st[ST_GAP_AT] = st[ST_HCNT]
    st[ST_LAM] = 1.0
    # reported state: VALID only if it was and the speed and flux-angle variances stay in bound
    out = h
    if h >= VALID:
        pa, pb = x[2], x[3]
        r2 = pa * pa + pb * pb
        var_th = (pb * pb * P[2, 2] - 2.0 * pa * pb * P[2, 3] + pa * pa * P[3, 3]) / (r2 * r2) if r2 > 0.0 else math.inf
        ok = P[4, 4] <= cfg[CF_COAST_W2] and var_th <= cfg[CF_COAST_TH2]
        out = VALID if (h == VALID and ok) else DEGRADED
    st[ST_OUT_STATE] = out
    return 0


@njit(cache=True, nogil=True)
def mem_coast(mem: np.ndarray, n: int, u_a: float, u_b: float) -> int:
    """Advance n sample periods by prediction only with the voltage (u_a, u_b) held in the
    rotor-flux frame (turned by the predicted flux angle: the drive's voltage rotates with the
    field; held in the stationary frame it would be wrong by w_s T_s per sample); P grows by
    F P F^T + Q per period. Returns 0, 1 (non-finite voltage: nothing done) or 2 (the result went
    non-finite: undone). Sets ST_OUT_STATE: VALID only if the filter was VALID and
    var(w_m) <= cfg[CF_COAST_W2] and var(theta_e) <= cfg[CF_COAST_TH2] afterwards, else
    DEGRADED (INIT/CONVERGING stay). The internal health is left to the next measurement."""
    st, P, scr, cfg, p, _ = _views(mem)
    return _coast(st, P, scr, cfg, p, n, u_a, u_b)


# Columns of the batch output
O_X = 0  # 0..5
O_LAM, O_NIS, O_STATE, O_REF, O_CODE = 6, 7, 8, 9, 10
O_RS = 11  # R_s in effect after the sample (ohm: the standstill identification moves it mid-batch)
N_O = 12


@njit(cache=True, nogil=True)
def mem_run(mem: np.ndarray, i_s_ab: np.ndarray, u_s_ab: np.ndarray, w_m_enc: np.ndarray,
            start: int, stop: int, out: np.ndarray) -> None:
    """filter_run on the parts of one ``mem`` array (the PSO tracker re-filters a window with new
    parameters on a copy of the filter's memory)."""
    st, P, scr, cfg, p, hist = _views(mem)
    filter_run(st, P, scr, cfg, p, hist, i_s_ab, u_s_ab, w_m_enc, start, stop, out)


@njit(cache=True, nogil=True)
def filter_run(st: np.ndarray, P: np.ndarray, scr: np.ndarray, cfg: np.ndarray, p: np.ndarray,
               hist: np.ndarray, i_s_ab: np.ndarray, u_s_ab: np.ndarray, w_m_enc: np.ndarray,
               start: int, stop: int, out: np.ndarray) -> None:
    """filter_step over samples [start, stop), one output row each (N_O columns)."""
    for k in range(start, stop):
        code = _filter_step(st, P, scr, cfg, p, hist, i_s_ab[k, 0], i_s_ab[k, 1], u_s_ab[k, 0],
                            u_s_ab[k, 1], w_m_enc[k])
        for i in range(6):
            out[k, O_X + i] = st[ST_X + i]
        out[k, O_LAM] = st[ST_LAM]
        out[k, O_NIS] = st[ST_NIS]
        out[k, O_STATE] = st[ST_OUT_STATE]
        out[k, O_REF] = st[ST_SPEED_REF]
        out[k, O_CODE] = code
        out[k, O_RS] = p[P_RS]
