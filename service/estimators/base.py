"""The estimator interface, the data it consumes and produces, and the registry by name.

Timing convention (the same on CAN, in CSV replays and in the offline runner): sample k
carries the stator current measured at t_k and the mean stator voltage applied over the
period that led to it, [t_k - T_s, t_k). An estimator therefore predicts from k-1 to k with
the voltage of sample k and corrects with the current of sample k: one sample in, the
estimate at t_k out, no hidden one-sample shift. (The drive computes its next voltage after
sending sample k, so it can use the estimate of k in sensorless control.)
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar, TypeVar

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import MachineParams, MachineType
from fluxtrack.core.signals import Estimate, EstimateBatch, Sample, SampleBatch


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
        bound (IM: ImTuning.coast_*, PMSM: PmsmTuning.theta_sigma_max / coast_w_frac);
        else DEGRADED (INIT/CONVERGING stay as they were). The caller's supervision decides
        what is published. coast(0) changes nothing; a non-finite voltage is rejected and
        counted (state kept, reported at most DEGRADED). n < 0: ValueError."""

    @staticmethod
    def step_args(sample: Sample) -> tuple[float, float, float, float]:
        """`step`'s sample as (i_alpha, i_beta, u_alpha, u_beta); a current or voltage that is not
        two numbers becomes NaN (the kernels reject and count it)."""
        try:
            return (float(sample.i_s_ab[0]), float(sample.i_s_ab[1]),
                    float(sample.u_s_ab[0]), float(sample.u_s_ab[1]))
        except (TypeError, ValueError, IndexError):
            return math.nan, math.nan, math.nan, math.nan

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

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Wait (bounded, s) until the estimator's workers can take their first job (stf-pso: its
        worker process started and its kernels loaded); True at once for most estimators."""
        return True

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
    import fluxtrack.estimators  # noqa: F401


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

