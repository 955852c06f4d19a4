"""`bench_record()`: the loop's per-frame time with the CAN recording on against off
(`fluxtrack bench --only record`).

The service's per-frame work (`DrivePipe.on_sample`: decode + E2E, supervision, STF step,
EST_STATE / EST_LOAD encode, sends to a no-op I/O) on the shipped config, timed frame by frame
(perf_counter_ns), in three variants interleaved per repeat so that machine noise hits them alike:

    off      no recording
    on       `Recorder` (.log): the loop only queues the frame; its writer thread formats and writes
    inline   the previous recorder's way, for comparison: the loop formats and writes every
             256 frames itself (python-can's candump writer + a flush to the OS)

Figures: p50/p99 per frame in us of each (median over repeats) and `record_on_vs_off_p99`,
`record_inline_vs_off_p99` (same-repeat ratios, median).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can


class _NoIO:
    fast = False

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        pass


def _service() -> Any:
    from fluxtrack.runtime.config import apply_overrides, load_config
    from fluxtrack.runtime.loop import Service

    cfg = apply_overrides(load_config(), bus={"interface": "virtual", "channel": "bench-record"}, algorithm="stf")
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False), log=replace(cfg.log, level="error"))
    svc = Service(cfg, bus=can.Bus(interface="virtual", channel="bench-record"), publishers=[])
    svc.io = _NoIO()
    return svc


def _run(frames: list[tuple[int, bytes, can.Message]], mode: str, tmp: Path, tag: str) -> list[int]:
    from fluxtrack.runtime.recorder import Recorder

    svc = _service()
    d = svc.drives[0]
    h = d.handlers(False)[d.codec.frame_id("DRIVE_SAMPLE")]
    rec = Recorder(tmp / f"{tag}.log") if mode == "on" else None
    inline = can.Logger(str(tmp / f"{tag}-inline.log")) if mode == "inline" else None
    pending: list[can.Message] = []
    pc = time.perf_counter_ns
    out = []
    now = time.time()
    try:
        for fid, data, msg in frames:
            t0 = pc()
            if rec is not None:
                rec.add(msg)
            elif inline is not None:
                pending.append(msg)
                if len(pending) >= 256:
                    for m in pending:
                        inline.on_message_received(m)
                    pending.clear()
                    inline.file.flush()
            h(fid, data, False, now)
            out.append(pc() - t0)
    finally:
        if rec is not None:
            rec.close()
        if inline is not None:
            inline.stop()
        svc.bus.shutdown()
        for dd in svc.drives:
            dd.est.close()
    return out


def _pct(xs: list[int], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * (len(s) - 1)))] / 1e3


def bench_record(n: int = 8000, repeats: int = 5) -> dict[str, Any]:
    from fluxtrack.tools.faults.harness import sample_payloads, trajectory

    tr = trajectory("im-load-step", max(0.2, (n + 10) * 1e-4))
    frames = [(fid, data, can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=1.0 + k * 1e-4))
              for k, fid, data in sample_payloads(tr, range(min(n, len(tr.t))))]
    res: dict[str, list[float]] = {k: [] for k in ("off50", "off99", "on50", "on99", "in50", "in99", "r_on", "r_in")}
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="fluxtrack-bench-record-") as td:
        tmp = Path(td)
        for r in range(repeats):
            t = {m: _run(frames, m, tmp, f"{m}{r}") for m in ("off", "on", "inline")}
            for m, key in (("off", "off"), ("on", "on"), ("inline", "in")):
                res[f"{key}50"].append(_pct(t[m], 0.5))
                res[f"{key}99"].append(_pct(t[m], 0.99))
            res["r_on"].append(res["on99"][-1] / res["off99"][-1])
            res["r_in"].append(res["in99"][-1] / res["off99"][-1])
    med = {k: statistics.median(v) for k, v in res.items()}
    return {"record_off_p50_us": round(med["off50"], 2), "record_off_p99_us": round(med["off99"], 2),
            "record_on_p50_us": round(med["on50"], 2), "record_on_p99_us": round(med["on99"], 2),
            "record_inline_p50_us": round(med["in50"], 2), "record_inline_p99_us": round(med["in99"], 2),
            "record_on_vs_off_p99": round(med["r_on"], 3), "record_inline_vs_off_p99": round(med["r_in"], 3),
            "record_frames": len(frames), "record_repeats": repeats,
            "record_loadavg": [round(load0, 2), round(os.getloadavg()[0], 2)]}
