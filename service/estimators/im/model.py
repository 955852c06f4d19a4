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

Discretisations (over T_s, the voltage held): ``"euler"`` (the paper's, x+ = x + T f(x)),
``"heun"`` (second order: x1 = x + T f(x), x+ = x + T/2 (f(x) + f(x1))) and ``"exact"``
(default). The Jacobian F is the exact derivative of the map used: Euler ``F = I + T A(x)``;
Heun ``F = I + T/2 (A(x) + A(x1) (I + T A(x)))`` (chain rule through the predictor stage).

``"exact"``: over one period the speed changes little (mechanical time constants >> T_s) while
the electrical state turns by w_m T_s, which is up to ~0.3 rad at 1 kHz and rated speed, where
Euler and Heun lose accuracy. With w_m held, the electrical model is linear; in complex space
vectors (i = i_a + j i_b, psi = psi_a + j psi_b, u = u_a + j u_b)::

    d/dt [i, psi] = M [i, psi] + [1/(sigma L_s), 0] u,
    M = [[-xi, eta/T_r - j eta w_m], [L_m/T_r, -1/T_r + j w_m]]

whose solution over T with u held is [i, psi]+ = Phi [i, psi] + Gamma u, Phi = exp(M T) in
closed form (2x2: eigenvalues mu +- d, exp(M T) = e^{mu T} (cosh(d T) I + sinh(d T)/d (M - mu I))),
Gamma = M^-1 (Phi - I) [1/(sigma L_s), 0] (M is regular: Re det M = R_s / (sigma L_s T_r) > 0).
This is ``transition`` (Phi, Gamma for a speed) and ``electrical_step`` (apply them); the PSO
fitness uses the same pair. The electrical step holds the mid-period speed
w_h = w_m + T/2 dw_m/dt (holding the start value leaves an O(T^2) local error under
acceleration); the speed advances by the trapezoid of the torque at the start and end of the
period. F (``kernels._predict_exact``): the electrical block is Phi (as a real 4x4) plus the
chain rule through w_h, whose column d/dw_h is the central difference of the exact map (step
1e-5 / T_s rad/s: relative error ~1e-10); the speed row by the chain rule through the
end-of-period torque.

Runtime parameters R_s, L_s, J (tracked by the PSO) live in a small float64 vector (see
``pack_params``) that the compiled kernels read every step; n_p, B are fixed, and L_m, L_r, R_r
move with a tracked L_s where the tracker reads its change as the main flux's
(``moved_inductances``: the leakage and the rotor time constant's resistance stay).
The inverter's voltage error left after its own compensation (dead time, device drops) is the
vector's V_dt (V per phase, fitted by the PSO rounds): the machine sees the reported voltage
minus V_dt ``dead_time_shape(i_s_ab)``, each phase pulled against its current (a sign with a
linear zone of i_band A, so that a noisy current near zero does not flip it).

This module is the one source of these equations: ``coefficients``, ``electrical``, ``speed_rate``
and ``jacobian`` below are written once, compiled by numba and inlined (``inline="always"``) into
the filter kernels (``kernels.py``) and the PSO fitness (``pso.py``); plain numpy code (the bench's
reference EKF) calls the same functions' Python originals (``.py_func``).
"""

from __future__ import annotations

import cmath

import numpy as np
from numba import njit

from fluxtrack.core.machines import ImParams
from fluxtrack.core.transforms import clarke3_jit, inverse_clarke3_jit

# Layout of the parameter vector read by the kernels.
P_RS, P_LS, P_RR, P_LR, P_LM, P_NP, P_J, P_B, P_TS = range(9)
P_VDT, P_IBAND = 9, 10  # inverter voltage error (V per phase) and its linear zone (A)
N_P = 11

EULER = 0
HEUN = 1
EXACT = 2
DISCRETISATIONS: dict[str, int] = {"euler": EULER, "heun": HEUN, "exact": EXACT}



def pack_params(params: ImParams, T_s: float) -> np.ndarray:
    """The kernels' parameter vector [R_s, L_s, R_r, L_r, L_m, n_p, J, B, T_s, V_dt, i_band]
    (SI); V_dt = 0 (no voltage error known yet), i_band = 0 (the filter sets it from its tuning)."""
    p = np.zeros(N_P)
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
def moved_inductances(L_s_new, L_s, L_m, L_r, R_r, main):
    """(L_m, L_r, R_r) (H, H, ohm) that go with a tracked stator inductance L_s_new against the
    current (L_s, L_m, L_r, R_r).

    main != 0: the step is the main flux's (saturation, a wrong L_m in the file): the leakage
    sigma L_s and the inverse-Gamma rotor resistance R_R = R_r (L_m / L_r)^2 stay, so the
    magnetising inductance L_M = L_m^2 / L_r takes the step; the circuit's own form is kept by
    holding its stator leakage L_s - L_m (zero in a Gamma file, sigma L_s in an inverse-Gamma
    one), which fixes the referral of L_m, L_r, R_r. The currents depend only on (R_s, L_s,
    sigma L_s, T_r = L_M / R_R), so one machine written in any of its equivalent circuits moves the
    same way. main == 0: the paper's reading, L_m, L_r, R_r fixed: the leakage sigma L_s takes the
    step."""
    if main == 0:
        return L_m, L_r, R_r
    L_M = L_m * L_m / L_r
    R_R = R_r * L_M / L_r
    L_m_new = L_s_new - (L_s - L_m)
    L_M_new = L_M + (L_s_new - L_s)
    L_r_new = L_m_new * L_m_new / L_M_new
    return L_m_new, L_r_new, R_R * L_r_new / L_M_new


@_inline
def inverse_gamma_R_R(R_r, L_m, L_r):
    """R_R = R_r (L_m / L_r)^2 (ohm): the rotor resistance as the inverse-Gamma circuit has it, the
    same in every equivalent circuit of the machine (the one ``stf-pso`` may track)."""
    return R_r * (L_m / L_r) ** 2


@_inline
def rotor_resistance_of(R_R, L_m, L_r):
    """The circuit's R_r (ohm) for an inverse-Gamma R_R at its L_m, L_r (``inverse_gamma_R_R``
    inverted)."""
    return R_R * (L_r / L_m) ** 2


def take_up_inductance(p: np.ndarray, L_s_new: float, main: bool) -> None:
    """Write a tracked L_s (H) into the parameter vector p, with L_m, L_r and R_r moved as
    ``moved_inductances`` says."""
    p[P_LM], p[P_LR], p[P_RR] = moved_inductances.py_func(L_s_new, p[P_LS], p[P_LM], p[P_LR], p[P_RR],
                                                           1.0 if main else 0.0)
    p[P_LS] = L_s_new


@_inline
def electrical(ia, ib, pa, pb, w, ua, ub, xi, etr, eta, lmtr, itr, isl):
    """d(i_a, i_b, psi_a, psi_b)/dt at speed w (electrical rad/s) and voltage (ua, ub)."""
    dia = -xi * ia + etr * pa + eta * w * pb + isl * ua
    dib = -xi * ib + etr * pb - eta * w * pa + isl * ub
    dpa = lmtr * ia - itr * pa - w * pb
    dpb = lmtr * ib - itr * pb + w * pa
    return dia, dib, dpa, dpb


@_inline
def transition(w, T, xi, etr, eta, lmtr, itr, isl):
    """Exact discrete electrical model over T (s) at the speed w (electrical rad/s), the voltage
    held: (Phi00, Phi01, Phi10, Phi11, Gamma0, Gamma1), complex, with
    i+ = Phi00 i + Phi01 psi + Gamma0 u and psi+ = Phi10 i + Phi11 psi + Gamma1 u in complex
    space vectors (module docstring). Coefficients as from ``coefficients``."""
    m00 = complex(-xi, 0.0)
    m01 = complex(etr, -eta * w)
    m10 = complex(lmtr, 0.0)
    m11 = complex(-itr, w)
    mu = 0.5 * (m00 + m11)
    det = m00 * m11 - m01 * m10
    d = cmath.sqrt(mu * mu - det)
    z = d * T
    e = cmath.exp(mu * T)
    ch = cmath.cosh(z)
    if abs(z) < 1e-4:
        sh = T * (1.0 + z * z / 6.0)  # sinh(z) / d without the 0/0
    else:
        sh = cmath.sinh(z) / d
    p00 = e * (ch + sh * (m00 - mu))
    p01 = e * sh * m01
    p10 = e * sh * m10
    p11 = e * (ch + sh * (m11 - mu))
    a0 = isl * (p00 - 1.0)
    a1 = isl * p10
    g0 = (m11 * a0 - m01 * a1) / det
    g1 = (m00 * a1 - m10 * a0) / det
    return p00, p01, p10, p11, g0, g1


@_inline
def electrical_step(ia, ib, pa, pb, ua, ub, p00, p01, p10, p11, g0, g1):
    """(i_a, i_b, psi_a, psi_b) after one period by a ``transition`` (Phi, Gamma)."""
    i = complex(ia, ib)
    psi = complex(pa, pb)
    u = complex(ua, ub)
    i1 = p00 * i + p01 * psi + g0 * u
    psi1 = p10 * i + p11 * psi + g1 * u
    return i1.real, i1.imag, psi1.real, psi1.imag


@_inline
def speed_rate(ia, ib, pa, pb, w, tl, zeta, bj, npj):
    """d w_m/dt = n_p/J (tau_M - tau_L - B w_M), tau_M = 1.5 n_p L_m/L_r (psi_a i_b - psi_b i_a)."""
    return zeta * (pa * ib - pb * ia) - bj * w - npj * tl


@_inline
def dead_time_shape(ia, ib, i_band):
    """Alpha/beta shape (s_a, s_b) of the inverter's voltage error, u_machine = u - V_dt s:
    each phase's sat(i_x / i_band) (its sign, linear for |i_x| < i_band) for the phase currents
    of i_s_ab (amplitude-invariant Clarke both ways; the common mode drops out)."""
    i1, i2, i3 = inverse_clarke3_jit(ia, ib)
    return clarke3_jit(_sat(i1, i_band), _sat(i2, i_band), _sat(i3, i_band))


@_inline
def _sat(i, band):
    if band > 0.0 and -band < i < band:
        return i / band
    return 1.0 if i > 0.0 else (-1.0 if i < 0.0 else 0.0)


@_inline
def torque(ia, ib, pa, pb, n_p, L_m, L_r):
    """Air-gap torque tau_M (N m)."""
    return 1.5 * n_p * L_m / L_r * (pa * ib - pb * ia)


STEADY_SPREAD = 0.1
"""`steady_state`: the largest relative spread (std / mean) of the current magnitude that still
counts as steady state; the two halves of the window must turn the current alike within it."""
STEADY_FLUX = 0.25
"""`steady_state`: the largest relative mismatch of |psi_r| and L_m i_d (the rotor circuit's own
steady state) -- room for a parameter file's L_m and saturation, not for a flux building up."""


def vector_turns(z: np.ndarray) -> np.ndarray:
    """Per-sample turn (rad, each in (-pi, pi]) of a complex space-vector sequence z (no zero
    entries): the angle of z[k] / z[k-1]."""
    return np.angle(z[1:] / z[:-1])


def steady_state(i_s: np.ndarray, u_s: np.ndarray, T_s: float, p: np.ndarray, w_min: float,
                 psi_n: float) -> tuple[float, ...] | None:
    """The state of a machine running in steady state, from m + 1 consecutive samples (rows of
    i_s, u_s: A, V, stator frame; p: the packed parameters) -- a flying start, as a drive catches
    a spinning motor. The stator frequency w_s is the mean turn of the current vector over the
    window; the stator flux follows from the voltage equation with d/dt = j w_s,
    psi_s = (u_s - R_s i_s) / (j w_s); the rotor flux psi_r = L_r/L_m (psi_s - sigma L_s i_s); the
    speed w_m = w_s - the slip R_r L_m/L_r i_q/|psi_r| (i_q: the current normal to psi_r); the
    load torque the air-gap torque. [i_a, i_b, psi_a, psi_b, w_m, tau_L] at the last sample, or
    None when the window is no steady state: |w_s| < w_min (electrical rad/s: at low frequency
    the voltage equation says nothing), the current's magnitude spread by more than
    STEADY_SPREAD or the window's two halves turning it differently (beyond that and the noise
    of the turn: a start, a step -- d/dt is not j w_s), a rotor flux outside 0.25..2 x psi_n
    (Wb, the rated flux), or one that is not L_m i_d within STEADY_FLUX (building up)."""
    i = i_s[:, 0] + 1j * i_s[:, 1]
    mag_i = np.abs(i)
    if np.any(mag_i <= 0.0) or np.std(mag_i) > STEADY_SPREAD * np.mean(mag_i):
        return None
    turn = vector_turns(i)  # per sample, each well inside (-pi, pi) at w_s T_s < pi
    w_s = float(np.sum(turn)) / (T_s * (len(i) - 1))
    h = len(turn) // 2
    first, second = float(np.sum(turn[:h])) / h, float(np.sum(turn[h:])) / (len(turn) - h)
    if not (abs(w_s) >= w_min) or abs(first - second) > 2.0 * STEADY_SPREAD * abs(w_s * T_s) + 2.0 * np.std(turn) / np.sqrt(h):
        return None
    # the window's phasors at its last sample: each sample turned on by w_s to that time and
    # averaged (the noise of one sample, ~10 % of the flux here, falls by sqrt(m + 1))
    back = np.exp(1j * w_s * T_s * np.arange(len(i) - 1, -1, -1))
    i_k = complex(np.mean(i * back))
    u_k = complex(np.mean((u_s[:, 0] + 1j * u_s[:, 1]) * back))
    R_s, L_r, L_m, n_p = p[P_RS], p[P_LR], p[P_LM], p[P_NP]
    c = coefficients.py_func(R_s, p[P_LS], p[P_RR], L_r, L_m, n_p, p[P_J], p[P_B])
    lmtr, isl = c[3], c[5]  # L_m / T_r, 1 / (sigma L_s)
    psi_s = (u_k - R_s * i_k) / (1j * w_s)
    psi_r = (L_r / L_m) * (psi_s - i_k / isl)
    mag = abs(psi_r)
    if not (0.25 * psi_n <= mag <= 2.0 * psi_n):
        return None
    # steady rotor flux is L_m i_d (its derivative in its own frame is 0): not while it builds up
    i_d = (psi_r.real * i_k.real + psi_r.imag * i_k.imag) / mag
    if abs(mag - L_m * i_d) > STEADY_FLUX * mag:
        return None
    cross = psi_r.real * i_k.imag - psi_r.imag * i_k.real  # |psi_r| i_q
    w_m = w_s - lmtr * cross / (mag * mag)  # slip: (L_m / T_r) i_q / |psi_r|
    return (i_k.real, i_k.imag, psi_r.real, psi_r.imag, w_m, torque.py_func(i_k.real, i_k.imag, psi_r.real,
                                                                                  psi_r.imag, n_p, L_m, L_r))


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
