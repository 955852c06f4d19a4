"""The service as a real process over udp_multicast in a private network namespace: a SIGTERM
mid-run (samples still unanswered, by the EST_LOAD count) exits 0 and the CAN recording holds
every frame the service had received."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import can
import pytest

from fluxtrack.runtime.config import DEFAULT_CONFIG


@pytest.mark.netns
@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_sigterm_mid_run_loses_nothing_recorded(netns_bus, kit, im_trajectory, tmp_path, suffix):
    rec, summary, ready = tmp_path / f"rx{suffix}", tmp_path / "summary.json", tmp_path / "ready"
    proc = netns_bus.popen(
        [sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(DEFAULT_CONFIG),
         "-i", "udp_multicast", "-c", kit.UDP_CHANNEL, "--no-zenoh", "--record", str(rec),
         "--summary", str(summary), "--ready-file", str(ready)],
        cwd=kit.ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ecu = None
    try:
        assert kit.wait_for(lambda: ready.exists() or proc.poll() is not None, 60.0), "serve did not start"
        assert proc.poll() is None, proc.communicate()[1]
        ecu = netns_bus.bus()
        n, window, term_after = 400, 40, 300
        frames = kit.sample_frames(im_trajectory, stop=n)
        acks = 0  # EST_LOAD (0x160): one per processed sample, the service's per-sample answer

        def take(timeout: float) -> None:
            nonlocal acks
            m = ecu.recv(timeout)
            if m is not None and m.arbitration_id == 0x160:
                acks += 1

        sent = 0
        for fid, data in frames[:term_after]:
            # keep `window` samples in flight: the service is busy, never idle, when we stop it
            deadline = time.monotonic() + 30.0
            while sent - acks >= window and time.monotonic() < deadline:
                take(0.05)
            assert sent - acks < window, f"the service stopped answering ({acks} of {sent})"
            ecu.send(kit.msg(fid, data))
            sent += 1
        unanswered = sent - acks
        assert unanswered > 0  # mid-run by protocol: samples sent and not yet answered
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if ecu is not None:
            ecu.shutdown()
    s = json.loads(summary.read_text())
    counted = s["drives"]["0"]["counters"]
    recorded = [m for m in can.LogReader(str(rec))]
    samples = [m for m in recorded if m.arbitration_id == 0x100]
    # every sample the service received is recorded, in order, bit for bit; it received at least
    # what it had answered, and at most what was sent
    assert acks <= counted["frames_in"] == len(samples) == counted["samples"] <= sent
    assert counted["samples_lost"] == 0
    assert [bytes(m.data) for m in samples] == [d for _, d in frames[:len(samples)]]
    assert s["recorded"] == len(recorded)
    assert s["record_dropped"] == 0
    assert "event=stopped" in err


@pytest.mark.netns
def test_sigterm_repeated_through_the_shutdown_still_writes_the_summary(netns_bus, kit, tmp_path):
    """A supervisor that repeats its SIGTERM while the service shuts down (the fleet demo did:
    the service stopped, then its stop_service signalled again) must not kill it between the loop
    and its summary: SIGTERM every millisecond until it exits, and the summary is there, whole."""
    summary, ready = tmp_path / "summary.json", tmp_path / "ready"
    proc = netns_bus.popen(
        [sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(DEFAULT_CONFIG),
         "-i", "udp_multicast", "-c", kit.UDP_CHANNEL, "--no-zenoh",
         "--summary", str(summary), "--ready-file", str(ready)],
        cwd=kit.ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert kit.wait_for(lambda: ready.exists() or proc.poll() is not None, 60.0), "serve did not start"
        assert proc.poll() is None, proc.communicate()[1]
        signals = 0
        deadline = time.monotonic() + 30.0
        while proc.poll() is None and time.monotonic() < deadline:
            proc.send_signal(signal.SIGTERM)
            signals += 1
            try:
                proc.wait(0.001)
            except subprocess.TimeoutExpired:
                pass
        assert proc.poll() is not None, "serve did not stop within 30 s of SIGTERM"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert signals >= 2  # it was still shutting down when signalled again
    # signals after the summary may end it by SIGTERM's default; the summary is written by then
    assert proc.returncode in (0, -signal.SIGTERM)
    s = json.loads(summary.read_text())
    assert "0" in s["drives"]
