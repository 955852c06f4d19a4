"""`bench_guard()`: what the hardening costs the service's per-sample path (`fluxtrack bench --only hardening`).

The per-sample work of `Service.run` without the socket: `io.recv` -> the frame handler
(`DrivePipe.on_sample`: decode + E2E, supervision, estimator step, EST_STATE encode) ->
`Service.send` -> `io.send`, on the real Service (shipped config, stf). The I/O underneath is a
list of pre-built received tuples (a can.Message in slot 4, as python-can's generic path has,
so the guard's error-frame test runs on a real message) and a no-op send. Three variants,
interleaved in each repeat so that machine noise hits them alike:

    bare      io = the plain list I/O
    guard     io = BusGuard(list I/O)
    health    guard + HealthMonitor.observe per estimate (checks at its decimated rate)

Returns medians in us/sample and the ratios guard/bare, health/bare (target: <= 1.10).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import can


class _ListIO:
    fast = False

    def __init__(self, items: list[tuple]) -> None:
        self.items = items
        self.i = 0
        self.sent = 0

    def recv(self, timeout: float) -> tuple | None:
        i = self.i
        self.i = i + 1
        return self.items[i]

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        self.sent += 1


def bench_guard(n: int = 20000, repeats: int = 7) -> dict[str, Any]:
    from dataclasses import replace

    from dbc.codec import Codec
    from service.app import Service
    from service.bus_guard import BusGuard
    from service.config import apply_overrides, load_config
    from service.faults.harness import SQRT3, trajectory
    from service.health import HealthMonitor, HealthSettings, covariance_of

    tr = trajectory("im-load-step", 0.8)
    cfg = load_config()
    cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": f"bench-guard-{time.monotonic_ns()}"})
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False), log=replace(cfg.log, level="error"))
    bus = can.Bus(interface="virtual", channel=cfg.bus["channel"])
    svc = Service(cfg, bus=bus, publishers=[])
    svc.open()
    try:
        d = svc.drives[0]
        enc = Codec.load(d.id).encoder("DRIVE_SAMPLE")
        fid = enc.frame_id
        total = 3 * n * repeats + n
        L = len(tr)
        items = []
        for k in range(total):
            j = (k + 2000) % L  # start where the filter is converged
            ia, ib_ = tr.i_s_ab[j]
            data = enc.encode(ia, 0.5 * (-ia + SQRT3 * ib_), tr.u_s_ab[j, 0], tr.u_s_ab[j, 1])
            m = can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=0.0)
            items.append((fid, data, False, 0.0, m, False))
        raw = _ListIO(items)
        guard = BusGuard(bus, lambda b: raw, counters=dict(svc.service_counters))
        mon = HealthMonitor(HealthSettings(), d.T_s, d.algorithm, d.settings.spec.params.nominal().w_M_n,
                            covariance=covariance_of(d.est))
        get = svc._handlers.get
        observe = mon.observe

        def loop(io: Any, health: bool) -> float:
            svc.io = io
            recv = io.recv
            t0 = time.perf_counter()
            for _ in range(n):
                r = recv(0.0)
                if r is not None:
                    h = get(r[0])
                    if h is not None:
                        h(r[0], r[1], r[2], r[3])
                        if health:
                            e = d.last
                            if e is not None:
                                observe(e, None)
            return (time.perf_counter() - t0) / n * 1e6

        loop(raw, False)  # warm-up (n spare frames)
        res: dict[str, list[float]] = {"bare": [], "guard": [], "health": []}
        for _ in range(repeats):
            res["bare"].append(loop(raw, False))
            res["guard"].append(loop(guard, False))
            res["health"].append(loop(guard, True))
        med = {k: statistics.median(v) for k, v in res.items()}
        # ratios of medians, and the median of the per-repeat ratios (same-moment pairs)
        r_guard = statistics.median(g / b for g, b in zip(res["guard"], res["bare"]))
        r_health = statistics.median(h / b for h, b in zip(res["health"], res["bare"]))
        return {"hardening_bare_us_per_sample": round(med["bare"], 3),
                "hardening_guard_us_per_sample": round(med["guard"], 3),
                "hardening_guard_health_us_per_sample": round(med["health"], 3),
                "hardening_guard_ratio": round(r_guard, 4), "hardening_guard_health_ratio": round(r_health, 4)}
    finally:
        svc.io = None
        svc.close()
        bus.shutdown()
