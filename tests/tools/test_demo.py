"""`fluxtrack demo`: sim ECU + the real service closed over CAN, lockstep, sensorless.

The HIL run must be the offline runner's closed loop with the CAN path modelled (same numbers,
any machine), and the plain offline runner's within the stated tolerance where only CAN
quantisation differs (PMSM: the estimator publishes from sample 0, no start-up feedback):
pmsm-load-step, classic CAN, max |dw_M| <= 0.05 rad/s, RMS <= 0.02 rad/s (measured 0.017 /
0.007 over 0.3 s; FD 0.008 / 0.003). The induction machine's first ~100 samples (estimator
INIT, not published) run on the drive's start-up feedback: its difference to the plain offline
run is then that of two start-ups of a sensorless loop, reported by the demo, not bounded here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
W_MAX_TOL, W_RMS_TOL = 0.05, 0.02  # rad/s, PMSM HIL vs plain offline (see the module doc)
SAME_TOL = 1e-9                   # HIL vs offline with the CAN path modelled


def _demo(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "fluxtrack.cli", "demo", "--no-progress", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _check(out: Path, stdout: str, n: int, pmsm: bool) -> dict:
    s = json.loads((out / "summary.json").read_text())
    ecu = s["ecu"]
    assert ecu["samples"] == n and ecu["lockstep_timeouts"] == 0 and not ecu["no_service"]
    # every sample answered (EST_LOAD), every one after the estimator's INIT got its estimate
    assert ecu["load_received"] == n and ecu["est_rejected"] == 0
    assert ecu["est_received"] == n - s["samples_without_estimate"]
    if pmsm:
        assert s["samples_without_estimate"] == 0
    else:
        assert 0 < s["samples_without_estimate"] < n // 10
    c = s["service"]["drives"]["0"]["counters"]
    assert c["e2e_errors"] == 0 and c["samples_lost"] == 0
    assert s["vs_can_path"]["w_M_max"] <= SAME_TOL and s["vs_can_path"]["u_s_max"] <= SAME_TOL
    assert s["vs_can_path"]["i_s_max"] <= SAME_TOL
    # ... and the difference is real (quantisation is not zero): the comparison is not vacuous
    assert s["vs_offline"]["w_M_max"] > 1e-6
    if pmsm:
        assert s["vs_offline"]["w_M_max"] <= W_MAX_TOL and s["vs_offline"]["w_M_rms"] <= W_RMS_TOL
    assert (out / "demo-speed.png").stat().st_size > 10_000
    assert "| all |" in stdout and "E2E errors at the service 0" in stdout
    return s


@pytest.mark.netns
def test_demo_lockstep_two_processes_in_netns(tmp_path):
    from fluxtrack.tools.demo import _netns_reason

    why = _netns_reason()
    if why:
        pytest.skip(f"needs a private network namespace: {why}")
    out = tmp_path / "demo"
    r = _demo("--transport", "netns", "--scenario", "pmsm-load-step", "--duration", "0.2", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "udp_multicast in a private network namespace" in r.stdout
    s = _check(out, r.stdout, 2000, pmsm=True)
    # no --algorithm: the PMSM scenario's machine default, on both sides of the bus
    assert s["algorithm"] == "pmsm-ekf" and s["service"]["drives"]["0"]["algorithm"] == "pmsm-ekf"


def test_demo_lockstep_in_process_virtual_fd(tmp_path):
    out = tmp_path / "demo"
    r = _demo("--transport", "virtual", "--fd", "--duration", "0.15", "--algorithm", "stf", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "virtual bus in one process" in r.stdout
    s = _check(out, r.stdout, 1500, pmsm=False)
    assert s["fd"] is True


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "no-such"], "unknown scenario"),
    (["--algorithm", "pmsm-ekf"], "not one for induction"),
    (["--scenario", "pmsm-load-step", "--algorithm", "stf"], "algorithm 'stf' is not one for pmsm machines"),
    (["--batch", "3"], "--batch needs --fd"),
    (["--compensation"], "PMSM"),
])
def test_demo_bad_input(tmp_path, args, needle):
    out = tmp_path / "never"
    r = _demo(*args, "--out", str(out), timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fluxtrack demo: error:") and needle in lines[0], r.stderr
    assert not out.exists()  # nothing started, nothing written


@pytest.mark.parametrize("scenario, default", [("im-load-step", "stf-pso"), ("pmsm-load-step", "pmsm-ekf")])
def test_demo_without_algorithm_runs_the_machines_default(tmp_path, scenario, default):
    """As serve and replay: no --algorithm is the scenario machine's default, and the service
    config the demo writes names it (so serve never sees an algorithm of another machine)."""
    import argparse
    import tomllib

    from fluxtrack.tools import demo

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    plan = demo._plan(parser.parse_args(["--scenario", scenario, "--out", str(tmp_path)]))
    assert plan.algorithm == default
    cfg = tomllib.loads(demo._service_config(plan, {"interface": "virtual", "channel": "x"}))
    assert cfg["drive"][0]["algorithm"] == default
    # the ECU's encoder reaches the estimator, as in the shipped config
    assert cfg["input"]["speed"]["w_M"] == {"message": "DRIVE_ENCODER", "signal": "W_M"}


def test_demo_deadline_stops_the_run_reports_it_and_exits_1(tmp_path):
    """The demo is bounded in wall time: past --deadline both sides are stopped, what was
    recorded is reported (table, plots) and one error line says so, exit 1."""
    out = tmp_path / "demo"
    r = _demo("--transport", "virtual", "--duration", "2.0", "--algorithm", "stf", "--deadline", "1.5",
              "--out", str(out), timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("fluxtrack demo: error:")]
    assert len(err) == 1 and "1.5 s deadline" in err[0] and "of 20000 samples" in err[0]
    s = json.loads((out / "summary.json").read_text())
    assert 0 < s["ecu"]["samples"] < 20000 and s["ecu"]["interrupted"] is True
    assert "vs_offline" not in s  # no comparison of a partial run
    assert "| all |" in r.stdout and (out / "demo-speed.png").exists()
