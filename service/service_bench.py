"""Benchmark of `fluxtrack serve` between processes: throughput, latency, and a bare python-can
echo on the same bus in the same run for comparison.

    bench_service(n=20000) -> dict   (keys below; medians over `repeats`)

Transport: python-can `udp_multicast` between two processes inside a private network namespace
that the bench creates itself (`unshare -n`, multicast routed on lo only; needs root). Without
root it falls back to the `virtual` bus with the service in a thread of this process (`transport`
says which; the figures are then not comparable with a real bus).

Measurements (the feeder plays the drive ECU, the service runs as `fluxtrack serve`):
  service_samples_per_s   classic DRIVE_SAMPLE, STF, windowed (at most `window` samples in
                          flight, paced by the EST_STATE replies): the sustained rate with no loss
  service_fd_samples_per_s  the same with DRIVE_SAMPLE_FD batches of 7 samples (EST_STATE_FD out);
                          window `fd_window` samples (default 32 frames in flight, as classic)
  service_latency_p50_us / _p99_us  at 1 kHz, the service's own figure: frame reception
                          timestamp -> EST_STATE sent (its latency ring)
  roundtrip_p50_us / _p99_us  the same run seen by the feeder (send -> reply received)
  echo_samples_per_s      a bare python-can process that answers each DRIVE_SAMPLE with one frame
  throughput_vs_echo      service / echo
  samples_lost            lost + rejected samples reported by the service over all runs (must be 0)
  service_cpu_us_per_sample / service_fd_cpu_us_per_sample / echo_cpu_us_per_sample
                          CPU time (user + system, /proc) of the serve / echo process per sample
                          during the measured part: what the service costs, independent of how
                          busy the machine is (throughput on a shared machine is not)
  loadavg                 the 1-minute load average at the start and end of the bench

Warm-up: each serve process is started, fed 301 samples (through the estimator's INIT) and only
then measured; the echo gets the same feeder code on the same bus in the same repeat.
`rt_priority`: run serve and echo alike under `chrt -f N` (SCHED_FIFO; root) to see what the
scheduler contributes to the latency tail on a loaded machine.
"""

from __future__ import annotations

import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from service.netns import PrivateNetns, netns_unavailable

ROOT = Path(__file__).resolve().parent.parent
UDP_CHANNEL = "239.74.163.2"
_ECHO = r"""
import sys, can
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], fd=True)
print("ready", flush=True)
n = 0
while True:
    m = bus.recv(1.0)
    if m is None:
        continue
    if m.arbitration_id == 0x7FF:
        break
    if m.arbitration_id in (0x100, 0x110):
        bus.send(can.Message(arbitration_id=0x140, data=m.data[:8], is_extended_id=False))
        n += 1
bus.shutdown()
print(n, flush=True)
"""


def netns_usable() -> bool:
    return netns_unavailable() is None


def _frames(n: int, fd: bool) -> list[tuple[int, bytes, bool]]:
    """n samples of a running IM (sim ECU trajectory, repeated) as DRIVE_SAMPLE(_FD) frames."""
    from dbc.codec import Codec
    from sim_ecu.drive import run
    from sim_ecu.scenario import load_scenario

    tr = run(load_scenario("im-load-step").shortened(1.0))
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    i_b = 0.5 * (-i_al + math.sqrt(3) * i_be)
    codec = Codec.load(0)
    rows = [(i_al[k % len(tr)], i_b[k % len(tr)], u[k % len(tr), 0], u[k % len(tr), 1]) for k in range(n)]
    if not fd:
        enc = codec.encoder("DRIVE_SAMPLE")
        return [(enc.frame_id, enc.encode(*r), False) for r in rows]
    enc = codec.encoder("DRIVE_SAMPLE_FD")
    return [(enc.frame_id, enc.encode_batch(k, rows[k:k + 7]), True) for k in range(0, n, 7)]


def _feed_windowed(bus: can.BusABC, frames, per_frame: int, window: int, reply_ids: set[int]) -> tuple[float, int]:
    """Send with at most `window` samples in flight (a reply = `per_frame` samples back)."""
    sent = got = 0
    t0 = time.perf_counter()
    for fid, data, is_fd in frames:
        while (sent - got) * per_frame >= window:
            m = bus.recv(0.05)
            if m is None:
                got = sent  # a stall (e.g. estimates suppressed): do not wait forever
            elif m.arbitration_id in reply_ids:
                got += 1
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_fd=is_fd,
                             bitrate_switch=is_fd))
        sent += 1
    deadline = time.perf_counter() + 2.0
    while got < sent and time.perf_counter() < deadline:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id in reply_ids:
            got += 1
    return time.perf_counter() - t0, got


