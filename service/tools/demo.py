"""`fluxtrack demo`: the closed hardware-in-the-loop demo, no hardware, nothing to configure.

    fluxtrack demo [--scenario NAME] [--duration S] [--algorithm NAME] [--clock lockstep|realtime]
                   [--fd] [--batch N] [--compensation] [--transport auto|netns|vcan|virtual]
                   [--out DIR] [--seed N] [--no-compare]

The sim ECU (`fluxtrack sim-ecu`, sensorless: its speed loop runs on the service's EST_STATE)
and the estimator service (`fluxtrack serve`) run as two processes on a CAN bus that stays on
this host. Transport (`--transport auto` picks the first that works, and the output says which):

1. netns: python-can `udp_multicast` inside a private network namespace made for the demo
   (`unshare -n`, lo up with multicast and a 224.0.0.0/4 route; needs root): the demo re-runs
   itself in the namespace and starts both processes there;
2. vcan: SocketCAN on vcan0, when that interface exists;
3. virtual: both in this process (service in a thread) over a python-can `virtual` bus.

Default: scenario im-load-step cut to 2 s (ramp to 50 rad/s, 20 N m load step at 1.5 s),
the machine's default algorithm, lockstep: the ECU waits for the estimate of sample k before
it computes the voltage after k, so the run is deterministic and -- CAN quantisation aside --
the offline runner's (`fluxtrack.tools.closed_loop.run_closed_loop`, sensorless). In lockstep the demo
also runs that offline loop twice and prints the differences:

- "CAN path": the offline loop with the CAN path modelled exactly (`CanPathEstimator`: samples
  and estimates through the real codec, the service's input converter, no feedback while the
  estimator does not publish). The HIL run must equal it (to float rounding: same numbers);
- "offline": the plain offline loop. The difference is the effect of CAN quantisation of
  currents (0.025 A classic / 0.005 A FD), voltages (0.125 / 0.02 V), encoder speed, and of
  the fed-back estimate (W_M 0.002 rad/s classic, THETA_E 1e-4 rad, PSI_R 5e-5 Wb), plus the
  start-up feedback during the estimator's INIT samples.

`--clock realtime` paces the ECU at T_s and reports deadline misses and the latency from a
sample's frame to its estimate. Output: a summary table (metrics from service/tools/metrics.py per
segment, frames, E2E errors, latency) on stdout and PNG plots + summary.json in `--out DIR`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.transforms import inverse_clarke

DEFAULT_SCENARIO = "im-load-step"
DEFAULT_DURATION = 2.0
UDP_CHANNEL = "239.74.163.7"  # IPv4 group, routed on lo inside the namespace only
TRANSPORTS = ("auto", "netns", "vcan", "virtual")


# ------------------------------------------------------------------------------ the CAN path, offline

class CanPathEstimator:
    """An estimator seen through CAN, for the offline runner: what the service and the sim ECU do
    to the numbers, without the bus. Each Sample goes through the real DRIVE_SAMPLE(_FD) and
    DRIVE_ENCODER encoders and the service's input converter; the estimate comes back through
    EST_STATE(_FD); while the estimate may not be published (INIT, DEGRADED, FAULT) the previous
    published one is held, before the first the ECU's start-up feedback. The returned Estimate
    carries those fed-back values (w_M, theta_e, psi_r) -- the rest is the inner estimator's."""

    def __init__(self, inner: Any, fd: bool, startup: Any, drive_id: int = 0, quantise: bool = True) -> None:
        from fluxtrack.dbc.codec import Codec
        from fluxtrack.runtime.config import load_config
        from fluxtrack.runtime.inputs import build_converter

        self.inner = inner
        self.fd = fd
        c = Codec.load(drive_id)
        self._rx = c.receiver()
        m = load_config().drives[0].input  # the shipped mapping: what `serve` uses for our DBC
        names = c.row_names("DRIVE_SAMPLE_FD") if fd else c.signal_names("DRIVE_SAMPLE")
        self._convert = build_converter(m, lambda r: names.index(r.signal))
        self._w_gain = m.w_M.gain if m.w_M is not None else None
        self._e_sample = c.encoder("DRIVE_SAMPLE_FD" if fd else "DRIVE_SAMPLE")
        self._e_enc = c.encoder("DRIVE_ENCODER")
        self._e_state = c.encoder("EST_STATE_FD" if fd else "EST_STATE")
        self._ids = {n: c.frame_id(n) for n in ("DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "DRIVE_ENCODER",
                                                  "EST_STATE", "EST_STATE_FD")}
        self._held = (startup.w_M, startup.theta_e, startup.psi_r if startup.psi_r is not None else 0.0)
        self.published = 0
        self.quantise = quantise  # False: only the publish/hold rule (to tell its effect from quantisation's)

    def _through(self, name: str, data: bytes, fd: bool):
        r = self._rx.decode(self._ids[name], data, fd)
        if not self.quantise:
            return None
        assert r.ok, r
        return r

    def step(self, s: Any) -> Any:
        from fluxtrack.core.signals import Sample
        from fluxtrack.runtime.supervision import may_publish_on_can

        if not self.quantise:
            e = self.inner.step(s)
            if may_publish_on_can(e.state) and all(map(math.isfinite, (e.w_M, e.theta_e, e.psi_r))):
                self._held = (e.w_M, e.theta_e, e.psi_r)
                self.published += 1
            w_M, th, psi = self._held
            return replace(e, w_M=w_M, theta_e=th, psi_r_ab=(psi, 0.0))
        i_a, i_b = inverse_clarke(*s.i_s_ab)
        if self.fd:
            r = self._through("DRIVE_SAMPLE_FD", self._e_sample.encode_batch(s.seq, [(i_a, i_b, *s.u_s_ab)]), True)
            vals = r.rows[0]
        else:
            vals = self._through("DRIVE_SAMPLE", self._e_sample.encode(i_a, i_b, *s.u_s_ab), False).values
        i_s_ab, u_s_ab = self._convert(vals)
        w = None
        if s.w_M_meas is not None and self._w_gain is not None:
            w = self._through("DRIVE_ENCODER", self._e_enc.encode(s.w_M_meas, 0.0), False).values[0] * self._w_gain
        e = self.inner.step(Sample(s.t, s.seq, i_s_ab, u_s_ab, w))
        if may_publish_on_can(e.state) and all(map(math.isfinite, (e.w_M, e.theta_e, e.psi_r))):
            if self.fd:
                r = self._through("EST_STATE_FD", self._e_state.encode_batch(s.seq, [(e.w_M, e.theta_e, e.psi_r)]), True)
                self._held = r.rows[0]
            else:
                self._held = self._through("EST_STATE", self._e_state.encode(e.w_M, e.theta_e, e.psi_r, s.seq & 15),
                                           False).values[:3]
            self.published += 1
        w_M, th, psi = self._held
        return replace(e, w_M=w_M, theta_e=th, psi_r_ab=(psi, 0.0))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def close(self) -> None:
        self.inner.close()


