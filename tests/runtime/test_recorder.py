"""The service as a real process over udp_multicast in a private network namespace: a SIGTERM
mid-run exits 0 and the CAN recording holds every frame the service had received."""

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
        n = 400
        frames = kit.sample_frames(im_trajectory, stop=n)
        replies = 0
        for k, (fid, data) in enumerate(frames):
            ecu.send(kit.msg(fid, data))
            # real-time-ish pacing; count the service's replies as they come
            deadline = time.monotonic() + 0.002
            while time.monotonic() < deadline:
                m = ecu.recv(0.0005)
                if m is not None and m.arbitration_id == 0x140:
                    replies += 1
        deadline = time.monotonic() + 5.0
        while replies < n - 150 and time.monotonic() < deadline:
            m = ecu.recv(0.05)
            if m is not None and m.arbitration_id == 0x140:
                replies += 1
        assert replies > 0, "no EST_STATE from the service"
        proc.send_signal(signal.SIGTERM)  # mid-run: the service is still waiting for frames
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
    assert counted["frames_in"] == len(samples) == n
    assert counted["samples"] == n and counted["samples_lost"] == 0
    assert s["recorded"] == len(recorded)
    assert [bytes(m.data) for m in samples] == [data for _, data in frames]  # every one, in order
    assert s["record_dropped"] == 0
    assert "event=stopped" in err
