"""Fixtures for the SocketCAN (vcan) test tier.

Every module here sets ``pytestmark = pytest.mark.vcan``.  The tier runs where
the kernel has vcan (directly) or inside the QEMU VM: ``deploy/vcan-vm/run.py``.

Fixtures:
  vcan_channel      "vcan0" (or $FLUXTRACK_VCAN_CHANNEL); created if possible, else skip
  vcan_fd_channel   same, but skips unless the interface is CAN FD capable (mtu 72)
  can_process       factory starting helper Python processes (killed at teardown)
  time_scale        multiply wall-clock waits by this (10 in the VM)
  hil_dir           where the HIL runs keep their files ($FLUXTRACK_VM_RUNDIR/hil in the VM)
  two_drive_run     session: sim ECU + `fluxtrack serve` per drive as processes on vcan0,
                    drive 0 induction (stf), drive 1 PMSM (pmsm-ekf), lockstep, sensorless,
                    plus a flooding third process (TwoDriveRun)
  fd_run            session: the same on CAN FD, `--fd --batch 7`, realtime, sensored (FdRun)
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

CAN_MTU, CANFD_MTU = 16, 72
IN_VM = os.environ.get("FLUXTRACK_IN_VCAN_VM") == "1"
# Guest Python under software emulation is ~25x slower than the host: scale waits.
TIME_SCALE = float(os.environ.get("FLUXTRACK_VCAN_TIME_SCALE") or (10.0 if IN_VM else 1.0))


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "vcan: needs a SocketCAN vcan interface (run directly or via deploy/vcan-vm/run.py)")


def _sysnet(name: str) -> Path:
    return Path("/sys/class/net") / name


def _run(cmd: list[str]) -> tuple[bool, str]:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError) as e:
        return False, str(e)
    return r.returncode == 0, (r.stderr or r.stdout).strip()


def ensure_vcan(name: str) -> tuple[bool, str]:
    """Make sure vcan interface ``name`` exists and is up; (ok, reason-if-not)."""
    if not _sysnet(name).exists():
        ok, err = _run(["ip", "link", "add", "dev", name, "type", "vcan"])
        if not ok:
            return False, (f"no {name} and cannot create it ({err or 'ip failed'}): kernel has no "
                           f"CAN/vcan or no permission; run deploy/vcan-vm/run.py, or see "
                           f"deploy/vcan-vm/README.md")
        _run(["ip", "link", "set", name, "mtu", str(CANFD_MTU)])
    operstate = (_sysnet(name) / "operstate").read_text().strip() if _sysnet(name).exists() else ""
    flags = int((_sysnet(name) / "flags").read_text(), 16)
    if not flags & 0x1:  # IFF_UP
        ok, err = _run(["ip", "link", "set", name, "up"])
        if not ok:
            return False, f"{name} exists but is down and cannot be raised ({err}); operstate={operstate}"
    return True, ""


def interface_mtu(name: str) -> int:
    return int((_sysnet(name) / "mtu").read_text())


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    name = os.environ.get("FLUXTRACK_VCAN_CHANNEL", "vcan0")
    ok, reason = ensure_vcan(name)
    if not ok:
        pytest.skip(reason)
    return name


@pytest.fixture(scope="session")
def vcan_fd_channel(vcan_channel: str) -> str:
    mtu = interface_mtu(vcan_channel)
    if mtu != CANFD_MTU:
        ok, _ = _run(["ip", "link", "set", vcan_channel, "mtu", str(CANFD_MTU)])
        if not ok or interface_mtu(vcan_channel) != CANFD_MTU:
            pytest.skip(f"{vcan_channel} is not CAN FD capable (mtu {mtu}); "
                        f"run: ip link set {vcan_channel} down mtu 72 up")
    return vcan_channel


@pytest.fixture(scope="session")
def time_scale() -> float:
    """Multiply wall-clock waits by this (large inside the emulated VM)."""
    return TIME_SCALE


class _SessionProcess:
    """What the tier's process handles share: `proc` runs in its own session (start_new_session),
    lines go to its stdin, and kill ends the whole session."""

    proc: subprocess.Popen
    lines: list[str]
    _cv: threading.Condition
    _readers: list[threading.Thread]

    def wait_line(self, prefix: str, timeout: float) -> str:
        """Wait (bounded) for an output line starting with ``prefix``; ends early once the
        process has exited and its output is read to the end."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not any(t.is_alive() for t in self._readers)):
                    break
                self._cv.wait(min(left, 0.2))
        raise AssertionError(self._no_line(prefix, timeout))

    def _no_line(self, prefix: str, timeout: float) -> str:
        raise NotImplementedError

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def _kill_session(self) -> None:
        """SIGKILL the session if it still runs, then reap (bounded)."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, 9)
            except ProcessLookupError:
                pass
        try:
            self.proc.wait(10)  # returns at once when poll() has already reaped it
        except subprocess.TimeoutExpired:
            pass


class CanProcess(_SessionProcess):
    """A helper Python process; stdout lines are collected by a reader thread."""

    def __init__(self, code: str, args: list[str], env: dict | None = None) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-c", code, *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env={**os.environ, **(env or {})}, start_new_session=True)
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._err: list[str] = []
        self._readers = [threading.Thread(target=self._pump, args=(stream, sink), daemon=True)
                         for stream, sink in ((self.proc.stdout, self.lines), (self.proc.stderr, self._err))]
        for t in self._readers:
            t.start()

    def _pump(self, stream, sink) -> None:
        for line in stream:
            with self._cv:
                sink.append(line.rstrip("\n"))
                self._cv.notify_all()

    @property
    def stderr(self) -> str:
        return "\n".join(self._err)

    def _no_line(self, prefix: str, timeout: float) -> str:
        return (f"helper did not print {prefix!r} within {timeout:.0f}s (rc={self.proc.poll()}); "
                f"stdout={self.lines[-10:]!r}; stderr:\n{self.stderr[-3000:]}")

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"helper did not exit within {timeout:.0f}s; stderr:\n{self.stderr[-3000:]}")

    def kill(self) -> None:
        self._kill_session()
        for s in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            try:
                s.close()
            except OSError:
                pass


@pytest.fixture
def can_process():
    """Factory: ``can_process(code, *args, env=None) -> CanProcess``; all are killed at teardown."""
    procs: list[CanProcess] = []

    def start(code: str, *args: str, env: dict | None = None) -> CanProcess:
        p = CanProcess(code, [str(a) for a in args], env)
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            p.kill()


# ================================================================== fluxtrack processes on vcan
# The HIL runs of the tier: `fluxtrack serve` and `fluxtrack sim-ecu` as separate processes on
# vcan0. Each Python start-up costs seconds in the VM, so the runs are session fixtures shared
# by the test modules (test_vcan_loop/_filters/_multi_drive/_replay use `two_drive_run`,
# test_vcan_fd and test_vcan_replay use `fd_run`); service/tools/demo.py's helpers build the plans,
# the ECU command lines and the offline reference.

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_CONFIG = ROOT / "service" / "fluxtrack.toml"
HIL_T_S = 1e-3        # s: 1 kHz keeps the emulated guest's runs short; both estimators converge
HIL_DURATION = 0.3    # s of simulated time per run (300 samples)


@pytest.fixture(scope="session")
def hil_dir(tmp_path_factory) -> Path:
    """Where the HIL runs keep their files (process logs, summaries, CAN logs, timeline.json):
    in the VM the run's results dir ($FLUXTRACK_VM_RUNDIR/hil, read by the host), else a tmp dir."""
    rundir = os.environ.get("FLUXTRACK_VM_RUNDIR")
    if rundir and os.access(rundir, os.W_OK):
        d = Path(rundir) / "hil"
        d.mkdir(exist_ok=True)
        return d
    return tmp_path_factory.mktemp("hil")


