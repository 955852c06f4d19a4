"""`fluxtrack scenario list` / `fluxtrack scenario run NAME --compare A,B --out DIR`

The offline scenario runner: each (algorithm, variant) through the closed loop
(`fluxtrack.tools.closed_loop.run_closed_loop`), then a report
(`fluxtrack.tools.scenario_report`) written to DIR: report.md, metrics.json and PNG plots.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from fluxtrack.core.errors import ConfigError
from fluxtrack.estimators import base as est_base
from fluxtrack.tools.closed_loop import VARIANTS, check_run, default_variants, load, run_closed_loop, scenario_names


def _csv_list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="scenario_cmd", metavar="{list,run}", required=True)
    sub.add_parser("list", help="list the scenarios", description="list the scenarios")
    p = sub.add_parser("run", help="run a scenario with estimators in the loop and write a report",
                       description="run a scenario with estimators in the loop and write a report")
    p.add_argument("name", metavar="NAME", help="scenario name (see `fluxtrack scenario list`)")
    p.add_argument("--compare", type=_csv_list, default=None, metavar="A,B,...",
                   help="algorithms to compare (default: every algorithm for the scenario's machine type)")
    p.add_argument("--variant", type=_csv_list, default=None, metavar="V,...",
                   help=f"control variants: {', '.join(VARIANTS)} (default: sensored,sensorless[,sensorless-comp for PMSM])")
    p.add_argument("--out", required=True, metavar="DIR", help="report directory (created)")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: the scenario's)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="run length in s (default: the scenario's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-encoder", action="store_true",
                   help="do not pass the encoder speed to the estimators (Sample.w_M_meas; the stf-pso tracker "
                        "then compares with its own estimate). The sensorless controller never sees it either way.")


def run(args: argparse.Namespace) -> int:
    if args.scenario_cmd == "list":
        for name in scenario_names():
            sc = load(name)
            desc = getattr(sc, "description", "") or ""
            print(f"{name:28s} {sc.params.type:9s} {float(sc.duration):6g} s  {desc}")
        return 0
    scenario = load(args.name)
    mtype = scenario.params.type
    algorithms = args.compare or est_base.names(mtype)
    variants = args.variant or default_variants(mtype)
    check_run(scenario, algorithms, variants)
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot create the report directory: {exc.strerror}") from None
    from fluxtrack.tools import scenario_report as report

    results = []
    for v in variants:
        for a in algorithms:
            r = run_closed_loop(scenario, a, v, seed=args.seed, progress=not args.no_progress, duration=args.duration,
                                encoder=not args.no_encoder)
            results.append(r)
    summary = report.write_report(results, out, scenario)
    print(summary["table"])
    print(f"report: {out / 'report.md'}")
    return 0
