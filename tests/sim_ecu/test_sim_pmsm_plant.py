"""Surface PMSM plant physics: back-EMF, short-circuit steady state, torque constant, power
balance, RK4 order."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fluxtrack.core.machines import PmsmParams
from fluxtrack.sim_ecu.plants import pmsm as pm

PARAMS = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.175, J=0.003, B=0.0)


def _emf_mean_voltage(psi_f, n_p, w_M, th_M0, T_s):
    """Mean over one period of the back-EMF w_e psi_f (-sin th_e, cos th_e)."""
    th0 = n_p * th_M0
    th1 = th0 + n_p * w_M * T_s
    return psi_f * (math.cos(th1) - math.cos(th0)) / T_s, psi_f * (math.sin(th1) - math.sin(th0)) / T_s


@pytest.mark.parametrize("w_M", [30.0, -150.0])
def test_back_emf_is_w_e_psi_f(w_M):
    """Feeding exactly w_e psi_f on the q axis keeps the current at zero; 1 % more does not."""
    def max_current(scale):
        plant = pm.PmsmPlant(PARAMS, 1e-4, n_sub=4, imposed=True)
        plant.x[pm.X_W_M] = w_M
        peak = 0.0
        for _ in range(1000):
            u = _emf_mean_voltage(scale * PARAMS.psi_f, PARAMS.n_p, w_M, plant.x[pm.X_THETA_M], 1e-4)
            plant.step(u)
            peak = max(peak, math.hypot(plant.x[0], plant.x[1]))
        return peak

    e = abs(PARAMS.n_p * w_M) * PARAMS.psi_f
    assert max_current(1.0) < 1e-4 * e / PARAMS.R_s
    # 1 % voltage error drives 1 % of e through the impedance: clearly visible
    assert max_current(1.01) > 0.5 * 0.01 * e / math.hypot(PARAMS.R_s, PARAMS.n_p * w_M * PARAMS.L_s)


def test_short_circuit_steady_state():
    """u = 0 at imposed speed: I = -E / (R_s + j w_e L_s), braking torque K_t i_q."""
    w_M = 80.0
    w_e = PARAMS.n_p * w_M
    plant = pm.PmsmPlant(PARAMS, 1e-4, n_sub=4, imposed=True)
    plant.x[pm.X_W_M] = w_M
    for _ in range(3000):  # 0.3 s >> L/R = 3 ms
        plant.step((0.0, 0.0))
    th = PARAMS.n_p * plant.x[pm.X_THETA_M]
    i_dq = complex(plant.x[0], plant.x[1]) * complex(math.cos(-th), math.sin(-th))
    I_ref = -1j * w_e * PARAMS.psi_f / (PARAMS.R_s + 1j * w_e * PARAMS.L_s)
    assert abs(i_dq - I_ref) < 1e-3 * abs(I_ref)
    assert pm.torque(plant.x, plant.p) == pytest.approx(PARAMS.K_t * I_ref.imag, rel=1e-3)
    assert pm.torque(plant.x, plant.p) < 0  # brakes


def test_torque_constant_accelerates_the_inertia():
    """A q-axis current i_q from standstill gives d w_M/dt = 1.5 n_p psi_f i_q / J; d current none."""
    p = pm.param_vector(PARAMS)
    dx = np.zeros(4)
    for th_M in np.linspace(-3, 3, 7):
        th = PARAMS.n_p * th_M
        for i_d, i_q in ((0.0, 2.0), (3.0, 0.0), (1.0, -1.5)):
            x = np.array([i_d * math.cos(th) - i_q * math.sin(th), i_d * math.sin(th) + i_q * math.cos(th), 0.0, th_M])
            pm.derivative(x, np.zeros(4), p, False, dx)
            assert dx[pm.X_W_M] == pytest.approx(1.5 * PARAMS.n_p * PARAMS.psi_f * i_q / PARAMS.J, abs=1e-9)


def test_power_balance_over_a_transient(power_balance):
    """1.5 u.i = copper losses + dW_mag/dt + mechanical power, integrated over an acceleration."""
    p_ = PmsmParams(n_p=2, R_s=2.875, L_s=0.0085, psi_f=0.175, J=0.003, B=1e-3)
    h_sub, n_per = 5e-6, 20
    plant = pm.PmsmPlant(p_, h_sub, n_sub=1)
    rng = np.random.default_rng(1)

    def voltage(k):
        t = k * 1e-4
        th = p_.n_p * plant.x[pm.X_THETA_M] + math.pi / 2 + 0.3 * math.sin(60 * t)  # roughly on q
        amp = 20.0 + 10.0 * math.sin(30 * t)
        return (amp * math.cos(th) + rng.normal(0, 3), amp * math.sin(th) + rng.normal(0, 3))

    E_in, residual = power_balance(plant, voltage, 2000, n_per, tau_L=0.3, k_w=2e-3)
    assert abs(plant.x[pm.X_W_M]) > 10.0
    assert abs(residual) < 1e-4 * E_in


def test_rk4_converges_at_fourth_order_and_beats_euler():
    p = pm.param_vector(PARAMS)
    x0 = np.array([1.0, -2.0, 150.0, 0.3])
    u = np.array([40.0, 60.0, 0.2, 0.0])
    T_s, n = 5e-4, 40

    def run(n_sub, euler=False):
        x = x0.copy()
        work = np.zeros((5, 4))
        dx = np.zeros(4)
        for _ in range(n):
            if euler:
                for _ in range(n_sub):
                    pm.derivative(x, u, p, False, dx)
                    x += T_s / n_sub * dx
            else:
                pm.step(x, u, p, T_s, n_sub, False, work)
        return x[:3]

    ref = run(256)
    errs = [np.linalg.norm(run(s) - ref) for s in (1, 2, 4)]
    assert 12 < errs[0] / errs[1] < 20
    assert 12 < errs[1] / errs[2] < 20
    assert np.linalg.norm(run(16, euler=True) - ref) > 100 * errs[2]