def can_path_run(scenario, algorithm: str | None, fd: bool = False, seed: int | None = None, quantise: bool = True,
                 variant: str = "sensorless"):
    """The offline closed loop (sensorless, or sensorless-comp) with the CAN path modelled (CanPathEstimator)."""
    from fluxtrack.estimators.base import create, default_name
    from fluxtrack.tools.closed_loop import run_closed_loop
    from fluxtrack.sim_ecu.drive import DriveSimulation
    from fluxtrack.sim_ecu.ecu import startup_feedback

    algorithm = algorithm or default_name(scenario.params.type)
    inner = create(algorithm, scenario.params, scenario.T_s, realtime=False)
    est = CanPathEstimator(inner, fd, startup_feedback(DriveSimulation(scenario, seed=seed)), quantise=quantise)
    try:
        return run_closed_loop(scenario, algorithm, variant, seed=seed, estimator=est)
    finally:
        est.close()


# ------------------------------------------------------------------------------ CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME", help=f"scenario (default {DEFAULT_SCENARIO})")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help=f"simulated seconds (default {DEFAULT_DURATION:g} for {DEFAULT_SCENARIO}, else the scenario's)")
    parser.add_argument("--algorithm", default=None, metavar="NAME", help="estimator (default: the machine type's default)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: deterministic, equals the offline runner (default); realtime: paced at T_s")
    parser.add_argument("--T-s", dest="T_s", type=float, default=None, metavar="S",
                        help="sample period overriding the scenario's (e.g. 1e-3: 1 kHz on classic CAN in realtime)")
    parser.add_argument("--fd", action="store_true", help="CAN FD: DRIVE_SAMPLE_FD / EST_STATE_FD (16-bit samples, SEQ)")
    parser.add_argument("--batch", type=int, default=None, metavar="N", help="realtime + FD: samples per frame (default 5)")
    parser.add_argument("--compensation", action="store_true", help="PMSM: load feed-forward from the estimator")
    parser.add_argument("--transport", choices=TRANSPORTS, default="auto", help="how the two sides meet (default auto)")
    parser.add_argument("--out", default="demo-out", metavar="DIR", help="plots and summary.json (default ./demo-out)")
    parser.add_argument("--seed", type=int, default=None, help="noise seed (default: the scenario's)")
    parser.add_argument("--no-compare", action="store_true", help="lockstep: skip the offline comparison runs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--deadline", type=float, default=None, metavar="S",
                        help="wall-time bound of the run: both sides are stopped after S s, what was "
                             "recorded is reported, exit 1 (default 60 s + 5 ms per sample)")
    parser.add_argument("--fleet", type=int, default=None, metavar="N",
                        help="a fleet instead: one zenoh router, N services x 2 drives, each with its sim ECUs on "
                             "its own netns bus; delivery per drive, liveliness, router latency (needs root)")
    parser.add_argument("--in-netns", action="store_true", help=argparse.SUPPRESS)  # set by the re-run in the namespace


