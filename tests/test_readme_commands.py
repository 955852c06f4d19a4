"""Every `fluxtrack ...` command line in README's "Usage" and "Running against a real inverter"
sections is parsed by the real command-line parser (a renamed flag or a missing option fails
here), and every one is run end to end, short, on a `virtual` bus, a private netns bus (root) or
zenoh on an explicit loopback port with scouting off; each run checks its output.

Substitutions (README text -> what the test uses), applied token by token:
  -i socketcan -c vcan0 / can0    -> -i virtual -c readme-<k>   (no CAN hardware in CI)
  [OPTION ...]                    -> the option given (brackets dropped); a|b -> a
  DRIVE -> 0, N -> 1, NAME -> pmsm-load-step (the line also gives --compensation, PMSM only),
  S -> 60, ENDPOINT / tcp/127.0.0.1:7447 -> tcp/127.0.0.1:<a free port> (a ZenohFeed publisher)
  --port 8765 -> --port 0 (any free WebSocket port)
  FILE / session.log / run.csv / est.csv / report/ / faults/ / DIR -> files in a temp folder
  my.toml -> service/fluxtrack.toml, my-motor.toml -> sim_ecu/machines/im-paper.toml
Appended to make the runs short (options the commands have for that):
  sim-ecu --duration 0.01; serve --no-zenoh --duration 0.3; monitor / foxglove --duration 1.5
  (the bare `fluxtrack monitor` also --connect to the feed); demo --transport virtual
  --duration 0.1 --no-progress; demo --fleet --out <temp> (netns, root); scenario run --duration
  0.1 --no-progress; bench --only codec (every part the README names must exist); faults
  --only masquerade --no-progress.
  The real-inverter serve line runs twice: on a virtual bus (--no-zenoh --duration 0.3), and as a
  process on udp_multicast in a private netns (-i udp_multicast -c <group>, --no-zenoh
  --ready-file, stopped by SIGTERM) recording the session that its replay line replays.
Inputs made by the test: run.csv from a 0.05 s sim run, whose frames feed that netns serve; FILE
for `plot` is the MCAP the `replay run.csv` line writes (with --out session.mcap).
RUN_BY (below) names the test that runs each line: a README line that none runs fails here.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fluxtrack.cli import COMMANDS, build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str, end: str) -> str:
    i = README.index(title)
    return README[i:README.index(end, i + len(title))]


def readme_commands() -> list[str]:
    usage = _section("## Usage", "\n## ")
    block = usage[usage.index("```sh"):usage.index("```", usage.index("```sh") + 5)]
    lines = [ln.split("#", 1)[0].strip() for ln in block.splitlines()]
    cmds = [ln for ln in lines if ln.startswith("fluxtrack ")]
    real = _section("## Running against a real inverter", "\nDeployment")
    cmds += [c for c in re.findall(r"`(fluxtrack [^`]+)`", real)]
    return cmds


PLACEHOLDERS = {"DRIVE": "0", "N": "1", "NAME": "pmsm-load-step", "S": "60", "8765": "0"}


def substitute(cmd: str, tmp: Path, k: int, endpoint: str = "tcp/127.0.0.1:7499") -> list[str]:
    cmd = re.sub(r"\[([^\]]*)\]", r"\1", cmd)  # optional parts: given
    out: list[str] = []
    files = {"FILE": "session.mcap", "session.log": "session.log", "run.csv": "run.csv", "est.csv": "est.csv",
             "report/": "report", "faults/": "faults", "DIR": "plots"}
    for tok in cmd.split()[1:]:
        if "|" in tok and not tok.startswith("-"):
            tok = tok.split("|")[0]
        if tok in PLACEHOLDERS:
            tok = PLACEHOLDERS[tok]
        elif tok in ("ENDPOINT", "tcp/127.0.0.1:7447"):
            tok = endpoint
        elif tok in files:
            tok = str(tmp / files[tok])
        elif tok == "my.toml":
            tok = str(ROOT / "service" / "fluxtrack.toml")
        elif tok == "my-motor.toml":
            tok = str(ROOT / "sim_ecu" / "machines" / "im-paper.toml")
        elif tok == "service/fluxtrack.toml":
            tok = str(ROOT / tok)
        elif tok == "socketcan":
            tok = "virtual"
        elif tok in ("vcan0", "can0"):
            tok = f"readme-{k}"
        out.append(tok)
    return out


COMMAND_LINES = readme_commands()


def test_the_readme_sections_have_their_commands():
    names = {c.split()[1] for c in COMMAND_LINES}
    assert {"sim-ecu", "serve", "monitor", "demo", "scenario", "replay", "bench", "faults"} <= names
    assert len(COMMAND_LINES) >= 15


@pytest.mark.parametrize("cmd", COMMAND_LINES)
def test_every_readme_command_line_parses(cmd, tmp_path):
    import importlib

    argv = substitute(cmd, tmp_path, 0)
    parser, subparsers = build_parser()
    name = argv[0]
    assert name in COMMANDS, f"README names an unknown command: {cmd}"
    importlib.import_module(COMMANDS[name][0]).add_arguments(subparsers[name])
    try:
        parser.parse_args(argv)
    except SystemExit as exc:  # argparse: an unknown option, a missing argument
        pytest.fail(f"README command does not parse ({exc.code}): {cmd!r} -> {argv}")


# Which test runs each README line (by the line's start; the longest key that fits owns it). A
# README line that no key owns fails test_every_readme_command_line_is_run_by_a_test.
RUN_BY = {
    "fluxtrack sim-ecu": "test_scenario_list_sim_ecu_and_serve_lines_run",
    "fluxtrack serve --config service/fluxtrack.toml": "test_scenario_list_sim_ecu_and_serve_lines_run",
    "fluxtrack scenario list": "test_scenario_list_sim_ecu_and_serve_lines_run",
    "fluxtrack serve --config my.toml": "test_real_inverter_serve_line_records_and_the_replay_line_replays",
    "fluxtrack replay session.log": "test_real_inverter_serve_line_records_and_the_replay_line_replays",
    "fluxtrack replay run.csv": "test_replay_csv_line_and_plot_line_run",
    "fluxtrack plot FILE": "test_replay_csv_line_and_plot_line_run",
    "fluxtrack monitor": "test_monitor_lines_run_against_a_zenoh_publisher",
    "fluxtrack monitor --connect": "test_monitor_lines_run_against_a_zenoh_publisher",
    "fluxtrack foxglove": "test_foxglove_line_runs_against_a_zenoh_publisher",
    "fluxtrack demo --fleet": "test_demo_fleet_line_runs_on_netns_buses",
    "fluxtrack demo [--scenario": "test_demo_line_runs_lockstep_fd_with_compensation",
    "fluxtrack scenario run": "test_scenario_run_line_writes_the_report",
    "fluxtrack bench": "test_bench_line_runs_one_small_part",
    "fluxtrack faults": "test_faults_line_writes_its_report",
}


def _owner(line: str) -> str | None:
    keys = [k for k in RUN_BY if line == k or line.startswith(k + " ")]
    return max(keys, key=len) if keys else None


def test_every_readme_command_line_is_run_by_a_test():
    owners = {c: _owner(c) for c in COMMAND_LINES}
    assert not [c for c, o in owners.items() if o is None], "README lines that no test runs (add to RUN_BY)"
    assert sorted(owners.values()) == sorted(RUN_BY), "each RUN_BY key owns exactly one README line"
    assert all(callable(globals().get(name)) for name in RUN_BY.values())


def _find(prefix: str) -> str:
    [line] = [c for c in COMMAND_LINES if _owner(c) == prefix]
    return line


def _run(argv: list[str], timeout: float) -> subprocess.CompletedProcess:
    """`python -m fluxtrack.cli ARGV` in its own process group; on timeout the whole group is
    stopped (SIGTERM, then SIGKILL) and the test fails with what it printed."""
    proc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
        pytest.fail(f"{argv} did not finish within {timeout} s:\n{out[-1500:]}\n{err[-1500:]}")
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


@pytest.fixture(scope="module")
def sim_run():
    """A 0.05 s sim run of im-load-step (the replay inputs)."""
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    return run(load_scenario("im-load-step").shortened(0.05))


def test_scenario_list_sim_ecu_and_serve_lines_run(tmp_path, capsys):
    assert main(substitute(_find("fluxtrack scenario list"), tmp_path, 1)) == 0
    assert "im-stf-paper" in capsys.readouterr().out
    argv = substitute(_find("fluxtrack sim-ecu"), tmp_path, 2) + ["--duration", "0.01"]
    assert main(argv) == 0
    argv = substitute(_find("fluxtrack serve --config service/fluxtrack.toml"), tmp_path, 3)
    assert main(argv + ["--no-zenoh", "--duration", "0.3"]) == 0
    # the real-inverter serve line, recording (to a virtual bus with nobody on it)
    argv = substitute(_find("fluxtrack serve --config my.toml"), tmp_path, 4)
    assert main(argv + ["--no-zenoh", "--duration", "0.3"]) == 0 and (tmp_path / "session.log").exists()


def test_replay_csv_line_and_plot_line_run(tmp_path, sim_run):
    from fluxtrack.tools.mcap_io import read_messages
    from fluxtrack.tools.samples_io import read_estimates_csv, write_samples_csv

    tr = sim_run
    write_samples_csv(tmp_path / "run.csv", tr.t, tr.i_s_ab, tr.u_s_ab)
    line = _find("fluxtrack replay run.csv")
    assert main(substitute(line, tmp_path, 5)) == 0
    assert len(read_estimates_csv(tmp_path / "est.csv")["t"]) == len(tr.t)
    # the same line writing an MCAP: FILE of the plot line
    argv = substitute(line, tmp_path, 5)
    argv[argv.index("--out") + 1] = str(tmp_path / "session.mcap")
    assert main(argv) == 0
    n_est = sum(1 for m in read_messages(tmp_path / "session.mcap") if m[0].endswith("/estimate"))
    assert n_est == len(tr.t)
    assert main(substitute(_find("fluxtrack plot FILE"), tmp_path, 6) + ["--no-progress"]) == 0
    pngs = sorted((tmp_path / "plots").glob("*.png"))
    assert pngs and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000 for p in pngs)


@pytest.mark.netns
def test_real_inverter_serve_line_records_and_the_replay_line_replays(tmp_path, sim_run, kit, netns_bus):
    """Steps 5 and 6 of "Running against a real inverter": the serve line as a real process on a
    udp_multicast bus in a private netns (for can0), fed the sim run's frames one by one (each
    answered by its EST_LOAD), stopped by SIGTERM (the recording flushed); the replay line then
    gives one estimate per recorded sample, at the samples' times."""
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.tools.samples_io import read_estimates_csv

    argv = substitute(_find("fluxtrack serve --config my.toml"), tmp_path, 7)
    argv[argv.index("virtual")] = "udp_multicast"
    argv[argv.index("readme-7")] = kit.UDP_CHANNEL
    ready = tmp_path / "ready"
    proc = netns_bus.popen([sys.executable, "-m", "fluxtrack.cli", *argv, "--no-zenoh", "--ready-file", str(ready)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    ecu = netns_bus.bus()
    try:
        assert kit.wait_for(lambda: ready.exists() or proc.poll() is not None, 120), "serve was not ready in 120 s"
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        id_load = Codec.load(0).frame_id("EST_LOAD")
        frames = kit.sample_frames(sim_run)
        for k, (fid, data) in enumerate(frames):
            ecu.send(kit.msg(fid, data))
            while (m := ecu.recv(30.0)) is not None and m.arbitration_id != id_load:
                pass
            assert m is not None, f"no EST_LOAD for sample {k} within 30 s"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err[-2000:]
    finally:
        ecu.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    samples = [ln for ln in (tmp_path / "session.log").read_text().splitlines() if f" {frames[0][0]:03X}#" in ln]
    assert len(samples) == len(frames)  # candump lines of DRIVE_SAMPLE: every one recorded
    assert main(substitute(_find("fluxtrack replay session.log"), tmp_path, 7)) == 0
    est = read_estimates_csv(tmp_path / "est.csv")
    assert len(est["t"]) == len(sim_run.t)
    assert np.allclose(est["t"], sim_run.t, atol=1e-9)


def test_monitor_lines_run_against_a_zenoh_publisher(tmp_path, zenoh_feed):
    from fluxtrack.tools.mcap_io import read_messages

    argv = substitute(_find("fluxtrack monitor --connect"), tmp_path, 8, zenoh_feed.endpoint)
    r = _run(argv + ["--duration", "1.5"], timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "alive: 0" in r.stdout and "alive: 0 3" not in r.stdout  # DRIVE 0 only
    est = [m[4] for m in read_messages(tmp_path / "session.mcap") if m[0].endswith("/estimate")]
    assert est and {m["drive"] for m in est} == {0}
    assert all(m["w_M"] == pytest.approx(zenoh_feed.w_M_of(0)) for m in est)
    # the real-inverter section's bare `fluxtrack monitor` (default endpoint -> the feed's)
    line = _find("fluxtrack monitor")
    r = _run(substitute(line, tmp_path, 9) + ["--connect", zenoh_feed.endpoint, "--duration", "1.5"], timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "alive: 0 3" in r.stdout


def test_foxglove_line_runs_against_a_zenoh_publisher(tmp_path, zenoh_feed):
    from fluxtrack.tools.mcap_io import read_messages

    argv = substitute(_find("fluxtrack foxglove"), tmp_path, 10, zenoh_feed.endpoint)
    r = _run(argv + ["--duration", "1.5"], timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("foxglove: ws://127.0.0.1:") and "recording" in r.stdout.splitlines()[0]
    est = [m[4] for m in read_messages(tmp_path / "session.mcap") if m[0].endswith("/estimate")]
    assert {m["drive"] for m in est} == {0, 3}
    assert all(m["w_M"] == pytest.approx(zenoh_feed.w_M_of(m["drive"])) for m in est)


def test_demo_line_runs_lockstep_fd_with_compensation(tmp_path):
    line = _find("fluxtrack demo [--scenario")
    out = tmp_path / "demo"
    argv = substitute(line, tmp_path, 11) + ["--transport", "virtual", "--duration", "0.1", "--no-progress",
                                              "--out", str(out)]
    r = _run(argv, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    n = 1000  # 0.1 s of pmsm-load-step at 10 kHz
    assert s["fd"] is True and s["ecu"]["samples"] == n and s["ecu"]["est_received"] == n
    assert s["ecu"]["est_rejected"] == 0 and s["ecu"]["lockstep_timeouts"] == 0
    assert (out / "demo-speed.png").stat().st_size > 10_000 and "| all |" in r.stdout


@pytest.mark.netns
def test_demo_fleet_line_runs_on_netns_buses(tmp_path):
    from fluxtrack.tools.netns import netns_unavailable

    why = netns_unavailable()
    if why:
        pytest.skip(why)
    argv = substitute(_find("fluxtrack demo --fleet"), tmp_path, 12) + ["--out", str(tmp_path)]
    r = _run(argv, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads((tmp_path / "fleet" / "fleet.json").read_text())
    assert sorted(res["drives"]) == ["0", "1"]  # N = 1 service x 2 drives
    assert all(d["delivery_pct"] == 100.0 and d["received"] >= 100 for d in res["drives"].values())


def test_scenario_run_line_writes_the_report(tmp_path):
    argv = substitute(_find("fluxtrack scenario run"), tmp_path, 13) + ["--duration", "0.1", "--no-progress"]
    assert main(argv) == 0
    doc = json.loads((tmp_path / "report" / "metrics.json").read_text())
    runs = {(r["algorithm"], r["variant"]): r["segments"][0] for r in doc["runs"]}
    assert {a for a, _ in runs} == {"ekf", "stf", "stf-pso"}
    assert all(seg["segment"] == "all" and seg["n"] == 1000 for seg in runs.values())  # 0.1 s at 10 kHz
    # the sensorless loop runs on the estimate (a different speed error), not on the sensor
    assert all(runs[(a, "sensorless")]["w_M_rms"] != runs[(a, "sensored")]["w_M_rms"] for a, _ in runs)
    assert (tmp_path / "report" / "report.md").stat().st_size > 0


def test_bench_line_runs_one_small_part(tmp_path, capsys):
    from fluxtrack.tools.bench.suite import PARTS

    argv = substitute(_find("fluxtrack bench"), tmp_path, 14)
    i = argv.index("--only")
    named = argv[i + 1].split(",")
    assert set(named) <= {p.name for p in PARTS}, f"README names bench parts that do not exist: {named}"
    argv[i + 1] = "codec"
    capsys.readouterr()
    assert main(argv) == 0
    fig = json.loads(capsys.readouterr().out)
    assert list(fig["bench_parts_s"]) == ["codec"]
    # every frame of the timed loops decoded OK (the part asserts it), and the figures are real
    assert fig["fast_decode_e2e_us"] > 0 and fig["fast_decode_batch_us_per_frame"] > 0 and fig["decode_ratio"] > 0


def test_faults_line_writes_its_report(tmp_path, capsys):
    argv = substitute(_find("fluxtrack faults"), tmp_path, 15) + ["--only", "masquerade", "--no-progress"]
    assert main(argv) == 0
    data = json.loads((tmp_path / "faults" / "faults.json").read_text())
    [sec] = data["sections"]
    assert sec["rows"][0]["trials"] > 0 and sec["rows"][0]["accepted"] == 0
    assert (tmp_path / "faults" / "faults.md").read_text().startswith("#")
