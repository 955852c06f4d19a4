"""An independent lockstep client (the sim ECU) matches the service's replies to its samples by
SAMPLE_COUNTER and stays matched through a lossy link: 1 % corrupted, 1 % lost and 0.5 % repeated
frames in both directions, and a 0.3 s stall of the service (the ECU times out and moves on,
the late answers arrive while it waits for a later sample)."""

from __future__ import annotations

import math

import can
import numpy as np

from fluxtrack.core.signals import EstimatorState
from fluxtrack.dbc.codec import Codec
from fluxtrack.sim_ecu.ecu import EcuConfig, SimEcu
from fluxtrack.sim_ecu.scenario import load_scenario
from fluxtrack.tools.faults.harness import Harness
from fluxtrack.tools.faults.link_faults import LossyLink, StallingBus

N = 2500
STALL_AT = 1200


def _wrap(x):
    return np.remainder(x + math.pi, 2 * math.pi) - math.pi


def test_a_counter_matching_lockstep_client_stays_matched_through_every_fault():
    c = Codec.load(0)
    stall = {}

    def service_bus(channel):
        stall["bus"] = StallingBus(channel, at=STALL_AT, stall_s=0.3, stall_id=c.frame_id("DRIVE_SAMPLE"))
        return stall["bus"]

    sc = load_scenario("im-load-step").shortened(N * 1e-4)
    with Harness(bus_factory=service_bus, algorithm="stf") as h:
        link = LossyLink(can.Bus(interface="virtual", channel=h.channel), send_ids={c.frame_id("DRIVE_SAMPLE")},
                         recv_ids={c.frame_id("EST_STATE"), c.frame_id("EST_LOAD")}, seed=12)
        try:
            # the ECU waits 50 ms for an answer, then holds its feedback and goes on: during the
            # 0.3 s stall it moves ahead by a few samples (< 15: no counter alias)
            ecu = SimEcu(sc, link, EcuConfig(clock="lockstep", feedback="sensorless", record=True,
                                             lockstep_timeout_s=0.05, ready_timeout_s=30.0))
            summ = ecu.run()
            assert h.drive.sup.samples > 0 and stall["bus"].stalled
            # the service has dealt with everything it was sent before its estimates are read
            done = lambda: h.drive.seq == N - 1 or h.drive.sup.frames_in >= N  # noqa: E731
            from fluxtrack.tools.faults.harness import wait_for

            assert wait_for(done, 10.0)
        finally:
            link.shutdown()
        sup = h.drive.sup
        served = {e.seq: e for e in h.pub.estimates}
    rec = ecu.record.trimmed()
    assert summ.samples == N

    # the faults really happened, in both directions, and the stall made the ECU give up and go on
    k = link.counts
    assert all(k[f"{d}_{f}"] > 0 for d in ("send", "recv") for f in ("corrupted", "lost", "repeated")), k
    assert sup.rejected.get("BAD_CRC", 0) == k["send_corrupted"] and sup.rejected.get("REPEATED", 0) == k["send_repeated"]
    assert sup.discontinuities == 0  # no resync: the service's sample numbers are the ECU's
    assert summ.rejected_by_kind.get("BAD_CRC", 0) == k["recv_corrupted"]
    assert summ.lockstep_timeouts > 0 and summ.load_late > 0  # answers that came after the ECU moved on

    # every estimate and every acknowledgement the ECU took for sample j is the service's for j
    got_est = np.flatnonzero(np.isfinite(rec.est[:, 0]))
    got_load = np.flatnonzero(np.isfinite(rec.load[:, 0]))
    assert len(got_est) > 0.9 * sup.published > 0.5 * N and len(got_load) > 0.9 * N
    for j in got_est:
        e = served[j]
        assert abs(rec.est[j, 0] - e.w_M) <= 0.0011 and abs(_wrap(rec.est[j, 1] - e.theta_e)) <= 6e-5, j
    for j in got_load:
        e = served[j]
        assert rec.load[j, 0] == int(e.state), j
        if e.state in (EstimatorState.CONVERGING, EstimatorState.VALID):
            assert abs(rec.load[j, 1] - e.tau_L) <= 2.1e-4, j
    # neighbouring samples are told apart by these checks: the angle moves ~0.01 rad per sample
    th = np.array([served[j].theta_e for j in got_est if j + 1 in served and j > 100])
    th1 = np.array([served[j + 1].theta_e for j in got_est if j + 1 in served and j > 100])
    assert np.median(np.abs(_wrap(th1 - th))) > 10 * 6e-5