class Timeline:
    """Wall-clock phases of a HIL run, written to timeline.json (seconds since the start)."""

    def __init__(self, path: Path) -> None:
        self.path, self.t0, self.marks = path, time.monotonic(), {}

    def mark(self, name: str) -> None:
        self.marks[name] = round(time.monotonic() - self.t0, 2)
        self.path.write_text(json.dumps(self.marks, indent=1))


def fluxtrack_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "fluxtrack.cli", *map(str, args)]


# `fluxtrack <args>` (fluxtrack.cli.main, the console script's function) in a process that has
# already imported the command's modules and loaded the sim ECU's compiled kernels, and starts
# the command when "GO" arrives on stdin. So its slow start-up in the emulated guest (~40 s)
# overlaps the services' instead of following it; what runs after GO is the command itself.
PRELOADED = r"""
import sys
argv = sys.argv[1:]
scenario, drive = argv[argv.index("--scenario") + 1], int(argv[argv.index("--drive") + 1])
import can.interfaces.socketcan  # noqa: F401  (python-can imports the interface on first use)
from fluxtrack.dbc.codec import Codec
from fluxtrack import cli
from fluxtrack.sim_ecu import cli as _ecu_cli, ecu as _ecu  # noqa: F401
from fluxtrack.sim_ecu.drive import DriveSimulation
from fluxtrack.sim_ecu.scenario import load_scenario
sim = DriveSimulation(load_scenario(scenario))
sim.measure()
sim.actuate(None)
Codec.load(drive)
print("LOADED", flush=True)
if sys.stdin.readline().strip() == "GO":
    sys.exit(cli.main(argv))
sys.exit(3)
"""


