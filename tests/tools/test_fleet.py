"""The fleet over a zenoh router, end to end with real processes: one router (a Python session in
router mode on loopback), three `fluxtrack serve` in client mode with two drives each, each with
its sim ECUs on its own netns udp_multicast bus; `fluxtrack monitor` and `fluxtrack foxglove`
(through a real Foxglove WebSocket client) connected to the router see all six drives; service 0
stops mid-run: its drives' liveliness goes, the others keep flowing; every estimate published is
received (100 % on loopback), counted per drive by seq."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from fluxtrack.tools.netns import netns_unavailable

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.netns


class WsCounter(threading.Thread):
    """A Foxglove client pumping in its own thread: every estimate message counted per drive."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        from fluxtrack.tools.foxglove_client import FoxgloveClient

        self.client = FoxgloveClient(url)
        self.seqs: dict[int, set[int]] = {}
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.client.on_message = self._on
        self.down: set[int] = set()

    def _on(self, topic: str, log_time: int, payload: bytes) -> None:
        m = json.loads(payload)
        with self.lock:
            if topic.endswith("/estimate"):
                self.seqs.setdefault(m["drive"], set()).add(m["seq"])
            elif m.get("state") == "down":
                self.down.add(m["drive"])

    def run(self) -> None:
        c = self.client
        while not self.stop.is_set():
            c.pump(0.05)
            c.subscribe([t for t in c.channels if t.endswith("/estimate") or t.endswith("/status")])

    def counts(self) -> dict[int, int]:
        with self.lock:
            return {d: len(s) for d, s in self.seqs.items()}

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.client.close()


def test_fleet_of_three_services_over_a_router(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(why)
    from fluxtrack.tools.fleet import Fleet, Viewer, router_latency, run_fleet, table

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    fleet = Fleet(3, 2, tmp_path)
    viewer = ws = monitor = bridge = None
    try:
        fleet.start()
        viewer = Viewer(fleet.endpoint)
        monitor = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "monitor", "--connect", fleet.endpoint,
                                    "--json", "--interval", "0.2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, cwd=REPO, env=env)
        mon_lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [mon_lines.put(x) for x in monitor.stdout], daemon=True).start()
        bridge = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "foxglove", "--connect", fleet.endpoint,
                                   "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  cwd=REPO, env=env)
        first = bridge.stdout.readline()
        assert first.startswith("foxglove: ws://127.0.0.1:"), first + bridge.stderr.read()
        ws = WsCounter(f"ws://127.0.0.1:{int(first.split(':')[3].split()[0])}")
        ws.start()
        # both viewers up and seeing all six drives before the ECUs start
        snap = None
        while snap is None or sorted(snap["alive"]) != list(range(6)):
            snap = json.loads(mon_lines.get(timeout=60))
        assert ws.client and viewer.wait(lambda: all(viewer.alive.get(d) for d in range(6)), 60)
        assert fleet_wait(lambda: sum(t.endswith("/estimate") for t in ws.client.channels) == 6, 60)
        # the client's subscriptions in force (the bridge says so) before any estimate is logged
        br_lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [br_lines.put(x) for x in bridge.stdout], daemon=True).start()
        want = {f"/fluxtrack/{d}/{k}" for d in range(6) for k in ("estimate", "status")}
        while want:
            line = br_lines.get(timeout=60)
            if " subscribed to " in line:
                want.discard(line.split(" subscribed to ", 1)[1].strip())

        res = run_fleet(fleet, viewer, stop_after=100, keep_flowing=50)
        print(table(res))
        for d, r in res["drives"].items():
            assert r["sent"] >= 100, (d, r)                # at least the 100 waited for before the stop
            assert r["received"] == r["sent"] and r["duplicates"] == 0, (d, r)   # 100 % delivery, none twice
        assert res["liveliness_drop_s"] is not None and res["others_kept_flowing"] is True
        assert "the other drives kept flowing: yes (drives " in table(res)
        sent = {d: r["sent"] for d, r in res["drives"].items()}
        # the Foxglove bridge and the monitor received every one as well
        assert fleet_wait(lambda: ws.counts() == sent, 20), (ws.counts(), sent)
        assert fleet_wait(lambda: ws.down >= {0, 1}, 20)
        mon = None  # the monitor's live JSON lines: every estimate counted, and all six gone by now
        while mon is None or mon["alive"] != [] or any(
                mon["drives"].get(str(d), {}).get("received", {}).get("estimate_samples") != n for d, n in sent.items()):
            mon = json.loads(mon_lines.get(timeout=20))
        assert sorted(mon["drives"]) == [str(d) for d in range(6)]
        lat = router_latency(fleet.endpoint, n=200)
        print(f"router latency: {lat}")
        assert lat["rtt_router_us"] > 0 and lat["rtt_direct_us"] > 0
    finally:
        if ws is not None:
            ws.close()
        for p in (monitor, bridge):
            if p is not None:
                p.terminate()
                p.wait(10)
        if viewer is not None:
            viewer.close()
        fleet.close()


def fleet_wait(cond, timeout: float) -> bool:
    import time

    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)  # polling another thread's counters (bounded)
    return True


def test_fleet_table_of_one_service_says_the_flow_check_had_nothing_to_check():
    """`demo --fleet 1` stops the only service: no other drive exists, so "kept flowing" is
    reported as not checked, neither "yes" nor a false "NO"."""
    from fluxtrack.tools.fleet import table

    res = {"drives": {0: {"service": 0, "sent": 120, "received": 120, "delivery_pct": 100.0, "duplicates": 0}},
           "liveliness_drop_s": 0.31, "others_kept_flowing": None, "flowing_checked": []}
    text = table(res)
    assert "kept flowing: not checked" in text and "NO" not in text and "yes" not in text
    res.update(others_kept_flowing=False, flowing_checked=[2, 3])
    assert "the other drives kept flowing: NO (drives 2, 3:" in table(res)


def test_a_service_that_died_is_named_not_counted_as_sent_minus_one(tmp_path):
    """A service that exits without its summary (here: killed) makes the fleet run fail with the
    service, its status and its log named, not a table row with "sent -1"."""
    why = netns_unavailable()
    if why:
        pytest.skip(why)
    import signal

    from fluxtrack.core.errors import ConfigError
    from fluxtrack.tools.fleet import Fleet

    fleet = Fleet(1, 1, tmp_path)
    try:
        fleet.start()
        p = fleet.services[0].proc
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        with pytest.raises(ConfigError, match=r"^service 0 wrote no summary: it exited with status -9 \(log .*serve0\.log"):
            fleet.stop_service(0)
    finally:
        fleet.close()
