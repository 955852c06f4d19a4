"""Supervision state machine: coast a short gap, coast and degrade after a longer one, fault after
the bound, recover when good samples return; the latency ring keeps a fixed size. And what the
long-gap rule is for: the filter bridged that way publishes no wrong VALID estimate, where
stepping across the gap does."""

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
    assert sup.publish_state(S.VALID) is S.VALID  # a converged filter (what the gap rules are about)
    return sup


def test_short_gap_coasts_and_keeps_the_state():
    sup = _sup()
    assert sup.on_sample(0, False, 100.0 + T_s) == STEP
    assert sup.on_sample(4, False, 100.0 + 6 * T_s) == COAST
    assert sup.coasted == 4 and sup.samples_lost == 4
    assert sup.publish_state(S.VALID) is S.VALID


def test_longer_gap_is_coasted_and_degrades_until_recovered():
    sup = _sup()
    assert sup.on_sample(50, False, 100.0 + 51 * T_s) == COAST and sup.coasted == 50
    states = [sup.publish_state(S.VALID) for _ in range(7)]
    assert states == [S.DEGRADED] * 5 + [S.VALID] * 2
    # an unknown-length gap (counter resynchronised) is treated the same way
    assert sup.on_sample(0, True, 100.0 + 60 * T_s) == STEP
    assert sup.publish_state(S.CONVERGING) is S.DEGRADED and sup.discontinuities == 1


def test_a_long_gap_before_the_filter_converged_restarts_it_a_short_one_is_coasted():
    """Not converged yet (INIT / CONVERGING): a gap above coast_cycles resets the filter (nothing
    worth predicting over it; under a flood, coasting such a filter kept it from converging for
    0.8 s after the flood); a short gap is still coasted; once VALID, a long gap is coasted."""
    sup = DriveSupervisor(0, T_s, CFG)
    assert sup.on_sample(0, False, 100.0) == STEP
    assert sup.on_sample(11, False, 100.0 + 12 * T_s) == RESET   # before any state: not converged
    assert sup.publish_state(S.INIT) is S.INIT
    assert sup.on_sample(10, False, 100.0 + 23 * T_s) == COAST   # up to coast_cycles: coasted
    assert sup.publish_state(S.CONVERGING) is S.CONVERGING
    assert sup.on_sample(50, False, 100.0 + 74 * T_s) == RESET and sup.hold == 0
    assert (sup.resets, sup.gap_resets) == (2, 2)
    assert sup.publish_state(S.VALID) is S.VALID
    assert sup.on_sample(50, False, 100.0 + 125 * T_s) == COAST and sup.resets == 2
    assert sup.publish_state(S.VALID) is S.DEGRADED   # the long gap's hold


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
    """The service itself stalls 0.5 s (5000 periods) while the drive keeps sending: the frames
    queue with their reception times and are then processed in a burst. Neither the samples nor
    the status ticks inside the burst (on the reception clock: the loop passes the reception
    time of the frame in hand) take that for a gap or silence; the latencies show the stall."""
    sup = _sup()
    sup.state = S.VALID
    stall, n = 0.5, 400
    t_proc = 100.0 + stall  # processing resumes; every frame since 100.0 is queued
    recorded = []
    for k in range(1, n):
        t_rx = 100.0 + k * T_s
        assert sup.on_sample(0, False, t_rx) == STEP
        t_proc += 2e-6  # the burst: 2 us per sample
        recorded.append(t_proc - t_rx)
        sup.latency.add(t_proc - t_rx)
        if k % 50 == 0:  # status ticks fall inside the burst
            sup.tick(t_rx)
            assert sup.current_state is S.VALID
    assert sup.resets == 0 and sup.samples_lost == 0 and sup.coasted == 0
    assert sup.on_sample(0, False, 100.0 + n * T_s) == STEP  # and after the burst, just go on
    # the latency percentiles against numpy on the recorded latencies: the stall is in them
    p = sup.latency.percentiles_us((50.0, 99.0, 100.0))
    want = np.percentile(np.array(recorded), [50.0, 99.0, 100.0]) * 1e6
    assert [p["p50"], p["p99"], p["max"]] == [round(float(v), 1) for v in want]
    assert p["max"] >= (stall - T_s) * 1e6  # the first queued frame waited the whole stall
    # the same 0.5 s on the wall clock with nothing queued would be a silent drive
    sup.tick(100.0 + n * T_s + 2 * stall)
    assert sup.current_state is S.FAULT


