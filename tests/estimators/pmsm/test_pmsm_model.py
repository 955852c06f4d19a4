"""PMSM EKF model: Jacobians against finite differences, discretisations against the ODE, wrap."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from fluxtrack.core.transforms import wrap_angle
from fluxtrack.estimators.pmsm.model import D_PSI, D_R, I_A, I_B, METHODS, N_X, TH_E, W_E, transition
from fluxtrack.core.machines import PmsmParams

P = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.175, J=0.003)
T_S = 1e-4


# The continuous model (the module docstring's equations) and an allocating wrapper of the
# kernel's transition: test references, so they live here.

def f_continuous(x: np.ndarray, u_a: float, u_b: float, R_s: float, L_s: float, psi_f: float,
                 out: np.ndarray) -> None:
    """dx/dt of the continuous model into `out` (A/s, A/s, rad/s^2, rad/s, ohm/s, Wb/s)."""
    w, th = x[W_E], x[TH_E]
    R_s = R_s + x[D_R]
    psi_f = psi_f + x[D_PSI]
    out[0] = (-R_s * x[I_A] + w * psi_f * math.sin(th) + u_a) / L_s
    out[1] = (-R_s * x[I_B] - w * psi_f * math.cos(th) + u_b) / L_s
    out[2] = 0.0
    out[3] = w
    out[4] = 0.0
    out[5] = 0.0


def jacobian_continuous(x: np.ndarray, R_s: float, L_s: float, psi_f: float, A: np.ndarray) -> None:
    """The continuous Jacobian A = df/dx (6x6) into `A`."""
    w, th = x[W_E], x[TH_E]
    a = (R_s + x[D_R]) / L_s
    c = (psi_f + x[D_PSI]) / L_s
    s, co = math.sin(th), math.cos(th)
    for i in range(N_X):
        for j in range(N_X):
            A[i, j] = 0.0
    A[0, 0] = -a
    A[0, 2] = c * s
    A[0, 3] = c * w * co
    A[1, 1] = -a
    A[1, 2] = -c * co
    A[1, 3] = c * w * s
    A[3, 2] = 1.0
    A[0, 4] = -x[I_A] / L_s
    A[1, 4] = -x[I_B] / L_s
    A[0, 5] = w * s / L_s
    A[1, 5] = -w * co / L_s


def transition_py(x_in_, u_ab, params, T_s: float, method: str = "exact", R_min: float = 0.0,
                  R_max: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Convenience wrapper (allocates): (x_next, F) for a `PmsmParams`; x of 4 (dR_s = dpsi_f = 0),
    5 or 6."""
    x_in = np.asarray(x_in_, dtype=np.float64)
    x = np.zeros(N_X)
    x[: x_in.shape[0]] = x_in
    x_out = np.empty(N_X)
    F = np.empty((N_X, N_X))
    transition(x, float(u_ab[0]), float(u_ab[1]), params.R_s, params.L_s, params.psi_f, T_s,
               METHODS[method], R_min, R_max, x_out, F)
    return x_out, F


def _fd_jacobian(x, u, method, rel=1e-6):
    Fn = np.zeros((6, 6))
    for j in range(6):
        h = rel * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        d = transition_py(xp, u, P, T_S, method)[0] - transition_py(xm, u, P, T_S, method)[0]
        d[3] = wrap_angle(d[3])
        Fn[:, j] = d / (2 * h)
    return Fn


states = st.tuples(
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-2000, 2000), st.floats(-math.pi, math.pi),
    st.floats(-1.0, 3.0),  # dR_s (ohm)
    st.floats(-0.05, 0.05),  # dpsi_f (Wb)
)


@pytest.mark.parametrize("method", ["euler", "exact"])
@settings(max_examples=60, deadline=None)
@given(x=states, u=st.tuples(st.floats(-300, 300), st.floats(-300, 300)))
def test_transition_jacobian_matches_finite_differences(method, x, u):
    x = np.array(x)
    _, F = transition_py(x, u, P, T_S, method)
    Fn = _fd_jacobian(x, u, method)
    scale = np.maximum(1.0, np.abs(F))
    assert np.all(np.abs(F - Fn) / scale < 1e-5), (F, Fn)