def preloaded_argv(fluxtrack_args: list[str]) -> list[str]:
    """`fluxtrack_args` as from fluxtrack_argv(), run through PRELOADED."""
    assert fluxtrack_args[1:3] == ["-m", "fluxtrack.cli"]
    return [sys.executable, "-c", PRELOADED, *fluxtrack_args[3:]]


class FluxtrackProcess(_SessionProcess):
    """A `fluxtrack ...` process: stdout+stderr merged, collected by a thread and kept in `log`."""

    def __init__(self, name: str, argv: list[str], log: Path, stdin: bool = False) -> None:
        self.name, self.argv, self.log_path = name, argv, log
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                     stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._pump_thread = threading.Thread(target=self._pump, daemon=True)
        self._readers = [self._pump_thread]
        self._pump_thread.start()

    def _pump(self) -> None:
        with open(self.log_path, "w", encoding="utf-8") as f:
            for line in self.proc.stdout:
                f.write(line)
                f.flush()
                with self._cv:
                    self.lines.append(line.rstrip("\n"))
                    self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def tail(self, n: int = 25) -> str:
        with self._cv:
            return f"--- {self.name} (rc={self.proc.poll()}) {shlex_join(self.argv)}\n" + "\n".join(self.lines[-n:])

    def _no_line(self, prefix: str, timeout: float) -> str:
        return f"{self.name}: no line {prefix!r} within {timeout:.0f} s\n{self.tail()}"

    def wait(self, timeout: float) -> int:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} did not exit within {timeout:.0f} s\n{self.tail()}") from None
        self._pump_thread.join(5)
        return rc

    def terminate(self, timeout: float) -> int | None:
        """SIGTERM (the commands end their loop, write recordings and summaries), bounded; then SIGKILL."""
        if self.proc.poll() is None:
            self.proc.send_signal(15)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        self._pump_thread.join(5)
        return self.proc.returncode

    def kill(self) -> None:
        self._kill_session()


def shlex_join(argv: list[str]) -> str:
    import shlex

    return shlex.join(str(a) for a in argv)


