"""Soak: millions of samples through the service's frame handler, checked as they go.

Path: the real `Service` (shipped config: paper IM, its configured estimator `stf`, supervision,
CAN encoders) is opened on a python-can `virtual` bus with nobody else on the channel; frames
go straight into the loop's frame handler (`DrivePipe.on_sample(fid, data, is_fd, t_rx)`, the
function `Service.run` calls per received frame), bypassing the socket: 10^7 frames through a
bus would take hours in Python. Every EST_STATE/EST_PARAMS/EST_STATUS still goes through
`Service.send` -> BusGuard -> python-can `send`, counted by id on the bus (`CountingBus`).
Frames: one continuous sim-ECU trajectory for the whole run, never looped or reset: the
im-load-step scenario (ramp to 50 rad/s, then its 20 N m load step on at 1.5 s and off at 3.0 s)
lengthened to n T_s with the load step repeated every 4 s of sample time (250 on/off pairs in
10^7 samples), generated in blocks of 8192 samples as it goes (bounded memory) and encoded with
the real codec (the E2E counter runs on). t_rx is the sample clock (t_start + k T_s), so a pause
of this process is no silence to the supervision; the filter must track the whole run without
an alarm, a reset or a fallback. Status (EST_STATUS, EST_PARAMS) is sent every 1000 samples
(0.1 s of sample time), as the loop does at its cycle times.

Checked every `check_every` samples: the estimate finite, the covariance symmetric positive
definite (smallest eigenvalue > 0) and bounded (largest eigenvalue), the speed error against
the plant's truth (max |w_M - w_M_true| after the first 1 s), RSS (/proc/self/statm); at the end the counters:
frames_in == decoded + rejected, samples == decoded (classic: one sample per frame),
published + suppressed == samples - nonfinite (decimation 1), EST_STATE frames on the bus ==
published, samples_lost == 0. tracemalloc's top growth is taken if RSS grows.
"""

from __future__ import annotations

import collections
import math
import os
import time
import tracemalloc
from dataclasses import dataclass, field, replace
from typing import Callable

import can
from can.interfaces.virtual import VirtualBus
import numpy as np

from fluxtrack.core.transforms import inverse_clarke

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE / 2 ** 20


