"""Induction machine plant physics: steady state against the equivalent circuit, power
balance over a transient, RK4 order of convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fluxtrack.core.machines import ImParams
from fluxtrack.sim_ecu.plants import im as im

PARAMS = ImParams(n_p=2, R_s=1.54, L_s=0.1004, R_r=1.294, L_r=0.0969, L_m=0.0915, J=0.15, B=0.0)


def equivalent_circuit(p: ImParams, U: float, w_e: float, slip: float) -> tuple[float, float]:
    """(|I_s| peak, torque) of the steady-state T-equivalent circuit, amplitude-invariant."""
    L_ls, L_lr = p.L_s - p.L_m, p.L_r - p.L_m
    Z_r = p.R_r / slip + 1j * w_e * L_lr
    Z_m = 1j * w_e * p.L_m
    Z = p.R_s + 1j * w_e * L_ls + Z_m * Z_r / (Z_m + Z_r)
    I_s = U / Z
    I_r = I_s * Z_m / (Z_m + Z_r)
    tau = 1.5 * p.n_p * abs(I_r) ** 2 * p.R_r / (slip * w_e)
    return abs(I_s), tau


def run_voltage_fed(p, U, w_e, w_M, T_s=1e-4, t_end=1.0, t_avg=0.2):
    """Sinusoidal voltage U at w_e (each period gets the exact mean of the sinusoid), speed held."""
    plant = im.ImPlant(p, T_s, n_sub=4, imposed=True)
    plant.x[im.X_W_M] = w_M
    n = int(round(t_end / T_s))
    n_avg = int(round(t_avg / T_s))
    taus, i_mag = [], []
    for k in range(n):
        t0, t1 = k * T_s, (k + 1) * T_s
        # mean of U e^{j w t} over [t0, t1)
        u = U * (np.exp(1j * w_e * t1) - np.exp(1j * w_e * t0)) / (1j * w_e * T_s)
        plant.step((u.real, u.imag))
        if k >= n - n_avg:
            taus.append(im.torque(plant.x, plant.p))
            o = plant.outputs()
            i_mag.append(math.hypot(o[0], o[1]))
    return float(np.mean(taus)), float(np.mean(i_mag))


@pytest.mark.parametrize("slip", [0.01, 0.03, 0.1, 0.3, 1.0, -0.03, -0.1])
def test_torque_slip_curve_matches_equivalent_circuit(slip):
    U, w_e = 200.0, 2 * math.pi * 50
    w_M = (1 - slip) * w_e / PARAMS.n_p
    I_ref, tau_ref = equivalent_circuit(PARAMS, U, w_e, slip)
    tau, i_mag = run_voltage_fed(PARAMS, U, w_e, w_M)
    assert tau == pytest.approx(tau_ref, rel=2e-3)
    assert i_mag == pytest.approx(I_ref, rel=2e-3)
    if slip < 0:
        assert tau < 0  # generating


def test_power_balance_over_a_transient(power_balance):
    """1.5 u.i = copper losses + dW_mag/dt + mechanical power, integrated over a start-up."""
    p = ImParams(n_p=2, R_s=1.54, L_s=0.1004, R_r=1.294, L_r=0.0969, L_m=0.0915, J=0.05, B=0.01)
    h_sub, n_per = 5e-6, 20  # voltage held for 100 us periods, energy integrated on 5 us
    plant = im.ImPlant(p, h_sub, n_sub=1)
    rng = np.random.default_rng(0)

    def voltage(k):  # 0.2 s: magnetising, accelerating, load
        t = k * 1e-4
        amp = min(1.0, t / 0.1) * 150.0
        return (amp * math.cos(2 * math.pi * 20 * t) + rng.normal(0, 5),
                amp * math.sin(2 * math.pi * 20 * t) + rng.normal(0, 5))

    E_in, residual = power_balance(plant, voltage, 2000, n_per, tau_L=2.0, k_w=0.02)
    assert plant.x[im.X_W_M] > 5.0  # it did accelerate: a real transient
    assert abs(residual) < 1e-4 * E_in


def _run(p, x0, u, T_s, n, n_sub, euler=False):
    x = x0.copy()
    work = np.zeros((5, im.N_STATES))
    dx = np.zeros(im.N_STATES)
    for _ in range(n):
        if euler:
            h = T_s / n_sub
            for _ in range(n_sub):
                im.derivative(x, u, p, False, dx)
                x += h * dx
        else:
            im.step(x, u, p, T_s, n_sub, False, work)
    return x


def test_rk4_converges_at_fourth_order_and_beats_euler():
    p = im.param_vector(PARAMS)
    x0 = im.state_from_currents(PARAMS, (5.0, 2.0), (0.8, 0.1), w_M=60.0)
    u = np.array([50.0, 120.0, 5.0, 0.0])
    T_s, n = 1e-3, 40
    ref = _run(p, x0, u, T_s, n, 256)
    errs = [np.linalg.norm(_run(p, x0, u, T_s, n, s)[:5] - ref[:5]) for s in (1, 2, 4)]
    assert 12 < errs[0] / errs[1] < 20
    assert 12 < errs[1] / errs[2] < 20
    # Euler with the same number of derivative evaluations (4 per RK4 step) is far worse
    err_euler = np.linalg.norm(_run(p, x0, u, T_s, n, 4 * 4, euler=True)[:5] - ref[:5])
    assert err_euler > 100 * errs[2]


def test_flux_formulation_matches_the_current_flux_model():
    """The plant's flux-state derivative, mapped to (i_s, psi_r), equals the models.md equations."""
    P = PARAMS
    p = im.param_vector(P)
    rng = np.random.default_rng(3)
    sigma = P.sigma
    T_r = P.T_r
    eta = P.L_m / (sigma * P.L_s * P.L_r)
    xi = (P.R_s * P.L_r**2 + P.R_r * P.L_m**2) / (sigma * P.L_s * P.L_r**2)
    dx = np.zeros(6)
    for _ in range(20):
        i = rng.normal(0, 10, 2)
        psi = rng.normal(0, 1, 2)
        w_M = rng.normal(0, 100)
        u = np.array([*rng.normal(0, 200, 2), 0.0, 0.0])
        x = im.state_from_currents(P, tuple(i), tuple(psi), w_M)
        im.derivative(x, u, p, True, dx)
        w_m = P.n_p * w_M
        dpsi = np.array([P.L_m / T_r * i[0] - psi[0] / T_r - w_m * psi[1],
                         P.L_m / T_r * i[1] - psi[1] / T_r + w_m * psi[0]])
        di = np.array([-xi * i[0] + eta / T_r * psi[0] + eta * w_m * psi[1] + u[0] / (sigma * P.L_s),
                       -xi * i[1] + eta / T_r * psi[1] - eta * w_m * psi[0] + u[1] / (sigma * P.L_s)])
        np.testing.assert_allclose(dx[2:4], dpsi, rtol=1e-9, atol=1e-9)
        # i_s = (psi_s - (L_m/L_r) psi_r) / (sigma L_s)
        di_plant = (dx[0:2] - P.L_m / P.L_r * dx[2:4]) / (sigma * P.L_s)
        np.testing.assert_allclose(di_plant, di, rtol=1e-9, atol=1e-6)
        tau = im.torque(x, p)
        assert tau == pytest.approx(1.5 * P.n_p * P.L_m / P.L_r * (psi[0] * i[1] - psi[1] * i[0]), rel=1e-9, abs=1e-9)
