"""`fluxtrack bench`: every speed figure of the project, measured in one run.

Each part lives beside the code it measures (`service/tools/bench/codec.py`, `service/tools/bench/plant.py`,
`service/tools/bench/im.py`, `pmsm_bench.py`, `service/tools/bench/zenoh.py`,
`service/tools/bench/service.py`); this module runs them in order, prints one table of medians with
the targets, and with `--json` prints one JSON object whose keys are stable (outside tools
read them). The machines are shared and noisy: every figure is a median of repeats, and the
comparisons (fast codec vs cantools, kernel vs numpy/filterpy EKF, service vs bare echo) are
ratios measured in the same run.

Two parts reporting the same key is an error (`DuplicateFigure`), never a silent first-wins.
The SocketCAN figures come from the vcan tier (tests/vcan/test_vcan_bench.py, in the VM where
the kernel has no CAN), which writes them to a JSON file (`vcan_json_path()`); `fluxtrack bench`
merges that file when it is present (`vcan_bench_file` names it, `vcan_loadavg` its load), under
the same no-duplicates rule.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

# (key, target, "max" = at most / "min" = at least, unit, what)
TARGETS: list[tuple[str, float, str, str, str]] = [
    ("decode_ratio", 10.0, "min", "x", "fast decode + E2E of DRIVE_SAMPLE vs cantools decode"),
    ("induction_sample_us", 20.0, "max", "us", "IM plant + FOC per sample"),
    ("pmsm_sample_us", 20.0, "max", "us", "PMSM plant + FOC per sample"),
    ("stf_step_us", 3.0, "max", "us", "one STF step (5 states) from Python"),
    ("ekf_pmsm_step_us", 2.0, "max", "us", "one PMSM EKF step from Python"),
    ("replay_samples_per_s", 1e6, "min", "1/s", "batch replay, kernel only"),
    ("pso_round_s", 0.5, "max", "s", "one PSO round, 50 x 200 on a 1000-sample window"),
    ("pso_round_warm_s", 0.025, "max", "s", "warm PSO round, realtime preset (50 x 10): within the 25 ms between rounds at 10 kHz"),
    ("service_samples_per_s", 8000.0, "min", "1/s", "service minimal (STF, no zenoh), udp_multicast"),
    ("service_shipped_samples_per_s", 10000.0, "min", "1/s",
     "service shipped (stf-pso, health, zenoh, ENCODER + SAMPLE), udp_multicast"),
    ("service_fd_samples_per_s", 20000.0, "min", "1/s", "service, FD batches"),
    ("service_latency_p99_us", 1000.0, "max", "us", "input frame -> EST_STATE, p99 at 1 kHz"),
    ("throughput_vs_echo", 0.5, "min", "x", "service minimal vs python-can's bare echo, udp_multicast"),
    ("roundtrip_p99_10khz_us", 1000.0, "max", "us", "shipped at 10 kHz, feeder round trip p99 (quiet machine)"),
    ("vcan_service_vs_python_can_echo", 0.5, "min", "x", "service minimal vs python-can's bare echo, socketcan"),
    ("zenoh_overhead_pct", 10.0, "max", "%", "zenoh publishing added to the per-sample cost"),
    ("foxglove_bridge_cpu_16_drives_pct", 5.0, "max", "%", "fluxtrack foxglove: 16 drives at 100 Hz, CPU of one core"),
    ("stf_pso_serve_done_vs_due", 0.95, "min", "x", "serve at 10 kHz, 20 s: PSO rounds done / due"),
    ("stf_pso_serve_p99_vs_stf", 1.5, "max", "x", "serve at 10 kHz: loop p99 latency, stf-pso / stf"),
    ("vcan_service_vs_fast_echo", 0.0, "min", "x", "service minimal vs the fast-path echo, socketcan (reported)"),
    ("overload_5x_accounted", 0.99, "min", "x", "5x flood: (processed + lost + shed) / sent"),
    ("overload_5x_published_age_max_us", 500.0, "max", "us", "5x flood: oldest estimate published (max_age 5 T_s)"),
    ("overload_5x_recover_ms", 100.0, "max", "ms", "after the 5x flood: first valid EST_LOAD"),
    ("overload_2x_recover_ms", 100.0, "max", "ms", "after the 2x flood: first valid EST_LOAD"),
]


@dataclass(frozen=True)
class Part:
    name: str
    run: Callable[[bool], dict[str, Any]]
    what: str


def _codec(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.codec import bench_codec

    return bench_codec(n=2000 if quick else 10000, repeats=5 if quick else 9)


def _plant(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.plant import bench_plant

    return bench_plant(n=1000 if quick else 5000, repeats=3 if quick else 7)


def _im(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.im import bench_im

    return bench_im(quick=quick)


def _im_realtime(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.im import bench_stf_pso_realtime

    return bench_stf_pso_realtime(quick=quick)


def _pmsm(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.pmsm import bench_pmsm

    if quick:
        return bench_pmsm(n_step=5000, n_batch=50000, repeats=3)
    return bench_pmsm()


def _service(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.service import bench_service

    if quick:
        return bench_service(n=4000, repeats=1, latency_samples=1000, latency_10khz_samples=2000)
    return bench_service()


def _serve_pso(quick: bool) -> dict[str, Any]:
    from fluxtrack.tools.bench.service import bench_serve_pso

    return bench_serve_pso(quick=quick)


PARTS: list[Part] = [
    Part("codec", _codec, "frame codec (fast path vs cantools)"),
    Part("plant", _plant, "sim ECU plant + FOC"),
    Part("im", _im, "induction-machine filters and PSO"),
    Part("im-rt", _im_realtime, "stf-pso per-step cost while PSO rounds run (thread vs sync)"),
    Part("pmsm", _pmsm, "PMSM EKF"),
    Part("service", _service, "service between processes, and a bare echo"),
    Part("serve-pso", _serve_pso, "serve at 10 kHz for 20 s: stf vs stf-pso (rounds due/done, round CPU, p99)"),
    Part("zenoh", lambda quick: {}, "zenoh publishing cost (needs the service figure)"),
    Part("foxglove", lambda quick: __import__("fluxtrack.tools.bench.foxglove", fromlist=["bench_foxglove"]).bench_foxglove(
        seconds=3.0 if quick else 10.0, windows=1 if quick else 3), "fluxtrack foxglove: CPU with 16 drives at 100 Hz and a subscribed client"),
    Part("overload", lambda quick: {}, "floods at 2x and 5x the service's capacity (needs the service figure)"),
    Part("record", lambda quick: __import__("fluxtrack.tools.bench.record", fromlist=["bench_record"]).bench_record(
        n=3000 if quick else 8000, repeats=3 if quick else 5), "the loop's per-frame p99 with the CAN recording on vs off"),
    Part("hardening", lambda quick: __import__("fluxtrack.tools.bench.hardening", fromlist=["bench_guard"]).bench_guard(
        n=5000 if quick else 20000, repeats=5 if quick else 9), "per-sample cost of BusGuard (+ health monitor) vs bare"),
]


def _zenoh(quick: bool, baseline_us: float | None) -> dict[str, Any]:
    from fluxtrack.tools.bench.zenoh import bench_zenoh

    return bench_zenoh(baseline_us=baseline_us, n=5000 if quick else 20000, repeats=3 if quick else 7)


def run_all(only: set[str] | None, quick: bool, progress: bool) -> dict[str, Any]:
    """Run the chosen parts; returns the flat figure dict (plus `bench_parts_s`)."""
    figures: dict[str, Any] = {}
    elapsed: dict[str, float] = {}
    for part in PARTS:
        if only and part.name not in only:
            continue
        t0 = time.perf_counter()
        if progress:
            print(f"bench: {part.name:8s} {part.what} ...", file=sys.stderr, flush=True)
        if part.name == "overload":
            from fluxtrack.tools.bench.overload import bench_overload

            rate = figures.get("service_samples_per_s")
            result = bench_overload(rate if isinstance(rate, (int, float)) and rate > 0 else 10000.0,
                                    duration_s=2.0 if quick else 10.0)
        elif part.name == "zenoh":
            rate = figures.get("service_samples_per_s")
            baseline = 1e6 / rate if isinstance(rate, (int, float)) and rate > 0 else None
            result = _zenoh(quick, baseline)
        else:
            result = part.run(quick)
        merge(figures, result, part.name)
        elapsed[part.name] = round(time.perf_counter() - t0, 2)
    vcan = vcan_json_path()
    if vcan.is_file():
        data = json.loads(vcan.read_text())
        merge(figures, {k: v for k, v in data.items()}, f"vcan tier ({vcan})")
        figures["vcan_bench_file"] = str(vcan)
    figures["bench_parts_s"] = elapsed
    return figures


class DuplicateFigure(RuntimeError):
    pass


def merge(figures: dict[str, Any], result: dict[str, Any], source: str) -> None:
    """Add a part's figures; a key another part already reported is an error."""
    clash = sorted(set(result) & set(figures))
    if clash:
        raise DuplicateFigure(f"bench: {source} reports {', '.join(clash)} already reported by another part")
    figures.update(result)
    for k in result:
        _SOURCE[k] = source


