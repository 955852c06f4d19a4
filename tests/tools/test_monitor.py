"""`fluxtrack monitor` as a real subprocess against a real ZenohPublisher on 127.0.0.1."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import queue
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Iterator

import pytest

from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference
from fluxtrack.runtime.publish.base import StatusSnapshot
from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

REPO = Path(__file__).resolve().parents[2]
T_S = 1.0 / 8000.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def monitor(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "fluxtrack.cli", "monitor", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env)


def w_M_of(drive: int) -> float:
    return 40.0 + 7.0 * drive


@pytest.fixture
def service() -> Iterator[int]:
    """A publisher for drives 0 and 3, fed from a thread like the service loop; yields its port."""
    port = free_port()
    pub = ZenohPublisher(zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{port}"], "batch_interval_s": 0.01}),
                         drives=(0, 3))
    base = Estimate(t=0.0, seq=0, w_M=0.0, w_m=0.0, theta_e=-1.2, psi_r_ab=(0.3, 0.4), tau_L=3.5, R_s=1.54,
                    L_s=0.1004, J=0.15, lam=1.0, nis=1.0, state=EstimatorState.VALID, speed_ref=SpeedReference.NONE)
    stop = threading.Event()

    def feed() -> None:
        k = 0
        while not stop.is_set():
            for _ in range(80):
                for d in (0, 3):
                    pub.publish_estimate(d, replace(base, t=k * T_S, seq=k, w_M=w_M_of(d), w_m=2 * w_M_of(d)))
                k += 1
            for d in (0, 3):
                pub.publish_params(d, replace(base, t=k * T_S, seq=k, R_s=1.5 + d))
                pub.publish_status(StatusSnapshot(d, k * T_S, "valid", "pmsm-ekf" if d else "stf", "none",
                                                  {"frames_in": k}, {"samples": 8000.0}, {"p50": 9.0, "p99": 31.0}))
            stop.wait(0.01)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        yield port
    finally:
        stop.set()
        th.join(timeout=2.0)
        pub.close()


def test_monitor_once_json_shows_what_the_publisher_sent(service):
    r = monitor("--connect", f"tcp/127.0.0.1:{service}", "--once", "--json", "--timeout", "10", "3")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert list(out["drives"]) == ["3"]  # only the drive asked for
    d3 = out["drives"]["3"]
    assert d3["alive"] is True and out["alive"] == [3]
    assert d3["estimate"]["w_M"] == pytest.approx(w_M_of(3)) and d3["estimate"]["w_m"] == pytest.approx(2 * w_M_of(3))
    assert d3["estimate"]["psi_r"] == pytest.approx(0.5) and d3["estimate"]["state"] == "valid"
    assert d3["params"]["R_s"] == pytest.approx(4.5)
    assert d3["status"]["algorithm"] == "pmsm-ekf" and d3["status"]["latency_us"]["p99"] == pytest.approx(31.0)


def test_monitor_duration_table_lists_all_drives_with_rates(service):
    r = monitor("--connect", f"tcp/127.0.0.1:{service}", "--duration", "1.0")
    assert r.returncode == 0, r.stderr
    assert "alive: 0 3" in r.stdout
    estimate_table = r.stdout.split("est/s")[1].split("\n\n")[0]  # rows: drive alive state w_M w_m ... est/s
    rows = {line.split()[0]: line.split() for line in estimate_table.splitlines()[1:]}
    assert set(rows) == {"0", "3"}
    assert float(rows["0"][3]) == pytest.approx(w_M_of(0)) and float(rows["3"][3]) == pytest.approx(w_M_of(3))
    est_per_s = float(rows["0"][9])
    # default max_rate_hz = 100 per drive in sample time; the feed's sample time runs at most at wall speed
    assert 0.0 < est_per_s <= 130.0


def test_monitor_live_json_lines_follow_liveliness():
    port = free_port()
    pub = ZenohPublisher(zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{port}"]}), drives=(5,))
    proc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "monitor", "--connect", f"tcp/127.0.0.1:{port}",
                             "--json", "--interval", "0.05"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()

    def wait_alive(expected: bool, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                snap = json.loads(lines.get(timeout=0.1))
            except queue.Empty:
                continue
            if snap["drives"].get("5", {}).get("alive") is expected:
                return snap
        raise AssertionError(f"monitor never showed drive 5 alive={expected}")

    try:
        assert wait_alive(True)["alive"] == [5]
        pub.close()  # the SIGTERM path of the service: the token is withdrawn
        assert wait_alive(False)["alive"] == []
    finally:
        pub.close()
        proc.terminate()
        proc.wait(timeout=5)


def test_monitor_unreachable_endpoint_is_a_one_line_error():
    r = monitor("--connect", f"tcp/127.0.0.1:{free_port()}", "--once", "--timeout", "1")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fluxtrack monitor: error:") and "tcp/127.0.0.1:" in lines[0]
