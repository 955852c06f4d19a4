"""`fluxtrack sim-ecu`: the simulated drive ECU on a CAN bus (sim_ecu/ecu.py does the work).

    fluxtrack sim-ecu [--scenario NAME] [bus options] [--clock fast|realtime|lockstep]
                      [--feedback sensored|sensorless] [--compensation] [--drive N] [--fd] [--batch N]
                      [--T-s S] [--duration S] [--seed N] [--print] [--truth-out FILE.csv]

Bus options are python-can's (`-i/--interface`, `-c/--channel`, `--bitrate`, `--fd`, ...; then
python-can's config files and CAN_* environment variables). When nothing is configured anywhere,
the ECU runs on an in-process `virtual` bus and prints what it sends (as `--print`): a first
look that needs nothing. Defaults: scenario im-load-step, clock realtime at the scenario's T_s
(100 us: fine on vcan, udp_multicast and virtual; on a real 500 k / 1 M classic bus, three
frames per sample limit the rate to ~2.5 kS/s: use `--T-s 1e-3`, or CAN FD with `--batch`),
feedback sensored.

Everything is validated (scenario, options, bus) before the first frame; bad input is a
one-line error and exit status 2. SIGINT/SIGTERM stop the loop; the bus is closed, a one-line
summary printed, exit 0.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from dataclasses import replace
from typing import Any

from fluxtrack.core.errors import ConfigError

DEFAULT_SCENARIO = "im-load-step"
PRINT_EVERY = 1000  # --print: one line per this many frames of a per-sample message


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fluxtrack.core.bus import add_bus_arguments

    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME",
                        help=f"scenario name or TOML path (default {DEFAULT_SCENARIO}; see `fluxtrack scenario list`)")
    parser.add_argument("--clock", choices=("fast", "realtime", "lockstep"), default="realtime",
                        help="fast: no pacing; realtime: frames paced at T_s (default); "
                             "lockstep: wait for the estimate of sample k before sending k+1")
    parser.add_argument("--feedback", choices=("sensored", "sensorless"), default="sensored",
                        help="control feedback: the true plant, or the estimator's EST_STATE (default sensored)")
    parser.add_argument("--compensation", action="store_true",
                        help="tau_L feed-forward from the estimator (EST_LOAD, else EST_PARAMS TAU_L)")
    parser.add_argument("--drive", type=int, default=0, metavar="N", help="drive id 0..15 (added to every frame id)")
    parser.add_argument("--batch", type=int, default=None, metavar="N",
                        help="samples per DRIVE_SAMPLE_FD frame, 1..7 (FD only; default 5 on FD, 1 in lockstep)")
    parser.add_argument("--T-s", dest="T_s", type=float, default=None, metavar="S",
                        help="sample period in s, overriding the scenario's (plant and controller re-sampled)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="run length in s (default: the scenario's)")
    parser.add_argument("--seed", type=int, default=None, help="noise seed (default: the scenario's)")
    parser.add_argument("--no-truth", action="store_true", help="do not send SIM_TRUTH")
    parser.add_argument("--e2e-counter", choices=("p01", "nibble16"), default="p01",
                        help="E2E alive counter, as serve's [e2e] counter: p01 = AUTOSAR P01 0..14 (default), "
                             "nibble16 = 0..15")
    parser.add_argument("--print", dest="print_frames", action="store_true",
                        help=f"print decoded frames as they are sent (cyclic ones all, per-sample ones every {PRINT_EVERY}th)")
    parser.add_argument("--lockstep-timeout", type=float, default=1.0, metavar="S",
                        help="lockstep: longest wait for an estimate once they flow (default 1 s)")
    parser.add_argument("--ready-timeout", type=float, default=30.0, metavar="S",
                        help="lockstep: longest wait for the service's first EST_STATUS before sample 0 (default 30 s)")
    parser.add_argument("--truth-out", metavar="FILE.csv", help="write the true trajectory (Trajectory.to_csv format)")
    parser.add_argument("--record-out", metavar="FILE.npz",
                        help="write the per-sample record (measurements, truth, received estimates, timing; see EcuRecord)")
    parser.add_argument("--progress", type=int, default=0, metavar="N",
                        help="print 'progress K N' to stderr every N samples")
    parser.add_argument("--summary", metavar="FILE", help="write the summary as JSON ('-': stdout)")
    add_bus_arguments(parser)


def _bus_config(args: argparse.Namespace) -> tuple[dict[str, Any], bool]:
    """(can.Bus kwargs, True when nothing was configured anywhere and the in-process default is used)."""
    import can.util

    from fluxtrack.core.bus import bus_kwargs_from_args

    kw = bus_kwargs_from_args(args)
    if "interface" in kw:
        return kw, False
    try:
        can.util.load_config(config=dict(kw))
        return kw, False
    except can.CanInterfaceNotImplementedError:
        out = dict(kw)
        out.update(interface="virtual", channel=kw.get("channel") or "fluxtrack")
        return out, True


def _positive(name: str, v: float | None) -> None:
    if v is not None and not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a positive number of seconds, got {v}")


def build(args: argparse.Namespace):
    """Validate everything and build (scenario, settings, bus kwargs, in_process); opens nothing."""
    from fluxtrack.sim_ecu.ecu import EcuConfig
    from fluxtrack.sim_ecu.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    _positive("--T-s", args.T_s)
    _positive("--duration", args.duration)
    _positive("--lockstep-timeout", args.lockstep_timeout)
    _positive("--ready-timeout", args.ready_timeout)
    if args.T_s is not None:
        if args.T_s > 6.5e-3:
            raise ConfigError(f"--T-s {args.T_s} s is longer than DRIVE_STATUS.T_S can carry (6.5 ms)")
        scenario = replace(scenario, T_s=float(args.T_s))
    if args.duration is not None:
        scenario = scenario.shortened(min(float(args.duration), float(scenario.duration)))
    if scenario.n_samples < 1:
        raise ConfigError(f"scenario {scenario.name!r}: no samples to run (duration {scenario.duration} s)")
    for opt, path in (("--truth-out", args.truth_out), ("--record-out", args.record_out), ("--summary", args.summary)):
        if path and path != "-":
            from pathlib import Path

            parent = Path(path).resolve().parent
            if not parent.is_dir():
                raise ConfigError(f"{opt} {path}: directory {parent} does not exist")
    kw, in_process = _bus_config(args)
    fd = bool(kw.get("fd", False))
    batch = args.batch if args.batch is not None else (5 if fd and args.clock != "lockstep" else 1)
    settings = EcuConfig(drive_id=args.drive, clock=args.clock, feedback=args.feedback,
                           compensation=args.compensation, fd=fd, batch=batch, truth=not args.no_truth,
                           lockstep_timeout_s=args.lockstep_timeout, ready_timeout_s=args.ready_timeout,
                           record=bool(args.record_out or args.truth_out), progress_every=max(0, args.progress),
                           e2e_counter=args.e2e_counter)
    settings.validate()
    return scenario, settings, kw, in_process


class _Printer:
    """Decodes and prints the frames seen on a second handle of the bus (--print)."""

    def __init__(self, bus_kwargs: dict[str, Any], drive_id: int, counter_modulo: int) -> None:
        from fluxtrack.dbc.codec import Codec
        from fluxtrack.core.bus import open_bus

        self.codec = Codec.load(drive_id, counter_modulo=counter_modulo)
        self.rx = self.codec.receiver()
        self.bus = open_bus(bus_kwargs)
        self.counts: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sim-ecu-print", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        recv = self.bus.recv
        while not self._stop.is_set():
            msg = recv(0.05)
            if msg is not None:
                self.on_message(msg)
        while (msg := recv(0.0)) is not None:  # what is still queued
            self.on_message(msg)

    def on_message(self, msg) -> None:
        name = self.codec.message_name(msg.arbitration_id)
        if name is None:
            return
        n = self.counts.get(name, 0)
        self.counts[name] = n + 1
        r = self.rx.decode(msg.arbitration_id, msg.data, msg.is_fd)
        if self.codec.per_sample(name) or name == "DRIVE_SAMPLE_FD":
            if n % PRINT_EVERY:
                return
        if not r.ok:
            print(f"{msg.arbitration_id:03x} {name}: rejected {r.detail}", flush=True)
            return
        sigs = self.codec.signal_names(name)
        if r.rows is not None:
            text = f"SEQ={r.values[1]} rows={len(r.rows)} first={' '.join(f'{x:.4g}' for x in r.rows[0])}"
        else:
            text = " ".join(f"{s}={v:.6g}" for s, v in zip(sigs, r.values) if v is not None)
        print(f"{msg.arbitration_id:03x} {name:16s} #{n:<7d} {text}", flush=True)

    def close(self) -> str:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.bus.shutdown()
        return "frames seen: " + ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))


def run(args: argparse.Namespace) -> int:
    from fluxtrack.core.bus import open_bus
    from fluxtrack.sim_ecu.ecu import SimEcu

    scenario, settings, kw, in_process = build(args)
    want_print = args.print_frames or in_process
    if in_process:
        print(f"sim-ecu: no CAN bus configured (options, python-can config, CAN_* env): using the in-process "
              f"virtual bus {kw['channel']!r} and printing what is sent", file=sys.stderr)
    if kw.get("interface") == "virtual":
        kw.setdefault("receive_own_messages", False)
    printer = _Printer(kw, settings.drive_id, settings.counter_modulo) if want_print else None  # a listener first: nothing is missed
    try:
        bus = open_bus(kw)
    except ConfigError:
        if printer is not None:
            printer.close()
        raise
    from fluxtrack.core.bus import enlarge_udp_buffer as _enlarge_udp_buffer

    _enlarge_udp_buffer(bus)  # udp_multicast: our own echoes + the estimates must not overflow 208 kB
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    def progress(k: int, n: int, sm) -> None:
        print(f"progress {k} {n} est {sm.est_received}", file=sys.stderr, flush=True)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ecu = None
    try:
        ecu = SimEcu(scenario, bus, settings, seed=args.seed, progress=progress if settings.progress_every else None)
        summary = ecu.run(stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
        seen = printer.close() if printer is not None else None
    print(summary.line(settings.clock), flush=True)
    if seen:
        print(f"sim-ecu: {seen}", flush=True)
    if ecu.record is not None:
        if args.truth_out:
            ecu.record.trajectory(scenario).to_csv(args.truth_out)
        if args.record_out:
            ecu.record.save(args.record_out)
    if args.summary:
        d = summary.as_dict()
        d.update(clock=settings.clock, feedback=settings.feedback, fd=settings.fd, batch=settings.batch,
                 T_s=scenario.T_s, scenario=scenario.name)
        text = json.dumps(d, indent=1)
        if args.summary == "-":
            print(text, flush=True)
        else:
            with open(args.summary, "w", encoding="utf-8") as f:
                f.write(text)
    if summary.no_service:
        print(f"sim-ecu: error: no EST_STATUS from drive {settings.drive_id}'s service within "
              f"{settings.ready_timeout_s:g} s (--ready-timeout); lockstep sends nothing until the service "
              f"is there: start `fluxtrack serve` on this bus", file=sys.stderr)
        return 1
    return 0
