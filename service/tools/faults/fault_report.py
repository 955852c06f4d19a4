"""The faults report: pluggable sections, each a function returning (title, rows[, notes]).

    SECTIONS: list[Section]         # append yours: register(Section("timeouts", fn, cost))
    build(quick, progress) -> list[SectionResult]
    to_markdown(results) -> str;  write(results, out_dir) -> (faults.md, faults.json)

A section function takes `quick: bool` and returns a `SectionResult` (title, rows: list of
dicts with the same keys, notes: lines printed under the table). `cost` is a relative weight
for the progress bar. A long section with a progress bar of its own is registered with
`own_bar=True`; its function then also takes `bars: bool` (False under `--no-progress`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable


@dataclass
class SectionResult:
    title: str
    rows: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0


@dataclass(frozen=True)
class Section:
    key: str
    fn: Callable[..., SectionResult]
    cost: float = 1.0
    own_bar: bool = False   # fn(quick, bars=...) shows a bar of its own when bars is True


SECTIONS: list[Section] = []


def register(section: Section) -> Section:
    """Add a section (replaces one with the same key)."""
    for i, s in enumerate(SECTIONS):
        if s.key == section.key:
            SECTIONS[i] = section
            return section
    SECTIONS.append(section)
    return section


def build(quick: bool = False, only: list[str] | None = None,
          progress: Callable[[str, float], None] | None = None, bars: bool = True) -> list[SectionResult]:
    out = []
    for s in SECTIONS:
        if only and s.key not in only:
            continue
        t0 = time.perf_counter()
        r = s.fn(quick, bars=bars) if s.own_bar else s.fn(quick)
        r.wall_s = round(time.perf_counter() - t0, 2)
        out.append(r)
        if progress is not None:
            progress(s.key, s.cost)
    return out


def _cell(v: Any) -> str:
    return str(v).replace("|", "\\|")


def table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no rows)\n"
    keys = list(rows[0].keys())
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(_cell(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def to_markdown(results: list[SectionResult], header: str = "# fluxtrack faults report") -> str:
    parts = [header, ""]
    for r in results:
        parts += [f"## {r.title}", "", table(r.rows)]
        parts += [f"- {n}" for n in r.notes]
        parts += ["", f"_({r.wall_s} s)_", ""]
    return "\n".join(parts)


def write(results: list[SectionResult], out_dir: str | Path, meta: dict[str, Any] | None = None) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "faults.md"
    js = out / "faults.json"
    md.write_text(to_markdown(results))
    js.write_text(json.dumps({"meta": meta or {}, "sections": [asdict(r) for r in results]}, indent=1, default=str))
    return md, js
