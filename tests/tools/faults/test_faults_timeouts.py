"""Timeout supervision through a real Service: stalls are coasted / flagged, never published stale as valid."""

from __future__ import annotations

from fluxtrack.runtime.config import SupervisionConfig
from fluxtrack.tools.faults.timeouts import run_stall_steady

ST = SupervisionConfig()


def test_one_missing_period_is_coasted_and_stays_valid():
    r = run_stall_steady(1, "lost", k0=3000, after=800)
    assert r.action == "coast 1"
    assert r.stale_valid == 0 and r.frames_checked > 3000
    # the coasted estimate keeps the estimator's own state (VALID inside its coast bounds)
    assert r.state_reached in ("valid", "converging")
    assert r.recovery_ms is not None and r.recovery_ms <= 10.0
    assert r.speed_err < 2.0     # rad/s, mechanical; the trajectory ramps to 50 rad/s


def test_gap_beyond_coast_is_degraded_for_recover_samples():
    r = run_stall_steady(10, "lost", k0=3000, after=800)
    assert r.action == "degraded hold" and r.state_reached == "degraded"
    assert r.stale_valid == 0
    # VALID again after the resync (2 rejected frames) + recover_samples held DEGRADED
    assert r.recovery_ms is not None and r.recovery_ms <= (ST.recover_samples + 3) * 0.1 + 1e-9
    if r.t_flag_ms is not None:  # a status tick fell inside the 1 ms silence
        assert r.t_flag_ms <= ST.coast_cycles * 0.1 + 100 + 5


def test_stall_of_fault_cycles_resets_and_reconverges():
    # from 0.3 s (40 rad/s) the stf re-converges after the reset; from some other start samples it
    # does not (reported in the faults section: a property of the filter, not of the supervision)
    r = run_stall_steady(1000, "lost", k0=3000, after=2600)
    assert r.action == "reset"
    assert r.stale_valid == 0
    assert r.state_reached in ("degraded", "fault", "converging", "init")
    # DEGRADED status within coast + one status cycle when a tick fell in the 100 ms of silence
    if r.t_flag_ms is not None:
        assert r.t_flag_ms <= ST.coast_cycles * 0.1 + 100 + 10
    assert r.recovery_ms is not None and r.recovery_ms > 0  # back through INIT/CONVERGING, then VALID
