"""What flows between the codec, the estimators and the publishers: samples, estimates, states.

Timing convention (the same on CAN, in CSV replays and in the offline runner): sample k
carries the stator current measured at t_k and the mean stator voltage applied over the
period that led to it, [t_k - T_s, t_k).
"""

from __future__ import annotations

import math

import enum
from dataclasses import dataclass, field

import numpy as np


class EstimatorState(enum.IntEnum):
    """Health of an estimate; the values are the `EST_STATUS.STATE` value table of the DBC."""

    INIT = 0
    CONVERGING = 1
    VALID = 2
    DEGRADED = 3
    FAULT = 4


class SpeedReference(enum.IntEnum):
    """Which speed the parameter tracker compares its model with."""

    NONE = 0
    ENCODER = 1
    ESTIMATE = 2


# Numeric ids of the algorithms, shared with the DBC value table of EST_STATUS.ALGORITHM and
# EST_COMMAND.ALGORITHM. Never renumber: outside clients rely on them.
ALGORITHM_IDS: dict[str, int] = {
    "ekf": 1,
    "stf": 2,
    "stf-pso": 3,
    "pmsm-ekf": 4,
    "pmsm-ekf-mech": 5,
}


@dataclass(frozen=True, slots=True)
class Sample:
    """One measurement: t (s), seq (sample counter), i_s_ab and u_s_ab (stationary frame, A and V).

    w_M_meas is the encoder's mechanical speed (rad/s) where the drive sends one, else None.
    """

    t: float
    seq: int
    i_s_ab: tuple[float, float]
    u_s_ab: tuple[float, float]
    w_M_meas: float | None = None


@dataclass(frozen=True, slots=True)
class Estimate:
    """One estimate, SI units.

    w_M mechanical speed (rad/s), w_m electrical speed (rad/s), theta_e rotor angle (PMSM) or
    rotor-flux angle (induction) in (-pi, pi], psi_r_ab rotor flux (Wb; PMSM: psi_f on the rotor
    axis), tau_L load/disturbance torque (N m), R_s (ohm), L_s (H), J (kg m^2) as currently used,
    lam the fading factor (1.0 for a plain EKF), nis the normalised innovation squared, V_dt
    the inverter voltage error the model subtracts along the current (V per phase: tracked by
    ``stf-pso``; 0 for an estimator that does not model it), R_r the induction machine's rotor
    resistance in use (ohm, the file's circuit; tracked by ``stf-pso``; NaN for a PMSM).
    """

    t: float
    seq: int
    w_M: float
    w_m: float
    theta_e: float
    psi_r_ab: tuple[float, float]
    tau_L: float
    R_s: float
    L_s: float
    J: float
    lam: float
    nis: float
    state: EstimatorState
    speed_ref: SpeedReference = SpeedReference.NONE
    V_dt: float = 0.0
    R_r: float = math.nan

    @property
    def psi_r(self) -> float:
        """Rotor flux magnitude (Wb)."""
        return float(np.hypot(self.psi_r_ab[0], self.psi_r_ab[1]))


@dataclass
class SampleBatch:
    """Many samples as arrays: t[N], i_s_ab[N, 2], u_s_ab[N, 2], optional w_M_meas[N]."""

    t: np.ndarray
    i_s_ab: np.ndarray
    u_s_ab: np.ndarray
    w_M_meas: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass
class EstimateBatch:
    """Estimates as arrays, one row per input sample (same fields as `Estimate`)."""

    t: np.ndarray
    w_M: np.ndarray
    w_m: np.ndarray
    theta_e: np.ndarray
    psi_r_ab: np.ndarray
    tau_L: np.ndarray
    R_s: np.ndarray
    L_s: np.ndarray
    J: np.ndarray
    lam: np.ndarray
    nis: np.ndarray
    state: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