def test_latency_ring_percentiles_are_those_of_the_last_size_latencies():
    """Random latencies, recorded independently: while filling and after many wraps, p50, p90,
    p99 and max equal numpy's percentiles of the last `size` recorded values (and not of older
    ones: the values trend upwards, so a stale window would be lower)."""
    rng = np.random.default_rng(7)
    ring = LatencyRing(64)
    buf = ring.buf
    recorded: list[float] = []
    qs = (50.0, 90.0, 99.0, 100.0)
    for k in range(1000):
        dt = float(rng.exponential(50e-6) + k * 1e-7)
        recorded.append(dt)
        ring.add(dt)
        if k in (0, 10, 63, 64, 65, 500, 999):
            last = np.array(recorded[-64:])
            p = ring.percentiles_us(qs)
            assert [p["p50"], p["p90"], p["p99"], p["max"]] == \
                [round(float(v), 1) for v in np.percentile(last, qs) * 1e6], k
    assert ring.buf is buf and ring.n == 64  # fixed size, no reallocation
    assert LatencyRing(8).percentiles_us() == {}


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


def _rt(t0=100.0, kernel_clock=True):
    sup = DriveSupervisor(0, T_s, SupervisionConfig(coast_cycles=10, fault_cycles=1000, recover_samples=5,
                                                    max_age_cycles=5))
    sup.realtime, sup.kernel_clock = True, kernel_clock
    assert sup.on_sample(0, False, t0) == STEP
    assert sup.publish_state(S.VALID) is S.VALID
    return sup


def test_realtime_loss_beyond_the_4_bit_counter_is_resolved_when_the_kernel_dropped_frames():
    """A burst of 37 dropped frames (the kernel reports 40 drops, SO_RXQ_OVFL): the counter says
    5 (37 mod 16), the kernel receive time 38 T_s; the count the counter allows nearest to the
    time's, at most what was dropped, is 37. Jitter of a few periods does not change it. Without
    new kernel drops a long silence is a sender's jitter, never loss; without kernel receive
    times (a replay) or in lockstep the counter is all there is."""
    def case(gap, dt, drops, **kw):
        sup = _rt(**{k: v for k, v in kw.items() if k == "kernel_clock"})
        sup.lockstep = kw.get("lockstep", False)
        return sup.resolve_gap(gap, 100.0 + dt * T_s, drops)

    assert case(37 % 16, 38, 40) == 37
    assert case(37 % 16, 38 + 5, 40) == 37   # late by 5 periods
    assert case(37 % 16, 38 - 6, 40) == 37   # early by 6
    assert case(37 % 16, 38, 30) == 21       # no more than the kernel dropped
    assert case(37 % 16, 38, 0) == 5         # no drops: the counter
    assert case(0, 17.5, 0) == 0             # a 1.6 ms burst gap of a USB adapter: no loss
    assert case(3, 0.2, 50) == 3             # frames faster than T_s: time says nothing more
    assert case(5, 38, 40, kernel_clock=False) == 5
    assert case(5, 38, 40, lockstep=True) == 5
    sup = _rt()
    assert sup.resolve_gap(5, 100.0 + 38 * T_s, 40) == 37
    assert sup.resolve_gap(0, 100.0 + 38 * T_s + 17 * T_s, 40) == 0  # the same drops, seen already


def test_stale_samples_are_shed_counted_and_bridged_by_the_next_fresh_one():
    sup = _rt()
    t = 100.0
    assert not sup.is_stale(t, t + 4.9 * T_s) and sup.is_stale(t, t + 5.1 * T_s)
    # 30 stale samples (2 of them after a lost one), then a fresh one with one more lost
    for k in range(30):
        sup.on_shed(1 if k in (3, 17) else 0, t + (k + 1) * T_s)
    assert sup.samples_shed == 30 and sup.samples_lost == 2 and sup.current_state is S.DEGRADED
    act = sup.on_sample(1, False, t + 34 * T_s)
    # bridged as one gap of 33 samples (> coast_cycles): coasted, degraded for recover_samples
    assert act == COAST and sup.coasted == 33 and sup.samples_lost == 3 and sup.samples_shed == 30
    assert [sup.publish_state(S.VALID) for _ in range(6)] == [S.DEGRADED] * 5 + [S.VALID]
    assert sup.samples == 2  # the shed ones were never stepped: sent = samples + lost + shed
    assert sup.samples + sup.samples_lost + sup.samples_shed == 1 + 1 + 30 + 3
    # a short shed run is coasted over, as any short gap
    sup.on_shed(0, t + 35 * T_s)
    assert sup.on_sample(0, False, t + 36 * T_s) == COAST and sup.coasted == 34
    assert sup.publish_state(S.VALID) is S.VALID  # and stays valid