_SOURCE: dict[str, str] = {}


def vcan_json_path() -> Path:
    """Where the vcan tier writes its figures: $FLUXTRACK_VCAN_BENCH_JSON, else the VM's
    read-write share (<cache>/rw/vcan-bench.json, the same path in the guest and on the host)."""
    env = os.environ.get("FLUXTRACK_VCAN_BENCH_JSON")
    if env:
        return Path(env)
    rundir = os.environ.get("FLUXTRACK_VM_RUNDIR")  # in the guest: <cache>/rw/runs/<id>
    if rundir:
        return Path(rundir).parent.parent / "vcan-bench.json"
    return Path(os.environ.get("FLUXTRACK_VM_CACHE") or "/var/cache/fluxtrack/vcan-vm") / "rw" / "vcan-bench.json"


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if value == 0 or not math.isfinite(value):
            return str(value)
        mag = abs(value)
        if mag >= 1e5:
            return f"{value:,.0f}"
        if mag >= 100:
            return f"{value:.1f}"
        return f"{value:.3g}"
    return str(value)


def targets_table(figures: dict[str, Any]) -> str:
    lines = ["| figure | measured | target | met | what |", "| --- | ---: | ---: | :---: | --- |"]
    for key, target, sense, unit, what in TARGETS:
        if key not in figures:
            continue
        v = figures[key]
        bound = ">=" if sense == "min" else "<="
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            # a figure whose runs broke their rule (e.g. a sample lost) is failed, not a rate
            lines.append(f"| `{key}` | FAILED | {bound} {_fmt(float(target))} {unit} | NO | {what} |")
            continue
        ok = (v >= target) if sense == "min" else (v <= target)
        lines.append(f"| `{key}` | {_fmt(v)} {unit} | {bound} {_fmt(float(target))} {unit} | "
                     f"{'yes' if ok else 'NO'} | {what} |")
    return "\n".join(lines)


