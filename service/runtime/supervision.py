"""Supervision of one drive's pipeline, on the service loop (never inside the filter maths).

Counts what came in and what was done with it, decides how a gap in the samples is bridged, and
which health state an estimate may be published with:

- gap of 1..coast_cycles samples: the estimator coasts (predicts only) over the missing samples,
  then takes the new one; the estimate keeps the estimator's own state;
- longer gap (below fault_cycles): coasted over as well, and every estimate is flagged DEGRADED
  until `recover_samples` good samples have passed (stale or catching-up estimates are never
  published as valid). Stepping across the gap instead would hand the filter a sample many
  periods ahead of its state with the covariance of one period: its angle and speed jump, and
  it can settle wrong while its own health still says VALID (tests/runtime/test_supervision.py
  shows wrong VALID estimates after 50..900-sample gaps that way, none when coasted; a long gap
  that hides a load step can still mislead the coasted filter, README "Overload"). A coast
  costs ~1 us per missing sample (compiled), so even a fault_cycles gap is ~1 ms;
- the same longer gap while the estimator has not converged yet (its last state INIT or
  CONVERGING): reset instead (counted in `resets`). There is no state worth predicting over yet, and
  coasting such a filter across the long shed runs of a flood kept it converging (DEGRADED,
  then reset by the converge_cycles rule) for ~0.8 s after the flood; reset, it is valid again
  ~0.2 s after, or ~55 ms at speed where the IM filter's flying start takes the machine's
  steady state from its first consecutive samples (README "Overload");
- a counter discontinuity (its length unknown): the estimator continues with the new sample,
  flagged DEGRADED for `recover_samples`;
- no good sample for fault_cycles sample periods (wall time), or a gap that long: FAULT; the
  estimator is reset when samples return and goes through INIT/CONVERGING again;
- a non-finite estimate: FAULT for that sample, not published, the estimator is reset.

While no sample arrives at all, `tick(now)` turns the reported state to DEGRADED after
coast_cycles periods and FAULT after fault_cycles periods of silence. `now` is on the reception
clock: the loop passes the reception time of the frame it is handling (wall time only when the
queue is empty), so a backlog queued while the service itself stalled is not silence.

Lockstep (`lockstep = True`, set by the service from DRIVE_STATUS.MODE = lockstep): the ECU waits
for our reply to each sample before it computes the next one, so wall-clock silence is not a gap
(a slow estimator step, a PSO round or a loaded machine would otherwise fault the estimator, its
reset suppresses the replies, and the ECU waits again: a livelock). Gaps are then judged by the
sample counter / SEQ only, and `tick` does not report silence. Realtime and unknown modes keep
the wall-time supervision: that is what protects a real drive.

Realtime mode (DRIVE_STATUS seen with any MODE but lockstep: the ECU samples on its own clock),
on a bus whose receive times are the kernel's (`kernel_clock`: the SocketCAN and udp_multicast
fast paths; a replayed log's timestamps are another clock):
- loss beyond the 4-bit counter: when the kernel reports dropped frames (SO_RXQ_OVFL, counted
  in rx_overflows), the kernel receive time since the previous frame against T_s says how many
  samples are missing; of the counts the counter allows (gap + 16 k, at most what was dropped)
  the one nearest to it is taken (`resolve_gap`), so a burst of 16 or more lost frames is
  counted, not aliased to a small gap;
- overload: a sample older than max_age_cycles T_s when the loop gets to it is shed (`on_shed`:
  counted in `samples_shed`, not stepped, EST_STATE withheld, EST_LOAD says degraded -- once
  per run of shed samples, so that shedding costs a fraction of a step); the next
  fresh sample bridges the whole gap as any gap (coasted; beyond coast_cycles also degraded
  for recover_samples), so the service skips to the newest samples instead of working through a
  backlog; an estimate that is older than max_age when it is ready is withheld too
  (`stale_withheld`). sent = samples + samples_lost + samples_shed.

Latency (frame reception -> EST_STATE sent) goes into a fixed ring (no allocation per sample);
percentiles are computed only when a status is built.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from fluxtrack.runtime.config import SupervisionConfig
from fluxtrack.core.signals import EstimatorState

STEP, COAST, RESET = 0, 1, 2
_VALIDISH = (EstimatorState.CONVERGING, EstimatorState.VALID)


class LatencyRing:
    """The last `size` latencies in seconds; percentiles in microseconds."""

    __slots__ = ("buf", "size", "n", "i")

    def __init__(self, size: int) -> None:
        self.buf = np.zeros(size, dtype=np.float64)
        self.size = size
        self.n = 0
        self.i = 0

    def add(self, dt_s: float) -> None:
        self.buf[self.i] = dt_s
        self.i = (self.i + 1) % self.size
        if self.n < self.size:
            self.n += 1

    def percentiles_us(self, qs: tuple[float, ...] = (50.0, 99.0, 100.0)) -> dict[str, float]:
        if self.n == 0:
            return {}
        vals = np.percentile(self.buf[: self.n], qs) * 1e6
        names = {50.0: "p50", 90.0: "p90", 99.0: "p99", 100.0: "max"}
        return {names.get(q, f"p{q:g}"): round(float(v), 1) for q, v in zip(qs, vals)}


class DriveSupervisor:
    """Counters and the gap / timeout state machine of one drive (see the module docstring)."""

    COUNTERS = ("frames_in", "decoded", "samples", "samples_lost", "coasted", "published",
                "suppressed", "nonfinite", "late", "resets", "commands", "commands_rejected",
                "unknown_id", "foreign_drive", "discontinuities", "stuck_converging", "samples_shed",
                "stale_withheld", "aliased_gaps")

    def __init__(self, drive_id: int, T_s: float, settings: SupervisionConfig) -> None:
        self.drive_id = drive_id
        self.T_s = T_s
        self.settings = settings
        self.coast_cycles = settings.coast_cycles
        self.coast_s = settings.coast_cycles * T_s
        self.fault_s = settings.fault_cycles * T_s
        self.late_s = settings.late_cycles * T_s
        self.latency = LatencyRing(settings.latency_window)
        self.converge_cycles = settings.converge_cycles
        self.converging_run = self.stuck_converging = 0
        self.unlocked = True                # the estimator's last state was INIT or CONVERGING
        self.gap_resets = 0                 # of `resets`: long gaps met while not yet converged
        self.reset_requested = False
        # hot counters as plain attributes (an attribute add is the cheapest thing Python does)
        self.frames_in = self.decoded = self.samples = self.samples_lost = 0
        self.coasted = self.published = self.suppressed = self.nonfinite = self.late = 0
        self.resets = self.commands = self.commands_rejected = 0
        self.unknown_id = self.foreign_drive = self.discontinuities = 0
        self.samples_shed = self.stale_withheld = self.aliased_gaps = 0
        self.published_age_max_us = 0       # oldest estimate published (reception -> EST_STATE sent);
                                            # a timing, not a counter: in the summary only
        self.realtime = False               # DRIVE_STATUS.MODE known and not lockstep
        self.kernel_clock = False           # t_rx are kernel receive times (a fast path), not a log's
        self.max_age_s = settings.max_age_cycles * T_s
        self.pending_shed = 0               # shed samples not yet bridged by a processed one
        self._drops_seen = 0                # the kernel drop count (rx_overflows) at the last sample
        self.rejected: dict[str, int] = {}
        self.last_detail = ""
        self.hold = 0                       # samples still to be flagged DEGRADED
        self.last_rx = time.time()          # reception time (s, bus timestamps) of the last good sample
        self.started = self.last_rx
        self.had_sample = False
        self.silent_state: EstimatorState | None = None
        self.lockstep = False               # DRIVE_STATUS.MODE = lockstep: no wall-time supervision
        self.state = EstimatorState.INIT    # state of the last published estimate
        self._rate_t = time.monotonic()
        self._rate_n = 0
        self.rate = 0.0

    # ---- frames ------------------------------------------------------------------------------
    def reject(self, kind: str, detail: str = "") -> None:
        """A frame rejected by the codec / E2E (kind: RejectKind name)."""
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        if detail:
            self.last_detail = f"{kind}: {detail}"

    @property
    def e2e_errors(self) -> int:
        r = self.rejected
        return sum(r.get(k, 0) for k in ("BAD_CRC", "REPEATED", "WRONG_SEQUENCE", "BAD_LENGTH"))

    # ---- samples -----------------------------------------------------------------------------
    def resolve_gap(self, gap: int, t_rx: float, drops: int, modulus: int = 16) -> int:
        """Realtime mode: the missing samples before one received at t_rx, from its counter gap
        (known modulo `modulus`), the kernel's drop count (`drops`: rx_overflows so far, the
        evidence that frames were lost at all) and the receive-time gap (n T_s since the previous
        frame: n - 1 missing): with new drops, the count the counter allows nearest to the
        time's, at most what was dropped. Without new drops the counter is taken as it is -- a
        sender's jitter (bursts of a USB adapter, a loaded host) is never counted as loss."""
        new = drops - self._drops_seen
        self._drops_seen = drops
        if new <= gap:
            return gap
        silence = t_rx - self.last_rx
        if not self.had_sample or silence <= 0.0 or not self.kernel_clock or self.lockstep:
            return gap
        k = min(round((silence / self.T_s - 1.0 - gap) / modulus), (new - gap) // modulus)
        if k <= 0:
            return gap
        self.aliased_gaps += 1
        return gap + modulus * k

    def is_stale(self, t_rx: float, now: float) -> bool:
        return self.realtime and self.kernel_clock and not self.lockstep and now - t_rx > self.max_age_s

    def on_shed(self, gap: int, t_rx: float) -> None:
        """A received sample skipped as stale (after `gap` missing ones): counted, bridged later."""
        self.samples_lost += gap
        self.samples_shed += 1
        self.pending_shed += gap + 1
        self.last_rx = t_rx
        self.state = EstimatorState.DEGRADED

    def on_sample(self, gap: int, discontinuity: bool, t_rx: float) -> int:
        """A good sample arrived after `gap` missing ones (from its counter); `discontinuity`: the
        counter lost track (resynchronised), the gap length is unknown; t_rx: its reception time
        (bus timestamp, s) -- silence is measured between receptions, so the service's own
        processing stalls are never mistaken for missing data. Returns STEP, COAST (coast `gap`
        samples first) or RESET (reset the estimator first)."""
        silence = t_rx - self.last_rx
        if silence < 0.0 or self.lockstep:
            # timestamps from another clock (replayed logs), or a lockstep ECU that waits for us:
            # judge by counters only
            silence = 0.0
        self.last_rx = t_rx
        self.silent_state = None
        self.samples += 1
        if not self.had_sample:
            self.had_sample = True
            return STEP
        if gap > 0:
            self.samples_lost += gap
        if self.pending_shed:  # received but shed: bridged here with the missing ones
            gap += self.pending_shed
            self.pending_shed = 0
        if gap <= 0 and not discontinuity:
            if silence < self.fault_s:
                return STEP
        if discontinuity:
            self.discontinuities += 1
        if silence >= self.fault_s or gap >= self.settings.fault_cycles:
            self.resets += 1
            self.hold = 0
            return RESET
        if gap > self.coast_cycles and self.unlocked:
            # a filter that has not converged yet has no state worth predicting over a long gap
            # (its covariance grows, its speed is open loop): it starts again on the fresh sample,
            # instead of converging from the drift (under a flood: ~0.8 s to valid after it)
            self.resets += 1
            self.gap_resets += 1
            self.hold = 0
            return RESET
        if discontinuity:  # its length is unknown: nothing to coast over
            self.hold = self.settings.recover_samples
            return STEP
        if gap > self.coast_cycles:  # coasted too (see the module docstring), then degraded
            self.hold = self.settings.recover_samples
        self.coasted += gap
        return COAST

    def publish_state(self, est_state: EstimatorState) -> EstimatorState:
        """The state an estimate may carry: DEGRADED while recovering from a long gap, and while
        the estimator has been CONVERGING for longer than converge_cycles (a filter that settled
        on a wrong solution says CONVERGING, never VALID; its estimates must not go out);
        `reset_requested` is set after twice as long."""
        self.unlocked = est_state <= EstimatorState.CONVERGING
        if est_state == EstimatorState.CONVERGING:
            self.converging_run += 1
            if self.converging_run > self.converge_cycles:
                if self.converging_run == self.converge_cycles + 1:
                    self.stuck_converging += 1
                if self.converging_run > 2 * self.converge_cycles:
                    self.reset_requested = True
                    self.converging_run = 0
                return EstimatorState.DEGRADED
        else:
            self.converging_run = 0
        if self.hold:
            self.hold -= 1
            if est_state < EstimatorState.DEGRADED:
                return EstimatorState.DEGRADED
        return est_state

    def on_nonfinite(self) -> None:
        self.nonfinite += 1
        self.resets += 1
        self.state = EstimatorState.FAULT

    def tick(self, now: float) -> None:
        """At status time (now: wall time, s, the bus timestamps' clock): silence -> DEGRADED -> FAULT."""
        if self.lockstep:  # the ECU waits for our reply: silence says nothing about the drive
            self.silent_state = None
            return
        silence = now - self.last_rx
        if silence >= self.fault_s:
            self.silent_state = EstimatorState.FAULT
        elif silence >= self.coast_s and (self.had_sample or silence >= self.fault_s):
            self.silent_state = EstimatorState.DEGRADED

    @property
    def current_state(self) -> EstimatorState:
        if self.silent_state is not None:
            return max(self.silent_state, self.state) if self.state == EstimatorState.FAULT else self.silent_state
        return self.state

    # ---- status ------------------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        out = {k: int(getattr(self, k)) for k in self.COUNTERS}
        out["e2e_errors"] = self.e2e_errors
        out["rejected"] = sum(self.rejected.values())
        for k, v in self.rejected.items():
            out[f"rejected_{k.lower()}"] = v
        return out

    def rates(self, now: float) -> dict[str, float]:
        dt = now - self._rate_t
        if dt > 0.2:
            self.rate = (self.samples - self._rate_n) / dt
            self._rate_t, self._rate_n = now, self.samples
        return {"samples_per_s": round(self.rate, 1)}

    def snapshot_extra(self) -> dict[str, Any]:
        return {"last_reject": self.last_detail} if self.last_detail else {}


def finite_estimate(e: Any) -> bool:
    """True when every published number of the estimate is finite."""
    return (math.isfinite(e.w_M) and math.isfinite(e.theta_e) and math.isfinite(e.psi_r_ab[0])
            and math.isfinite(e.psi_r_ab[1]) and math.isfinite(e.tau_L) and math.isfinite(e.R_s)
            and math.isfinite(e.L_s) and math.isfinite(e.J))


def may_publish_on_can(state: EstimatorState) -> bool:
    """EST_STATE goes out only while the state is converging or valid (the DBC's rule)."""
    return state in _VALIDISH
