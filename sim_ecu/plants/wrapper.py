"""The plants' Python face (tests, notebooks): state, parameters and scratch arrays in one object.

A plant module subclasses `PlantWrapper` with its `machine_type` and `kernels` (the module
itself: `param_vector`, `step`, `observe`, `N_STATES`, `N_INPUTS`, `N_OUTPUTS`). The drive
calls the kernels directly.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from fluxtrack.core.machines import MachineParams


class PlantWrapper:
    """Holds a plant's state x, parameter vector p, input vector u and scratch arrays."""

    machine_type: str
    kernels: ModuleType

    def __init__(self, params: MachineParams, T_s: float, n_sub: int = 4, imposed: bool = False):
        k = self.kernels
        self.params = params
        self.p = k.param_vector(params)
        self.T_s = float(T_s)
        self.n_sub = int(n_sub)
        self.imposed = bool(imposed)
        self.x = np.zeros(k.N_STATES)
        self.u = np.zeros(k.N_INPUTS)
        self._work = np.zeros((5, k.N_STATES))
        self._out = np.zeros(k.N_OUTPUTS)

    def step(self, u_s_ab: tuple[float, float], tau_L: float = 0.0, k_w: float = 0.0) -> None:
        """Integrate over one period T_s with the voltage u_s_ab (V), load tau_L (N m) and
        speed-proportional load k_w (N m s/rad) held."""
        self.u[0], self.u[1], self.u[2], self.u[3] = u_s_ab[0], u_s_ab[1], tau_L, k_w
        self.kernels.step(self.x, self.u, self.p, self.T_s, self.n_sub, self.imposed, self._work)

    def outputs(self) -> np.ndarray:
        """A copy of the plant's observe() outputs (layout O_*)."""
        self.kernels.observe(self.x, self.p, self._out)
        return self._out.copy()