def test_age_is_judged_only_in_realtime_mode_on_kernel_receive_times():
    for realtime, kernel, lockstep in ((False, True, False), (True, False, False), (True, True, True)):
        sup = _rt(kernel_clock=kernel)
        sup.realtime, sup.lockstep = realtime, lockstep
        assert not sup.is_stale(100.0, 200.0)


def _im_load_step():
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS, measurement_blocks
    from fluxtrack.sim_ecu.scenario import load_scenario

    sc = load_scenario("im-load-step")
    rows = np.concatenate([b.copy() for b in measurement_blocks(sc)])  # a yielded block is reused
    col = {k: i for i, k in enumerate(MEAS_FIELDS)}
    return sc, *(rows[:, col[k]] for k in ("i_alpha", "i_beta", "u_alpha", "u_beta", "w_M"))


def _published_wrong(bridge_by_step: bool, k_gap: int, gap: int) -> tuple[int, int]:
    """The service's default IM filter, sensorless, on im-load-step with `gap` samples missing
    after sample k_gap, bridged as the supervisor says (or, for comparison, stepped across), with
    the service's health monitor acting on it: (estimates published VALID whose speed is off by
    more than the monitor's own plausibility bound, health actions)."""
    from fluxtrack.core.signals import Sample
    from fluxtrack.estimators.base import create
    from fluxtrack.runtime.health import FALLBACK, RESET as H_RESET, HealthConfig, HealthMonitor, covariance_of

    sc, i_a, i_b, u_a, u_b, w_M = _im_load_step()
    p = sc.estimator_params
    hc = HealthConfig()
    w_M_n = p.nominal().w_M_n
    tol = max(hc.speed_tol_abs, hc.speed_tol_frac * w_M_n)
    est = create("stf", p, sc.T_s)
    mon = HealthMonitor(hc, sc.T_s, "stf", w_M_n, covariance=covariance_of(est))
    sup = DriveSupervisor(0, sc.T_s, SupervisionConfig())
    wrong = actions = 0
    k = 0
    t_rx = 100.0
    while k < len(i_a):
        act = sup.on_sample(gap if k == k_gap + gap + 1 else 0, False, t_rx + k * sc.T_s)
        if act == COAST and not bridge_by_step:
            est.coast(gap, (u_a[k_gap], u_b[k_gap]))  # the last voltage, as the pipeline holds it
        elif act == RESET:
            est.reset()
        e = est.step(Sample(k * sc.T_s, k, (i_a[k], i_b[k]), (u_a[k], u_b[k])))
        h = mon.observe(e)
        if h in (H_RESET, FALLBACK):
            actions += 1
            est.reset()
        state = sup.publish_state(mon.publish_state(e.state))
        if state is S.VALID and k > 5000 and abs(e.w_M - w_M[k]) > tol:
            wrong += 1
        k = k + 1 + gap if k == k_gap else k + 1
    return wrong, actions


def test_a_long_gap_bridged_by_the_supervisor_publishes_no_wrong_valid_estimate():
    """Gaps of 50, 200 and 900 samples (5, 20, 90 ms at 10 kHz: a shed backlog, lost FD batches;
    1000 = fault_cycles resets the filter)
    at rated flux and speed: coasted over, no estimate goes out VALID with a wrong speed and the
    health monitor never has to act. Stepping across the same gap (the rule before) gives the
    filter a sample many periods ahead of its state with one period's covariance: wrong VALID
    estimates go out until the health monitor resets the filter (~200 ms of re-convergence)."""
    for gap in (50, 200, 900):
        assert _published_wrong(False, 10_000, gap) == (0, 0), gap
    stepped = [_published_wrong(True, 10_000, gap) for gap in (50, 200, 900)]
    assert all(w > 0 and a > 0 for w, a in stepped), stepped
