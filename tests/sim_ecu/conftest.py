"""Fixtures of the sim ECU tests (the netns and virtual-bus fixtures are in tests/conftest.py)."""

from __future__ import annotations

import pytest


def _power_balance(plant, voltage, n_periods: int, n_per: int, tau_L: float, k_w: float) -> tuple[float, float]:
    """(E_in, residual) in J of a plant wrapper (fluxtrack.sim_ecu.plants.wrapper.PlantWrapper) run for
    n_periods periods of n_per steps (plant.T_s each), voltage(k) -> u_s_ab (V) held over period k.

    Per step, trapezoid: input power 1.5 u.i, copper losses, load power (tau_L + (B + k_w) w_M) w_M.
    residual = E_in - (E_cu + E_load + change of magnetic + kinetic energy): 0 up to the
    integration error when the plant's equations conserve energy.
    """
    kn, P, h = plant.kernels, plant.params, plant.T_s

    def powers(u):
        o = plant.outputs()
        w = plant.x[kn.X_W_M]
        return (1.5 * (u[0] * o[kn.O_I_A] + u[1] * o[kn.O_I_B]), kn.copper_losses(plant.x, plant.p),
                tau_L * w + (P.B + k_w) * w * w)

    def stored():
        return kn.magnetic_energy(plant.x, plant.p) + 0.5 * P.J * plant.x[kn.X_W_M] ** 2

    E_in = E_cu = E_load = 0.0
    W0 = stored()
    for k in range(n_periods):
        u = voltage(k)
        for _ in range(n_per):
            a = powers(u)
            plant.step(u, tau_L, k_w)
            b = powers(u)
            E_in += 0.5 * h * (a[0] + b[0])
            E_cu += 0.5 * h * (a[1] + b[1])
            E_load += 0.5 * h * (a[2] + b[2])
    return E_in, E_in - (E_cu + E_load + (stored() - W0))


@pytest.fixture
def power_balance():
    """The energy balance of a plant run: `power_balance(plant, voltage, n_periods, n_per, tau_L,
    k_w) -> (E_in, residual)` (J), see `_power_balance`."""
    return _power_balance
