"""`fluxtrack sim-ecu` as a real process on python-can `udp_multicast` inside a private network
namespace; the receiver is this test process, its socket opened in the same namespace."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fluxtrack.dbc.codec import Codec
from fluxtrack.sim_ecu.drive import run as run_sensored
from fluxtrack.sim_ecu.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
CHANNEL = "239.74.163.2"  # = tests/conftest.py UDP_CHANNEL (routed on lo in the namespace)


@pytest.mark.netns
def test_sim_ecu_process_over_udp_multicast(netns_bus, tmp_path):
    T_s, dur = 1e-3, 0.15  # 1 kHz realtime: paced, so no socket buffer can overflow
    rx_bus = netns_bus.bus()
    summary = tmp_path / "ecu.json"
    proc = netns_bus.popen([sys.executable, "-m", "fluxtrack.cli", "sim-ecu", "--scenario", "pmsm-load-step",
                            "-i", "udp_multicast", "-c", CHANNEL, "--clock", "realtime", "--T-s", str(T_s),
                            "--duration", str(dur), "--summary", str(summary)],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    msgs = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            m = rx_bus.recv(0.05)
            if m is not None:
                msgs.append(m)
            elif proc.poll() is not None:
                break
        while (m := rx_bus.recv(0.1)) is not None:
            msgs.append(m)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        rx_bus.shutdown()
    assert proc.returncode == 0, err
    assert "sim-ecu: samples 150" in out
    sc = replace(load_scenario("pmsm-load-step"), T_s=T_s).shortened(dur)
    ref = run_sensored(sc)
    c = Codec.load(0)
    rx = c.receiver()
    rows = []
    for m in msgs:
        r = rx.decode(m.arbitration_id, m.data, m.is_fd)
        assert r.ok, r.detail
        if r.name == "DRIVE_SAMPLE":
            rows.append(r.values)
    assert rx.stats().lost == 0
    assert len(rows) == sc.n_samples == 150
    rows = np.array(rows)
    assert np.max(np.abs(rows[:, 0] - ref.i_s_ab[:, 0])) <= 0.0125 + 1e-9
    i_b = 0.5 * (math.sqrt(3.0) * ref.i_s_ab[:, 1] - ref.i_s_ab[:, 0])
    assert np.max(np.abs(rows[:, 1] - i_b)) <= 0.0125 + 1e-9
    assert np.max(np.abs(rows[:, 2:4] - ref.u_s_ab)) <= 0.0625 + 1e-9
    import json

    s = json.loads(summary.read_text())
    assert s["samples"] == 150 and s["frames"] == len(msgs) and s["T_s"] == T_s
