"""The service's bus loop: one thread, frames in, estimates out.

Receive a frame (through `frame_io` behind the bus guard), record it, hand it to the drive
pipeline that owns its id (`fluxtrack.runtime.pipeline.DrivePipe`), and at the DBC cycle
times send EST_PARAMS and EST_STATUS. Supervision (fluxtrack/runtime/supervision.py) sits on
this loop: counters, gaps, timeouts, latency. `close()` writes out the recording, closes the
publishers (zenoh token withdrawn), shuts the bus down and logs a summary.

Nothing is opened before the whole configuration has been validated and every estimator built.
"""

from __future__ import annotations

import gc
import math
import queue
import threading
import time
from typing import Any, Sequence

import can

from fluxtrack.core.bus import enlarge_udp_buffer, open_bus
from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.config import ServiceConfig
from fluxtrack.dbc.frame_io import frame_io
from fluxtrack.runtime.logs import event, flush as flush_logs, setup_logging
from fluxtrack.runtime.pipeline import DrivePipe, Handler, override_params
from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot

_CAN_RTR_FLAG = 0x40000000  # linux/can.h; python-can adds CAN_EFF_FLAG itself ("extended": False)
_INPUT_MESSAGES = ("DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "DRIVE_ENCODER", "DRIVE_STATUS", "EST_COMMAND")
_OUTPUT_MESSAGES = ("EST_STATE", "EST_STATE_FD", "EST_PARAMS", "EST_STATUS", "EST_LOAD", "SIM_TRUTH")



class Service:
    """The loop: bus -> drives -> publishers. `open()`, `run(stop)`, `close()`, `summary()`.

    `bus` and `publishers` may be given (tests, benches, the demo); otherwise they are made from
    the config. Estimators are built in the constructor, before anything is opened."""

    def __init__(self, cfg: ServiceConfig, bus: can.BusABC | None = None,
                 publishers: Sequence[Publisher] | None = None) -> None:
        self.cfg = cfg
        self.loop_cpu: int | None = None  # the CPU `serve` pinned the loop to (fluxtrack.core.cpus)
        check_fd_output(cfg, bus)
        self.log = setup_logging(cfg.log.level, cfg.log.format, cfg.log.file)
        for w in cfg.warnings:
            event(self.log, "config_warning", 30, message=w)
        self.drives = [DrivePipe(self, d) for d in cfg.drives]  # validates algorithms and tuning
        self.bus = bus
        self._own_bus = bus is None
        self.publishers: list[Publisher] = list(publishers) if publishers is not None else []
        self._make_publishers = publishers is None
        self.can_out = cfg.publish.can
        self.load_out = cfg.publish.can and cfg.publish.load  # EST_LOAD per sample ([publish] load)
        self.recorder = None
        self.commands: "queue.SimpleQueue[tuple[int, dict[str, Any]]]" = queue.SimpleQueue()
        self.service_counters = {"unknown_id": 0, "foreign_drive": 0, "ignored": 0, "send_errors": 0}
        self._handlers: dict[int, Handler] = {}
        self.io: Any = None
        self._gc_managed = False
        self._ignore: set[int] = set()
        self._closed = False
        self.started = time.time()
        self.stopped: float | None = None

    # ---- opening -----------------------------------------------------------------------------
    def open(self) -> None:
        cfg = self.cfg
        for d in self.drives:
            self._handlers.update(d.handlers(cfg.publish.commands))
            for name in _OUTPUT_MESSAGES + _INPUT_MESSAGES:
                fid = d.codec.frame_id(name)
                if name in d.codec.names and fid not in self._handlers:
                    self._ignore.add(fid)  # our own outputs (echoed by udp_multicast), SIM_TRUTH, ...
        if cfg.log.record:
            from fluxtrack.runtime.recorder import open_recorder

            self.recorder = open_recorder(cfg.log.record, cfg.zenoh)
            if isinstance(self.recorder, Publisher):  # .mcap: the estimates beside the frames
                self.publishers.append(self.recorder)
        if self.bus is None:
            kwargs = dict(cfg.bus)
            if kwargs.get("interface") == "socketcan":
                kwargs.setdefault("can_filters", self.can_filters())
            self.bus = open_bus(kwargs)
            enlarge_udp_buffer(self.bus)
        # own outputs and other ignored ids are skipped before any decoding where the bus allows;
        # the guard keeps the bus alive (error frames, ENOBUFS, interface down: reopened with backoff)
        from fluxtrack.runtime.bus_guard import service_guard

        def reopen() -> can.BusABC:
            b = open_bus(kwargs)
            enlarge_udp_buffer(b)
            return b

        self.io = service_guard(self, lambda b: frame_io(b, self._ignore, self.service_counters,
                                                         want_msg=self.recorder is not None, kernel_filter=True),
                                kwargs if self._own_bus else None, reopen if self._own_bus else None)
        for d in self.drives:  # kernel receive times: realtime loss and age checks can trust t_rx
            d.sup.kernel_clock = bool(self.io.fast)
        if self._make_publishers and cfg.zenoh.enabled:
            from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher

            self.publishers.append(ZenohPublisher(cfg.zenoh, drives=[d.id for d in self.drives],
                                                  config_provider=self._config_for,
                                                  command_handler=self._zenoh_command))
        event(self.log, "started", drives=",".join(f"{d.id}:{d.algorithm}" for d in self.drives),
              bus=_describe_bus(self.cfg.bus), record=cfg.log.record or "-",
              zenoh=bool(self.publishers), can_out=self.can_out, fast_io=self.io.fast,
              transport=self.io.transport, loop_cpu="-" if self.loop_cpu is None else self.loop_cpu)

    def manage_gc(self) -> None:
        """For a process that is this service (`fluxtrack serve`): the start-up heap (numba,
        cantools, zenoh) is moved out of the cyclic collector's view (`gc.freeze`), automatic
        collections are made rare, and the loop collects at its status ticks instead (young
        generations every tick, all every ~1 s), so that no collection lands on a sample.
        Per-sample objects are acyclic and freed by reference counting. Process-wide: not for
        a service embedded in another program (tests, demo)."""
        gc.collect()
        gc.freeze()
        gc.set_threshold(100_000, 1_000, 1_000)
        self._gc_managed = True

    def can_filters(self) -> list[dict[str, Any]]:
        """Kernel filters: the input messages of all 16 drive ids (mask 0x7F0), so frames of
        drives not served are still seen and counted as foreign; everything else is dropped."""
        seen = set()
        out = []
        for d in self.drives:
            ids = [f for f in d.handlers(self.cfg.publish.commands)]
            for f in ids:
                key = (f & ~0xF) if d.source is None else f
                if key in seen:
                    continue
                seen.add(key)
                # CAN_RTR_FLAG in the mask: remote frames with our ids stay out too
                out.append({"can_id": key, "can_mask": (0x7F0 if d.source is None else 0x7FF) | _CAN_RTR_FLAG,
                            "extended": False})
        return out

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, stop: threading.Event, duration: float | None = None) -> dict[str, Any]:
        bus = self.bus
        assert bus is not None, "open() first"
        get = self._handlers.get
        ignore = self._ignore
        rec = self.recorder
        sc = self.service_counters
        pub = self.cfg.publish
        status_T = pub.status_period_s or self.drives[0].codec.cycle_time_s("EST_STATUS") or 0.1
        params_T = pub.params_period_s or self.drives[0].codec.cycle_time_s("EST_PARAMS") or 0.1
        report_T = self.cfg.log.report_interval_s
        mono = time.monotonic
        t0 = mono()
        t_end = t0 + duration if duration else math.inf
        next_status = t0 + status_T
        next_params = t0 + params_T
        next_report = t0 + report_T if report_T else math.inf
        next_tick = min(next_status, next_params, t_end)
        recv = self.io.recv
        stop_set = stop.is_set
        timeout = min(0.05, status_T / 2)
        gc_every = max(1, round(1.0 / status_T))  # a young-generation sweep per status tick, a full one per ~1 s
        ticks = 0
        try:
            while not stop_set():
                r = recv(timeout)
                t_bus = None  # None: nothing queued; else the reception time of the frame in hand
                if r is not None:
                    t_bus = r[3]
                    fid = r[0]
                    if rec is not None:
                        rec.add(r[4])
                    h = get(fid)
                    if h is not None:
                        h(fid, r[1], r[2], r[3])
                    elif fid in ignore:
                        sc["ignored"] += 1
                    else:
                        self._unknown(r)
                now = mono()
                if now < next_tick:
                    continue
                if now >= t_end:
                    break
                if not self.commands.empty():
                    self._drain_commands()
                if now >= next_params:
                    next_params += params_T * max(1, math.floor((now - next_params) / params_T) + 1)
                    for d in self.drives:
                        d.send_params()
                if now >= next_status:
                    next_status += status_T * max(1, math.floor((now - next_status) / status_T) + 1)
                    snaps = [d.status(now, t_bus) for d in self.drives]
                    for d, s in zip(self.drives, snaps):
                        d.send_status(s)
                    if rec is not None:
                        rec.flush()
                    if self._gc_managed:
                        ticks += 1
                        gc.collect(2 if ticks % gc_every == 0 else 1)
                    if now >= next_report:
                        next_report = now + report_T
                        for s in snaps:
                            self._log_status(s)
                next_tick = min(next_status, next_params, t_end)
        finally:
            self.stopped = time.time()
        return self.summary()

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        try:
            self.io.send(frame_id, data, is_fd)
        except (can.CanError, OSError) as exc:
            sc = self.service_counters
            sc["send_errors"] += 1
            if sc["send_errors"] in (1, 10, 100, 1000) or sc["send_errors"] % 10000 == 0:
                event(self.log, "send_error", 30, count=sc["send_errors"], error=" ".join(str(exc).split()))

    def _unknown(self, r: tuple) -> None:
        loc = self.drives[0].codec.locate(r[0]) if not r[5] else None
        key = "foreign_drive" if loc is not None else "unknown_id"
        self.service_counters[key] += 1

    # ---- commands from zenoh (their thread) -> the loop ----------------------------------------
    def _zenoh_command(self, drive_id: int, cmd: dict[str, Any]) -> dict[str, Any]:
        """zenoh's command handler (runs on a zenoh thread): validated commands are queued for the
        loop, which applies them between samples. `params` overrides are checked here against the
        drive's current machine (names of its type, the machine's own rules) so that a bad one is
        answered with an error; the loop checks them again when it applies them."""
        if cmd.get("cmd") == "params":
            d = next((x for x in self.drives if x.id == drive_id), None)
            if d is None:
                raise ValueError(f"drive {drive_id} is not served")
            override_params(d.settings.spec.params, cmd["values"])  # raises ValueError / ConfigError
            self.commands.put((drive_id, {"cmd": "params", "values": dict(cmd["values"])}))
            return {"queued": "params", "values": dict(cmd["values"])}
        self.commands.put((drive_id, cmd))
        return {"queued": cmd.get("cmd")}

    def _drain_commands(self) -> None:
        by_id = {d.id: d for d in self.drives}
        while not self.commands.empty():
            drive_id, cmd = self.commands.get_nowait()
            d = by_id.get(drive_id)
            if d is None:
                continue
            if cmd["cmd"] == "reset":
                d.command(reset=True, source="zenoh")
            elif cmd["cmd"] == "algorithm":
                d.command(algorithm=cmd["name"], source="zenoh")
            elif cmd["cmd"] == "params":
                d.set_params(cmd["values"], source="zenoh")

    def _config_for(self, drive_id: int) -> dict[str, Any]:
        d = next((x for x in self.drives if x.id == drive_id), None)
        if d is None:
            return {}
        return {"drive": drive_id, "algorithm": d.algorithm, "T_s": d.T_s, "decimation": d.decimation,
                "machine": d.settings.spec.params.type, "config": self.cfg.source, "bus": _describe_bus(self.cfg.bus),
                "params_overrides": dict(d.params_overrides)}

    # ---- reporting and shutdown -----------------------------------------------------------------
    def _log_status(self, s: StatusSnapshot) -> None:
        c = s.counters
        event(self.log, "status", drive=s.drive_id, state=s.state, algorithm=s.algorithm,
              samples=c["samples"], lost=c["samples_lost"], e2e_errors=c["e2e_errors"],
              published=c["published"], rate=s.rates.get("samples_per_s", 0.0),
              p50_us=s.latency_us.get("p50", 0.0), p99_us=s.latency_us.get("p99", 0.0),
              health=s.extra["health"]["health"] if "health" in s.extra else "off")

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Wait (bounded, s, for all drives together) until every drive's estimator can take its
        first job (`Estimator.wait_ready`: stf-pso's worker process started and warmed up), so
        that the first PSO round due finds its worker ready. False: one was not (logged)."""
        deadline = time.monotonic() + timeout
        ok = True
        for d in self.drives:
            if not d.est.wait_ready(max(0.0, deadline - time.monotonic())):
                ok = False
                event(self.log, "estimator_not_ready", 30, drive=d.id, algorithm=d.algorithm,
                      message="its worker was not ready in time; the first rounds may be dropped")
        return ok

    def summary(self) -> dict[str, Any]:
        now = time.monotonic()
        drives = {}
        for d in self.drives:
            s = d.status(now)
            drives[str(d.id)] = {"state": s.state, "algorithm": s.algorithm, "counters": s.counters,
                                 "latency_us": s.latency_us, "rates": s.rates, "health": s.extra.get("health")}
            drives[str(d.id)]["published_age_max_us"] = d.sup.published_age_max_us
            pso = d.pso_status()  # stf-pso: its rounds (run, rejected, ...), also after a switch away
            if pso is not None:
                drives[str(d.id)]["pso"] = pso
        zpub: dict[str, int] = {}
        for p in self.publishers:
            by_drive = getattr(p, "published_by_drive", None)
            if by_drive is not None:
                zpub.update({str(k): v for k, v in by_drive().items()})
        return {"drives": drives, "service": dict(self.service_counters), "zenoh_published": zpub,
                "recorded": self.recorder.written if self.recorder is not None else None,
                "record_dropped": getattr(self.recorder, "dropped", 0) if self.recorder is not None else None,
                "duration_s": round((self.stopped or time.time()) - self.started, 3), "loop_cpu": self.loop_cpu}

    def close(self) -> None:
        """Write the recording, close publishers (zenoh token withdrawn), shut the bus; idempotent."""
        if self._closed:
            return
        self._closed = True
        errors = []
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception as exc:  # keep closing the rest
                errors.append(f"recorder: {exc}")
        for p in self.publishers:
            try:
                p.close()
            except Exception as exc:
                errors.append(f"publisher: {exc}")
        for d in self.drives:
            try:
                d.est.close()
            except Exception as exc:
                errors.append(f"estimator: {exc}")
        if self.bus is not None and self._own_bus:
            try:
                self.io.shutdown() if self.io is not None else self.bus.shutdown()  # the guard's current bus
            except Exception as exc:
                errors.append(f"bus: {exc}")
        s = self.summary()
        event(self.log, "stopped", recorded=s["recorded"] if s["recorded"] is not None else "-",
              **{f"drive{k}": f"samples:{v['counters']['samples']},frames_in:{v['counters']['frames_in']},"
                 f"lost:{v['counters']['samples_lost']},e2e_errors:{v['counters']['e2e_errors']}"
                 for k, v in s["drives"].items()},
              errors="; ".join(errors) or "-")
        flush_logs(self.log)


def check_fd_output(cfg: ServiceConfig, bus: can.BusABC | None = None) -> None:
    """`[publish] fd = "on"` needs a CAN FD bus: `[bus] fd = true` (or `--fd`), or a given bus
    that says it is CAN FD; else one ConfigError before anything is opened ("auto" falls back to
    EST_STATE on a classic bus, "on" never does)."""
    if cfg.publish.fd != "on" or cfg.bus.get("fd") is True:
        return
    if bus is not None and getattr(bus, "protocol", None) is can.CanProtocol.CAN_FD:
        return
    raise ConfigError(f"{cfg.source}: publish.fd = \"on\" needs a CAN FD bus: set [bus] fd = true or pass --fd "
                      "(or use fd = \"auto\")")


def _describe_bus(bus: Any) -> str:
    return f"{bus.get('interface', '<python-can config>')}:{bus.get('channel', '<default>')}"