def all_figures_table(figures: dict[str, Any]) -> str:
    lines = ["| key | value |", "| --- | ---: |"]
    for key in sorted(figures):
        if key == "bench_parts_s":
            continue
        lines.append(f"| `{key}` | {_fmt(figures[key])} |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    parser.add_argument("--quick", action="store_true", help="fewer samples and repeats (a smoke run)")
    parser.add_argument("--only", default=None,
                        help=f"comma-separated parts to run: {','.join(p.name for p in PARTS)}")


def run(args: argparse.Namespace) -> int:
    from fluxtrack.core.errors import ConfigError

    only = None
    if args.only:
        only = {s.strip() for s in args.only.split(",") if s.strip()}
        unknown = sorted(only - {p.name for p in PARTS})
        if unknown:
            raise ConfigError(f"unknown bench part {unknown[0]!r}; choose from {', '.join(p.name for p in PARTS)}")
    figures = run_all(only, args.quick, progress=not args.json)
    if args.json:
        print(json.dumps(figures, sort_keys=True, default=str))
    else:
        print("Targets (medians; ratios measured in the same run):\n")
        print(targets_table(figures))
        print("\nAll figures:\n")
        print(all_figures_table(figures))
        print(f"\nparts (s): {figures['bench_parts_s']}")
    return 0
