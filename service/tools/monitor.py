"""`fluxtrack monitor`: a live terminal view of what fluxtrack services publish on zenoh.

    fluxtrack monitor                          # all drives, via tcp/127.0.0.1:7447, until Ctrl-C
    fluxtrack monitor --connect tcp/10.0.0.5:7447 3
    fluxtrack monitor --once --json 0          # first estimate/params/status of drive 0, as JSON
    fluxtrack monitor --duration 5 --json      # what arrived in 5 s, as JSON

The monitor opens its own zenoh session (client mode by default, no listening, multicast
scouting off) connected to the given endpoint(s): a service in peer mode or a router. It
subscribes to `<prefix>/<drive>/{estimate,params,status}` and to the liveliness tokens
`<prefix>/<drive>/alive`, and redraws a plain-ANSI table a few times a second.

--once: stop when the drive (or, without DRIVE, some drive) has sent an estimate, params and a
status, or after --timeout; --duration: stop after S seconds. Either prints what was received
(a table, or one JSON object with --json) and exits 0 if any estimate arrived, 1 otherwise.
Live with --json: one JSON object per refresh (JSON lines). --mcap FILE records what arrives, as
the Foxglove bridge logs it (`fluxtrack.tools.foxglove_bridge`: same topics, schemas, log times).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import signal
import sys
import threading
import time
from typing import Any, TextIO

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.zenoh_config import DEFAULT_ENDPOINT, zenoh_config_from_dict
from fluxtrack.tools.zenoh_view import close_session, open_session, parse_key, subscribe

RATE_WINDOW_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("drive", nargs="?", type=int, metavar="DRIVE", help="drive id to show (default: all)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--mode", choices=("client", "peer"), default="client",
                        help="zenoh session mode of the monitor (default client)")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="zenoh JSON5 config merged underneath (credentials, TLS)")
    parser.add_argument("--key-prefix", default="fluxtrack", help="key prefix of the services (default fluxtrack)")
    parser.add_argument("--interval", type=float, default=0.25, help="refresh period in s (default 0.25)")
    parser.add_argument("--once", action="store_true", help="print the first complete set received, then exit")
    parser.add_argument("--duration", type=float, metavar="S", help="collect for S seconds, print, exit")
    parser.add_argument("--timeout", type=float, default=5.0, help="--once gives up after this many s (default 5)")
    parser.add_argument("--json", action="store_true", help="JSON output instead of the table")
    parser.add_argument("--mcap", metavar="FILE",
                        help="also record what arrives into an MCAP file (the Foxglove bridge's topics and schemas)")


class MonitorState:
    """What has been received, per drive; fed from zenoh's threads, read by the display."""

    def __init__(self, prefix: str, drive: int | None) -> None:
        self.prefix = prefix
        self.drive = drive
        self.lock = threading.Lock()
        self.drives: dict[int, dict[str, Any]] = {}
        self.t0 = time.monotonic()

    def _entry(self, d: int) -> dict[str, Any]:
        e = self.drives.get(d)
        if e is None:
            e = self.drives[d] = {
                "alive": None, "estimate": None, "params": None, "status": None,
                "received": {"estimate_msgs": 0, "estimate_samples": 0, "params": 0, "status": 0, "bad": 0},
                "dropped": 0, "last_rx": None, "_arrivals": collections.deque(),
            }
        return e

    def _drive_of(self, key: str) -> tuple[int, str] | None:
        return parse_key(self.prefix, key, self.drive)

    def on_sample(self, sample: Any) -> None:
        where = self._drive_of(str(sample.key_expr))
        if where is None:
            return
        d, leaf = where
        now = time.monotonic()
        with self.lock:
            e = self._entry(d)
            try:
                body = json.loads(sample.payload.to_bytes())
            except ValueError:
                e["received"]["bad"] += 1
                return
            e["last_rx"] = now
            if leaf == "estimate" and isinstance(body, dict) and isinstance(body.get("samples"), list):
                samples = body["samples"]
                e["received"]["estimate_msgs"] += 1
                e["received"]["estimate_samples"] += len(samples)
                e["dropped"] = body.get("dropped", e["dropped"])
                if samples:
                    e["estimate"] = samples[-1]
                arr = e["_arrivals"]
                arr.append((now, len(samples)))
                while arr and arr[0][0] < now - RATE_WINDOW_S:
                    arr.popleft()
            elif leaf in ("params", "status") and isinstance(body, dict):
                e[leaf] = body
                e["received"][leaf] += 1

    def on_liveliness(self, sample: Any) -> None:
        where = self._drive_of(str(sample.key_expr))
        if where is None or where[1] != "alive":
            return
        import zenoh

        with self.lock:
            self._entry(where[0])["alive"] = sample.kind == zenoh.SampleKind.PUT

    def complete(self) -> bool:
        """--once condition: the selected drive (or some drive) has estimate, params and status."""
        with self.lock:
            return any(
                e["estimate"] is not None and e["params"] is not None and e["status"] is not None
                for e in self.drives.values()
            )

    def any_estimate(self) -> bool:
        with self.lock:
            return any(e["received"]["estimate_msgs"] > 0 for e in self.drives.values())

    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        out: dict[str, Any] = {}
        with self.lock:
            for d in sorted(self.drives):
                e = self.drives[d]
                arr = [a for a in e["_arrivals"] if a[0] >= now - RATE_WINDOW_S]
                span = min(RATE_WINDOW_S, now - self.t0) or 1e-9
                out[str(d)] = {
                    "alive": e["alive"],
                    "estimate": e["estimate"],
                    "params": e["params"],
                    "status": e["status"],
                    "received": dict(e["received"]),
                    "rates_hz": {
                        "estimate_msgs": len(arr) / span,
                        "estimate_samples": sum(n for _, n in arr) / span,
                    },
                    "dropped": e["dropped"],
                    "age_s": None if e["last_rx"] is None else now - e["last_rx"],
                }
        alive = [int(d) for d, v in out.items() if v["alive"]]
        return {"elapsed_s": now - self.t0, "alive": alive, "drives": out}


