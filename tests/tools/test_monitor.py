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
from pathlib import Path

import pytest

from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def monitor(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "fluxtrack.cli", "monitor", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env)


@pytest.fixture
def service(zenoh_feed):
    """The conftest's ZenohFeed: a real publisher for drives 0 and 3 (.port, .w_M_of)."""
    return zenoh_feed


def test_monitor_once_json_shows_what_the_publisher_sent(service):
    r = monitor("--connect", f"tcp/127.0.0.1:{service.port}", "--once", "--json", "--timeout", "10", "3")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert list(out["drives"]) == ["3"]  # only the drive asked for
    d3 = out["drives"]["3"]
    assert d3["alive"] is True and out["alive"] == [3]
    assert d3["estimate"]["w_M"] == pytest.approx(service.w_M_of(3)) and d3["estimate"]["w_m"] == pytest.approx(2 * service.w_M_of(3))
    assert d3["estimate"]["psi_r"] == pytest.approx(0.5) and d3["estimate"]["state"] == "valid"
    assert d3["params"]["R_s"] == pytest.approx(4.5)
    assert d3["status"]["algorithm"] == "pmsm-ekf" and d3["status"]["latency_us"]["p99"] == pytest.approx(31.0)


def test_monitor_duration_table_lists_all_drives_with_rates(service):
    r = monitor("--connect", f"tcp/127.0.0.1:{service.port}", "--duration", "1.0")
    assert r.returncode == 0, r.stderr
    assert "alive: 0 3" in r.stdout
    estimate_table = r.stdout.split("est/s")[1].split("\n\n")[0]  # rows: drive alive state w_M w_m ... est/s
    rows = {line.split()[0]: line.split() for line in estimate_table.splitlines()[1:]}
    assert set(rows) == {"0", "3"}
    assert float(rows["0"][3]) == pytest.approx(service.w_M_of(0)) and float(rows["3"][3]) == pytest.approx(service.w_M_of(3))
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