class CountingBus(VirtualBus):
    """A virtual bus that counts what the service sends, by id."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.sent: collections.Counter[int] = collections.Counter()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent[msg.arbitration_id] += 1
        super().send(msg, timeout)


@dataclass
class SoakResult:
    samples: int
    wall_s: float
    rate: float                       # samples/s
    nonfinite: int
    min_eig: float                    # smallest eigenvalue of P seen at the checks
    max_eig: float                    # largest eigenvalue of P seen at the checks
    max_w_err: float                  # max |w_M - w_M_true| (rad/s) at the checks after the first 1 s
    not_pd: int                       # checks with P not positive definite / not finite / asymmetric
    rss_mb: list[tuple[int, float]]   # (samples, RSS MB)
    growth_mb: float                  # RSS end - RSS after warm-up
    counters: dict[str, int]
    consistent: dict[str, bool]
    est_state_frames: int
    top_growth: list[str] = field(default_factory=list)
    algorithm: str = ""
    health: dict | None = None        # the drive's health monitor status at the end (None: disabled)

    @property
    def ok(self) -> bool:
        return self.nonfinite == 0 and self.not_pd == 0 and all(self.consistent.values())


LOAD_PERIOD_S = 4.0  # the im-load-step load step (on at 1.5 s, off at 3.0 s), repeated with this period


def sample_blocks(scenario):
    """A scenario's sensored run, block by block (bounded memory), as DRIVE_SAMPLE's signals
    (I_A, I_B, U_ALPHA, U_BETA as lists) and the true w_M (array) of each block."""
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS, measurement_blocks

    col = {name: i for i, name in enumerate(MEAS_FIELDS)}
    c_ia, c_ib, c_ua, c_ub, c_w = (col[k] for k in ("i_alpha", "i_beta", "u_alpha", "u_beta", "w_M"))
    for rows in measurement_blocks(scenario):
        yield (rows[:, c_ia].tolist(), inverse_clarke(rows[:, c_ia], rows[:, c_ib])[1].tolist(),
               rows[:, c_ua].tolist(), rows[:, c_ub].tolist(), rows[:, c_w].copy())


def soak_scenario(n: int):
    """im-load-step as one trajectory of n samples, its load step repeated every LOAD_PERIOD_S."""
    from fluxtrack.sim_ecu.scenario import Profile, load_scenario

    base = load_scenario("im-load-step")
    dur = n * base.T_s
    steps = []
    for m in range(int(dur // LOAD_PERIOD_S) + 1):
        for t, v in base.load.steps:
            if t + m * LOAD_PERIOD_S < dur:
                steps.append((t + m * LOAD_PERIOD_S, v))
    return replace(base, duration=dur, load=Profile(base.load.initial, tuple(steps)), segments=())


def soak(n: int = 10_000_000, check_every: int = 10_000, rss_points: int = 10, warmup: int | None = None,
         algorithm: str | None = None, progress: Callable[[int], None] | None = None,
         rss_limit_mb: float = 4.0) -> SoakResult:
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.config import apply_overrides, load_config

    cfg = load_config()
    cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": f"soak-{os.getpid()}-{time.monotonic_ns()}"},
                          algorithm=algorithm)
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False), log=replace(cfg.log, level="error"))
    bus = CountingBus(channel=cfg.bus["channel"])
    svc = Service(cfg, bus=bus, publishers=[])
    svc.open()
    d = svc.drives[0]
    enc = Codec.load(d.id).encoder("DRIVE_SAMPLE")
    fid = enc.frame_id
    encode = enc.encode
    sc = soak_scenario(n)
    T_s = sc.T_s
    handler = svc._handlers[fid]
    from fluxtrack.runtime.health import check_covariance, covariance_of

    warmup = warmup if warmup is not None else min(n // 5, 200_000)
    rss_every = max(check_every, (n // rss_points) // check_every * check_every)
    status_every = 1000
    rss: list[tuple[int, float]] = []
    min_eig = math.inf
    not_pd = 0
    nonfinite = 0
    rss_warm = None
    snap0 = None
    top: list[str] = []
    max_eig = 0.0
    max_w_err = 0.0
    k_settled = int(round(1.0 / T_s))
    t_start = d.sup.last_rx  # the sample clock starts at the supervisor's own start
    t0 = time.perf_counter()
    try:
        k = 0
        for i_al, i_b, u_a, u_b, w_true in sample_blocks(sc):
            for j in range(len(i_al)):
                k += 1
                t_rx = t_start + k * T_s
                handler(fid, encode(i_al[j], i_b[j], u_a[j], u_b[j]), False, t_rx)
                if k % status_every == 0:
                    d.send_params()
                    d.send_status(d.status(time.monotonic(), t_rx))
                if k % check_every != 0:
                    continue
                e = d.last
                if e is None or not math.isfinite(e.w_M):
                    nonfinite += 1
                elif k > k_settled:
                    max_w_err = max(max_w_err, abs(e.w_M - float(w_true[j])))
                cov = covariance_of(d.est)
                if cov is not None:
                    P = cov()
                    why = check_covariance(P, 1e-6, math.inf)
                    if why is not None:
                        not_pd += 1
                    else:
                        dg = P.diagonal()
                        act = dg != 0.0
                        eig = np.linalg.eigvalsh(P[np.ix_(act, act)])
                        min_eig = min(min_eig, float(eig[0]))
                        max_eig = max(max_eig, float(eig[-1]))
                if k == warmup or (k % rss_every == 0) or k == n:
                    r = rss_mb()
                    rss.append((k, round(r, 2)))
                    if k >= warmup and rss_warm is None:
                        rss_warm = r
                    elif rss_warm is not None and r - rss_warm > rss_limit_mb / 2 and snap0 is None:
                        tracemalloc.start()  # growth: find where from the next point on
                        snap0 = tracemalloc.take_snapshot()
                if progress is not None:
                    progress(check_every)
        wall = time.perf_counter() - t0
        if snap0 is not None:
            snap1 = tracemalloc.take_snapshot()
            tracemalloc.stop()
            top = [str(s) for s in snap1.compare_to(snap0, "lineno")[:5]]
        sup = d.sup
        c = sup.counters()
        rej = sum(sup.rejected.values())
        n_state = bus.sent[d.id_state]
        consistent = {
            "frames_in == decoded + rejected": c["frames_in"] == c["decoded"] + rej,
            "samples == decoded == frames sent": c["samples"] == c["decoded"] == n,
            "published + suppressed == samples - nonfinite": c["published"] + c["suppressed"] == c["samples"] - c["nonfinite"],
            "EST_STATE frames == published": n_state == c["published"],
            "samples_lost == 0, rejected == 0": c["samples_lost"] == 0 and rej == 0,
            "EST_STATUS frames == status ticks": bus.sent[d.id_status] == n // status_every,
        }
        growth = (rss[-1][1] - rss_warm) if rss_warm is not None else 0.0
        return SoakResult(n, round(wall, 2), round(n / wall, 0), nonfinite + c["nonfinite"], min_eig, max_eig,
                          round(max_w_err, 3), not_pd, rss,
                          round(growth, 2), c, consistent, n_state, top, d.algorithm,
                          d.health.status() if d.health is not None else None)
    finally:
        svc.close()
        bus.shutdown()


def section(quick: bool, bars: bool = True):
    from fluxtrack.tools.faults.fault_report import SectionResult

    n = 200_000 if quick else 10_000_000
    bar = None
    if bars and not quick:
        try:
            import sys

            from tqdm import tqdm

            bar = tqdm(total=n, desc="soak", unit="sample", unit_scale=True, file=sys.stderr, leave=False)
        except ImportError:
            bar = None
    try:
        r = soak(n, progress=bar.update if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    rows = [{"samples": f"{r.samples:,}", "algorithm": r.algorithm, "wall (s)": r.wall_s, "rate (samples/s)": f"{r.rate:,.0f}",
             "non-finite": r.nonfinite, "P not PD (checks)": r.not_pd, "smallest eigenvalue of P": f"{r.min_eig:.3e}",
             "largest eigenvalue of P": f"{r.max_eig:.3e}", "max speed error after 1 s (rad/s)": r.max_w_err,
             "RSS start -> end (MB)": f"{r.rss_mb[0][1]} -> {r.rss_mb[-1][1]}", "RSS growth after warm-up (MB)": r.growth_mb,
             "counters consistent": "yes" if all(r.consistent.values()) else "NO"}]
    notes = ["Path: frames straight into the service loop's frame handler (DrivePipe.on_sample), bypassing the socket; "
             "outputs through Service.send -> BusGuard -> python-can virtual bus (counted by id). Frames: "
             + " ".join(__doc__.split("Frames:")[1].split("Checked")[0].split()),
             "RSS (samples: MB): " + ", ".join(f"{k:,}: {v}" for k, v in r.rss_mb),
             "Counters: " + ", ".join(f"{k} {'ok' if v else 'MISMATCH'}" for k, v in r.consistent.items()) +
             f"; frames_in {r.counters['frames_in']:,}, published {r.counters['published']:,}, suppressed {r.counters['suppressed']:,}, "
             f"resets {r.counters['resets']} (t_rx is the sample clock: one continuous trajectory, nothing resets it)."]
    if r.health is not None:
        h = r.health
        notes.append(f"Health: {h['health']}, alarms {h['alarms']}, resets {h['resets']}, recoveries {h['recoveries']}, "
                     f"fallbacks {h['fallbacks']}, faults {h['faults']} (none expected: one continuous trajectory)")
    if r.top_growth:
        notes.append("tracemalloc top growth: " + "; ".join(r.top_growth))
    return SectionResult("Soak: samples through the service", rows, notes)
