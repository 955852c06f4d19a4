"""A fleet of fluxtrack services over one zenoh router, with sim ECUs (`fluxtrack demo --fleet N`,
and the fleet integration test).

    router    a Python zenoh session in router mode on tcp/127.0.0.1:PORT (scouting off)
    services  N `fluxtrack serve` processes in client mode connected to the router, each with
              `drives_per_service` drives (ids i*k .. i*k+k-1), each on its own CAN bus: python-can
              udp_multicast inside its own private network namespace (the bus is opened there,
              `[bus] netns`; the zenoh session stays on the host's loopback)
    ECUs      one `fluxtrack sim-ecu` process per drive inside its service's namespace (realtime,
              sensored, at `T_s`; `duration` only bounds the run: the ECUs are stopped by SIGTERM
              once the checks below are done)
    viewer    a zenoh client of the router counting every estimate per drive (by seq) and the
              liveliness of every drive (`fluxtrack.tools.zenoh_view`)

`run_fleet` stops service 0 once its drives have delivered `stop_after` estimates each, measures
how long until the viewer sees their liveliness go, checks that the other drives keep flowing,
stops the ECUs and the other services, and compares the estimates each service published
(`serve --summary`: zenoh `published` per drive) with those the viewer received. The router's
added latency is a ping over the router against one over a direct peer link (`router_latency`).
Needs root (network namespaces).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fluxtrack.core.errors import ConfigError

UDP_GROUP = "239.74.163.3"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _zcfg(table: dict[str, Any]) -> Any:
    from fluxtrack.runtime.zenoh_config import to_zenoh_config, zenoh_config_from_dict

    return to_zenoh_config(zenoh_config_from_dict({"multicast_scouting": False, **table}))


def open_router(port: int) -> Any:
    """A zenoh router on tcp/127.0.0.1:port (a Python session in router mode)."""
    import zenoh

    return zenoh.open(_zcfg({"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"], "connect": []}))


class Viewer:
    """Counts estimates per drive and stamps liveliness changes (monotonic s); zenoh's threads."""

    def __init__(self, endpoint: str, prefix: str = "fluxtrack") -> None:
        from fluxtrack.tools import zenoh_view

        self.prefix = prefix
        self.lock = threading.Lock()
        self.seqs: dict[int, set[int]] = {}
        self.duplicates: dict[int, int] = {}
        self.alive: dict[int, bool] = {}
        self.changes: list[tuple[float, int, bool]] = []
        self.cond = threading.Condition(self.lock)
        self.session = zenoh_view.open_session([endpoint])
        self.subs = zenoh_view.subscribe(self.session, prefix, None, self._on_sample, self._on_alive)

    def _on_sample(self, sample: Any) -> None:
        from fluxtrack.tools.zenoh_view import parse_key

        where = parse_key(self.prefix, str(sample.key_expr))
        if where is None or where[1] != "estimate":
            return
        body = json.loads(sample.payload.to_bytes())
        with self.cond:
            got = self.seqs.setdefault(where[0], set())
            for s in body["samples"]:
                if s["seq"] in got:
                    self.duplicates[where[0]] = self.duplicates.get(where[0], 0) + 1
                got.add(s["seq"])
            self.cond.notify_all()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        from fluxtrack.tools.zenoh_view import parse_key

        where = parse_key(self.prefix, str(sample.key_expr))
        if where is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self.cond:
            self.alive[where[0]] = up
            self.changes.append((time.monotonic(), where[0], up))
            self.cond.notify_all()

    def count(self, d: int) -> int:
        with self.lock:
            return len(self.seqs.get(d, ()))

    def wait(self, cond: Any, timeout: float) -> bool:
        """Wait (bounded) until cond() holds, woken by every sample and liveliness change."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not cond():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.5))
        return True

    def close(self) -> None:
        from fluxtrack.tools.zenoh_view import close_session

        close_session(self.session, self.subs)


def router_latency(endpoint: str, n: int = 300) -> dict[str, float]:
    """Median ping round trip (us) between two client sessions over the router, and between two
    peers connected directly; the router's added one-way latency is half the difference."""
    import zenoh

    def rtt(a_cfg: Any, b_cfg: Any) -> float:
        a, b = zenoh.open(a_cfg), zenoh.open(b_cfg)
        got = threading.Event()
        try:
            sub_b = b.declare_subscriber("fleet/ping", lambda s: b.put("fleet/pong", s.payload.to_bytes()))
            sub_a = a.declare_subscriber("fleet/pong", lambda s: got.set())
            pub = a.declare_publisher("fleet/ping")
            for _ in range(50):  # until the route is up both ways
                got.clear()
                pub.put(b"x")
                if got.wait(0.2):
                    break
            times = []
            for _ in range(n):
                got.clear()
                t0 = time.perf_counter()
                pub.put(b"x")
                if not got.wait(2.0):
                    raise RuntimeError("ping lost")
                times.append(time.perf_counter() - t0)
            sub_a.undeclare()
            sub_b.undeclare()
            times.sort()
            return times[len(times) // 2] * 1e6
        finally:
            a.close()
            b.close()

    client = {"mode": "client", "listen": [], "connect": [endpoint]}
    via_router = rtt(_zcfg(client), _zcfg(client))
    port = free_port()
    direct = rtt(_zcfg({"mode": "peer", "listen": [], "connect": [f"tcp/127.0.0.1:{port}"]}),
                 _zcfg({"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"], "connect": []}))
    return {"rtt_router_us": via_router, "rtt_direct_us": direct, "router_added_us": (via_router - direct) / 2}