@dataclass(frozen=True)
class DemoPlan:
    scenario: Any
    algorithm: str
    clock: str
    fd: bool
    batch: int
    compensation: bool
    seed: int | None
    out: Path
    machine_path: Path
    deadline_s: float = math.inf


def _plan(args: argparse.Namespace) -> DemoPlan:
    from fluxtrack.estimators import base as est_base
    from fluxtrack.sim_ecu.scenario import MACHINE_DIR, load_scenario

    sc = load_scenario(args.scenario)
    dur = args.duration
    if dur is not None and not (math.isfinite(dur) and dur > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {dur}")
    if dur is None and sc.name == DEFAULT_SCENARIO:
        dur = DEFAULT_DURATION
    if args.T_s is not None:
        if not (math.isfinite(args.T_s) and 0 < args.T_s <= 6.5e-3):
            raise ConfigError(f"--T-s must be in (0, 6.5e-3] s, got {args.T_s}")
        sc = replace(sc, T_s=float(args.T_s))
    if dur is not None:
        sc = sc.shortened(min(dur, sc.duration))
    mtype = sc.params.type
    algo = args.algorithm or est_base.default_name(mtype)
    if algo not in est_base.names(mtype):
        raise ConfigError(f"algorithm {algo!r} is not one for {mtype} machines; choose from {', '.join(est_base.names(mtype))}")
    if args.compensation and mtype != "pmsm":
        raise ConfigError("--compensation (load feed-forward) is for PMSM scenarios")
    mp = Path(sc.machine)
    if not mp.is_absolute():
        mp = MACHINE_DIR / f"{sc.machine}.toml" if not mp.suffix else (Path(sc.source).parent / mp)
    if not mp.is_file():
        raise ConfigError(f"scenario {sc.name!r}: the demo needs its machine as a file (got {sc.machine!r})")
    batch = args.batch if args.batch is not None else (5 if args.fd and args.clock == "realtime" else 1)
    if batch != 1 and not args.fd:
        raise ConfigError("--batch needs --fd (classic CAN carries one sample per frame)")
    if batch != 1 and args.clock == "lockstep":
        raise ConfigError("lockstep needs --batch 1")
    if not 1 <= batch <= 7:
        raise ConfigError(f"--batch must be 1..7, got {batch}")
    deadline = args.deadline
    if deadline is not None and not (math.isfinite(deadline) and deadline > 0):
        raise ConfigError(f"--deadline must be a positive number of seconds, got {deadline}")
    if deadline is None:
        deadline = deadline_for(sc.n_samples)
    return DemoPlan(sc, algo, args.clock, bool(args.fd), batch, bool(args.compensation), args.seed,
                    Path(args.out), mp.resolve(), float(deadline))


def deadline_for(n_samples: int) -> float:
    """The default wall-time bound of a demo run (s): generous, 60 s + 5 ms per sample (a
    healthy lockstep run on a loaded 2-core machine needs ~0.5 ms per sample)."""
    return 60.0 + 5e-3 * n_samples


class _Deadline:
    """Calls `on_expiry` once, `seconds` from now (a daemon timer); `expired` says whether it did."""

    def __init__(self, seconds: float, on_expiry) -> None:
        self.expired = False
        self.seconds = seconds
        self._fn = on_expiry
        self._t = threading.Timer(seconds, self._fire) if math.isfinite(seconds) else None
        if self._t is not None:
            self._t.daemon = True
            self._t.start()

    def _fire(self) -> None:
        self.expired = True
        self._fn()

    def cancel(self) -> None:
        if self._t is not None:
            self._t.cancel()


def _netns_reason() -> str | None:
    from fluxtrack.tools.netns import netns_unavailable

    return netns_unavailable()


def _private_netns() -> bool:
    """True when this process is in a namespace with only lo (the demo's own)."""
    import socket

    try:
        return [name for _, name in socket.if_nameindex()] == ["lo"]  # this netns (sysfs may show the host's)
    except OSError:
        return False


def run(args: argparse.Namespace) -> int:
    if args.fleet is not None:
        if not 1 <= args.fleet <= 8:
            raise ConfigError(f"--fleet must be 1..8 services (2 drives each, ids 0..15), got {args.fleet}")
        from fluxtrack.tools.fleet import demo as fleet_demo

        return fleet_demo(args.fleet, Path(args.out) / "fleet")
    plan = _plan(args)  # every input checked before anything starts
    try:
        plan.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {plan.out}: cannot create the directory: {exc.strerror}") from None
    if args.in_netns:
        if not _private_netns():
            raise ConfigError("--in-netns outside a private network namespace: refusing udp_multicast on host interfaces")
        return _run_processes(plan, {"interface": "udp_multicast", "channel": UDP_CHANNEL},
                              "udp_multicast in a private network namespace", args)
    transport = args.transport
    if transport == "auto":
        if _netns_reason() is None:
            transport = "netns"
        elif Path("/sys/class/net/vcan0").exists():
            transport = "vcan"
        else:
            transport = "virtual"
    if transport == "netns":
        why = _netns_reason()
        if why:
            raise ConfigError(f"--transport netns: cannot make a private network namespace ({why})")
        return _rerun_in_netns(args, plan)
    if transport == "vcan":
        if not Path("/sys/class/net/vcan0").exists():
            raise ConfigError("--transport vcan: there is no vcan0 interface")
        return _run_processes(plan, {"interface": "socketcan", "channel": "vcan0"}, "socketcan vcan0", args)
    return _run_in_process(plan, args)


def _rerun_in_netns(args: argparse.Namespace, plan: DemoPlan) -> int:
    argv = [a for a in sys.argv[1:]]
    # `fluxtrack demo ...` again, inside the namespace (the out dir made absolute)
    i = argv.index("demo") if "demo" in argv else 0
    rest = [a for a in argv[i + 1:]]
    cmd = [sys.executable, "-m", "fluxtrack.cli", "demo", *rest, "--in-netns", "--out", str(plan.out.resolve())]
    setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$@\""
    proc = subprocess.Popen(["unshare", "-n", "sh", "-c", setup, "sh", *cmd])
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            return 130


# ------------------------------------------------------------------------------ running it

def _service_config(plan: DemoPlan, bus: dict[str, Any]) -> str:
    def val(v: Any) -> str:
        return json.dumps(v) if not isinstance(v, bool) else ("true" if v else "false")

    lines = ["# written by fluxtrack demo", "[bus]"]
    lines += [f"{k} = {val(v)}" for k, v in bus.items()]
    lines += [f"fd = {val(plan.fd)}", "", "[[drive]]", "id = 0", f"machine = {val(str(plan.machine_path))}",
              f"algorithm = {val(plan.algorithm)}", "", "[input]", f"T_s = {plan.scenario.T_s!r}", "",
              # as the shipped config: the sim ECU's encoder is the PSO's speed reference (stf-pso
              # holds its rounds without one) and the health monitor's plausibility check
              "[input.speed]", 'w_M = { message = "DRIVE_ENCODER", signal = "W_M" }', "",
              "[zenoh]", "enabled = false", "", "[log]", "level = \"warning\"", "report_interval_s = 0.0", ""]
    return "\n".join(lines)


def _ecu_argv(plan: DemoPlan, bus: dict[str, Any], record: Path, summary: Path, progress: int) -> list[str]:
    sc = plan.scenario
    argv = [sys.executable, "-m", "fluxtrack.cli", "sim-ecu", "--scenario", sc.source or sc.name,
            "--duration", repr(sc.duration), "--clock", plan.clock, "--feedback", "sensorless",
            "-i", bus["interface"], "-c", bus["channel"], "--record-out", str(record), "--summary", str(summary),
            "--progress", str(progress), "--batch", str(plan.batch), "--T-s", repr(sc.T_s)]
    if plan.fd:
        argv.append("--fd")
    if plan.compensation:
        argv.append("--compensation")
    if plan.seed is not None:
        argv += ["--seed", str(plan.seed)]
    return argv


def _wait_file(path: Path, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            return
        if proc.poll() is not None:
            raise ConfigError(f"the service exited with status {proc.returncode} before it was ready "
                              f"(see {path.parent / 'serve.log'})")
        time.sleep(0.01)
    raise ConfigError(f"the service was not ready within {timeout:g} s")


def _stop(proc: subprocess.Popen | None, timeout: float = 10.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _bar(plan: DemoPlan, args: argparse.Namespace):
    if args.no_progress:
        return None
    from tqdm import tqdm

    return tqdm(total=plan.scenario.n_samples, unit="sample", desc=f"demo {plan.scenario.name} {plan.clock}",
                file=sys.stderr, mininterval=0.2)


def _run_processes(plan: DemoPlan, bus: dict[str, Any], how: str, args: argparse.Namespace) -> int:
    out = plan.out
    print(f"demo: transport {how}; sim ECU and service are separate processes", flush=True)
    cfg_path = out / "serve.toml"
    cfg_path.write_text(_service_config(plan, bus), encoding="utf-8")
    ready, serve_summary = out / ".serve-ready", out / "serve-summary.json"
    record, ecu_summary = out / "ecu-record.npz", out / "ecu-summary.json"
    for p in (ready, serve_summary, record, ecu_summary):
        p.unlink(missing_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    svc = ecu = None
    procs: list[subprocess.Popen] = []

    def expire() -> None:  # the deadline: stop both (SIGTERM: the ECU still writes its record)
        for p in list(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)

    deadline = _Deadline(plan.deadline_s, expire)
    t_end = time.monotonic() + plan.deadline_s
    bar = _bar(plan, args)
    with open(out / "serve.log", "w", encoding="utf-8") as log:
        try:
            svc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(cfg_path),
                                    "--ready-file", str(ready), "--summary", str(serve_summary), "--no-zenoh"],
                                   stdout=log, stderr=subprocess.STDOUT, env=env)
            procs.append(svc)
            try:
                _wait_file(ready, svc, min(120.0, max(0.0, t_end - time.monotonic())))
            except ConfigError:
                if deadline.expired or time.monotonic() >= t_end:
                    print(f"fluxtrack demo: error: the service was not ready within the {plan.deadline_s:g} s deadline",
                          file=sys.stderr)
                    return 1
                raise
            ecu = subprocess.Popen(_ecu_argv(plan, bus, record, ecu_summary, 200), stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, env=env)
            procs.append(ecu)
            lines: list[str] = []
            assert ecu.stderr is not None
            for line in ecu.stderr:  # progress lines until the ECU ends (its stderr closes)
                if line.startswith("progress "):
                    k = int(line.split()[1])
                    if bar is not None:
                        bar.update(k - bar.n)
                else:
                    lines.append(line.rstrip())
            rc = ecu.wait(30)
            ecu_out = ecu.stdout.read() if ecu.stdout else ""
            if deadline.expired:
                _stop(svc)  # its summary is written on SIGTERM
            elif rc != 0:
                raise ConfigError(f"the sim ECU failed (status {rc}): {' | '.join(lines[-3:]) or ecu_out.strip()}")
            if svc.poll() is not None and not deadline.expired:
                print(f"fluxtrack demo: error: the service exited with status {svc.returncode} during the run "
                      f"(see {out / 'serve.log'})", file=sys.stderr)
                return 1
        finally:
            deadline.cancel()
            if bar is not None:
                bar.close()
            _stop(ecu)
            _stop(svc)
    from fluxtrack.sim_ecu.ecu import EcuRecord

    if not record.exists() or not ecu_summary.exists():
        print(f"fluxtrack demo: error: the run did not finish within the {plan.deadline_s:g} s deadline "
              f"and the sim ECU wrote no record", file=sys.stderr)
        return 1
    rec = EcuRecord.load(record)
    ecu_sum = json.loads(ecu_summary.read_text(encoding="utf-8"))
    svc_sum = json.loads(serve_summary.read_text(encoding="utf-8")) if serve_summary.exists() else {}
    rc = _report(plan, rec, ecu_sum, svc_sum, how, args, compare=not deadline.expired)
    return _deadline_error(plan, ecu_sum) if deadline.expired else rc


def _deadline_error(plan: DemoPlan, ecu_sum: dict) -> int:
    print(f"fluxtrack demo: error: the run did not finish within the {plan.deadline_s:g} s deadline: stopped after "
          f"{ecu_sum.get('samples')} of {plan.scenario.n_samples} samples (lockstep timeouts "
          f"{ecu_sum.get('lockstep_timeouts')})", file=sys.stderr)
    return 1


def _run_in_process(plan: DemoPlan, args: argparse.Namespace) -> int:
    import can

    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.config import config_from_dict
    import tomllib

    from fluxtrack.sim_ecu.ecu import EcuConfig, SimEcu

    how = "python-can virtual bus in one process (no netns, no vcan0: service in a thread)"
    print(f"demo: transport {how}", flush=True)
    channel = f"fluxtrack-demo-{os.getpid()}"
    bus_kw = {"interface": "virtual", "channel": channel}
    text = _service_config(plan, bus_kw)
    (plan.out / "serve.toml").write_text(text, encoding="utf-8")
    cfg = config_from_dict(tomllib.loads(text), source="demo", base_dir=plan.out)
    svc = Service(cfg, bus=can.Bus(**bus_kw, fd=plan.fd), publishers=[])
    stop = threading.Event()
    svc.open()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True, name="demo-service")
    th.start()
    bar = _bar(plan, args)
    bus = can.Bus(**bus_kw, fd=plan.fd)
    ecu_stop = threading.Event()
    deadline = _Deadline(plan.deadline_s, ecu_stop.set)
    try:
        settings = EcuConfig(clock=plan.clock, feedback="sensorless", compensation=plan.compensation,
                               fd=plan.fd, batch=plan.batch, record=True, progress_every=200 if bar else 0)
        ecu = SimEcu(plan.scenario, bus, settings, seed=plan.seed,
                     progress=(lambda k, n, sm: bar.update(k - bar.n)) if bar else None)
        summary = ecu.run(ecu_stop)
    finally:
        deadline.cancel()
        if bar is not None:
            bar.close()
        stop.set()
        th.join(10)
        svc.close()
        svc.bus.shutdown()
        bus.shutdown()
    rc = _report(plan, ecu.record.trimmed(), summary.as_dict(), svc.summary(), how, args,
                 compare=not deadline.expired)
    return _deadline_error(plan, summary.as_dict()) if deadline.expired else rc


# ------------------------------------------------------------------------------ results

def hil_signals(rec, machine_type: str) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """(t, est, truth, mask) from an EcuRecord: est of the samples whose estimate arrived (mask)."""
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS

    c = {n: rec.meas[:, i] for i, n in enumerate(MEAS_FIELDS)}
    psi_ab = np.column_stack([c["psi_r_alpha"], c["psi_r_beta"]])
    theta = np.arctan2(psi_ab[:, 1], psi_ab[:, 0]) if machine_type == "induction" else c["theta_e"]
    truth = {"w_M": c["w_M"], "theta_e": theta, "psi_r_ab": psi_ab}
    w, th, psi = rec.est[:, 0], rec.est[:, 1], rec.est[:, 2]
    est = {"w_M": w, "theta_e": th, "psi_r_ab": np.column_stack([psi * np.cos(th), psi * np.sin(th)])}
    mask = np.isfinite(w)
    return c["t"], est, truth, mask


def compare_runs(rec, ref) -> dict[str, float]:
    """Largest differences between a HIL record and an offline RunResult over the same samples:
    true speed w_M (rad/s), measured current |di_s_ab| (A), reported voltage |du_s_ab| (V)."""
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS

    n = min(rec.n, len(ref.t))
    c = {f: rec.meas[:n, i] for i, f in enumerate(MEAS_FIELDS)}
    dw = c["w_M"] - ref.truth["w_M"][:n]
    di = np.hypot(c["i_alpha"] - ref.meas["i_s_ab"][:n, 0], c["i_beta"] - ref.meas["i_s_ab"][:n, 1])
    du = np.hypot(c["u_alpha"] - ref.meas["u_s_ab"][:n, 0], c["u_beta"] - ref.meas["u_s_ab"][:n, 1])
    return {"w_M_max": float(np.max(np.abs(dw))), "w_M_rms": float(np.sqrt(np.mean(dw ** 2))),
            "i_s_max": float(np.max(di)), "u_s_max": float(np.max(du)), "n": n}


def _deterministic_in_serve(algorithm: str) -> bool:
    """False for stf-pso: in `serve` its PSO rounds run in a worker process (create(realtime=True)),
    applied when they finish, so the HIL run depends on timing and cannot equal an offline run."""
    return algorithm != "stf-pso"


def _report(plan: DemoPlan, rec, ecu_sum: dict, svc_sum: dict, how: str, args: argparse.Namespace,
            compare: bool = True) -> int:
    from fluxtrack.tools import metrics as M
    from fluxtrack.tools.closed_loop import run_closed_loop, segments_of

    sc = plan.scenario
    t, est, truth, mask = hil_signals(rec, sc.params.type)
    segs = segments_of(sc)
    rows = M.segment_metrics(t[mask], {k: v[mask] for k, v in est.items()}, {k: v[mask] for k, v in truth.items()},
                             segs) if mask.any() else []
    drive = (svc_sum.get("drives") or {}).get("0", {})
    counters = drive.get("counters", {})
    lat = drive.get("latency_us", {})
    out: dict[str, Any] = {"scenario": sc.name, "duration_s": sc.duration, "T_s": sc.T_s, "algorithm": plan.algorithm,
                           "clock": plan.clock, "fd": plan.fd, "batch": plan.batch, "transport": how,
                           "ecu": ecu_sum, "service": svc_sum, "metrics": [r.as_dict() for r in rows]}
    print()
    print(f"## {sc.name}: {sc.params.type}, {plan.algorithm}, sensorless over CAN{' FD' if plan.fd else ''}, "
          f"{plan.clock}, {sc.duration:g} s at T_s = {sc.T_s * 1e6:g} us")
    if not getattr(args, "algorithm", None):
        print(f"algorithm {plan.algorithm}: the {sc.params.type} machine's default"
              + (" (STF + online PSO of R_s, L_s, J, the encoder speed of DRIVE_ENCODER as its reference; "
                 "stable in the sensorless closed loop)" if plan.algorithm == "stf-pso" else ""))
    print()
    print(M.segment_table(rows) if rows else "(no estimates received)")
    print()
    e2e = counters.get("e2e_errors", 0)
    print(f"frames: ECU sent {ecu_sum.get('frames')} ({ecu_sum.get('samples')} samples), service in "
          f"{counters.get('frames_in', '?')} / published {counters.get('published', '?')}; "
          f"EST_STATE at the ECU {ecu_sum.get('est_received')} accepted, {ecu_sum.get('est_rejected')} rejected; "
          f"E2E errors at the service {e2e}, samples lost {counters.get('samples_lost', '?')}")
    if plan.clock == "realtime":
        def us(x):
            return "n/a" if x is None else f"{x * 1e6:.0f} us"
        print(f"realtime: deadline misses {ecu_sum.get('deadline_misses')}, lateness p50 {us(ecu_sum.get('lateness_p50_s'))} "
              f"p99 {us(ecu_sum.get('lateness_p99_s'))} worst {us(ecu_sum.get('worst_lateness_s'))}; "
              f"round trip sample->estimate p50 {us(ecu_sum.get('latency_p50_s'))} p99 {us(ecu_sum.get('latency_p99_s'))}; "
              f"service latency p50 {lat.get('p50', float('nan')):.0f} us p99 {lat.get('p99', float('nan')):.0f} us")
    else:
        no_est = int(rec.n - int(mask.sum()))
        out["samples_without_estimate"] = no_est
        print(f"lockstep: timeouts {ecu_sum.get('lockstep_timeouts')}, samples answered by EST_LOAD "
              f"{ecu_sum.get('load_received')}, samples without an EST_STATE {no_est} (estimator INIT / suppressed)")
        if not args.no_compare and compare and rec.n == sc.n_samples:
            variant = "sensorless-comp" if plan.compensation else "sensorless"
            if _deterministic_in_serve(plan.algorithm):
                d_can = compare_runs(rec, can_path_run(sc, plan.algorithm, plan.fd, plan.seed, variant=variant))
                out["vs_can_path"] = d_can
                print(f"vs offline runner with the CAN path modelled: max |dw_M| {d_can['w_M_max']:.3g} rad/s, "
                      f"max |du_s| {d_can['u_s_max']:.3g} V")
            else:
                print(f"vs offline runner with the CAN path modelled: skipped ({plan.algorithm} runs its PSO in a "
                      f"worker process in serve, so the HIL run depends on timing; --algorithm stf for an exact comparison)")
            ref_off = run_closed_loop(sc, plan.algorithm, variant, seed=plan.seed)
            d_off = compare_runs(rec, ref_off)
            out["vs_offline"] = d_off
            if plan.compensation:
                _print_compensation(out, rec, run_closed_loop(sc, plan.algorithm, "sensorless", seed=plan.seed),
                                    segs)
            print(f"vs plain offline runner (CAN quantisation + start-up): max |dw_M| {d_off['w_M_max']:.3g} rad/s, "
                  f"RMS {d_off['w_M_rms']:.3g} rad/s, max |du_s| {d_off['u_s_max']:.3g} V")
    files = _plots(plan, t, est, truth, mask, rec, plan.out)
    (plan.out / "summary.json").write_text(json.dumps(out, indent=1, default=_json_default), encoding="utf-8")
    print(f"plots: {', '.join(str(f) for f in files)}; summary: {plan.out / 'summary.json'}")
    return 0


def _print_compensation(out: dict, rec, ref_plain, segs: dict) -> None:
    """The load feed-forward's effect: speed tracking error |w_M_ref - w_M| of the HIL run (with
    compensation) against the offline sensorless run without it, per segment after the start."""
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS

    t = rec.meas[:, MEAS_FIELDS.index("t")]
    e_hil = np.abs(rec.meas[:, MEAS_FIELDS.index("w_M_ref")] - rec.meas[:, MEAS_FIELDS.index("w_M")])
    n = min(len(t), len(ref_plain.t))
    e_off = np.abs(ref_plain.truth["w_M_ref"][:n] - ref_plain.truth["w_M"][:n])
    res = {}
    print("compensation (load feed-forward from EST_LOAD) vs none (offline sensorless): speed tracking error")
    print("| segment | max |w_M_ref - w_M| with (rad/s) | without (rad/s) |")
    print("|---|---|---|")
    for name, (a, b) in segs.items():
        m = (t[:n] >= a) & (t[:n] < b)
        if not m.any() or a == 0:
            continue
        w, wo = float(e_hil[:n][m].max()), float(e_off[m].max())
        res[name] = {"with": w, "without": wo}
        print(f"| {name} | {w:.3f} | {wo:.3f} |")
    out["compensation"] = res


def _json_default(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return str(x)


def _plots(plan: DemoPlan, t, est, truth, mask, rec, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fluxtrack.tools.metrics import angle_error, flux_error_pct
    from fluxtrack.tools.plot import Series, speed_figure
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS

    w_ref = rec.meas[:, MEAS_FIELDS.index("w_M_ref")]
    files = []
    errors = {"w_M_err": (est["w_M"] - truth["w_M"])[mask],
              "theta_e_err": angle_error(est["theta_e"], truth["theta_e"])[mask]}
    if plan.scenario.params.type == "induction":
        errors["psi_r_err_pct"] = flux_error_pct(est["psi_r_ab"], truth["psi_r_ab"])[mask]
    series = Series(f"{plan.scenario.name}: sensorless over CAN, {plan.algorithm}, {plan.clock}", t[mask],
                    est["w_M"][mask], truth["w_M"][mask], w_ref[mask], errors)
    p = out / "demo-speed.png"
    speed_figure(series, p, "w_M estimate (EST_STATE)")
    files.append(p)
    if plan.clock == "realtime":
        lat = (rec.t_rx - rec.t_send)
        lat = lat[np.isfinite(lat)] * 1e6
        if lat.size:
            fig, ax = plt.subplots(figsize=(7, 4))
            ax.hist(lat, bins=100)
            ax.set_xlabel("sample frame -> its estimate at the ECU (us)")
            ax.set_ylabel("samples")
            fig.tight_layout()
            p = out / "demo-latency.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            files.append(p)
    return files
