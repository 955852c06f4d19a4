"""deploy/: the systemd unit is one systemd itself accepts (every key known, in its section)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "deploy" / "systemd" / "fluxtrack.service"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_unit_verifies_clean(tmp_path):
    # the unit names /opt/fluxtrack's console script; point it at one that exists here
    text = UNIT.read_text().replace("/opt/fluxtrack/bin/fluxtrack", sys.executable)
    unit = tmp_path / "fluxtrack.service"
    unit.write_text(text)
    out = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)],
                         capture_output=True, text=True, timeout=60)
    problems = [line for line in (out.stdout + out.stderr).splitlines() if str(unit) in line or "fluxtrack.service" in line]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr


def test_systemd_unit_runs_the_loop_under_fifo_and_restarts_on_failure():
    keys = dict(line.split("=", 1) for line in UNIT.read_text().splitlines() if "=" in line and not line.startswith("#"))
    assert keys["CPUSchedulingPolicy"] == "fifo" and 1 <= int(keys["CPUSchedulingPriority"]) < 50
    assert keys["Restart"] == "on-failure" and keys["KillSignal"] == "SIGTERM"
    assert keys["ExecStart"].split()[1:3] == ["serve", "--config"]
