"""Fixtures for the service tests: sim-ECU trajectories as fluxtrack frames, an in-process service
on a python-can `virtual` bus, and `netns` (a private network namespace for udp_multicast between
real processes)."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest

from fluxtrack.runtime.publish.base import Publisher
from fluxtrack.tools.netns import PrivateNetns, netns_unavailable

ROOT = Path(__file__).resolve().parents[1]
SQRT3 = math.sqrt(3.0)
UDP_CHANNEL = "239.74.163.2"  # IPv4 group: routed on lo inside the namespace


@pytest.fixture(scope="session")
def im_trajectory():
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    return run(load_scenario("im-load-step").shortened(0.8))


@pytest.fixture(scope="session")
def pmsm_trajectory():
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    return run(load_scenario("pmsm-load-step").shortened(0.8))


def sample_frames(tr, drive_id: int = 0, start: int = 0, stop: int | None = None):
    """DRIVE_SAMPLE payloads (frame_id, data) of a trajectory, through the real codec (E2E on)."""
    from fluxtrack.dbc.codec import Codec

    enc = Codec.load(drive_id).encoder("DRIVE_SAMPLE")
    i_al, i_be = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1]
    i_b = 0.5 * (-i_al + SQRT3 * i_be)
    u = tr.u_s_ab
    stop = len(tr) if stop is None else stop
    return [(enc.frame_id, enc.encode(i_al[k], i_b[k], u[k, 0], u[k, 1])) for k in range(start, stop)]


def msg(frame_id: int, data: bytes, is_fd: bool = False) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=is_fd)


def wait_for(cond, timeout: float = 10.0, step: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


class RunningService:
    """A `Service` on a virtual bus in a thread; `ecu` is a second bus on the same channel."""

    def __init__(self, cfg, channel: str) -> None:
        from fluxtrack.runtime.loop import Service

        self.ecu = can.Bus(interface="virtual", channel=channel)
        self.svc = Service(cfg, bus=can.Bus(interface="virtual", channel=channel), publishers=[])
        self.svc.open()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.svc.run, args=(self.stop,), daemon=True)
        self.thread.start()
        self.received: list[can.Message] = []

    def drive(self, drive_id: int = 0):
        return next(d for d in self.svc.drives if d.id == drive_id)

    def handled(self) -> int:
        """Frames the service loop has dealt with so far (any outcome)."""
        sc = self.svc.service_counters
        return sum(d.sup.frames_in for d in self.svc.drives) + sc["ignored"] + sc["unknown_id"] + sc["foreign_drive"]

    def send(self, frames, sync: bool = True, timeout: float = 60.0) -> None:
        """Send frames ((frame_id, data) or (frame_id, data, is_fd)); with sync wait until the
        loop has handled each one -- lockstep on processing, so that the test never races the
        service thread. The bound is only a safety net: a frame that makes the loop build an
        estimator (a health fallback) waits for its kernels, seconds on a loaded host."""
        for fid, data, *fd in frames:
            n = self.handled()
            self.ecu.send(msg(fid, data, is_fd=bool(fd and fd[0])))
            if sync and not wait_for(lambda: self.handled() > n, timeout, step=0.0002):
                raise AssertionError(f"the service did not handle frame {fid:#x} within {timeout} s")

    def drain(self, quiet: float = 0.05) -> None:
        while True:
            m = self.ecu.recv(quiet)
            if m is None:
                return
            self.received.append(m)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.svc.close()
        self.ecu.shutdown()


@pytest.fixture
def serve_virtual(request):
    """Factory: serve_virtual(cfg_overrides..., wall_clock=False) -> RunningService; stopped at
    teardown. Unless `wall_clock`, supervision judges by counters only (fault_cycles 10^6): the
    feeder waits for each frame to be handled, and a stall of the loaded test machine between
    two frames must not turn exact counters into a wall-clock race."""
    from fluxtrack.runtime.config import apply_overrides, load_config

    made: list[RunningService] = []

    def make(cfg=None, wall_clock: bool = False, **overrides):
        cfg = cfg or load_config()
        if not wall_clock:
            cfg = replace(cfg, supervision=replace(cfg.supervision, fault_cycles=10**6))
        channel = f"t-{request.node.name}-{len(made)}"
        cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": channel}, **overrides)
        cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False))
        r = RunningService(cfg, channel)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


# ------------------------------------------------------------------------------ netns

class NetNs(PrivateNetns):
    """fluxtrack.tools.netns.PrivateNetns plus a udp_multicast bus opened inside it."""

    def bus(self, **kwargs) -> can.BusABC:
        with self.entered():
            return can.Bus(interface="udp_multicast", channel=UDP_CHANNEL, **kwargs)


def netns_available() -> str | None:
    """None when usable, else the reason to skip."""
    return netns_unavailable()


@pytest.fixture
def netns_bus():
    why = netns_available()
    if why:
        pytest.skip(why)
    ns = NetNs()
    try:
        yield ns
    finally:
        ns.close()


def write_file(dir_path: Path, text: str, name: str = "s.toml") -> Path:
    """`text` written to dir_path / name (a scenario or config file for one test)."""
    p = dir_path / name
    p.write_text(text)
    return p


def p01_crc(frame_id: int, data: bytes) -> int:
    """Independent bitwise E2E P01 CRC of a frame (CRC-8 SAE J1850, polynomial 0x1D) over the data
    id low byte, high byte, then the payload after the CRC byte: AUTOSAR chains Crc_CalculateCRC8
    with start value 0xFF and not-first-call, whose internal xor makes the effective register start
    at 0x00, and the chained results cancel the final xor."""
    crc = 0x00
    for b in bytes([frame_id & 0xFF, frame_id >> 8]) + bytes(data[1:]):
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def foreign_frames(tr, db, n: int, modulo: int = 15, u_dc: float = 560.0) -> list[tuple[int, bytes]]:
    """The foreign inverter of tests/data/foreign_inverter.dbc (`db`, cantools) for the first n
    samples of a trajectory: currents in mA with inverted sign, duty cycles with U_DC, two
    messages per sample, E2E P01 with the counter k % modulo (15: AUTOSAR 0..14; 16: a 0..15
    sender, encoded past the DBC's range on purpose)."""
    from e2e.p01 import e2e_p01_protect

    cur, pwm = db.get_message_by_name("INV_CURRENTS"), db.get_message_by_name("INV_PWM")
    i_al, i_be = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1]
    i_b = 0.5 * (-i_al + SQRT3 * i_be)
    u_al, u_be = tr.u_s_ab[:, 0], tr.u_s_ab[:, 1]
    u_b = -0.5 * u_al + SQRT3 / 2 * u_be
    out = []
    for k in range(n):
        c = k % modulo
        d1 = bytearray(cur.encode({"CRC": 0, "CNT": c, "IA_MA": round(-1000 * i_al[k]), "IB_MA": round(-1000 * i_b[k])},
                                  strict=False))
        e2e_p01_protect(d1, cur.frame_id, increment_counter=False)
        duty = [0.5 + u / u_dc for u in (u_al[k], u_b[k], -u_al[k] - u_b[k])]
        d2 = bytearray(pwm.encode({"CRC": 0, "CNT": c, "DUTY_A": duty[0], "DUTY_B": duty[1], "DUTY_C": duty[2],
                                   "UDC": u_dc}, strict=False))
        e2e_p01_protect(d2, pwm.frame_id, increment_counter=False)
        out += [(cur.frame_id, bytes(d1)), (pwm.frame_id, bytes(d2))]
    return out


