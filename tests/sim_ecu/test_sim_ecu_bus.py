"""The sim ECU on a python-can `virtual` bus, in one process: the frames it sends (decoded by the
real codec, E2E checked) carry the plant's trajectory within CAN quantisation, in the DBC's
order; sensorless feedback takes EST_STATE and rejects corrupted ones; bad input fails first."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
from pathlib import Path

import can
import numpy as np
import pytest

from fluxtrack.dbc.codec import Codec
from fluxtrack.core.errors import ConfigError
from fluxtrack.sim_ecu.drive import run as run_sensored
from fluxtrack.sim_ecu.ecu import EcuConfig, SimEcu
from fluxtrack.sim_ecu.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SQRT3 = math.sqrt(3.0)


def _bus(name: str, fd: bool = False) -> can.BusABC:
    return can.Bus(interface="virtual", channel=name, receive_own_messages=False, fd=fd)


def _collect(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize("fd,batch", [(False, 1), (True, 5)])
def test_frames_carry_the_trajectory(request, fd, batch):
    sc = load_scenario("pmsm-load-step").shortened(0.05)
    ref = run_sensored(sc)  # the same plant, sensored, no bus
    ch = f"ecu-{request.node.name}"
    tx, listener = _bus(ch, fd), _bus(ch, fd)
    try:
        summ = SimEcu(sc, tx, EcuConfig(fd=fd, batch=batch)).run()
        msgs = _collect(listener)
    finally:
        tx.shutdown()
        listener.shutdown()
    c = Codec.load(0)
    rx = c.receiver()
    n = sc.n_samples
    assert summ.samples == n
    assert summ.frames == len(msgs)
    rows, enc, truth, status = [], [], [], []
    for m in msgs:
        r = rx.decode(m.arbitration_id, m.data, m.is_fd)
        assert r.ok, r.detail
        if r.name == "DRIVE_SAMPLE":
            rows.append(r.values)
        elif r.name == "DRIVE_SAMPLE_FD":
            assert r.values[1] == len(rows)  # SEQ = index of the first row
            rows.extend(r.rows)
        elif r.name == "DRIVE_ENCODER":
            enc.append(r.values)
        elif r.name == "SIM_TRUTH":
            truth.append(r.values)
        elif r.name == "DRIVE_STATUS":
            status.append(r.values)
    assert rx.stats().e2e_errors == 0 and rx.stats().lost == 0
    assert len(rows) == n
    rows = np.array(rows)
    i_al, i_be = ref.i_s_ab[:, 0], ref.i_s_ab[:, 1]
    i_b = 0.5 * (SQRT3 * i_be - i_al)
    lsb_i, lsb_u = (0.005, 0.02) if fd else (0.025, 0.125)
    assert np.max(np.abs(rows[:, 0] - i_al)) <= lsb_i / 2 + 1e-9
    assert np.max(np.abs(rows[:, 1] - i_b)) <= lsb_i / 2 + 1e-9
    assert np.max(np.abs(rows[:, 2:4] - ref.u_s_ab)) <= lsb_u / 2 + 1e-9
    # encoder + truth once per frame (FD: for the frame's newest sample)
    last = np.arange(batch - 1, n, batch) if batch > 1 else np.arange(n)
    if batch > 1 and last[-1] != n - 1:
        last = np.append(last, n - 1)
    assert len(enc) == len(truth) == len(last)
    assert np.max(np.abs(np.array(enc)[:, 0] - ref.w_M_enc[last])) <= 0.0001 / 2 + 1e-9
    tr = np.array(truth)
    assert np.max(np.abs(tr[:, 3] - ref.tau_L[last])) <= 0.02 / 2 + 1e-9
    assert np.max(np.abs(tr[:, 2] - ref.theta_e[last])) <= 0.0008 / 2 + 1e-9
    # DRIVE_STATUS before sample 0 and every 100 ms of sample time: U_DC, T_S, MACHINE pmsm, MODE sensored
    assert len(status) == math.ceil(n / round(0.1 / sc.T_s))
    u_dc, T_s, machine, mode, fault = status[0]
    assert abs(u_dc - sc.U_DC) <= 0.01 and abs(T_s - sc.T_s) < 1e-7 and machine == 1 and mode == 2 and fault == 0


def test_frame_order_encoder_truth_then_sample(request):
    sc = load_scenario("im-load-step").shortened(0.002)
    ch = f"ecu-{request.node.name}"
    tx, listener = _bus(ch), _bus(ch)
    try:
        SimEcu(sc, tx, EcuConfig()).run()
        names = [Codec.load(0).message_name(m.arbitration_id) for m in _collect(listener)]
    finally:
        tx.shutdown()
        listener.shutdown()
    assert names[0] == "DRIVE_STATUS"
    assert names[1:] == ["DRIVE_ENCODER", "SIM_TRUTH", "DRIVE_SAMPLE"] * sc.n_samples


class _Estimator(threading.Thread):
    """A stand-in service: answers each DRIVE_SAMPLE with an EST_STATE whose values are given by
    `answer(k)` (None: suppressed, not sent) and then, like `serve`, an EST_LOAD (STATE, TAU_L,
    TAU_M) = `load(k)` (None: no EST_LOAD), both naming the sample by its COUNTER
    (SAMPLE_COUNTER); `corrupt(k)` flips an EST_STATE payload bit (the CRC must catch it).
    Like `serve`, it first sends an EST_STATUS (STATE `status_state`): the lockstep ECU sends
    nothing before it."""

    def __init__(self, bus, answer, corrupt=lambda k: False, load=lambda k: (2, 0.0, 0.0), status_state=2):
        super().__init__(daemon=True)
        self.bus, self.answer, self.corrupt, self.load = bus, answer, corrupt, load
        c = Codec.load(0)
        self.enc = c.encoder("EST_STATE")
        self.enc_load = c.encoder("EST_LOAD")
        self.enc_status = c.encoder("EST_STATUS")
        self.status_state = status_state
        self.id_sample = c.frame_id("DRIVE_SAMPLE")
        self.stop = threading.Event()
        self.k = 0

    def run(self):
        self.bus.send(can.Message(arbitration_id=self.enc_status.frame_id, is_extended_id=False,
                                  data=self.enc_status.encode(self.status_state, 1, 0, 0, 0, 0, 0)))
        while not self.stop.is_set():
            m = self.bus.recv(0.05)
            if m is None or m.arbitration_id != self.id_sample:
                continue
            a = self.answer(self.k)
            c = m.data[1] & 15  # the answered sample's COUNTER
            if a is not None:
                data = bytearray(self.enc.encode(*a, c))
                if self.corrupt(self.k):
                    data[5] ^= 0x10
                self.bus.send(can.Message(arbitration_id=self.enc.frame_id, data=data, is_extended_id=False))
            ld = self.load(self.k)
            if ld is not None:
                state, tau_L, tau_M = ld
                self.bus.send(can.Message(arbitration_id=self.enc_load.frame_id, is_extended_id=False,
                                          data=self.enc_load.encode_dict({"STATE": state, "TAU_L": tau_L,
                                                                          "TAU_M": tau_M, "SAMPLE_COUNTER": c})))
            self.k += 1


def _lockstep_run(request, sc, answer, est_kw: dict, **ecu_kw):
    """A lockstep sensorless SimEcu run on a virtual bus against an `_Estimator(answer, **est_kw)`
    thread, both stopped (bounded) after; (ecu, summary)."""
    ch = f"ecu-{request.node.name}"
    ecu_bus, svc_bus = _bus(ch), _bus(ch)
    est = _Estimator(svc_bus, answer, **est_kw)
    est.start()
    try:
        ecu = SimEcu(sc, ecu_bus, EcuConfig(clock="lockstep", feedback="sensorless", record=True,
                                            lockstep_timeout_s=5.0, **ecu_kw))
        return ecu, ecu.run()
    finally:
        est.stop.set()
        est.join(2)
        ecu_bus.shutdown()
        svc_bus.shutdown()


def test_lockstep_sensorless_uses_est_state_and_rejects_bad_crc(request):
    """Feed the true speed/angle back as EST_STATE (quantised) with every 10th frame corrupted:
    the ECU must count 1 in 10 rejected, never use those, and hold the previous estimate; the
    EST_LOAD after it still answers the sample (no lockstep timeout)."""
    sc = load_scenario("pmsm-load-step").shortened(0.03)
    ref = run_sensored(sc)
    ecu, summ = _lockstep_run(request, sc, lambda k: (ref.w_M[k], ref.theta_e[k], 0.1),
                              dict(corrupt=lambda k: k % 10 == 9))
    n = sc.n_samples
    assert summ.samples == n
    assert summ.est_rejected == n // 10 and summ.rejected_by_kind == {"BAD_CRC": n // 10}
    assert summ.lockstep_timeouts == 0 and summ.load_received == n  # EST_LOAD is the answer
    rec = ecu.record
    good = np.array([k % 10 != 9 for k in range(n)])
    assert np.all(np.isnan(rec.est[~good, 0]))
    assert np.max(np.abs(rec.est[good, 0] - ref.w_M[good])) <= 0.001 + 1e-9
    # feedback after a rejected frame = the previous (k-1) estimate, its angle advanced by the
    # electrical speed over the one period it is old (delay compensation); else delay 0
    k_bad = np.flatnonzero(~good)
    assert np.allclose(rec.fb[k_bad, 0], rec.est[k_bad - 1, 0])
    n_p, T_s = sc.params.n_p, sc.T_s
    want = np.remainder(rec.est[k_bad - 1, 1] + n_p * rec.est[k_bad - 1, 0] * T_s + np.pi, 2 * np.pi) - np.pi
    assert np.max(np.abs(np.remainder(rec.fb[k_bad, 1] - want + np.pi, 2 * np.pi) - np.pi)) < 1e-9
    assert np.max(np.abs(n_p * rec.est[k_bad - 1, 0] * T_s)) > 2e-3  # the advance is really there (at speed)
    assert np.array_equal(rec.fb[good, 1], rec.est[good, 1]) and summ.delay_compensated == len(k_bad)


def test_lockstep_est_load_answers_suppressed_samples_and_gates_the_feed_forward(request):
    """A service in INIT / after a reset publishes no EST_STATE, but answers every sample with an
    EST_LOAD: the ECU must not wait (no timeouts, quick), hold the last estimate, and take TAU_L as
    feed-forward only from EST_LOAD frames whose STATE is converging or valid."""
    sc = load_scenario("pmsm-load-step").shortened(0.02)
    ref = run_sensored(sc)
    n = sc.n_samples
    suppressed = lambda k: k < 20 or 80 <= k < 120  # noqa: E731  (INIT, then a reset)
    ecu, summ = _lockstep_run(
        request, sc, lambda k: None if suppressed(k) else (ref.w_M[k], ref.theta_e[k], 0.1),
        dict(load=lambda k: (0 if k < 20 else 3, 99.0, 1.0) if suppressed(k) else (2, 0.001 * k, 1.0)),
        compensation=True, ready_timeout_s=5.0)
    assert summ.samples == n and summ.lockstep_timeouts == 0 and not summ.no_service
    assert summ.load_received == n  # and no wait ran into lockstep_timeout_s (counted above), on any load
    rec = ecu.record
    sup = np.array([suppressed(k) for k in range(n)])
    assert np.all(np.isnan(rec.est[sup, 0])) and np.all(np.isfinite(rec.est[~sup, 0]))
    # feedback during the reset = the last estimate before it (sample 79), feed-forward held too
    assert np.all(rec.fb[80:120, 0] == rec.est[79, 0])
    assert np.allclose(rec.fb[80:120, 2], 0.079, atol=2e-4)  # TAU_L LSB 0.4 mNm
    assert np.all(rec.fb[:20, 2] == 0.0)  # the INIT frames' 99 N m never used
    assert np.allclose(rec.fb[20:80, 2], 0.001 * np.arange(20, 80), atol=2e-4)
    # each EST_LOAD recorded for the sample it names
    assert np.allclose(rec.load[20:80, 1], 0.001 * np.arange(20, 80), atol=2e-4)


def test_sensorless_start_up_feedback_before_any_estimate(request):
    """A service in INIT the whole time (EST_STATUS, then an EST_LOAD per sample, no EST_STATE):
    every sample is answered, and the drive holds its start-up assumption."""
    sc = load_scenario("im-load-step").shortened(0.005)
    ecu, summ = _lockstep_run(request, sc, lambda k: None, dict(load=lambda k: (0, 0.0, 0.0), status_state=0),
                              ready_timeout_s=5.0)
    assert summ.samples == sc.n_samples and summ.lockstep_timeouts == 0 and summ.est_received == 0
    assert summ.load_received == sc.n_samples and summ.service_state == 0
    # at rest, flux on alpha at psi_ref
    assert np.all(ecu.record.fb[:, 0] == sc.initial.w_M) and np.all(ecu.record.fb[:, 1] == 0.0)
    assert np.all(ecu.record.fb[:, 3] == ecu.sim.gains.psi_ref)


def test_lockstep_sends_nothing_without_a_service(request):
    """No EST_STATUS within ready_timeout_s: the run ends before sample 0, nothing was sent."""
    sc = load_scenario("im-load-step").shortened(0.005)
    ch = f"ecu-{request.node.name}"
    bus, listener = _bus(ch), _bus(ch)
    try:
        summ = SimEcu(sc, bus, EcuConfig(clock="lockstep", feedback="sensorless", ready_timeout_s=0.05)).run()
        seen = _collect(listener)
    finally:
        bus.shutdown()
        listener.shutdown()
    assert summ.no_service and summ.samples == 0 and summ.frames == 0 and seen == []
    assert "no service" in summ.line("lockstep")


def test_lockstep_start_order_does_not_matter(request):
    """The ECU first, the service later: the ECU waits for the service's EST_STATUS (by
    protocol, no timing), then every sample is answered, the first like the others."""
    sc = load_scenario("pmsm-load-step").shortened(0.01)
    ref = run_sensored(sc)
    ch = f"ecu-{request.node.name}"
    ecu_bus, svc_bus, listener = _bus(ch), _bus(ch), _bus(ch)
    ecu = SimEcu(sc, ecu_bus, EcuConfig(clock="lockstep", feedback="sensorless", record=True,
                                        lockstep_timeout_s=5.0, ready_timeout_s=30.0))
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("summ", ecu.run()), daemon=True)
    est = _Estimator(svc_bus, lambda k: (ref.w_M[k], ref.theta_e[k], 0.1))
    try:
        t.start()
        assert ecu.awaiting_service.wait(30.0)  # the ECU is up and waiting
        assert _collect(listener) == []          # ... and has sent nothing yet
        est.start()                              # now the service comes
        t.join(30.0)
        assert not t.is_alive()
    finally:
        est.stop.set()
        est.join(2)
        for b in (ecu_bus, svc_bus, listener):
            b.shutdown()
    summ = out["summ"]
    n = sc.n_samples
    assert summ.samples == n and summ.lockstep_timeouts == 0 and not summ.no_service
    assert summ.load_received == n and summ.est_received == n and summ.service_wait_s > 0
    np.testing.assert_allclose(ecu.record.est[:, 0], ref.w_M[:n], atol=0.001)  # sample 0 answered too


def test_settings_are_validated():
    for bad in (dict(clock="slow"), dict(feedback="encoder"), dict(batch=3), dict(fd=True, batch=8),
                dict(fd=True, batch=2, clock="lockstep"), dict(lockstep_timeout_s=0.0), dict(drive_id=16)):
        with pytest.raises(ConfigError):
            EcuConfig(**bad).validate()


def _cli(*args, env=None, timeout=60):
    return subprocess.run([sys.executable, "-m", "fluxtrack.cli", "sim-ecu", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "no-such-scenario"], "unknown scenario"),
    (["--duration", "-1"], "--duration"),
    (["--batch", "3"], "batch > 1 needs a CAN FD bus"),
    (["-i", "socketcan", "-c", "nosuchcan7"], "cannot open CAN bus"),
    (["--truth-out", "/nonexistent-dir/t.csv"], "does not exist"),
])
def test_cli_bad_input_one_line_error(args, needle):
    r = _cli(*args, "--clock", "fast")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fluxtrack sim-ecu: error:") and needle in lines[0], r.stderr
    assert "samples" not in r.stdout  # no run summary: nothing ran


def test_cli_bad_scenario_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[scenario]\nmachine = 'im-paper'\nduration = 0.1\nU_DC = 560.0\nbogus = 1\n")
    r = _cli("--scenario", str(p), "--clock", "fast")
    assert r.returncode == 2 and "bogus" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    p.write_text("[scenario\n")
    r = _cli("--scenario", str(p), "--clock", "fast")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_cli_default_in_process_bus_prints_and_writes_truth(tmp_path):
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)  # no python-can config file
    out = tmp_path / "truth.csv"
    r = _cli("--clock", "fast", "--duration", "0.05", "--truth-out", str(out), env=env)
    assert r.returncode == 0, r.stderr
    assert "virtual" in r.stderr
    assert "DRIVE_SAMPLE" in r.stdout and "sim-ecu: samples 500, frames 1501" in r.stdout
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    ref = run_sensored(load_scenario("im-load-step").shortened(0.05))
    assert data.shape[0] == 500
    assert np.allclose(data[:, 8], ref.w_M)  # the CSV's w_M column is the plant's


@pytest.mark.parametrize("bad", [["--scenario", "no-such-scenario"], ["--truth-out", "/nonexistent-dir/t.csv"],
                                 ["--batch", "9", "--fd"], ["--T-s", "0.01"]])
def test_cli_bad_input_sends_nothing(request, bad):
    """In process, on a virtual bus with a listener: the error comes before the first frame."""
    import argparse

    from fluxtrack.sim_ecu import cli

    ch = f"ecu-{request.node.name}"
    listener = _bus(ch, fd=True)
    try:
        p = argparse.ArgumentParser()
        cli.add_arguments(p)
        args = p.parse_args(["-i", "virtual", "-c", ch, "--clock", "fast", *bad])
        with pytest.raises(ConfigError) as ei:
            cli.run(args)
        assert "\n" not in str(ei.value)
        assert listener.recv(0.05) is None
    finally:
        listener.shutdown()


def test_realtime_ecu_behind_its_schedule_still_hears_the_service(request):
    """A realtime ECU that cannot keep its schedule (here T_s = 2 us: every sample is late) still
    reads the replies between its samples and feeds them back (before, a late ECU never received:
    its loop ran on no estimate at all). Not all of them: the stand-in shares the GIL with the
    ECU and lags by a switch interval's worth of samples, more than the 4-bit SAMPLE_COUNTER
    tells apart, so the wait for the last answer can take an older reply for it and end with a
    few dozen still in flight (measured: 955 and 999 of 1000 on the loaded CI machine)."""
    from dataclasses import replace

    sc = replace(load_scenario("pmsm-load-step"), T_s=2e-6).shortened(0.002)
    ref = run_sensored(sc)
    n = sc.n_samples
    ch = f"ecu-{request.node.name}"
    ecu_bus, svc_bus = _bus(ch), _bus(ch)
    est = _Estimator(svc_bus, lambda k: (ref.w_M[min(k, n - 1)], ref.theta_e[min(k, n - 1)], 0.1))
    est.start()
    try:
        ecu = SimEcu(sc, ecu_bus, EcuConfig(clock="realtime", feedback="sensorless", record=True))
        summ = ecu.run()
    finally:
        est.stop.set()
        est.join(2)
        ecu_bus.shutdown()
        svc_bus.shutdown()
    assert summ.samples == n and summ.deadline_misses >= n // 2  # behind its schedule, as meant
    # most answers the stand-in service sent were read during the run, and fed back
    assert n // 2 <= summ.est_received <= est.k and summ.est_rejected == 0
    assert summ.est_used >= n // 2  # the feedback of most samples came from a received estimate