def _feed_paced(bus: can.BusABC, frames, rate_hz: float) -> list[float]:
    rtt = []
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    for fid, data, is_fd in frames:
        while time.perf_counter() < t_next:
            pass
        t_next += period
        t_send = time.perf_counter()
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        while time.perf_counter() - t_send < period * 0.9:
            m = bus.recv(period * 0.9)
            if m is not None and m.arbitration_id == 0x140:
                rtt.append((time.perf_counter() - t_send) * 1e6)
                break
    return rtt


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, s) of a process so far."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _start_serve(ns: PrivateNetns, tmp: Path, fd: bool, tag: str,
                 prefix: list[str] | None = None) -> tuple[subprocess.Popen, Path]:
    summary, ready = tmp / f"{tag}.json", tmp / f"{tag}.ready"
    argv = list(prefix or []) + [sys.executable, "-m", "service.cli", "serve", "-i", "udp_multicast", "-c", UDP_CHANNEL,
            "--algorithm", "stf", "--no-zenoh", "--summary", str(summary), "--ready-file", str(ready)]
    if fd:
        argv.append("--fd")
    err = open(tmp / f"{tag}.err", "w")
    with ns.entered():
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    err.close()
    deadline = time.monotonic() + 60
    while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    if not ready.exists():
        proc.kill()
        raise RuntimeError("fluxtrack serve did not start")
    return proc, summary


def _stop_serve(proc: subprocess.Popen, summary: Path) -> dict[str, Any]:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
    if not summary.exists():
        err = summary.with_suffix(".err")
        tail = err.read_text().strip().splitlines()[-3:] if err.exists() else []
        raise RuntimeError(f"fluxtrack serve exited {proc.returncode} without a summary: {' | '.join(tail)}")
    return json.loads(summary.read_text())["drives"]["0"]


