"""Benchmark: what `ZenohPublisher.publish_estimate` costs the service loop per sample.

`bench_zenoh(baseline_us=None)` opens a real session on loopback (free port, scouting off) with
a subscriber attached in a second session, drives `publish_estimate` in a tight loop with
8 kS/s sample times, and compares with a no-op publisher. The worker thread runs meanwhile
(serialising and putting), so its GIL share is included in the loop's cost; the tight loop
squeezes many seconds of sample time into a fraction of a second, so the worker's share is
larger than in real time: the figure is pessimistic.

`zenoh_overhead_pct` = extra cost per call / baseline_us; baseline_us is the service's own
per-sample cost (the service bench passes it); without it, the 8 kS/s sample period (125 us).
"""

from __future__ import annotations

import json
import socket
import statistics
import time
from dataclasses import replace
from typing import Any

from fluxtrack.core.signals import Estimate, EstimatorState
from fluxtrack.runtime.publish import zenoh_payloads as payloads
from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot
from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

T_S = 1.0 / 8000.0


class NullPublisher(Publisher):
    def publish_estimate(self, drive_id: int, estimate: Estimate) -> None:
        pass

    def publish_params(self, drive_id: int, estimate: Estimate) -> None:
        pass

    def publish_status(self, status: StatusSnapshot) -> None:
        pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _per_call_us(pub: Publisher, estimates: list[Estimate], repeats: int) -> float:
    call = pub.publish_estimate
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for e in estimates:
            call(0, e)
        runs.append((time.perf_counter_ns() - t0) / len(estimates) / 1000.0)
    return statistics.median(runs)


def bench_zenoh(baseline_us: float | None = None, n: int = 20_000, repeats: int = 7,
                table: dict[str, Any] | None = None) -> dict[str, Any]:
    """Median per-call cost (us) of publish_estimate with zenoh vs a no-op publisher.

    table: extra [zenoh] keys (e.g. {"max_rate_hz": 0} for the every-sample worst case).
    """
    import zenoh

    port = _free_port()
    settings = zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{port}"], **(table or {})})
    base = Estimate(t=0.0, seq=0, w_M=100.0, w_m=200.0, theta_e=0.5, psi_r_ab=(0.9, 0.1), tau_L=5.0, R_s=1.5,
                    L_s=0.1, J=0.15, lam=1.0, nis=2.0, state=EstimatorState.VALID)
    received = [0]
    pub = ZenohPublisher(settings, drives=(0,))
    sub_cfg = zenoh.Config()
    sub_cfg.insert_json5("mode", '"client"')
    sub_cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    sub_cfg.insert_json5("scouting/multicast/enabled", "false")
    sub = zenoh.open(sub_cfg)
    try:
        sub.declare_subscriber("fluxtrack/0/estimate", lambda s: received.__setitem__(0, received[0] + 1))
        deadline = time.monotonic() + 5.0
        while not pub.matched(0) and time.monotonic() < deadline:
            time.sleep(0.005)
        noop = NullPublisher()
        # Fresh estimates for every repeat: sample time keeps increasing, as in the service.
        k0 = 0
        zen_runs, noop_runs = [], []
        for _ in range(repeats):
            ests = [replace(base, t=(k0 + k) * T_S, seq=k0 + k) for k in range(n)]
            k0 += n
            noop_runs.append(_per_call_us(noop, ests, 1))
            zen_runs.append(_per_call_us(pub, ests, 1))
        pub.flush()
        zenoh_us = statistics.median(zen_runs)
        noop_us = statistics.median(noop_runs)
        extra = max(0.0, zenoh_us - noop_us)
        baseline = baseline_us if baseline_us is not None else T_S * 1e6
        counters = pub.counters()
        # The worker's cost per published sample (JSON of a 160-sample batch = 20 ms at 8 kS/s):
        # its CPU share at rate R samples/s is R * serialise_us_per_sample * 1e-6.
        batch = ests[:160]
        t0 = time.perf_counter_ns()
        for _ in range(20):
            payloads.dumps(payloads.estimate_batch(0, batch, 0))
        ser_us = (time.perf_counter_ns() - t0) / (20 * len(batch)) / 1000.0
        return {
            "zenoh_call_us": zenoh_us,
            "noop_call_us": noop_us,
            "zenoh_extra_us": extra,
            "baseline_us": baseline,
            "baseline_source": "service" if baseline_us is not None else "sample period 8 kS/s",
            "zenoh_overhead_pct": 100.0 * extra / baseline,
            "samples": n * repeats,
            "published": counters["published"],
            "dropped": counters["dropped"],
            "serialise_us_per_sample": ser_us,
            "worker_cpu_pct_at_max_rate": (settings.max_rate_hz or 1.0 / T_S) * ser_us * 1e-4,
            "max_rate_hz": settings.max_rate_hz,
            "decimation": settings.decimation,
        }
    finally:
        pub.close()
        sub.close()


if __name__ == "__main__":
    for t in (None, {"max_rate_hz": 0.0}):
        print(json.dumps({"table": t, **bench_zenoh(table=t)}, indent=1))
