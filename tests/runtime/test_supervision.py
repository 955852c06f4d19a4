"""Supervision state machine: coast a short gap, degrade after a longer one, fault after the
bound, recover when good samples return; the latency ring keeps a fixed size."""

from __future__ import annotations

import numpy as np

from fluxtrack.runtime.config import SupervisionConfig
from fluxtrack.core.signals import EstimatorState as S
from fluxtrack.runtime.supervision import COAST, RESET, STEP, DriveSupervisor, LatencyRing

T_s = 1e-4
CFG = SupervisionConfig(coast_cycles=10, fault_cycles=1000, recover_samples=5)


def _sup(t0=100.0):
    sup = DriveSupervisor(0, T_s, CFG)
    assert sup.on_sample(0, False, t0) == STEP
    return sup


def test_short_gap_coasts_and_keeps_the_state():
    sup = _sup()
    assert sup.on_sample(0, False, 100.0 + T_s) == STEP
    assert sup.on_sample(4, False, 100.0 + 6 * T_s) == COAST
    assert sup.coasted == 4 and sup.samples_lost == 4
    assert sup.publish_state(S.VALID) is S.VALID


def test_longer_gap_degrades_until_recovered():
    sup = _sup()
    assert sup.on_sample(50, False, 100.0 + 51 * T_s) == STEP
    states = [sup.publish_state(S.VALID) for _ in range(7)]
    assert states == [S.DEGRADED] * 5 + [S.VALID] * 2
    # an unknown-length gap (counter resynchronised) is treated the same way
    assert sup.on_sample(0, True, 100.0 + 60 * T_s) == STEP
    assert sup.publish_state(S.CONVERGING) is S.DEGRADED and sup.discontinuities == 1


def test_silence_degrades_then_faults_and_samples_after_it_reset_the_estimator():
    sup = _sup()
    sup.state = S.VALID
    sup.tick(100.0 + 5 * T_s)
    assert sup.current_state is S.VALID
    sup.tick(100.0 + 20 * T_s)
    assert sup.current_state is S.DEGRADED
    sup.tick(100.0 + 1500 * T_s)
    assert sup.current_state is S.FAULT
    # the sender comes back (the counter says nothing is missing, but time says 1500 periods)
    assert sup.on_sample(0, False, 100.0 + 1501 * T_s) == RESET
    assert sup.current_state is S.VALID and sup.resets == 1  # silence cleared; estimator decides
    # a gap longer than the bound by counter alone
    assert sup.on_sample(2000, False, 100.0 + 1502 * T_s) == RESET


def test_processing_stalls_are_not_gaps():
    """Silence is measured between reception timestamps, not between processing times."""
    sup = _sup()
    for k in range(1, 50):
        assert sup.on_sample(0, False, 100.0 + k * T_s) == STEP
    assert sup.resets == 0 and sup.samples_lost == 0


def test_latency_ring_is_fixed_size():
    ring = LatencyRing(64)
    buf = ring.buf
    for k in range(1000):
        ring.add((k % 100) * 1e-6)
    assert ring.buf is buf and ring.n == 64
    p = ring.percentiles_us()
    last = np.array([(k % 100) for k in range(1000 - 64, 1000)], float)
    assert p["p50"] == round(float(np.percentile(last, 50)), 1)
    assert p["max"] == last.max()


def test_lockstep_silence_is_not_a_gap_but_the_counter_still_is():
    """A lockstep ECU waits for our reply: wall-time silence must neither reset the estimator nor
    be reported as FAULT; a gap by counter still is judged as one. Leaving lockstep brings the
    wall-time supervision back."""
    sup = _sup()
    sup.lockstep = True
    sup.state = S.VALID
    sup.tick(100.0 + 5000 * T_s)
    assert sup.current_state is S.VALID
    assert sup.on_sample(0, False, 100.0 + 5001 * T_s) == STEP  # 0.5 s later: no reset
    assert sup.resets == 0
    assert sup.on_sample(4, False, 100.0 + 5002 * T_s) == COAST
    assert sup.on_sample(2000, False, 100.0 + 5003 * T_s) == RESET and sup.resets == 1
    sup.lockstep = False
    sup.tick(100.0 + 9000 * T_s)
    assert sup.current_state is S.FAULT
    assert sup.on_sample(0, False, 100.0 + 9001 * T_s) == RESET


def test_stuck_converging_is_withheld_then_reset():
    """An estimator that never leaves CONVERGING (a filter settled on a wrong solution after a
    reset at speed) is published DEGRADED after converge_cycles samples, and a reset is asked
    for after twice as many; a VALID sample in between clears the run."""
    from fluxtrack.runtime.config import SupervisionConfig
    from fluxtrack.core.signals import EstimatorState as S
    from fluxtrack.runtime.supervision import DriveSupervisor

    sup = DriveSupervisor(0, 1e-4, SupervisionConfig(converge_cycles=50))
    states = [sup.publish_state(S.CONVERGING) for _ in range(50)]
    assert set(states) == {S.CONVERGING}
    assert sup.publish_state(S.CONVERGING) == S.DEGRADED and sup.stuck_converging == 1
    assert not sup.reset_requested
    for _ in range(49):
        assert sup.publish_state(S.CONVERGING) == S.DEGRADED
    assert not sup.reset_requested
    sup.publish_state(S.CONVERGING)
    assert sup.reset_requested
    sup.reset_requested = False
    # a normal convergence: VALID before the limit, never withheld
    for _ in range(30):
        assert sup.publish_state(S.CONVERGING) == S.CONVERGING
    assert sup.publish_state(S.VALID) == S.VALID
    for _ in range(40):
        assert sup.publish_state(S.CONVERGING) == S.CONVERGING
