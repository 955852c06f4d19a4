"""The estimator interface, the data it consumes and produces, and the registry by name.

Timing convention (the same on CAN, in CSV replays and in the offline runner): sample k
carries the stator current measured at t_k and the mean stator voltage applied over the
period that led to it, [t_k - T_s, t_k). An estimator therefore predicts from k-1 to k with
the voltage of sample k and corrects with the current of sample k: one sample in, the
estimate at t_k out, no hidden one-sample shift. (The drive computes its next voltage after
sending sample k, so it can use the estimate of k in sensorless control.)
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, TypeVar

import numpy as np

from service.machines import ConfigError, MachineParams, MachineType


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
    lam the fading factor (1.0 for a plain EKF), nis the normalised innovation squared.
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


class Estimator(ABC):
    """Base of every estimator: pure computation, no I/O.

    Subclasses set `name` and `machine_type`, and are registered with `@register`.
    realtime: the estimator runs in a real-time sample loop (the service): work that would
    block a sample (the stf-pso rounds) goes to a worker thread. False (offline runner, replay,
    tests): everything inline, deterministic. `create` defaults to True, direct construction
    to False.
    """

    name: ClassVar[str]
    machine_type: ClassVar[MachineType]

    def __init__(self, params: MachineParams, T_s: float, tuning: Any | None = None, *,
                 realtime: bool = False) -> None:
        if params.type != self.machine_type:
            raise ConfigError(
                f"algorithm {self.name!r} is for {self.machine_type} machines, not {params.type}"
            )
        self.params = params
        self.T_s = float(T_s)
        self.realtime = bool(realtime)

    @abstractmethod
    def step(self, sample: Sample) -> Estimate:
        """Consume one sample, return the estimate at its time. Never raises on bad numbers:
        a non-finite sample is rejected and counted, and the last good state is kept."""

    @abstractmethod
    def coast(self, n: int, u_s_ab: tuple[float, float]) -> Estimate:
        """Advance n sample periods by prediction only (missing samples): no measurement
        update, the covariance grows by the model (P = F P F^T + Q per period), the voltage
        u_s_ab (V, the last good sample's) held. Returns the estimate at the end (t and seq
        advanced by n from the last sample). Its state is VALID only if the estimator was
        VALID and the speed and angle standard deviations stay within the estimator's VALID
        bound (IM: ImFilterTuning.coast_*, PMSM: PmsmTuning.theta_sigma_max / coast_w_frac);
        else DEGRADED (INIT/CONVERGING stay as they were). The caller's supervision decides
        what is published. coast(0) changes nothing; a non-finite voltage is rejected and
        counted (state kept, reported at most DEGRADED). n < 0: ValueError."""

    @staticmethod
    def coast_args(n: int, u_s_ab: tuple[float, float]) -> tuple[int, float, float]:
        """`coast`'s arguments checked: (n, u_alpha, u_beta); ValueError for n < 0, a voltage
        that is not two numbers becomes NaN (the kernels reject and count it)."""
        n = int(n)
        if n < 0:
            raise ValueError(f"coast: n must be >= 0 samples, got {n}")
        try:
            return n, float(u_s_ab[0]), float(u_s_ab[1])
        except (TypeError, ValueError, IndexError):
            return n, math.nan, math.nan

    @abstractmethod
    def run_batch(self, batch: SampleBatch) -> EstimateBatch:
        """Run over many samples at once (replay); same results as calling `step` per sample."""

    @abstractmethod
    def reset(self) -> None:
        """Back to the initial state and covariance."""

    @abstractmethod
    def set_params(self, params: MachineParams) -> None:
        """Take up new machine parameters (between samples)."""

    @property
    @abstractmethod
    def rejected(self) -> int:
        """Number of samples rejected as non-finite."""

    def close(self) -> None:
        """Release workers (the PSO tracker); a no-op for most estimators."""

    @property
    def tracking(self) -> bool:
        """Online parameter tracking (stf-pso's PSO rounds) currently on."""
        return False

    def set_tracking(self, on: bool) -> bool:
        """Turn online parameter tracking on or off (EST_COMMAND TRACKING); returns the state it
        is in afterwards (`tracking`): always False for an estimator without a tracker."""
        return False


_REGISTRY: dict[str, type[Estimator]] = {}
_DEFAULTS: dict[str, str] = {}
E = TypeVar("E", bound=type[Estimator])


def register(cls: E) -> E:
    """Class decorator: make an estimator selectable by its `name`."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"estimator name {cls.name!r} registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def set_default(machine_type: MachineType, name: str) -> None:
    _DEFAULTS[machine_type] = name


def _load_builtin() -> None:
    # Importing the implementations registers them; done lazily so that `base` stays light.
    import service.estimators  # noqa: F401


def names(machine_type: MachineType | None = None) -> list[str]:
    _load_builtin()
    return sorted(n for n, c in _REGISTRY.items() if machine_type in (None, c.machine_type))


def default_name(machine_type: MachineType) -> str:
    _load_builtin()
    return _DEFAULTS[machine_type]


def create(name: str | None, params: MachineParams, T_s: float, tuning: Any | None = None, *,
           realtime: bool = True) -> Estimator:
    """Create an estimator by name (None: the best default for the machine type).

    realtime (default True: the service's sample loop): stf-pso runs its PSO rounds in a worker
    thread unless the tuning says ``pso.mode = "sync"``; False (offline runner, replay): inline
    and deterministic unless the tuning says ``"thread"``. See `Estimator`."""
    _load_builtin()
    if name is None:
        name = _DEFAULTS[params.type]
    cls = _REGISTRY.get(name)
    if cls is None:
        raise ConfigError(f"unknown algorithm {name!r}; choose from {', '.join(names(params.type))}")
    return cls(params, T_s, tuning, realtime=realtime)


Factory = Callable[[MachineParams, float], Estimator]
