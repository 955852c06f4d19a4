"""Timeout supervision through a real Service on the harness's own reception clock: stalls are
exactly N T_s of silence, placed against the status ticks; each is coasted / flagged as specified,
never published stale as valid."""

from __future__ import annotations

import pytest

from fluxtrack.runtime.config import SupervisionConfig
from fluxtrack.tools.faults.timeouts import run_stall

ST = SupervisionConfig()
T_S_MS = 0.1
# the stall starts after the frame at (k0 + 1) T_s; status ticks fall at m * 100 ms + T_s / 2
AT_TICK = 2999         # a tick 0.5 T_s into the silence (and the next 100 ms later)
BEFORE_TICK = 2989     # a tick 10.5 T_s into the silence: just past coast_cycles


def test_one_missing_period_is_coasted_and_stays_valid():
    r = run_stall(1, "lost", k0=AT_TICK, after=800)
    assert r.action == "coast 1"
    assert r.stale_valid == 0 and r.frames_checked > 3000
    # a status tick fell in the 2 T_s of silence and did not flag (silence < coast_cycles); the
    # coasted estimate keeps the estimator's own VALID state: it never left VALID
    assert r.status_in_stall == 1 and r.t_flag_ms is None
    assert r.state_reached == "valid"
    assert r.recovery_ms == 0.0
    assert r.speed_err < 2.0     # rad/s, mechanical; the trajectory ramps to 50 rad/s


def test_gap_beyond_coast_is_degraded_for_recover_samples():
    r = run_stall(10, "lost", k0=BEFORE_TICK, after=800)
    assert r.action == "degraded hold" and r.state_reached == "degraded"
    assert r.stale_valid == 0
    # the tick 10.5 T_s into the 11 T_s of silence flags DEGRADED (silence >= coast_cycles)
    assert r.status_in_stall == 1
    assert r.t_flag_ms == pytest.approx((ST.coast_cycles + 0.5) * T_S_MS)
    # VALID again after the resync (2 rejected frames) + recover_samples held DEGRADED
    assert r.recovery_ms == pytest.approx((ST.recover_samples + 2) * T_S_MS)


def test_frozen_counter_is_flagged_by_silence_only():
    # no counter gap: the per-sample supervision steps on; only the status tick in the silence flags
    r = run_stall(10, "frozen", k0=BEFORE_TICK, after=800)
    assert r.action == "step (not seen)"
    assert r.t_flag_ms == pytest.approx((ST.coast_cycles + 0.5) * T_S_MS) and r.state_reached == "degraded"
    assert r.stale_valid == 0 and r.recovery_ms == 0.0


def test_stall_of_fault_cycles_resets_and_reconverges():
    # from 0.3 s (40 rad/s) the stf re-converges after the reset; from some other start samples it
    # does not (reported in the faults section: a property of the filter, not of the supervision)
    r = run_stall(1000, "lost", k0=AT_TICK, after=2600)
    assert r.action == "reset"
    assert r.stale_valid == 0
    # ticks at 0.5 T_s (VALID, nothing to say yet) and at 1000.5 T_s >= fault_cycles: FAULT
    assert r.status_in_stall == 2
    assert r.t_flag_ms == pytest.approx((ST.fault_cycles + 0.5) * T_S_MS) and r.state_reached == "fault"
    assert r.recovery_ms is not None and r.recovery_ms > 0  # back through INIT/CONVERGING, then VALID