@dataclass
class ServiceProc:
    index: int
    drives: list[int]
    netns: Any
    proc: subprocess.Popen
    summary: Path
    ecus: list[subprocess.Popen] = field(default_factory=list)
    signalled: bool = False  # SIGTERM sent: it is stopping (not signalled twice)


class Fleet:
    """Router, services and ECUs; `close()` stops whatever still runs (bounded waits)."""

    def __init__(self, n_services: int = 3, drives_per_service: int = 2, workdir: str | Path = "fleet-out",
                 scenario: str = "im-stf-paper", T_s: float = 1e-3, duration: float = 120.0,
                 router_port: int | None = None, machine: str = "im-paper", algorithm: str = "stf") -> None:
        from fluxtrack.tools.netns import netns_unavailable

        why = netns_unavailable()
        if why:
            raise ConfigError(f"the fleet {why}")
        if not 1 <= n_services * drives_per_service <= 16:
            raise ConfigError(f"a fleet of {n_services} x {drives_per_service} drives: drive ids are 0..15")
        self.n, self.k = n_services, drives_per_service
        self.out = Path(workdir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.scenario, self.T_s, self.duration = scenario, T_s, duration
        self.machine, self.algorithm = machine, algorithm
        self.port = router_port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.router: Any = None
        self.services: list[ServiceProc] = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")

    def start(self, ready_timeout: float = 120.0) -> None:
        """The router, then every service (each ready: bus open, loop running)."""
        from fluxtrack.tools.netns import PrivateNetns

        self.router = open_router(self.port)
        for i in range(self.n):
            ns = PrivateNetns()
            drives = list(range(i * self.k, (i + 1) * self.k))
            cfg = self.out / f"serve{i}.toml"
            cfg.write_text(self._service_toml(drives, ns.path), encoding="utf-8")
            ready, summary = self.out / f".serve{i}.ready", self.out / f"serve{i}-summary.json"
            for p in (ready, summary):
                p.unlink(missing_ok=True)
            log = open(self.out / f"serve{i}.log", "w", encoding="utf-8")
            proc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(cfg),
                                     "--ready-file", str(ready), "--summary", str(summary)],
                                    stdout=log, stderr=subprocess.STDOUT, env=self.env)
            log.close()
            self.services.append(ServiceProc(i, drives, ns, proc, summary))
            self._ready = getattr(self, "_ready", []) + [ready]
        deadline = time.monotonic() + ready_timeout
        for s, ready in zip(self.services, self._ready):
            while not ready.exists():
                if s.proc.poll() is not None:
                    raise ConfigError(f"service {s.index} exited with status {s.proc.returncode} "
                                      f"(see {self.out / f'serve{s.index}.log'})")
                if time.monotonic() > deadline:
                    raise ConfigError(f"service {s.index} was not ready within {ready_timeout:g} s")
                time.sleep(0.05)  # polling a file another process creates (bounded)

    def _service_toml(self, drives: list[int], netns: str) -> str:
        lines = ["# written by fluxtrack.tools.fleet", "[bus]", 'interface = "udp_multicast"',
                 f'channel = "{UDP_GROUP}"', f'netns = "{netns}"', ""]
        for d in drives:
            lines += ["[[drive]]", f"id = {d}", f'machine = "{self.machine}"', f'algorithm = "{self.algorithm}"', ""]
        lines += ["[input]", f"T_s = {self.T_s!r}", "", "[zenoh]", 'mode = "client"', "listen = []",
                  f'connect = ["{self.endpoint}"]', "multicast_scouting = false", "",
                  "[log]", 'level = "warning"', "report_interval_s = 0.0", ""]
        return "\n".join(lines)

    def start_ecus(self) -> None:
        for s in self.services:
            for d in s.drives:
                argv = [sys.executable, "-m", "fluxtrack.cli", "sim-ecu", "--scenario", self.scenario, "--clock", "realtime",
                        "--feedback", "sensored", "--drive", str(d), "-i", "udp_multicast", "-c", UDP_GROUP,
                        "--T-s", repr(self.T_s), "--duration", repr(self.duration),
                        "--summary", str(self.out / f"ecu{d}-summary.json")]
                s.ecus.append(s.netns.popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=self.env))

    def stop_ecus(self, timeout: float = 20.0) -> None:
        """SIGTERM every ECU (the run length is set by the protocol, not by the ECUs' duration,
        which only bounds it); an ECU that had failed is an error."""
        for s in self.services:
            for e in s.ecus:
                if e.poll() is None:
                    e.send_signal(signal.SIGTERM)
        for s in self.services:
            for e in s.ecus:
                try:
                    rc = e.wait(timeout)
                except subprocess.TimeoutExpired:
                    e.kill()
                    rc = e.wait(5)
                if rc not in (0, -signal.SIGTERM):
                    err = e.stderr.read().decode(errors="replace").strip().splitlines() if e.stderr else []
                    raise ConfigError(f"a sim ECU of service {s.index} failed (status {rc}): {' | '.join(err[-2:])}")

    def stop_service(self, i: int, timeout: float = 60.0) -> dict[str, Any]:
        """SIGTERM, wait (bounded), return its summary; a service that wrote none (it had failed,
        or did not stop in time) is an error naming its status and its log's last line."""
        s = self.services[i]
        killed = False
        if s.proc.poll() is None:
            if not s.signalled:  # once: the service is shutting down from the first
                s.proc.send_signal(signal.SIGTERM)
                s.signalled = True
            try:
                s.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                s.proc.kill()
                s.proc.wait(5)
                killed = True
        if not s.summary.exists():
            log = self.out / f"serve{i}.log"
            last = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-1:] if log.exists() else []
            why = f"did not stop within {timeout:g} s of SIGTERM" if killed else f"exited with status {s.proc.returncode}"
            raise ConfigError(f"service {i} wrote no summary: it {why} (log {log}: {' '.join(last) or 'empty'})")
        return json.loads(s.summary.read_text(encoding="utf-8"))

    def close(self) -> None:
        for s in self.services:
            for e in s.ecus:
                if e.poll() is None:
                    e.terminate()
                    try:
                        e.wait(5)
                    except subprocess.TimeoutExpired:
                        e.kill()
            if s.proc.poll() is None:
                try:
                    self.stop_service(s.index)
                except ConfigError:
                    pass  # cleanup after a failed run: its first error is the one reported
            s.netns.close()
        if self.router is not None:
            self.router.close()
            self.router = None


