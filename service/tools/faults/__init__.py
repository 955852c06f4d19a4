"""`fluxtrack faults --out DIR [--quick]`: fault injection and robustness figures.

Sections (service/tools/faults/fault_report.py, pluggable): E2E detection of bit errors and random
corruption (e2e_injection), masquerades, sequence faults through the service's supervision,
estimator health under wrong machine parameters (health_faults), health-check cost. Prints
the Markdown tables and writes DIR/faults.md and DIR/faults.json.
"""

from __future__ import annotations

import argparse
import sys

from fluxtrack.tools.faults import sections as _sections  # noqa: F401  (registers the built-in sections)
from fluxtrack.tools.faults.fault_report import SECTIONS, build, to_markdown, write


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for faults.md and faults.json")
    parser.add_argument("--quick", action="store_true", help="a fast run (< 1 min): fewer trials, shorter runs")
    parser.add_argument("--only", default="", metavar="KEYS",
                        help=f"comma-separated sections to run (of: {', '.join(s.key for s in SECTIONS)})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    from fluxtrack.core.errors import ConfigError

    only = [k for k in (args.only or "").split(",") if k]
    unknown = [k for k in only if k not in {s.key for s in SECTIONS}]
    if unknown:
        raise ConfigError(f"unknown section {unknown[0]!r}; choose from {', '.join(s.key for s in SECTIONS)}")
    chosen = [s for s in SECTIONS if not only or s.key in only]
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(s.cost for s in chosen), desc="faults", unit="", file=sys.stderr,
                   bar_format="{l_bar}{bar}| {elapsed}<{remaining}")

    def progress(key: str, cost: float) -> None:
        if bar is not None:
            bar.set_postfix_str(key)
            bar.update(cost)

    try:
        results = build(quick=args.quick, only=only or None, progress=progress, bars=not args.no_progress)
    finally:
        if bar is not None:
            bar.close()
    md, js = write(results, args.out, meta={"quick": bool(args.quick)})
    print(to_markdown(results))
    print(f"written: {md}, {js}")
    return 0
