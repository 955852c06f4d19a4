"""`fluxtrack serve`: the real-time estimator service on a CAN bus.

    fluxtrack serve [--config fluxtrack.toml] [bus options] [--params machine.toml] [--drive N ...]

Loads and validates the configuration (file + command line), builds the service
(`fluxtrack.runtime.loop.Service`), opens it and runs until SIGINT/SIGTERM or `--duration`;
then the recording is written out, publishers closed, the bus shut down; exit status 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from dataclasses import replace
from typing import Any

from fluxtrack.core import cpus
from fluxtrack.core.bus import add_bus_arguments, bus_kwargs_from_args
from fluxtrack.core.signals import ALGORITHM_IDS
from fluxtrack.runtime.config import apply_overrides, load_config
from fluxtrack.runtime.loop import Service

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="TOML", help="service configuration (default: the shipped fluxtrack.toml)")
    parser.add_argument("--params", metavar="MACHINE.toml", help="machine parameters for every drive (overrides the config)")
    parser.add_argument("--drive", type=int, action="append", metavar="N",
                        help="serve only drive N (repeatable); with one configured drive, serve it as N")
    parser.add_argument("--algorithm", choices=sorted(ALGORITHM_IDS), help="algorithm for every drive")
    parser.add_argument("--record", metavar="FILE", help="record every received frame (.asc .blf .log .csv .trc .mf4; .mcap: with the estimates; .txt is print-only, not replayable)")
    parser.add_argument("--no-zenoh", action="store_true", help="no zenoh session")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--summary", metavar="FILE", help="write the final counters as JSON ('-' = stdout)")
    parser.add_argument("--ready-file", metavar="FILE", help="create FILE once the bus is open, the estimators' workers are ready and the loop runs")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, params=args.params)
    cfg = apply_overrides(cfg, bus=bus_kwargs_from_args(args), drives=args.drive, record=args.record,
                          algorithm=args.algorithm)
    if args.no_zenoh:
        cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False))
    # a real-time loop gets a CPU of its own: everything started from here on stays off it
    loop_cpu, others = cpus.plan(cfg.realtime.loop_cpu)
    if loop_cpu is not None:
        cpus.keep_off(others)
    svc = Service(cfg)
    svc.loop_cpu = loop_cpu
    svc.open()
    svc.wait_ready()  # stf-pso: its worker process started and warmed up before the first frame
    svc.manage_gc()
    if loop_cpu is not None:
        cpus.pin_loop(loop_cpu)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    # the handlers stay until the summary is written: a second SIGTERM during the shutdown (a
    # supervisor repeating itself) must not kill the process between the loop and its summary
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            if args.ready_file:
                open(args.ready_file, "w").close()
            svc.run(stop, duration=args.duration)
        finally:
            svc.close()
        summary = svc.summary()
        if args.summary:
            text = json.dumps(summary, indent=1, default=str)
            if args.summary == "-":
                print(text, flush=True)
            else:
                with open(args.summary, "w", encoding="utf-8") as f:
                    f.write(text)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0