def run_fleet(fleet: Fleet, viewer: Viewer, stop_after: int = 100, keep_flowing: int = 50,
              timeout: float = 120.0) -> dict[str, Any]:
    """The fleet run described in the module docstring; returns the figures (per drive: sent,
    received, delivery; liveliness drop time of the stopped service's drives)."""
    all_drives = [d for s in fleet.services for d in s.drives]
    if not viewer.wait(lambda: all(viewer.alive.get(d) for d in all_drives), timeout):
        raise ConfigError(f"the viewer did not see every drive's liveliness: {viewer.alive}")
    fleet.start_ecus()
    first = fleet.services[0]
    if not viewer.wait(lambda: all(len(viewer.seqs.get(d, ())) >= stop_after for d in all_drives), timeout):
        raise ConfigError(f"estimates did not arrive from every drive: { {d: viewer.count(d) for d in all_drives} }")
    t_stop = time.monotonic()
    first.proc.send_signal(signal.SIGTERM)
    first.signalled = True
    gone = viewer.wait(lambda: all(viewer.alive.get(d) is False for d in first.drives), timeout)
    drop_s = None
    if gone:
        drop_s = max(t for t, d, up in viewer.changes if d in first.drives and not up) - t_stop
    # the others keep flowing: every other drive whose ECU still runs (on a loaded host the ECUs
    # start seconds apart, and an early one may have finished its scenario) gets more estimates
    others = [d for s in fleet.services[1:] for d, e in zip(s.drives, s.ecus) if e.poll() is None]
    base = {d: viewer.count(d) for d in others}
    # None: nothing to check (one service, or no other ECU still running)
    flowing = viewer.wait(lambda: all(len(viewer.seqs.get(d, ())) >= base[d] + keep_flowing for d in others),
                          timeout) if others else None
    summaries = {0: fleet.stop_service(0)}
    fleet.stop_ecus()
    for s in fleet.services[1:]:
        summaries[s.index] = fleet.stop_service(s.index)
    sent: dict[int, int] = {}
    for s in fleet.services:
        z = summaries[s.index].get("zenoh_published", {})
        for d in s.drives:
            sent[d] = int(z.get(str(d), -1))
    # the last batches: wait (bounded) until the viewer has as many as were sent
    viewer.wait(lambda: all(len(viewer.seqs.get(d, ())) >= sent[d] for d in all_drives), 10.0)
    per_drive = {d: {"service": d // fleet.k, "sent": sent[d], "received": viewer.count(d),
                     "duplicates": viewer.duplicates.get(d, 0),
                     "delivery_pct": 100.0 * viewer.count(d) / sent[d] if sent[d] > 0 else 0.0} for d in all_drives}
    return {"drives": per_drive, "stopped_service": 0, "liveliness_drop_s": drop_s, "others_kept_flowing": flowing,
            "flowing_checked": others, "alive_after": {d: viewer.alive.get(d) for d in all_drives}}