class ProcessSet:
    """Context manager: every process started through it is killed on exit (success or failure)."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        self.procs: list[FluxtrackProcess] = []

    def start(self, name: str, argv: list[str], stdin: bool = False) -> FluxtrackProcess:
        p = FluxtrackProcess(name, argv, self.logdir / f"{name}.log", stdin)
        self.procs.append(p)
        return p

    def tails(self) -> str:
        return "\n".join(p.tail() for p in self.procs)

    def __enter__(self) -> "ProcessSet":
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()


def hil_machine_file(dst_dir: Path, machine: str, T_s: float = HIL_T_S) -> Path:
    """sim_ecu/machines/<machine>.toml with [sample] T_s set: the file `serve --params` and
    `replay --params` take (both read T_s from it)."""
    import re

    from fluxtrack.sim_ecu.scenario import MACHINE_DIR

    text = (MACHINE_DIR / f"{machine}.toml").read_text(encoding="utf-8")
    new, n = re.subn(r"(?m)^T_s\s*=\s*[^#\n]*", f"T_s = {T_s!r}", text)
    assert n == 1, f"{machine}.toml: expected one T_s line, found {n}"
    out = dst_dir / f"{machine}-{T_s:g}.toml"
    out.write_text(new, encoding="utf-8")
    return out


def hil_plan(scenario: str, algorithm: str, out: Path, *, fd: bool = False, batch: int | None = None,
             clock: str = "lockstep", duration: float = HIL_DURATION, T_s: float = HIL_T_S):
    """A fluxtrack.tools.demo.DemoPlan (scenario cut and re-sampled, algorithm checked for the machine)."""
    import argparse

    from fluxtrack.tools import demo

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)  # `fluxtrack demo`'s own options: every one has its default
    argv = ["--scenario", scenario, "--duration", repr(duration), "--T-s", repr(T_s), "--algorithm", algorithm,
            "--clock", clock, "--out", str(out)]
    argv += (["--fd"] if fd else []) + (["--batch", str(batch)] if batch is not None else [])
    return demo._plan(parser.parse_args(argv))


@dataclass
class DriveRun:
    """One drive of a HIL run: its plan, the ECU's summary and record, the service's summary."""

    drive_id: int
    plan: Any
    machine_file: Path
    ecu: dict
    record: Any            # fluxtrack.sim_ecu.ecu.EcuRecord
    service: dict          # the serve --summary JSON
    can_log: Path          # serve --record (candump .log)
    ecu_proc: FluxtrackProcess
    serve_proc: FluxtrackProcess

    @property
    def counters(self) -> dict:
        return self.service["drives"][str(self.drive_id)]["counters"]

    @property
    def machine_type(self) -> str:
        return self.plan.scenario.params.type


def _serve_argv(channel: str, d: int, machine_file: Path, algorithm: str, work: Path, fd: bool) -> list[str]:
    argv = fluxtrack_argv("serve", "--config", SHIPPED_CONFIG, "-i", "socketcan", "-c", channel,
                          "--params", machine_file, "--drive", d, "--algorithm", algorithm, "--no-zenoh",
                          "--record", work / f"can{d}.log", "--ready-file", work / f"serve{d}.ready",
                          "--summary", work / f"serve{d}.json")
    return argv + (["--fd"] if fd else [])


def _ecu_argv(plan, channel: str, d: int, work: Path, ts: float) -> list[str]:
    from fluxtrack.tools import demo

    argv = demo._ecu_argv(plan, {"interface": "socketcan", "channel": channel}, work / f"ecu{d}.npz",
                          work / f"ecu{d}.json", 20)
    # the ECU waits for its service's EST_STATUS before sample 0 (start order does not matter);
    # the bounds only catch a dead service: a healthy one answers every sample
    return argv + ["--drive", str(d), "--ready-timeout", repr(60.0 * ts), "--lockstep-timeout", repr(10.0 * ts)]


def _wait_ready(path: Path, p: FluxtrackProcess, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if p.proc.poll() is not None:
            raise AssertionError(f"{p.name} exited (status {p.proc.returncode}) before it was ready\n{p.tail()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{p.name} not ready within {timeout:.0f} s\n{p.tail()}")
        time.sleep(0.02)


def _collect(drives: list[tuple[int, Any, Path]], procs: dict, work: Path, ps: ProcessSet) -> dict[int, DriveRun]:
    from fluxtrack.sim_ecu.ecu import EcuRecord

    out = {}
    for d, plan, mfile in drives:
        ecu_p, svc_p = procs[("ecu", d)], procs[("serve", d)]
        summary = work / f"serve{d}.json"
        assert summary.exists(), f"serve drive {d} wrote no summary\n{ps.tails()}"
        out[d] = DriveRun(d, plan, mfile, json.loads((work / f"ecu{d}.json").read_text()),
                          EcuRecord.load(work / f"ecu{d}.npz"), json.loads(summary.read_text()),
                          work / f"can{d}.log", ecu_p, svc_p)
    return out


# A third party on the bus: foreign ids, extended ids, other drives' frames (see test_vcan_filters).
FLOODER = r"""
import json, sys, time, can
channel, spec = sys.argv[1], json.loads(sys.argv[2])
bus = can.Bus(interface="socketcan", channel=channel)
frames = [(kind, can.Message(arbitration_id=fid, is_extended_id=ext, data=bytes.fromhex(data)))
          for kind, fid, ext, data in spec["frames"]]
