"""The publisher interface the service loop drives, one instance per output (CAN, zenoh).

Calls come from the service loop's thread once per sample (`publish_estimate`) or at the
status cycle (`publish_params`, `publish_status`). An implementation must return quickly:
decimate, batch or hand off to a worker thread, and drop rather than block under congestion.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

from fluxtrack.core.signals import Estimate


@dataclass(frozen=True)
class StatusSnapshot:
    """Health and counters of one drive's pipeline at one instant (what EST_STATUS carries).

    state: EstimatorState name in lower case; algorithm: registered name; counters: frames in,
    decoded, E2E failures by kind, samples lost, rejected, coasted...; rates in 1/s; latency
    percentiles in microseconds.
    """

    drive_id: int
    t: float
    state: str
    algorithm: str
    speed_ref: str
    counters: dict[str, int] = field(default_factory=dict)
    rates: dict[str, float] = field(default_factory=dict)
    latency_us: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


class Publisher(ABC):
    """One output of the service."""

    @abstractmethod
    def publish_estimate(self, drive_id: int, estimate: Estimate) -> None:
        """Every sample (or every k-th, by configuration). Must not block."""

    @abstractmethod
    def publish_params(self, drive_id: int, estimate: Estimate) -> None:
        """At the EST_PARAMS cycle: R_s, L_s, J, tau_L, lambda of the latest estimate."""

    @abstractmethod
    def publish_status(self, status: StatusSnapshot) -> None:
        """At the EST_STATUS cycle."""

    def close(self) -> None:
        """Flush and release; idempotent."""