def table(res: dict[str, Any]) -> str:
    lines = ["| drive | service | sent | received | delivery | duplicates |", "|---:|---:|---:|---:|---:|---:|"]
    for d, r in sorted(res["drives"].items()):
        lines.append(f"| {d} | {r['service']} | {r['sent']} | {r['received']} | {r['delivery_pct']:.1f} % | {r['duplicates']} |")
    drop = res["liveliness_drop_s"]
    lines.append("")
    lines.append(f"service 0 stopped: its drives' liveliness gone after {drop * 1e3:.0f} ms" if drop is not None
                 else "service 0 stopped: its drives' liveliness was NOT seen going")
    if res["others_kept_flowing"] is None:
        lines.append("the other drives kept flowing: not checked (no other service's drive still running)")
    else:
        lines.append(f"the other drives kept flowing: {'yes' if res['others_kept_flowing'] else 'NO'} "
                     f"(drives {', '.join(map(str, res['flowing_checked']))}: +50 estimates each after the stop)")
    if "latency" in res:
        lat = res["latency"]
        lines.append(f"router: ping RTT {lat['rtt_router_us']:.0f} us via the router, {lat['rtt_direct_us']:.0f} us "
                     f"peer to peer: {lat['router_added_us']:.0f} us added one way (medians)")
    return "\n".join(lines)


def demo(n_services: int, out: str | Path, duration: float = 120.0) -> int:
    """`fluxtrack demo --fleet N`: N services x 2 drives; prints the table, writes fleet.json."""
    fleet = Fleet(n_services, 2, out, duration=duration)
    viewer = None
    try:
        print(f"fleet: router {fleet.endpoint}, {n_services} services x 2 drives, each with its sim ECUs "
              f"on its own netns bus", flush=True)
        fleet.start()
        viewer = Viewer(fleet.endpoint)
        res = run_fleet(fleet, viewer)
        viewer.close()
        viewer = None
        res["latency"] = router_latency(fleet.endpoint)
    finally:
        if viewer is not None:
            viewer.close()
        fleet.close()
    print(table(res))
    (Path(out) / "fleet.json").write_text(json.dumps(res, indent=1, default=str), encoding="utf-8")
    ok = all(r["delivery_pct"] == 100.0 for r in res["drives"].values()) and res["liveliness_drop_s"] is not None
    return 0 if ok else 1