def test_continuous_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.uniform([-10, -10, -800, -3, -1, -0.05], [10, 10, 800, 3, 2, 0.05])
        A = np.zeros((6, 6))
        jacobian_continuous(x, P.R_s, P.L_s, P.psi_f, A)
        An = np.zeros((6, 6))
        for j in range(6):
            h = 1e-6 * max(1.0, abs(x[j]))
            fp, fm = np.zeros(6), np.zeros(6)
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            f_continuous(xp, 10.0, -5.0, P.R_s, P.L_s, P.psi_f, fp)
            f_continuous(xm, 10.0, -5.0, P.R_s, P.L_s, P.psi_f, fm)
            An[:, j] = (fp - fm) / (2 * h)
        np.testing.assert_allclose(A, An, rtol=1e-6, atol=1e-3)


def test_euler_is_I_plus_A_Ts():
    x = np.array([1.0, -2.0, 400.0, 2.0, 0.3, 0.01])
    _, F = transition_py(x, (30.0, 10.0), P, T_S, "euler")
    A = np.zeros((6, 6))
    jacobian_continuous(x, P.R_s, P.L_s, P.psi_f, A)
    np.testing.assert_allclose(F, np.eye(6) + A * T_S, rtol=0, atol=1e-12)


def test_resistance_limits_hold_the_model_and_zero_its_column():
    x = np.array([2.0, -1.0, 300.0, 0.4, 5.0, 0.0])  # R_s + dR_s = 7.9 ohm, above the limit
    lim, F = transition_py(x, (30.0, 10.0), P, T_S, "exact", R_min=1.0, R_max=4.0)
    ref, _ = transition_py(np.r_[x[:4], 4.0 - P.R_s, 0.0], (30.0, 10.0), P, T_S, "exact")
    np.testing.assert_allclose(lim[:4], ref[:4], atol=1e-12)
    assert F[0, 4] == F[1, 4] == 0.0


def test_back_emf_signs_are_the_physical_ones():
    # rotor at theta = 0 turning forward: back-EMF e = w psi (sin, -cos) = (0, -w psi)
    x = np.array([0.0, 0.0, 100.0, 0.0, 0.0, 0.0])
    dx = np.zeros(6)
    f_continuous(x, 0.0, 0.0, P.R_s, P.L_s, P.psi_f, dx)
    assert dx[0] == pytest.approx(0.0, abs=1e-9)
    assert dx[1] == pytest.approx(-100.0 * P.psi_f / P.L_s)


@pytest.mark.parametrize("x0", [[1.0, -2.0, 600.0, 3.1, 0.0, 0.0], [0.0, 0.0, -1500.0, -3.0, 0.5, 0.01],
                                [4.0, 1.0, 0.0, 0.5, -0.2, -0.02]])
def test_exact_step_matches_the_ode_and_euler_does_not(x0):
    x0 = np.array(x0)
    u = (50.0, 30.0)

    def f(_t, z):
        out = np.zeros(6)
        f_continuous(z, u[0], u[1], P.R_s, P.L_s, P.psi_f, out)
        return out

    ref = solve_ivp(f, (0, T_S), x0, rtol=1e-12, atol=1e-12, method="DOP853").y[:, -1]
    ex, _ = transition_py(x0, u, P, T_S, "exact")
    eu, _ = transition_py(x0, u, P, T_S, "euler")
    np.testing.assert_allclose(ex[:2], ref[:2], atol=1e-9)
    assert wrap_angle(ex[3] - ref[3]) == pytest.approx(0.0, abs=1e-12)
    if x0[2] != 0.0:
        # Euler's local error is O(T_s^2) in the back-EMF: orders of magnitude larger
        assert np.abs(eu[:2] - ref[:2]).max() > 1e3 * np.abs(ex[:2] - ref[:2]).max()


def test_a_step_across_pi_wraps():
    # a step across +pi lands just above -pi
    x1, _ = transition_py(np.array([0.0, 0.0, 1000.0, math.pi - 0.05]), (0.0, 0.0), P, T_S, "exact")
    assert x1[3] == pytest.approx(math.pi - 0.05 + 0.1 - 2 * math.pi)
