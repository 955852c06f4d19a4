"""Benchmark: the CPU of `fluxtrack foxglove` serving 16 drives at the default 100 Hz estimate rate.

A real ZenohPublisher (loopback, scouting off) is fed 16 drives in real time: one estimate per
drive every 10 ms (the default `max_rate_hz` = 100 in sample time), params and status at 10 Hz,
batched by its worker as in the service. The bridge runs as its own process (`fluxtrack
foxglove --port 0`) with a Foxglove WebSocket client subscribed to all 48 channels. After a
warm-up (every drive seen by the client), the bridge's CPU time (utime + stime from /proc) over
a window divided by the wall time, in `windows` back-to-back windows: their median is
`foxglove_bridge_cpu_16_drives_pct` (100 = one core), each is in `foxglove_bridge_cpu_windows_pct`;
`foxglove_bridge_delivered` = estimate messages the client received whose sample time (their log
time) lies in the windows / estimates published in them (exactly 1.0: it keeps up). Counting
by sample time, not by arrival, keeps messages in flight at either edge of the window out of it.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import replace
from typing import Any

from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference

N_DRIVES = 16
RATE_HZ = 100.0


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_foxglove(seconds: float = 10.0, windows: int = 3, warmup_timeout: float = 60.0) -> dict[str, Any]:
    from fluxtrack.runtime.publish.base import StatusSnapshot
    from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
    from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict
    from fluxtrack.tools.fleet import free_port
    from fluxtrack.tools.foxglove_client import FoxgloveClient

    port = free_port()
    pub = ZenohPublisher(zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{port}"]}), drives=range(N_DRIVES))
    base = Estimate(t=0.0, seq=0, w_M=100.0, w_m=200.0, theta_e=0.5, psi_r_ab=(0.9, 0.1), tau_L=5.0, R_s=1.5,
                    L_s=0.1, J=0.15, lam=1.0, nis=2.0, state=EstimatorState.VALID, speed_ref=SpeedReference.NONE)
    stop = threading.Event()
    sent = [0]

    def feed() -> None:
        k = 0
        t0 = time.monotonic()
        while not stop.is_set():
            for d in range(N_DRIVES):
                pub.publish_estimate(d, replace(base, t=k / RATE_HZ, seq=k, w_M=100.0 + d))
            sent[0] += N_DRIVES
            if k % 10 == 0:
                for d in range(N_DRIVES):
                    pub.publish_params(d, replace(base, t=k / RATE_HZ, seq=k))
                    pub.publish_status(StatusSnapshot(d, time.time(), "valid", "stf", "none", {"frames_in": k}))
            k += 1
            left = t0 + k / RATE_HZ - time.monotonic()
            if left > 0:
                stop.wait(left)  # real-time pacing of the feed (a bench, not a test)

    proc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "foxglove", "--connect", f"tcp/127.0.0.1:{port}",
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    feeder = threading.Thread(target=feed, daemon=True)
    client = None
    try:
        first = proc.stdout.readline()
        if not first.startswith("foxglove: ws://"):
            raise RuntimeError(f"the bridge did not start: {first}{proc.stderr.read()}")
        client = FoxgloveClient(f"ws://127.0.0.1:{int(first.split(':')[3].split()[0])}")
        per_step: Counter[int] = Counter()   # estimate messages received per sample step k (t = k / RATE_HZ)
        drives_seen: set[int] = set()

        def on_message(topic: str, log_time: int, payload: bytes) -> None:
            if topic.endswith("/estimate"):
                per_step[round(log_time * RATE_HZ / 1e9)] += 1
                drives_seen.add(int(topic.split("/")[2]))

        client.on_message = on_message
        feeder.start()
        deadline = time.monotonic() + warmup_timeout
        while len(drives_seen) < N_DRIVES and time.monotonic() < deadline:
            client.pump(0.05)
            client.subscribe(list(client.channels))
        if len(drives_seen) < N_DRIVES:
            raise RuntimeError(f"the client saw {len(drives_seen)} of {N_DRIVES} drives")
        # sent counts whole steps (16 estimates each): steps [sent0/16, sent1/16) are the window's
        wall0, sent0 = time.monotonic(), sent[0]
        cpu_pct = []   # one figure per window: the median is quoted (a shared machine is noisy)
        for _ in range(windows):
            cpu_a, wall_a = _cpu_s(proc.pid), time.monotonic()
            end = wall_a + seconds
            while time.monotonic() < end:
                client.pump(0.05)
            cpu_pct.append(100.0 * (_cpu_s(proc.pid) - cpu_a) / (time.monotonic() - wall_a))
        wall1, sent1 = time.monotonic(), sent[0]
        stop.set()
        feeder.join(2)
        pub.flush()
        # the window's estimates still in flight: read (bounded) until the client has them
        steps = range(sent0 // N_DRIVES, sent1 // N_DRIVES)
        expected = N_DRIVES * len(steps)

        def received_in_window() -> int:
            return sum(per_step[k] for k in steps)

        drain = time.monotonic() + 5.0
        while received_in_window() < expected and time.monotonic() < drain:
            client.pump(0.05)
        received = received_in_window()
        return {"foxglove_bridge_cpu_16_drives_pct": statistics.median(cpu_pct),
                "foxglove_bridge_cpu_windows_pct": [round(c, 2) for c in cpu_pct],
                "foxglove_bridge_delivered": received / max(1, expected),
                "foxglove_bridge_messages_per_s": received / (wall1 - wall0),
                "foxglove_bench_loadavg": os.getloadavg()[0]}
    finally:
        stop.set()
        if client is not None:
            client.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        pub.close()