def _f(x: Any, fmt: str = "{:9.3f}", width: int = 9) -> str:
    if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x):
        return fmt.format(x)
    return "-".rjust(width)


def render(snap: dict[str, Any], endpoints: list[str]) -> str:
    lines = [
        f"fluxtrack monitor  {' '.join(endpoints)}  {snap['elapsed_s']:6.1f} s  "
        f"alive: {' '.join(map(str, snap['alive'])) or '-'}",
        "",
        "drive alive state      w_M rad/s  w_m rad/s   theta_e    psi_r Wb  tau_L N m   lambda   est/s  msg/s dropped   age s",
    ]
    for d, v in snap["drives"].items():
        e = v["estimate"] or {}
        alive = {True: "yes", False: "NO", None: "?"}[v["alive"]]
        lines.append(
            f"{d:>5} {alive:>5} {str(e.get('state', '-')):<9}"
            f"{_f(e.get('w_M'), '{:11.3f}', 11)}{_f(e.get('w_m'), '{:11.3f}', 11)}{_f(e.get('theta_e'), '{:10.4f}', 10)}"
            f"{_f(e.get('psi_r'), '{:12.4f}', 12)}{_f(e.get('tau_L'), '{:11.3f}', 11)}{_f(e.get('lambda'), '{:9.4f}', 9)}"
            f"{v['rates_hz']['estimate_samples']:8.1f}{v['rates_hz']['estimate_msgs']:7.1f}{v['dropped']:8d}"
            f"{_f(v['age_s'], '{:8.2f}', 8)}"
        )
    lines += ["", "drive algorithm  speed_ref   R_s ohm      L_s H   J kg m^2   latency us p50/p99    counters"]
    for d, v in snap["drives"].items():
        p = v["params"] or {}
        s = v["status"] or {}
        lat = s.get("latency_us") or {}
        p50 = lat.get("p50", lat.get("median"))
        p99 = lat.get("p99", lat.get("max"))
        counters = s.get("counters") or {}
        ctext = " ".join(f"{k}={c}" for k, c in list(counters.items())[:6])
        lines.append(
            f"{d:>5} {str(s.get('algorithm', '-')):<10} {str(s.get('speed_ref', '-')):<9}"
            f"{_f(p.get('R_s'), '{:10.4f}', 10)}{_f(p.get('L_s'), '{:11.5f}', 11)}{_f(p.get('J'), '{:11.5f}', 11)}"
            f"  {_f(p50, '{:8.1f}', 8)} /{_f(p99, '{:8.1f}', 8)}    {ctext}"
        )
    if not snap["drives"]:
        lines.append("(nothing received yet)")
    return "\n".join(lines)


def _open_session(args: argparse.Namespace) -> Any:
    return open_session(args.connect, args.mode, args.zenoh_config)


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    if args.drive is not None and args.drive < 0:
        raise ConfigError(f"drive id must be >= 0, got {args.drive}")
    if args.interval <= 0 or (args.duration is not None and args.duration < 0) or args.timeout <= 0:
        raise ConfigError("--interval and --timeout must be > 0, --duration >= 0")
    prefix = zenoh_config_from_dict({"key_prefix": args.key_prefix}).key_prefix
    state = MonitorState(prefix, args.drive)
    endpoints = args.connect or [DEFAULT_ENDPOINT]
    on_sample, on_liveliness, recorder = state.on_sample, state.on_liveliness, None
    if args.mcap:
        from fluxtrack.tools.foxglove_bridge import Relay

        recorder = Relay.to_mcap(prefix, args.mcap, args.drive)
        on_sample, on_liveliness = _both(state.on_sample, recorder.on_sample), _both(state.on_liveliness, recorder.on_liveliness)
    session = _open_session(args)
    subs: list[Any] = []
    old_term = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM ends like Ctrl-C: the MCAP file is closed
    try:
        subs = subscribe(session, prefix, args.drive, on_sample, on_liveliness)
        finite = args.once or args.duration is not None
        deadline = time.monotonic() + (args.duration if args.duration is not None else args.timeout)
        live_view = not finite and not args.json and out.isatty()
        while True:
            now = time.monotonic()
            if finite and (now >= deadline or (args.once and state.complete())):
                break
            if not finite:
                snap = state.snapshot()
                if args.json:
                    out.write(json.dumps(snap) + "\n")
                else:
                    out.write(("\x1b[H\x1b[2J" if live_view else "") + render(snap, endpoints) + "\n\n")
                out.flush()
            time.sleep(min(args.interval, max(0.0, deadline - now)) if finite else args.interval)
        snap = state.snapshot()
        out.write((json.dumps(snap, indent=1) if args.json else render(snap, endpoints)) + "\n")
        out.flush()
        return 0 if state.any_estimate() else 1
    finally:
        signal.signal(signal.SIGTERM, old_term)
        close_session(session, subs)
        if recorder is not None:
            recorder.close()


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _both(a: Any, b: Any) -> Any:
    def call(sample: Any) -> None:
        a(sample)
        b(sample)

    return call