print("READY", flush=True)
kind, fid, ext, data = spec["marker"]
marker = can.Message(arbitration_id=fid, is_extended_id=ext, data=bytes.fromhex(data))
sent = {}
if sys.stdin.readline().strip() == "GO":
    print("START", repr(time.perf_counter()), flush=True)
    for r in range(spec["rounds"]):
        for k, m in frames:
            bus.send(m, timeout=1.0)
            sent[k] = sent.get(k, 0) + 1
        time.sleep(spec["gap"])
    bus.send(marker, timeout=1.0)  # the last frame: once a service has recorded it, it has seen all
    sent[kind] = sent.get(kind, 0) + 1
print("DONE", repr(time.perf_counter()), json.dumps(sent), flush=True)
bus.shutdown()
"""


FLOOD_ROUNDS = 12  # x 23 frames: over well before the loops end, even in the VM


def flood_spec(rounds: int, gap: float) -> dict:
    """Frames nobody on the bus serves: kinds `foreign_std` (11-bit ids outside the DBC),
    `extended` (29-bit ids, some with the low bits of our input ids), `drive2_input` (input
    messages of drive 2: they pass the services' kernel filters by design and are counted
    `foreign_drive`), `drive2_output` (drive 2's SIM_TRUTH / EST_STATE: not input messages, the
    kernel drops them)."""
    from fluxtrack.dbc.codec import Codec

    fluxtrack_ids = {Codec.load(d).frame_id(n) for d in range(16) for n in Codec.load(0).names}
    foreign = [i for i in (0x000, 0x001, 0x07F, 0x0FF, 0x1B0, 0x1C5, 0x1FF, 0x200, 0x2A0, 0x300,
                           0x4F0, 0x500, 0x6FF, 0x700, 0x7F0, 0x7FF) if i not in fluxtrack_ids]
    c0, c2 = Codec.load(0), Codec.load(2)
    ext = [c0.frame_id(n) for n in ("DRIVE_SAMPLE", "DRIVE_ENCODER", "DRIVE_STATUS")]
    ext += [(0x1ABC << 11) | c0.frame_id("DRIVE_SAMPLE"), 0x1FFFFFFF]
    frames = [("foreign_std", i, False, "0011223344556677") for i in foreign]
    frames += [("extended", i, True, "8899aabbccddeeff") for i in ext]
    frames += [("drive2_input", c2.frame_id("DRIVE_SAMPLE"), False,
                c2.encoder("DRIVE_SAMPLE").encode(1.0, -0.5, 10.0, -5.0).hex()),
               ("drive2_input", c2.frame_id("DRIVE_ENCODER"), False, c2.encoder("DRIVE_ENCODER").encode(5.0, 0.1).hex()),
               ("drive2_input", c2.frame_id("DRIVE_STATUS"), False,
                c2.encoder("DRIVE_STATUS").encode(560.0, 1e-3, 0, 3, 0).hex()),
               ("drive2_output", c2.frame_id("SIM_TRUTH"), False, c2.encoder("SIM_TRUTH").encode(0.5, 0.0, 0.0, 0.0).hex()),
               ("drive2_output", c2.frame_id("EST_STATE"), False, c2.encoder("EST_STATE").encode(5.0, 0.1, 0.5, 0).hex())]
    assert not fluxtrack_ids & {f[1] for f in frames if f[0] == "foreign_std"}
    marker = ("drive2_input", c2.frame_id("DRIVE_STATUS"), False, "f1a9f1a9f1a9f1a9")
    return {"frames": frames, "rounds": rounds, "gap": gap, "marker": marker}


def _wait_recorded(log: Path, frame: tuple, p: FluxtrackProcess, timeout: float) -> None:
    """Until the service's candump recording (flushed every status tick, 100 ms) holds `frame`:
    the service has then handled every frame the kernel queued for it before that one."""
    _, fid, _, data = frame
    needle = f" {fid:03X}#{data.upper()}"
    deadline = time.monotonic() + timeout
    while True:
        if log.exists() and needle in log.read_text(encoding="ascii", errors="replace").upper():
            return
        if p.proc.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"{p.name}: {needle.strip()} not in {log} within {timeout:.0f} s\n{p.tail()}")
        time.sleep(0.05)


@dataclass
class TwoDriveRun:
    drives: dict[int, DriveRun]
    flood_sent: dict[str, int]  # frames the flooder sent, per kind (see flood_spec)
    flood_spec: dict
    flood_start: float         # perf_counter when the flooder began (the first loop at sample 20)
    work: Path


def _first_line(procs: list, prefix: str, timeout: float):
    """The first of `procs` to print a line starting with `prefix` (bounded)."""
    deadline = time.monotonic() + timeout
    while True:
        for p in procs:
            try:
                p.wait_line(prefix, 0.02)
                return p
            except AssertionError:
                if time.monotonic() > deadline:
                    raise


@pytest.fixture(scope="session")
def two_drive_run(vcan_channel, time_scale, hil_dir) -> TwoDriveRun:
    """Two drives on vcan0, four processes: sim ECU drive 0 (induction, im-load-step) with a
    service serving drive 0 (stf), sim ECU drive 1 (PMSM, pmsm-load-step) with a second service
    serving drive 1 (pmsm-ekf); lockstep clock, sensorless feedback, 0.3 s at T_s 1 ms. Both
    services run the shipped config (kernel filters on, CAN recording on). A fifth process floods
    the bus with frames nobody serves while the ECUs run."""
    work = hil_dir / "two-drives"
    work.mkdir()
    tl = Timeline(work / "timeline.json")
    ts = time_scale
    drives = [(0, hil_plan("im-load-step", "stf", work), hil_machine_file(work, "im-paper")),
              (1, hil_plan("pmsm-load-step", "pmsm-ekf", work), hil_machine_file(work, "pmsm-paper"))]
    procs: dict = {}
    with ProcessSet(work) as ps:
        for d, plan, mfile in drives:
            procs[("serve", d)] = ps.start(f"serve{d}", _serve_argv(vcan_channel, d, mfile, plan.algorithm, work, False))
        for d, plan, _ in drives:
            procs[("ecu", d)] = ps.start(f"ecu{d}", preloaded_argv(_ecu_argv(plan, vcan_channel, d, work, ts)),
                                         stdin=True)
        spec = flood_spec(rounds=FLOOD_ROUNDS, gap=0.002 * ts)
        flooder = CanProcess(FLOODER, [vcan_channel, json.dumps(spec)])
        try:
            flooder.wait_line("READY", 60 * ts)
            tl.mark("flooder ready")
            for d, _, _ in drives:
                _wait_ready(work / f"serve{d}.ready", procs[("serve", d)], 60 * ts)
            tl.mark("services ready")
            for d, _, _ in drives:
                procs[("ecu", d)].wait_line("LOADED", 60 * ts)
            tl.mark("ECUs loaded")
            for d, _, _ in drives:
                procs[("ecu", d)].send("GO")
            # flood while both loops run: from the first ECU's 20th sample on (waiting for both
            # to reach it let a fast loop finish before a slow one had started, on a loaded host)
            _first_line([procs[("ecu", d)] for d, _, _ in drives], "progress 20 ", 60 * ts)
            tl.mark("an ECU at sample 20")
            flooder.send("GO")
            for d, _, _ in drives:
                rc = procs[("ecu", d)].wait(120 * ts)
                assert rc == 0, f"sim-ecu drive {d} failed\n{ps.tails()}"
                tl.mark(f"ECU {d} done")
            done = flooder.wait_line("DONE", 30 * ts).split(maxsplit=2)
            tl.mark("flood done")
            for d, _, _ in drives:
                _wait_recorded(work / f"can{d}.log", spec["marker"], procs[("serve", d)], 30 * ts)
            tl.mark("flood recorded by both services")
            for d, _, _ in drives:
                rc = procs[("serve", d)].terminate(20 * ts)
                assert rc == 0, f"serve drive {d} exited {rc}\n{ps.tails()}"
            tl.mark("services stopped")
        finally:
            flooder.kill()
        runs = _collect(drives, procs, work, ps)
    start = float(flooder.wait_line("START", 0).split()[1])
    return TwoDriveRun(runs, json.loads(done[2]), spec, start, work)


@dataclass
class FdRun:
    drive: DriveRun
    est_rows: dict[int, tuple[float, float, float]]  # sample -> EST_STATE_FD row, as captured here
    est_frames: list                                 # the captured EST_STATE_FD can.Messages
    sample_frames: int                               # DRIVE_SAMPLE_FD frames captured here


@pytest.fixture(scope="session")
def fd_run(vcan_fd_channel, time_scale, hil_dir) -> FdRun:
    """CAN FD on vcan0 (mtu 72): sim ECU (induction, im-load-step) with `--fd --batch 7`, clock
    realtime at T_s 1 ms, sensored feedback (the loop does not depend on how fast the emulated
    service answers), and `serve --fd`. This process captures every DRIVE_SAMPLE_FD and
    EST_STATE_FD frame on its own socket, until the estimate of the last sample is in."""
    import can

    from fluxtrack.dbc.codec import Codec

    work = hil_dir / "fd"
    work.mkdir()
    tl = Timeline(work / "timeline.json")
    ts = time_scale
    plan = hil_plan("im-load-step", "stf", work, fd=True, batch=7, clock="realtime")
    mfile = hil_machine_file(work, "im-paper")
    n = plan.scenario.n_samples
    c = Codec.load(0)
    id_est, id_sample = c.frame_id("EST_STATE_FD"), c.frame_id("DRIVE_SAMPLE_FD")
    rx = c.receiver()
    est_rows: dict[int, tuple] = {}
    est_frames: list = []
    sample_frames = [0]
    bus = can.Bus(interface="socketcan", channel=vcan_fd_channel, fd=True,
                  can_filters=[{"can_id": id_est, "can_mask": 0x7FF, "extended": False},
                               {"can_id": id_sample, "can_mask": 0x7FF, "extended": False}])
    procs: dict = {}
    try:
        with ProcessSet(work) as ps:
            procs[("serve", 0)] = ps.start("serve0", _serve_argv(vcan_fd_channel, 0, mfile, "stf", work, True))
            argv = _ecu_argv(plan, vcan_fd_channel, 0, work, ts) + ["--feedback", "sensored"]  # the last one counts
            procs[("ecu", 0)] = ps.start("ecu0", preloaded_argv(argv), stdin=True)
            _wait_ready(work / "serve0.ready", procs[("serve", 0)], 60 * ts)
            tl.mark("service ready")
            procs[("ecu", 0)].wait_line("LOADED", 60 * ts)
            tl.mark("ECU loaded")
            procs[("ecu", 0)].send("GO")
            deadline = time.monotonic() + 120 * ts
            # every sample's estimate, except those of the estimator's INIT (never published)
            while time.monotonic() < deadline and not (est_rows and max(est_rows) >= n - 1):
                m = bus.recv(0.2)
                if m is None:
                    if procs[("serve", 0)].proc.poll() is not None:
                        break
                    continue
                if m.arbitration_id == id_sample:
                    sample_frames[0] += 1
                    continue
                est_frames.append(m)
                r = rx.decode(m.arbitration_id, bytes(m.data), m.is_fd)
                assert r.ok, f"EST_STATE_FD rejected: {r.kind} {r.detail}"
                seq0 = r.values[1]
                for j, row in enumerate(r.rows):
                    est_rows[seq0 + j] = tuple(row)
            tl.mark("last estimate captured")
            rc = procs[("ecu", 0)].wait(60 * ts)
            assert rc == 0, f"sim-ecu failed\n{ps.tails()}"
            tl.mark("ECU done")
            assert procs[("serve", 0)].terminate(20 * ts) == 0, ps.tails()
            tl.mark("service stopped")
            runs = _collect([(0, plan, mfile)], procs, work, ps)
    finally:
        bus.shutdown()
    return FdRun(runs[0], est_rows, est_frames, sample_frames[0])
