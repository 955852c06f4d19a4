"""Bus faults through the service's BusGuard: on FaultyBus (a python-can bus failing on schedule)
with the real Service, and the guard's backoff on a controllable clock."""

from __future__ import annotations

import errno

import can
import pytest

from fluxtrack.runtime.bus_guard import BusGuard, error_code
from fluxtrack.tools.faults import bus_faults as B


@pytest.mark.parametrize("case", [
    lambda: B.case_error_frames(300),
    lambda: B.case_bus_off(300),
    lambda: B.case_enobufs(300),
    lambda: B.case_rx_overflow(),
], ids=["error_frames", "bus_off", "enobufs", "rx_overflow"])
def test_fault_counted_and_service_survives(case):
    r = case()
    assert r.alive, r
    assert r.ok, r
    assert r.samples_done >= r.samples_in - r.injected if r.name == "receive buffer full" else r.samples_done == r.samples_in


def test_error_frames_are_never_decoded_as_samples():
    r = B.case_error_frames(300, every=1)  # class 0x100 == DRIVE_SAMPLE's id among them
    assert r.counted["error_frames"] == r.injected == 300
    assert r.counted["decoded"] == 300 and r.counted["rejected"] == 0


def test_interface_down_then_up_reconnects():
    r = B.case_down_up(300, 0.35)
    assert r.alive and r.ok, r
    assert r.counted["reconnects"] == 1 and r.counted["send_dropped_down"] >= 0
    # the loop notices within one recv timeout (50 ms); reconnects at 0.1 + 0.2 + 0.4 s after that at the latest
    assert 350 - 60 <= r.counted["down_time_ms"] <= 700 + 60


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_backoff_doubles_to_the_ceiling_and_resets_on_success():
    clock = _Clock()
    fb = B.FaultyBus("backoff-test")
    from fluxtrack.dbc.frame_io import frame_io

    g = BusGuard(fb, lambda b: frame_io(b, set(), {}), counters={}, clock=clock, sleep=clock.sleep)
    try:
        fb.down = True
        assert g.recv(0.05) is None and g.state == "bus_down"
        tries = []
        while clock.t < 20.0:
            before = g.counters["reconnect_failures"]
            g.recv(10.0)
            if g.counters["reconnect_failures"] > before:
                tries.append(clock.t)
        gaps = [round(b - a, 6) for a, b in zip(tries, tries[1:])]
        assert gaps[:5] == [0.2, 0.4, 0.8, 1.6, 3.2] and set(gaps[5:]) == {5.0}
        fb.down = False
        for _ in range(3):  # (fake) wait for the next attempt, then the attempt
            if g.state == "up":
                break
            g.recv(10.0)
        assert g.state == "up" and g.counters["reconnects"] == 1 and g.counters["bus_down"] == 0
        fb.down = True
        t0 = clock.t
        g.recv(0.0)
        g.recv(10.0)  # waits out the first backoff: 0.1 s again
        assert clock.t - t0 == pytest.approx(0.1)
        g.recv(10.0)
        assert g.counters["reconnect_failures"] == len(tries) + 1
    finally:
        fb.shutdown()


def test_send_errors_classified():
    fb = B.FaultyBus("send-test")
    from fluxtrack.dbc.frame_io import frame_io

    c: dict = {}
    g = BusGuard(fb, lambda b: frame_io(b, set(), c), counters=c)
    try:
        fb.enobufs_every = 1
        g.send(0x140, bytes(8), False)  # ENOBUFS: counted, dropped, no exception
        assert c["send_errors_enobufs"] == 1 and g.state == "up"
        fb.enobufs_every = 0
        fb.down = True
        g.send(0x140, bytes(8), False)  # ENETDOWN: the bus is down, frame dropped
        assert g.state == "bus_down" and c["send_dropped_down"] == 1
    finally:
        fb.shutdown()
    assert error_code(can.CanOperationError("x", errno.ENOBUFS)) == errno.ENOBUFS


def test_other_send_errors_reach_the_service():
    class Odd(B.FaultyBus):
        def send(self, msg, timeout=None):
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")

    fb = Odd("odd-test")
    from fluxtrack.dbc.frame_io import frame_io

    g = BusGuard(fb, lambda b: frame_io(b, set(), {}), counters={})
    try:
        with pytest.raises(can.CanOperationError):
            g.send(0x140, bytes(8), True)
        assert g.state == "up"
    finally:
        fb.shutdown()


def test_remote_frames_under_a_sample_id_are_counted_never_decoded():
    """On buses without kernel filters (virtual, udp_multicast) an RTR frame with DRIVE_SAMPLE's
    id reaches the service: it carries no data, so it is counted and dropped, never a sample and
    never an E2E error."""
    from fluxtrack.tools.faults.harness import wait_for

    h, bus = B._harness()
    try:
        frames = B._frames(60)
        fid = frames[0][1]
        n_rtr = 0
        for i, (k, f, data) in enumerate(frames):
            h.send(f, data)
            if i % 3 == 0:
                h.ecu.send(can.Message(arbitration_id=fid, is_remote_frame=True, dlc=8, is_extended_id=False))
                n_rtr += 1
        assert wait_for(lambda: h.svc.service_counters["remote_frames"] >= n_rtr, 5.0)
        sc, sup = h.svc.service_counters, h.drive.sup
        assert sc["remote_frames"] == n_rtr
        assert sup.decoded == len(frames) and sum(sup.rejected.values()) == 0 and sup.e2e_errors == 0
    finally:
        h.close()
