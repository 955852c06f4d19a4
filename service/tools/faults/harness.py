"""A real `Service` in a thread on a python-can `virtual` bus, fed by an ECU bus in lockstep.

Shared by the timeout, bus-fault and soak experiments. Frames are real DRIVE_SAMPLE frames of a
sim-ECU trajectory through the real codec (E2E on); the service is the shipped configuration
(service/fluxtrack.toml: drive 0, the paper's induction machine, T_s = 100 us) with its bus
replaced by the virtual one (or a fault-injecting bus) and zenoh off.
"""

from __future__ import annotations

import functools
import itertools
import sys
import threading
import time
from dataclasses import replace
from typing import Any, Callable, Iterable

import can

from fluxtrack.core.transforms import inverse_clarke
from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot

_ids = itertools.count()


@functools.lru_cache(maxsize=4)
def trajectory(scenario: str = "im-load-step", duration: float = 0.8):
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    return run(load_scenario(scenario).shortened(duration))


def sample_payloads(tr, indices: Iterable[int], drive_id: int = 0) -> list[tuple[int, int, bytes]]:
    """(trajectory index, frame id, data) of DRIVE_SAMPLE frames for `indices`, encoded in that
    order (the E2E counter advances once per frame encoded)."""
    from fluxtrack.dbc.codec import Codec

    enc = Codec.load(drive_id).encoder("DRIVE_SAMPLE")
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    out = []
    for k in indices:
        out.append((k, enc.frame_id, enc.encode(*inverse_clarke(i_al[k], i_be[k]), u[k, 0], u[k, 1])))
    return out


class RecordingPublisher(Publisher):
    """Every estimate the service publishes (the zenoh publisher's feed), in order."""

    def __init__(self) -> None:
        self.estimates: list[Any] = []
        self.statuses: list[StatusSnapshot] = []

    def publish_estimate(self, drive_id: int, estimate: Any) -> None:
        self.estimates.append(estimate)

    def publish_params(self, drive_id: int, estimate: Any) -> None:
        pass

    def publish_status(self, status: StatusSnapshot) -> None:
        self.statuses.append(status)

    def close(self) -> None:
        pass


def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.00005)
    return cond()


class Harness:
    """Service(cfg, bus) running in a thread; `ecu` a second virtual bus on the same channel."""

    def __init__(self, bus_factory: Callable[[str], can.BusABC] | None = None, cfg: Any = None,
                 publisher: RecordingPublisher | None = None, algorithm: str | None = None,
                 lockstep: bool = False) -> None:
        from fluxtrack.runtime.loop import Service
        from fluxtrack.runtime.config import apply_overrides, load_config

        self.channel = f"fx-{next(_ids)}-{time.monotonic_ns()}"
        cfg = cfg or load_config()
        cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": self.channel}, algorithm=algorithm)
        cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False), log=replace(cfg.log, level="error"))
        self.ecu = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self.bus = bus_factory(self.channel) if bus_factory else can.Bus(interface="virtual", channel=self.channel)
        self.pub = publisher if publisher is not None else RecordingPublisher()
        self.svc = Service(cfg, bus=self.bus, publishers=[self.pub])
        self.svc.open()
        # short GIL slices: the lockstep round trip (feeder <-> service thread) in ~0.1 ms, not 5 ms
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(1e-4)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.svc.run, args=(self.stop,), daemon=True)
        self.thread.start()
        if lockstep:
            self.announce_lockstep()

    def announce_lockstep(self, timeout: float = 5.0) -> None:
        """DRIVE_STATUS with MODE = lockstep, as the sim ECU sends it before sample 0: the feeder
        waits for each reply, so wall-clock silence (a loaded machine, a burst the test holds
        back) is no gap for the service's supervision; only the counter tells losses."""
        from fluxtrack.dbc.codec import Codec
        from fluxtrack.sim_ecu.ecu import MODE_IDS

        enc = Codec.load(self.drive.id).encoder("DRIVE_STATUS")
        data = enc.encode(560.0, self.drive.T_s, 0, MODE_IDS["lockstep"], 0)
        self.ecu.send(can.Message(arbitration_id=enc.frame_id, data=data, is_extended_id=False, timestamp=time.time()))
        if not wait_for(lambda: self.drive.sup.lockstep, timeout):
            raise RuntimeError("the service did not take DRIVE_STATUS MODE = lockstep")

    @property
    def drive(self) -> Any:
        return self.svc.drives[0]

    def outcomes(self) -> int:
        """Sample frames fully dealt with: an estimate published (any state), or rejected / non-finite."""
        sup = self.drive.sup
        return len(self.pub.estimates) + sum(sup.rejected.values()) + sup.nonfinite

    def send(self, fid: int, data: bytes, timestamp: float | None = None, sync: bool = True,
             timeout: float = 5.0) -> None:
        n = self.outcomes()
        ts = time.time() if timestamp is None else timestamp
        self.ecu.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=ts))
        if sync and not wait_for(lambda: self.outcomes() > n, timeout):
            raise RuntimeError(f"the service did not process frame {fid:#x} within {timeout} s")

    def outputs(self) -> list[can.Message]:
        out = []
        while True:
            m = self.ecu.recv(0.0)
            if m is None:
                return out
            out.append(m)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        sys.setswitchinterval(self._switch)
        self.svc.close()
        try:
            self.bus.shutdown()
        except Exception:
            pass
        self.ecu.shutdown()

    def __enter__(self) -> "Harness":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
