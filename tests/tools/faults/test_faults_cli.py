"""`fluxtrack faults` as a real process: tables printed and written; bad options -> exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def _run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "fluxtrack.cli", "faults", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_faults_quick_sections_written(tmp_path):
    p = _run("--out", str(tmp_path), "--quick", "--only", "masquerade,sequence", "--no-progress")
    assert p.returncode == 0, p.stderr
    md = (tmp_path / "faults.md").read_text()
    assert "## E2E: masquerade" in md and "## E2E: sequence faults" in md and "## E2E: masquerade" in p.stdout
    data = json.loads((tmp_path / "faults.json").read_text())
    titles = [s["title"] for s in data["sections"]]
    assert len(titles) == 2
    mask = data["sections"][0]["rows"][0]
    assert mask["accepted"] == 0 and mask["trials"] > 0
    seq = {r["fault"]: r for r in data["sections"][1]["rows"]}
    assert seq["repeat"]["stale accepted"] == 0 and seq["corrupt x1"]["worst state"] == "valid"


def test_faults_unknown_section_is_a_usage_error(tmp_path):
    p = _run("--out", str(tmp_path), "--only", "nope")
    assert p.returncode == 2
    assert "unknown section 'nope'" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_no_progress_reaches_a_section_with_its_own_bar():
    # the soak's 10^7-sample bar obeys --no-progress like the report's own bar
    from fluxtrack.tools.faults import fault_report, sections  # noqa: F401  (registers the shipped sections)
    from fluxtrack.tools.faults.fault_report import SECTIONS, Section, SectionResult, build, register

    assert next(s for s in SECTIONS if s.key == "soak").own_bar
    seen: list[bool] = []

    def probe(quick: bool, bars: bool = True) -> SectionResult:
        seen.append(bars)
        return SectionResult("probe", [])

    register(Section("probe-bars", probe, own_bar=True))
    try:
        build(quick=True, only=["probe-bars"], bars=False)
        build(quick=True, only=["probe-bars"])
    finally:
        SECTIONS[:] = [s for s in SECTIONS if s.key != "probe-bars"]
    assert seen == [False, True]