def bench_service(n: int = 20000, repeats: int = 3, window: int = 32, latency_samples: int = 5000,
                  fd_window: int | None = None, rt_priority: int | None = None) -> dict[str, Any]:
    """Run the measurements described in the module docstring; medians over `repeats`."""
    if not netns_usable():
        return _bench_virtual(n, window)
    fd_window = fd_window or 7 * window
    prefix = ["chrt", "-f", str(rt_priority)] if rt_priority else None
    load0 = os.getloadavg()[0]
    out: dict[str, list[float]] = {k: [] for k in ("svc", "fd", "echo", "p50", "p99", "rtt50", "rtt99",
                                                   "cpu_svc", "cpu_fd", "cpu_echo")}
    lost = 0
    # one continuous stream per run: the warm-up (through the estimator's INIT) and then the
    # measured part, so that counters and SEQ continue as from a real drive
    W = 301
    classic_all, fd_all = _frames(W + n, False), _frames(W + n, True)
    warm, classic = classic_all[:W], classic_all[W:]
    warm_fd, fd_frames = fd_all[:W // 7], fd_all[W // 7:]
    n_fd = sum(len(range(k, min(k + 7, W + n))) for k in range(0, W + n, 7)[W // 7:])
    ns = PrivateNetns()
    try:
        with tempfile.TemporaryDirectory(prefix="fluxtrack-bench-") as td:
            tmp = Path(td)
            with ns.entered():
                bus = can.Bus(interface="udp_multicast", channel=UDP_CHANNEL, fd=True)
            try:
                for r in range(repeats):
                    for fd in (False, True):
                        proc, summary = _start_serve(ns, tmp, fd, f"s{r}{int(fd)}", prefix)
                        win = fd_window if fd else window
                        # through INIT, estimates flowing
                        _feed_windowed(bus, warm_fd if fd else warm, 7 if fd else 1, win,
                                       {0x150} if fd else {0x140})
                        c0 = _cpu_s(proc.pid)
                        dt, _ = _feed_windowed(bus, fd_frames if fd else classic, 7 if fd else 1, win,
                                               {0x150} if fd else {0x140})
                        c1 = _cpu_s(proc.pid)
                        d = _stop_serve(proc, summary)
                        lost += d["counters"]["samples_lost"] + d["counters"]["rejected"]
                        out["fd" if fd else "svc"].append((n_fd if fd else n) / dt)
                        out["cpu_fd" if fd else "cpu_svc"].append((c1 - c0) / (n_fd if fd else n) * 1e6)
                    # latency at 1 kHz
                    proc, summary = _start_serve(ns, tmp, False, f"l{r}", prefix)
                    _feed_paced(bus, warm, 2000.0)
                    rtt = _feed_paced(bus, classic[:latency_samples], 1000.0)  # > the latency ring
                    d = _stop_serve(proc, summary)
                    out["p50"].append(d["latency_us"].get("p50", float("nan")))
                    out["p99"].append(d["latency_us"].get("p99", float("nan")))
                    if rtt:
                        rtt.sort()
                        out["rtt50"].append(rtt[len(rtt) // 2])
                        out["rtt99"].append(rtt[int(0.99 * (len(rtt) - 1))])
                    # bare echo on the same bus
                    with ns.entered():
                        echo = subprocess.Popen(list(prefix or []) + [sys.executable, "-c", _ECHO, UDP_CHANNEL],
                                                stdout=subprocess.PIPE, text=True)
                    echo.stdout.readline()
                    c0 = _cpu_s(echo.pid)
                    dt, _ = _feed_windowed(bus, classic, 1, window, {0x140})
                    out["cpu_echo"].append((_cpu_s(echo.pid) - c0) / n * 1e6)
                    bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
                    echo.communicate(timeout=10)
                    out["echo"].append(n / dt)
            finally:
                bus.shutdown()
    finally:
        ns.close()
    med = {k: statistics.median(v) if v else float("nan") for k, v in out.items()}
    return {
        "transport": "udp_multicast between processes in a private netns",
        "service_samples_per_s": round(med["svc"]),
        "service_fd_samples_per_s": round(med["fd"]),
        "service_latency_p50_us": round(med["p50"], 1),
        "service_latency_p99_us": round(med["p99"], 1),
        "roundtrip_p50_us": round(med["rtt50"], 1),
        "roundtrip_p99_us": round(med["rtt99"], 1),
        "echo_samples_per_s": round(med["echo"]),
        "throughput_vs_echo": round(med["svc"] / med["echo"], 2),
        "samples_lost": lost,
        "service_cpu_us_per_sample": round(med["cpu_svc"], 1),
        "service_fd_cpu_us_per_sample": round(med["cpu_fd"], 1),
        "echo_cpu_us_per_sample": round(med["cpu_echo"], 1),
        "loadavg": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "n": n, "repeats": repeats, "window": window, "fd_window": fd_window, "rt_priority": rt_priority,
    }


def _bench_virtual(n: int, window: int) -> dict[str, Any]:
    """Fallback without root: virtual bus, service in a thread of this process."""
    import threading
    from dataclasses import replace

    from service.app import Service
    from service.config import apply_overrides, load_config

    cfg = apply_overrides(load_config(), bus={"interface": "virtual", "channel": "bench"}, algorithm="stf")
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False))
    feeder = can.Bus(interface="virtual", channel="bench")
    svc = Service(cfg, bus=can.Bus(interface="virtual", channel="bench"), publishers=[])
    svc.open()
    stop = threading.Event()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    try:
        _feed_paced(feeder, _frames(300, False), 2000.0)
        dt, _ = _feed_windowed(feeder, _frames(n, False), 1, window, {0x140})
    finally:
        stop.set()
        th.join(5)
        svc.close()
        feeder.shutdown()
    d = svc.summary()["drives"]["0"]
    return {"transport": "virtual, one process (fallback: no root for a private netns)",
            "service_samples_per_s": round(n / dt), "service_latency_p50_us": d["latency_us"].get("p50"),
            "service_latency_p99_us": d["latency_us"].get("p99"), "echo_samples_per_s": None,
            "samples_lost": d["counters"]["samples_lost"], "n": n}


if __name__ == "__main__":
    print(json.dumps(bench_service(int(sys.argv[1]) if len(sys.argv) > 1 else 20000,
                                   repeats=int(sys.argv[2]) if len(sys.argv) > 2 else 3,
                                   rt_priority=int(sys.argv[3]) if len(sys.argv) > 3 else None), indent=1))
