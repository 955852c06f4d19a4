"""Overload: `fluxtrack serve` flooded with DRIVE_SAMPLE at 2x and 5x its capacity for 10 s
(udp_multicast in a private netns, the fast path; the same feeder as the service bench).

    bench_overload(capacity) -> dict   (capacity: the minimal service's samples/s of the same run)

The feeder announces realtime mode (DRIVE_STATUS, MODE sensorless, T_S 100 us: the drive samples
on its own clock) and then sends DRIVE_SAMPLE frames with continuous counters, of one continuous
trajectory (im-load-step lengthened, never wrapped back to standstill), at `factor` x
capacity, in short bursts (every ~0.2 ms), for `duration_s`; then 1 s at the drive's own 10 kHz
(long enough to time a recovery that misses the 100 ms target: a filter reset at low speed,
where no flying start applies, needs ~200 ms to report valid). From the
service's summary and the frames it sends back:
  overload_<f>x_up               the service still ran and wrote its summary
  overload_<f>x_offered_per_s    the rate really offered
  overload_<f>x_accounted        (samples + samples_lost + samples_shed) / sent -- every sample
                                 either processed or counted (target: within 1 %)
  overload_<f>x_shed / _lost / _processed  the service's counters
  overload_<f>x_rx_overflows     kernel drops counted (SO_RXQ_OVFL where it is on)
  overload_<f>x_published_age_max_us  the oldest estimate the service published as valid
                                 (reception -> EST_STATE sent; the limit is max_age_cycles T_s)
  overload_<f>x_stale_withheld   estimates withheld as too old
  overload_<f>x_recover_ms       after the flood: first post-flood sample sent -> first EST_LOAD
                                 with STATE = valid received at the feeder (target: 100 ms);
                                 None when none came in the tail -- e.g. the drive's own 10 kHz
                                 is above the service's capacity on a loaded machine (it then
                                 keeps shedding, and every bridged gap holds it degraded)
  overload_<f>x_tail_not_valid   EST_LOADs of the tail that were not valid (the re-convergence,
                                 and samples shed in the tail when the service falls behind its
                                 10 kHz)
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack

from fluxtrack.tools.bench.service import (UdpTransport, Feeder, _drive_status, _load_id, _start_serve, _stop_serve,
                                           netns_usable)

_VALID = 2  # EST_LOAD STATE value table


def bench_overload(capacity: float, factors: tuple[float, ...] = (2.0, 5.0), duration_s: float = 10.0,
                   tail_s: float = 1.0) -> dict[str, Any]:
    if not netns_usable():
        return {"overload": "skipped: needs root for a private netns"}
    id_load = _load_id()
    T_s = 1e-4
    res: dict[str, Any] = {"overload_capacity_per_s": round(capacity), "overload_duration_s": duration_s}
    tr = UdpTransport()
    load0 = os.getloadavg()[0]
    try:
        with tempfile.TemporaryDirectory(prefix="fluxtrack-overload-") as td:
            tmp = Path(td)
            bus = tr.bus()
            try:
                feeder = Feeder(bus, {id_load})
                # one continuous trajectory for the longest run (warm-up, the largest flood with
                # margin, the tail): a wrap back to standstill would be a state jump the filter must
                # re-converge from, which is no part of an overload
                n_max = int(1.0 / T_s * (0.1 + tail_s) + 1.2 * max(factors) * capacity * duration_s) + 1000
                base = feeder.pack(_continuous_frames(n_max))
                status = _drive_status(feeder, "sensorless", T_s)
                for f in factors:
                    key = f"overload_{f:g}x"
                    proc, summary = _start_serve(tr, tmp, False, key, None)
                    feeder.send(status)
                    k = 0

                    def nxt() -> bytes:
                        nonlocal k
                        g = base[k % len(base)]
                        k += 1
                        return g
                    # warm-up at the drive's rate (through INIT), then the flood
                    _paced(feeder, nxt, 1.0 / T_s, 0.1)
                    rate = f * capacity
                    n0 = k
                    t0 = time.perf_counter()
                    _paced(feeder, nxt, rate, duration_s)
                    offered = (k - n0) / (time.perf_counter() - t0)
                    # the drive's own rate again: how soon are estimates valid?
                    feeder.send(status)
                    t_tail = time.perf_counter()
                    valid_at, not_valid = _paced(feeder, nxt, 1.0 / T_s, tail_s, watch_valid=id_load)
                    sent = k
                    alive = proc.poll() is None
                    d = _stop_serve(proc, summary)
                    c = d["counters"]
                    acc = (c["samples"] + c["samples_lost"] + c["samples_shed"]) / sent
                    res.update({
                        f"{key}_up": alive, f"{key}_offered_per_s": round(offered), f"{key}_sent": sent,
                        f"{key}_processed": c["samples"], f"{key}_lost": c["samples_lost"],
                        f"{key}_shed": c["samples_shed"], f"{key}_accounted": round(acc, 4),
                        f"{key}_rx_overflows": c.get("rx_overflows", 0),
                        f"{key}_published_age_max_us": d["published_age_max_us"],
                        f"{key}_stale_withheld": c["stale_withheld"],
                        f"{key}_recover_ms": round((valid_at - t_tail) * 1e3, 1) if valid_at else None,
                        f"{key}_tail_not_valid": not_valid,
                        f"{key}_final_state": d["state"],
                        f"{key}_health": (d.get("health") or {}).get("health"),
                    })
            finally:
                bus.shutdown()
    finally:
        tr.close()
    res["overload_loadavg"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
    return res


def _continuous_frames(n: int) -> list[tuple[int, bytes, bool]]:
    """n DRIVE_SAMPLE frames of one continuous sim-ECU trajectory: im-load-step lengthened to
    n T_s with its load step repeated every 4 s (the soak's), generated by the plant in blocks."""
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.tools.faults.soak import sample_blocks, soak_scenario

    enc = Codec.load(0).encoder("DRIVE_SAMPLE")
    out: list[tuple[int, bytes, bool]] = []
    for i_al, i_b, u_a, u_b, _ in sample_blocks(soak_scenario(n)):
        out.extend((enc.frame_id, enc.encode(*sig), False) for sig in zip(i_al, i_b, u_a, u_b))
    return out


def _paced(feeder: Feeder, nxt, rate_hz: float, duration_s: float,
           watch_valid: int | None = None) -> tuple[float | None, int]:
    """Send at rate_hz (bursts every ~0.2 ms) for duration_s. With watch_valid (EST_LOAD's id):
    (the time the first EST_LOAD with STATE = valid came back -- None: none did --, how many were
    not valid); without: (None, 0)."""
    t0 = time.perf_counter()
    sent = 0
    first = None
    not_valid = 0
    sock = feeder.sock
    while True:
        now = time.perf_counter()
        if now - t0 >= duration_s:
            break
        due = int((now - t0) * rate_hz) + 1
        while sent < due:
            feeder.send(nxt())
            sent += 1
        if watch_valid is not None:
            while True:
                try:
                    raw = sock.recv(4096, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                try:
                    m = msgpack.unpackb(raw, raw=False)
                except Exception:
                    continue
                if m.get("arbitration_id") != watch_valid:
                    continue
                if (m["data"][1] >> 4) == _VALID:
                    first = first or time.perf_counter()
                else:
                    not_valid += 1
        else:
            feeder.drain()
        time.sleep(0.0002)  # short bursts: a drive sends evenly
    return first, not_valid
