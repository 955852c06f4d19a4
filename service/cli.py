"""The `fluxtrack` command line: one console script, one module per subcommand.

Each subcommand module exposes `add_arguments(parser)` and `run(args) -> int`; it is imported
only when its command runs, so `fluxtrack --help` stays fast and one broken optional
dependency cannot take every command down.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from fluxtrack.core.errors import ConfigError

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "sim-ecu": ("fluxtrack.sim_ecu.cli", "run the simulated drive ECU on a CAN bus"),
    "serve": ("fluxtrack.runtime.serve", "run the estimator service against a CAN bus"),
    "demo": ("fluxtrack.tools.demo", "closed hardware-in-the-loop demo: sim ECU + service, summary and plots"),
    "scenario": ("fluxtrack.tools.scenario_runner", "offline scenario runner (estimators in the loop, as fast as possible)"),
    "replay": ("fluxtrack.tools.replay", "run an estimator over a CSV or CAN log and write estimates"),
    "monitor": ("fluxtrack.tools.monitor", "live terminal view of estimates published on zenoh"),
    "plot": ("fluxtrack.tools.plot", "PNG plots of a recorded session (MCAP, MF4, CAN log, estimates CSV)"),
    "foxglove": ("fluxtrack.tools.foxglove_bridge", "serve the zenoh estimates to Foxglove (WebSocket, MCAP)"),
    "bench": ("fluxtrack.tools.bench.suite", "benchmarks: codec, plant, filters, PSO, service"),
    "faults": ("fluxtrack.tools.faults", "fault-injection and robustness report"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="fluxtrack",
        description="Sensorless speed, flux and position estimation for electric drives over CAN.",
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers: dict[str, argparse.ArgumentParser] = {}
    for name, (_, help_text) in COMMANDS.items():
        subparsers[name] = sub.add_parser(name, help=help_text, description=help_text)
    return parser, subparsers


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, subparsers = build_parser()
    # Only the chosen command's module is imported and asked for its arguments.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    module = None
    if chosen in COMMANDS:
        try:
            module = importlib.import_module(COMMANDS[chosen][0])
        except ModuleNotFoundError as exc:
            print(f"fluxtrack: error: command {chosen!r} is not available: {exc}", file=sys.stderr)
            return 2
        module.add_arguments(subparsers[chosen])
    args = parser.parse_args(argv)
    if args.version:
        from fluxtrack import __version__

        print(f"fluxtrack {__version__}")
        return 0
    if module is None:
        parser.print_help()
        return 2
    try:
        return int(module.run(args) or 0)
    except ConfigError as exc:
        print(f"fluxtrack {chosen}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