class EstimateCollector(Publisher):
    """A Publisher that keeps every estimate the service gives it, in order (what a zenoh
    subscriber would see); params and status are dropped."""

    def __init__(self) -> None:
        self.estimates = []

    def publish_estimate(self, drive_id, estimate):
        self.estimates.append(estimate)

    def publish_params(self, drive_id, estimate):
        pass

    def publish_status(self, status):
        pass


class ZenohFeed:
    """A real ZenohPublisher on 127.0.0.1:`port` for `drives`, fed from a thread like the service
    loop: estimates (w_M = w_M_of(drive), seq counting up), params (R_s = 1.5 + drive) and status."""

    T_S = 1.0 / 8000.0

    def __init__(self, drives=(0, 3)) -> None:
        from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
        from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict
        from fluxtrack.tools.fleet import free_port

        self.port, self.drives = free_port(), tuple(drives)
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.pub = ZenohPublisher(zenoh_config_from_dict({"listen": [self.endpoint], "batch_interval_s": 0.01}),
                                  drives=self.drives)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._feed, daemon=True)
        self._thread.start()

    @staticmethod
    def w_M_of(drive: int) -> float:
        return 40.0 + 7.0 * drive

    def _feed(self) -> None:
        from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference
        from fluxtrack.runtime.publish.base import StatusSnapshot

        base = Estimate(t=0.0, seq=0, w_M=0.0, w_m=0.0, theta_e=-1.2, psi_r_ab=(0.3, 0.4), tau_L=3.5, R_s=1.54,
                        L_s=0.1004, J=0.15, lam=1.0, nis=1.0, state=EstimatorState.VALID,
                        speed_ref=SpeedReference.NONE)
        k = 0
        while not self._stop.is_set():
            for _ in range(80):
                for d in self.drives:
                    w = self.w_M_of(d)
                    self.pub.publish_estimate(d, replace(base, t=k * self.T_S, seq=k, w_M=w, w_m=2 * w))
                k += 1
            for d in self.drives:
                self.pub.publish_params(d, replace(base, t=k * self.T_S, seq=k, R_s=1.5 + d))
                self.pub.publish_status(StatusSnapshot(d, k * self.T_S, "valid", "pmsm-ekf" if d else "stf", "none",
                                                       {"frames_in": k}, {"samples": 8000.0},
                                                       {"p50": 9.0, "p99": 31.0}))
            self._stop.wait(0.01)  # the feed's pace (sample time runs at most at wall speed)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.pub.close()


@pytest.fixture
def zenoh_feed():
    """A ZenohFeed for drives 0 and 3 (see the class); closed at teardown."""
    feed = ZenohFeed()
    try:
        yield feed
    finally:
        feed.close()


@pytest.fixture(scope="session")
def kit():
    """The helpers above for test modules (importlib import mode: conftest is not importable)."""
    from types import SimpleNamespace

    return SimpleNamespace(ROOT=ROOT, msg=msg, sample_frames=sample_frames, wait_for=wait_for,
                           UDP_CHANNEL=UDP_CHANNEL, EstimateCollector=EstimateCollector,
                           p01_crc=p01_crc, foreign_frames=foreign_frames,
                           write_file=write_file)
