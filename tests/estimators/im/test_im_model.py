"""IM model: the discrete Jacobians are the exact derivatives of the maps (central differences),
and Heun is the more accurate discretisation of the continuous model."""

import numpy as np
import pytest

from fluxtrack.estimators.im import kernels as k
from fluxtrack.estimators.im.model import DISCRETISATIONS, pack_params
from fluxtrack.core.machines import ImParams


class ImModel:
    """The compiled model functions one call at a time (this test's view; not the hot path).

    ``discrete(x, u)`` returns x+ (shape nx), ``jacobian(x, u)`` the exact F of that map.
    """

    def __init__(self, params: ImParams, T_s: float, discretisation: str = "heun",
                 tau_L_state: bool = False) -> None:
        self._k = k
        self.p = pack_params(params, T_s)
        self.disc = DISCRETISATIONS[discretisation]
        self.nx = 6 if tau_L_state else 5
        self._x = np.zeros(6)
        self._xo = np.zeros(6)
        self._F = np.zeros((6, 6))
        self._scr = np.zeros((3, 6, 6))
        self._v = np.zeros((2, 6))

    def continuous(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self._x[:] = 0.0
        self._x[: self.nx] = x
        out = np.zeros(6)
        self._k.deriv(self._x, u[0], u[1], self.p, self.nx, out)
        return out[: self.nx].copy()

    def discrete(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self._x[:] = 0.0
        self._x[: self.nx] = x
        self._k.discrete_step(self._x, u[0], u[1], self.p, self.nx, self.disc, self._xo, self._F,
                              self._scr, self._v, False)
        return self._xo[: self.nx].copy()

    def jacobian(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self._x[:] = 0.0
        self._x[: self.nx] = x
        self._k.discrete_step(self._x, u[0], u[1], self.p, self.nx, self.disc, self._xo, self._F,
                              self._scr, self._v, True)
        return self._F[: self.nx, : self.nx].copy()

PR = ImParams(n_p=2, R_s=1.54, L_s=0.1004, R_r=1.294, L_r=0.0969, L_m=0.0915, J=0.15, B=0.01)


@pytest.mark.parametrize("disc", ["euler", "heun", "exact"])
@pytest.mark.parametrize("tau_L_state", [False, True])
def test_jacobian_matches_central_differences(disc, tau_L_state):
    rng = np.random.default_rng(3)
    m = ImModel(PR, 2e-4, disc, tau_L_state)
    for _ in range(20):
        x = np.concatenate([rng.normal(0, 10, 2), rng.normal(0, 0.8, 2), rng.normal(0, 300, 1), rng.normal(0, 20, 1)])
        x = x[: m.nx]
        u = rng.normal(0, 200, 2)
        F = m.jacobian(x, u)
        Fn = np.empty_like(F)
        for j in range(m.nx):
            h = 1e-5 * max(1.0, abs(x[j]))
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            Fn[:, j] = (m.discrete(xp, u) - m.discrete(xm, u)) / (2 * h)
        np.testing.assert_allclose(F, Fn, rtol=1e-6, atol=1e-8)
        # the Heun and exact maps are not I + T A: the chain-rule terms must be there
        if disc in ("heun", "exact"):
            Fe = ImModel(PR, 2e-4, "euler", tau_L_state).jacobian(x, u)
            assert np.abs(F - Fe).max() > 1e-5


def _fine_heun(pr, T, x, u, n, *args):
    """Reference: one period T as n Heun sub-steps of T / n."""
    fine, ref = ImModel(pr, T / n, "heun", *args), x.copy()
    for _ in range(n):
        ref = fine.discrete(ref, u)
    return ref


def test_heun_is_second_order():
    """Local error against a finely sub-stepped Heun run: Euler O(T^2), Heun O(T^3) per step."""
    x = np.array([5.0, -3.0, 0.6, 0.5, 300.0, 10.0])
    u = np.array([250.0, -100.0])
    errs = {}
    for disc in ("euler", "heun"):
        e = []
        for T in (4e-4, 2e-4):
            e.append(np.abs(ImModel(PR, T, disc, True).discrete(x, u) - _fine_heun(PR, T, x, u, 200, True)).max())
        errs[disc] = e
    assert 3.0 < errs["euler"][0] / errs["euler"][1] < 5.0  # ~4: second-order local error
    assert 6.0 < errs["heun"][0] / errs["heun"][1] < 10.0  # ~8: third-order local error
    assert errs["heun"][1] < 0.05 * errs["euler"][1]


def test_continuous_model_torque_balance():
    """Speed row: d w_m/dt = n_p/J (tau_M - tau_L - B w_M) with tau_M = 1.5 n_p L_m/L_r psi x i."""
    m = ImModel(PR, 1e-4, "heun", True)
    x = np.array([3.0, 4.0, 0.7, -0.2, 100.0, 7.0])
    d = m.continuous(x, np.zeros(2))
    tau_M = 1.5 * PR.n_p * PR.L_m / PR.L_r * (x[2] * x[1] - x[3] * x[0])
    assert d[4] == pytest.approx(PR.n_p / PR.J * (tau_M - x[5] - PR.B * x[4] / PR.n_p), rel=1e-12)
    # rotor flux at standstill relaxes towards L_m i with T_r
    assert d[2] == pytest.approx((PR.L_m * x[0] - x[2]) / PR.T_r - x[4] * x[3], rel=1e-12)


def test_exact_electrical_step_is_the_solution_at_held_speed():
    """With the speed held (J huge), the exact map equals a very fine RK reference of the
    electrical ODE to ~1e-9 at w_m T = 0.3 rad, where Heun is off by orders of magnitude more."""
    pr = ImParams(n_p=2, R_s=1.54, L_s=0.1004, R_r=1.294, L_r=0.0969, L_m=0.0915, J=1e12, B=0.0)
    T = 1e-3
    x = np.array([5.0, -3.0, 0.6, 0.5, 300.0])  # w_m T = 0.3 rad
    u = np.array([250.0, -100.0])
    ref = _fine_heun(pr, T, x, u, 2000)
    err = {d: np.abs(ImModel(pr, T, d).discrete(x, u)[:4] - ref[:4]).max() for d in ("heun", "exact")}
    assert err["exact"] < 1e-6
    assert err["heun"] > 100 * err["exact"]


def test_exact_speed_row_is_second_order():
    """The torque trapezoid: with a finite inertia the exact map's speed is within O(T^3)."""
    x = np.array([5.0, -3.0, 0.6, 0.5, 300.0, 10.0])
    u = np.array([250.0, -100.0])
    e = []
    for T in (4e-4, 2e-4):
        e.append(np.abs(ImModel(PR, T, "exact", True).discrete(x, u) - _fine_heun(PR, T, x, u, 200, True)).max())
    assert e[0] / e[1] > 6.0
