"""`bench_guard()`: what the hardening costs the service's per-sample path (`fluxtrack bench --only hardening`).

The per-sample work of `Service.run` without the socket: `io.recv` -> the frame handlers
(`DrivePipe.on_encoder`: the encoder speed; `DrivePipe.on_sample`: decode + E2E, supervision,
estimator step, health, EST_STATE / EST_LOAD encode) -> `Service.send` -> `io.send`, on the real
Service (shipped config, stf, the encoder speed of `[input.speed]` as the sim ECU sends it: one
DRIVE_ENCODER before each DRIVE_SAMPLE). The I/O underneath is a list of pre-built received
tuples (a can.Message in slot 4, as python-can's generic path has, so the guard's error-frame
test runs on a real message) and a no-op send. The samples are one continuous closed-loop
trajectory (converged from the first timed sample, no jump anywhere: a jump would be a real
alarm and the health variant would be timing resets). Three variants, interleaved in each
repeat so that machine noise hits them alike:

    bare      io = the plain list I/O, the drive's health monitor off (`enabled = false`)
    guard     io = BusGuard(list I/O), health off
    health    guard + the drive's own HealthMonitor, as `serve` runs it ([supervision.health]
              defaults: observed on every estimate inside DrivePipe.step, checks decimated)

Returns medians in us/sample (per repeat: its chunks summed), the ratios guard/bare and
health/bare (the median over same-moment chunk triples; target: <= 1.10), and the
monitor's alarms over the run (0: the health variant timed healthy operation).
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


def bench_guard(n: int = 20000, repeats: int = 7, encoder: bool = True, chunk: int = 500) -> dict[str, Any]:
    """encoder: send DRIVE_ENCODER before each DRIVE_SAMPLE (the shipped config's speed input;
    the monitor's encoder check runs); False: DRIVE_SAMPLE only (w_M_meas None). chunk: samples
    per turn of a variant."""
    from dataclasses import replace

    from fluxtrack.dbc.codec import Codec
    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.bus_guard import BusGuard
    from fluxtrack.runtime.config import apply_overrides, load_config
    from fluxtrack.core.transforms import inverse_clarke
    from fluxtrack.tools.faults.harness import trajectory

    warm = 2000  # samples before the first one fed: the filter is converged by then
    total = 3 * n * repeats + n
    T_s = load_config().drives[0].T_s
    tr = trajectory("im-load-step", (warm + total + 10) * T_s)  # beyond 4 s: 50 rad/s, no load
    cfg = load_config()
    cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": f"bench-guard-{time.monotonic_ns()}"})
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False), log=replace(cfg.log, level="error"))
    bus = can.Bus(interface="virtual", channel=cfg.bus["channel"])
    svc = Service(cfg, bus=bus, publishers=[])
    svc.open()
    try:
        d = svc.drives[0]
        mon = d.health
        assert mon is not None, "the shipped config enables [supervision.health]"
        c = Codec.load(d.id)
        enc, enc_w = c.encoder("DRIVE_SAMPLE"), c.encoder("DRIVE_ENCODER")
        fid, fid_w = enc.frame_id, enc_w.frame_id
        items = []
        for j in range(warm, warm + total):
            if encoder:
                data = enc_w.encode(tr.w_M_enc[j], tr.theta_M_enc[j])
                m = can.Message(arbitration_id=fid_w, data=data, is_extended_id=False, timestamp=0.0)
                items.append((fid_w, data, False, 0.0, m, False))
            data = enc.encode(*inverse_clarke(*tr.i_s_ab[j]), tr.u_s_ab[j, 0], tr.u_s_ab[j, 1])
            m = can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=0.0)
            items.append((fid, data, False, 0.0, m, False))
        per = 2 if encoder else 1  # frames per sample
        raw = _ListIO(items)
        guard = BusGuard(bus, lambda b: raw, counters=dict(svc.service_counters))
        get = svc._handlers.get
        # the filter starts converged: run the first `warm` samples of the trajectory through it
        from fluxtrack.core.signals import Sample

        for j in range(warm):
            d.est.step(Sample(j * T_s, j, tuple(tr.i_s_ab[j]), tuple(tr.u_s_ab[j]), float(tr.w_M_enc[j])))

        def loop(io: Any, health: bool, m: int) -> float:
            svc.io = io
            d.health = mon if health else None
            recv = io.recv
            t0 = time.perf_counter()
            for _ in range(m * per):
                r = recv(0.0)
                if r is not None:
                    h = get(r[0])
                    if h is not None:
                        h(r[0], r[1], r[2], r[3])
            return time.perf_counter() - t0

        loop(raw, True, n)  # warm-up (n spare samples)
        # the variants take turns chunk by chunk (order rotated), so that load changes of the shared
        # machine hit all three alike; a repeat's figure is the sum of its chunks
        variants = (("bare", raw, False), ("guard", guard, False), ("health", guard, True))
        res: dict[str, list[float]] = {"bare": [], "guard": [], "health": []}
        chunk_ratios: dict[str, list[float]] = {"guard": [], "health": []}
        for _ in range(repeats):
            tot = dict.fromkeys(res, 0.0)
            for c0 in range(0, n, chunk):
                m = min(chunk, n - c0)
                rot = (c0 // chunk) % 3
                t = {}
                for name, io, health in variants[rot:] + variants[:rot]:
                    t[name] = loop(io, health, m)
                    tot[name] += t[name]
                chunk_ratios["guard"].append(t["guard"] / t["bare"])
                chunk_ratios["health"].append(t["health"] / t["bare"])
            for k in res:
                res[k].append(tot[k] / n * 1e6)
        d.health = mon
        med = {k: statistics.median(v) for k, v in res.items()}
        # the median of same-moment chunk ratios: robust against the load of the shared machine
        r_guard = statistics.median(chunk_ratios["guard"])
        r_health = statistics.median(chunk_ratios["health"])
        return {"hardening_bare_us_per_sample": round(med["bare"], 3),
                "hardening_guard_us_per_sample": round(med["guard"], 3),
                "hardening_guard_health_us_per_sample": round(med["health"], 3),
                "hardening_guard_ratio": round(r_guard, 4), "hardening_guard_health_ratio": round(r_health, 4),
                "hardening_health_checks": mon.checks, "hardening_health_alarms": mon.alarms,
                "hardening_health_state": mon.state.name.lower()}
    finally:
        svc.io = None
        svc.close()
        bus.shutdown()
