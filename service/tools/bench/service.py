"""Benchmark of `fluxtrack serve` between processes: throughput, latency, and a bare python-can
echo on the same bus in the same run for comparison.

    bench_service(n=20000) -> dict   (keys below; medians over `repeats`)

Transport: python-can `udp_multicast` between two processes inside a private network namespace
that the bench creates itself (`unshare -n`, multicast routed on lo only; needs root). Without
root it falls back to the `virtual` bus with the service in a thread of this process (`transport`
says which; the figures are then not comparable with a real bus).

The feeder (this process) plays the drive ECU flooding the bus, and is kept cheap so that it is
never what limits the figure: its frames are encoded before the clock starts and sent as
python-can datagrams (`UdpMulticastIO.packed`, byte for byte what python-can sends) on the raw
socket of a python-can bus, and a kernel filter (`frame_io.attach_id_filter`) lets only the
replies reach it (not its own frames looped back, not the other outputs), read non-blocking in
bursts. Its CPU time per sample is reported (`feeder_cpu_us_per_sample`). The serve and echo
processes are python-can as they are (`fluxtrack serve`; the echo is bus.recv + bus.send).

Transports: `udp_multicast` (above) or `socketcan` on a vcan interface (`transport="socketcan"`,
`channel`; the vcan tier runs it, tests/vcan/test_vcan_bench.py). The feeder then works on its
python-can socketcan bus's raw CAN_RAW socket (`SocketcanIO`), with python-can kernel filters
that pass only the replies.

Run rule (`run_counts`): a rate counts only from a clean run -- every sample acknowledged and the
service's own counters at samples_lost = 0 and rejected = 0 (an echo: every sample answered). A
figure with a run that breaks it is reported as None (FAILED in the table), its reasons in
`service_runs_failed`, never as a rate; the ratios built on it too.

Measurements (medians over `repeats`, each repeat runs every part once, ratios per repeat):
  service_samples_per_s   minimal: `fluxtrack serve --algorithm stf --no-zenoh`, classic
                          DRIVE_SAMPLE, one frame per sample, closed loop at saturation:
                          the feeder keeps `window` samples in flight, counted back by the
                          service's EST_LOAD (its per-sample acknowledgement, sent for every
                          processed sample), so the service is never idle and never overrun; the
                          figure is samples / (first send -> last acknowledgement); EST_STATE
                          frames are counted too (`service_est_state_per_sample`)
  service_shipped_samples_per_s  the shipped configuration (service/fluxtrack.toml: health on,
                          zenoh on -- on a private tcp/127.0.0.1 port, no scouting) with the IM
                          default stf-pso (its PSO rounds run in their worker thread meanwhile:
                          `service_shipped_pso_rounds`), fed DRIVE_ENCODER + DRIVE_SAMPLE per
                          sample as the sim ECU sends them
  service_fd_samples_per_s  minimal with DRIVE_SAMPLE_FD batches of 7 samples (EST_STATE_FD and
                          one EST_LOAD per batch out); window `fd_window` samples
  zenoh_on_vs_off         minimal with zenoh on (private port) / minimal with zenoh off
  fast_echo_samples_per_s an echo on the service's own I/O path (`frame_io`'s fast path with its
                          kernel filter, a process that answers each DRIVE_SAMPLE with one frame)
  echo_samples_per_s      python-can's bare echo (bus.recv + bus.send), the same feeder
  throughput_vs_echo / service_vs_fast_echo / shipped_vs_fast_echo  ratios per repeat
  open_loop_*             a check of the closed-loop figure without flow control: the feeder
                          floods at a fixed offered rate (`open_loop_fraction` x the classic
                          figure, paced by the clock in bursts of 1 ms) for `open_loop_s`
                          seconds; open_loop_kept = in how many repeats every sample was
                          acknowledged and the last acknowledgement came within 20 ms of the
                          last send (no backlog built up)
  service_latency_p50_us / _p99_us  minimal at 1 kHz, the service's own figure: frame reception
                          timestamp -> EST_STATE sent (its latency ring)
  roundtrip_p50_us / _p99_us  the same run seen by the feeder: send -> that sample's EST_LOAD
                          received (it follows the sample's EST_STATE; every sample has one, so
                          late answers count too)
  roundtrip_p50_10khz_us / roundtrip_p99_10khz_us  the shipped configuration fed at 10 kHz
                          (DRIVE_ENCODER + DRIVE_SAMPLE per period), round trip at the feeder;
                          serve under SCHED_FIFO 10 as the systemd unit ships it where the bench
                          may (root: `roundtrip_10khz_sched`): its loop alone on a CPU
                          (`[realtime] loop_cpu`), the feeder kept off that CPU as the drive's
                          ECU, another machine, would be (`feeder_off_loop_cpu`). Round trips (here and at 1 kHz)
                          run from just before the send to the reply's kernel receive time at
                          the feeder's socket (SO_TIMESTAMPNS), as an ECU stamps reception in
                          hardware: the feeder's own scheduling on the shared cores is not the
                          service's latency
  roundtrip_p50_10khz_read_us / _p99_read_us  the same run's round trips to the time the feeder
                          read each reply (what the figure was before: feeder delays included)
  samples_lost            lost + rejected samples reported by the service over all runs
  service_cpu_us_per_sample / service_shipped_cpu_us_per_sample / service_fd_cpu_us_per_sample /
  echo_cpu_us_per_sample / fast_echo_cpu_us_per_sample / feeder_cpu_us_per_sample
                          CPU time (user + system, /proc) per sample during the measured part:
                          what each costs, independent of how busy the machine is (throughput on
                          a shared machine is not)
  loadavg                 the 1-minute load average at the start and end of the bench

Warm-up: each serve process is started, fed 301 samples (through the estimator's INIT) and only
then measured; the echo gets the same feeder code on the same bus in the same repeat.
`rt_priority`: run serve and echo alike under `chrt -f N` (SCHED_FIFO; root) to see what the
scheduler contributes to the latency tail on a loaded machine.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from fluxtrack.core import cpus
from fluxtrack.dbc.frame_io import _ANC_SIZE as _ANC, _ID_AT, _SO_TIMESTAMPNS, _TS
from fluxtrack.tools.netns import PrivateNetns, netns_unavailable

UDP_CHANNEL = "239.74.163.2"
ID_STATE, ID_STATE_FD = 0x140, 0x150  # drive 0 (the echo answers with 0x140 too)
_ECHO = r"""
import sys, can
bus = can.Bus(interface=sys.argv[1], channel=sys.argv[2], fd=True)
print("ready", flush=True)
n = 0
while True:
    m = bus.recv(1.0)
    if m is None:
        continue
    if m.arbitration_id == 0x7FF:
        break
    if m.arbitration_id in (0x100, 0x110):
        bus.send(can.Message(arbitration_id=0x140, data=m.data[:8], is_extended_id=False))
        n += 1
bus.shutdown()
print(n, flush=True)
"""
# the same echo on the service's own I/O path (frame_io's fast path and kernel filter)
_FAST_ECHO = r"""
import sys, can
from fluxtrack.dbc.frame_io import frame_io
bus = can.Bus(interface=sys.argv[1], channel=sys.argv[2], fd=True)
io = frame_io(bus, {0x140}, {"ignored": 0}, kernel_filter=True)
assert io.fast, "no fast path for this bus"
print("ready", flush=True)
recv, send, n = io.recv, io.send, 0
while True:
    r = recv(1.0)
    if r is None:
        continue
    if r[0] == 0x7FF:
        break
    if r[0] in (0x100, 0x110):
        send(0x140, bytes(r[1][:8]), False)
        n += 1
bus.shutdown()
print(n, flush=True)
"""


class UdpTransport:
    """python-can udp_multicast inside a private network namespace."""

    name = "udp_multicast"

    def __init__(self, ns: PrivateNetns | None = None) -> None:
        self.ns = ns or PrivateNetns()
        self.channel = UDP_CHANNEL

    def bus(self) -> can.BusABC:
        with self.ns.entered():
            return can.Bus(interface="udp_multicast", channel=UDP_CHANNEL, fd=True)

    def popen(self, argv: list[str], **kw: Any) -> subprocess.Popen:
        with self.ns.entered():
            return subprocess.Popen(argv, **kw)

    def close(self) -> None:
        self.ns.close()


class SocketcanTransport:
    """python-can socketcan on an existing (v)can interface."""

    name = "socketcan"

    def __init__(self, channel: str) -> None:
        self.channel = channel

    def bus(self) -> can.BusABC:
        return can.Bus(interface="socketcan", channel=self.channel, fd=True)

    def popen(self, argv: list[str], **kw: Any) -> subprocess.Popen:
        return subprocess.Popen(argv, **kw)

    def close(self) -> None:
        pass


def netns_usable() -> bool:
    return netns_unavailable() is None


def _load_id() -> int:
    from fluxtrack.dbc.codec import Codec

    return Codec.load(0).frame_id("EST_LOAD")


def _drive_status(feeder: Feeder, mode: str, T_s: float = 1e-4) -> Any:
    """A packed DRIVE_STATUS announcing the drive's MODE. "lockstep" for the windowed runs: the
    feeder waits for the replies (64 in flight), so a pause of either process is no silence of
    the drive and the service judges none by wall time (in the emulated VM such pauses reset the
    filter and no estimate went out); "sensorless" for the real-time feeds (the overload)."""
    from fluxtrack.dbc.codec import Codec

    st = Codec.load(0).encoder("DRIVE_STATUS")
    return feeder.io.packed(st.frame_id, st.encode_dict({"T_S": T_s, "U_DC": 300.0, "MODE": mode,
                                                         "MACHINE": "induction"}), False)


def _frames(n: int, fd: bool, encoder: bool = False) -> list:
    """n samples of a running IM as DRIVE_SAMPLE(_FD) frames: one continuous sim ECU trajectory
    (im-load-step, up to its 4 s = 40000 samples; repeated beyond, which the estimator sees as a
    jump). encoder: each sample is (DRIVE_ENCODER, DRIVE_SAMPLE), as the sim ECU sends them."""
    from fluxtrack.core.transforms import inverse_clarke
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    sc = load_scenario("im-load-step")
    tr = run(sc.shortened(min(sc.duration, max(1.0, (n + 10) * sc.T_s))))
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    i_b = inverse_clarke(i_al, i_be)[1]
    codec = Codec.load(0)
    rows = [(i_al[k % len(tr)], i_b[k % len(tr)], u[k % len(tr), 0], u[k % len(tr), 1]) for k in range(n)]
    if not fd:
        enc = codec.encoder("DRIVE_SAMPLE")
        if encoder:
            ew = codec.encoder("DRIVE_ENCODER")
            m = len(tr)
            return [((ew.frame_id, ew.encode(tr.w_M_enc[k % m], tr.theta_M_enc[k % m]), False),
                     (enc.frame_id, enc.encode(*r), False)) for k, r in enumerate(rows)]
        return [(enc.frame_id, enc.encode(*r), False) for r in rows]
    enc = codec.encoder("DRIVE_SAMPLE_FD")
    return [(enc.frame_id, enc.encode_batch(k, rows[k:k + 7]), True) for k in range(0, n, 7)]


def _udp_id(raw: bytes) -> int:
    b = raw[_ID_AT] if len(raw) > _ID_AT + 2 else -1
    return (raw[_ID_AT + 1] << 8) | raw[_ID_AT + 2] if b == 0xCD else b if b < 0x80 else -1


def _socketcan_id(raw: bytes) -> int:
    return int.from_bytes(raw[:4], sys.byteorder) if len(raw) >= 8 else -1  # flags set: no match


class Feeder:
    """The drive ECU's side of the bench (see the module docstring): pre-packed frames (python-can
    datagrams on udp_multicast, struct can_frame on socketcan: byte for byte what python-can
    sends) on the raw socket of a python-can bus; only the frames with `watch` ids reach it
    (kernel filter), counted per id. A packed item is one frame or a tuple of frames (a sample
    of the shipped configuration: DRIVE_ENCODER, DRIVE_SAMPLE)."""

    def __init__(self, bus: can.BusABC, watch: set[int]) -> None:
        from fluxtrack.dbc.frame_io import SocketcanIO, UdpMulticastIO, attach_id_filter

        if type(bus).__name__ == "SocketcanBus":
            bus.set_filters([{"can_id": i, "can_mask": 0x7FF | 0x40000000 | 0x80000000, "extended": False}
                             for i in sorted(watch)])
            self.io = SocketcanIO(bus, set(), {"ignored": 0})
            self.filtered = bus._is_filtered
            self._id_of = _socketcan_id
        else:
            self.io = UdpMulticastIO(bus, set(), {"ignored": 0})  # non-blocking socket, templates
            self.filtered = attach_id_filter(self.io.sock, watch, keep=True)
            self._id_of = _udp_id
        self.sock = self.io.sock
        self._raw_send = self.io._sock_send
        for opt in (33, socket.SO_RCVBUF):  # SO_RCVBUFFORCE (root), else up to rmem_max:
            try:                            # a descheduled feeder must not drop replies
                self.sock.setsockopt(socket.SOL_SOCKET, opt, 16 << 20)
                break
            except OSError:
                continue
        self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)  # reply times: the kernel's (paced)
        self.rtt_read: list[float] = []
        self.watch = frozenset(watch)
        self.poll = select.poll()
        self.poll.register(self.sock.fileno(), select.POLLIN)
        self.count = {i: 0 for i in watch}

    def pack(self, frames: list) -> list:
        def one(f):
            return tuple(one(g) for g in f) if isinstance(f[0], tuple) else self.io.packed(*f)
        return [one(f) for f in frames]

    def drain(self) -> int:
        """Read what is queued (non-blocking); returns how many watched frames came."""
        recv, count, got, id_of = self.sock.recv, self.count, 0, self._id_of
        while True:
            try:
                raw = recv(4096, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return got
            fid = id_of(raw)
            if fid in count:
                count[fid] += 1
                got += 1

    def wait(self, timeout_s: float) -> bool:
        return bool(self.poll.poll(timeout_s * 1000.0))

    def send(self, item: bytes | tuple) -> None:
        if isinstance(item, tuple):
            for f in item:
                self.send(f)
            return
        try:
            self._raw_send(item)
        except BlockingIOError:  # the socket's send buffer is full: wait for room
            select.select([], [self.sock], [], 0.1)
            self._raw_send(item)

    def windowed(self, dgrams: list[bytes], ack_id: int, per_frame: int, window: int,
                 sleep_s: float = 0.0002) -> tuple[float, int]:
        """Send with at most `window` samples in flight; a frame counts as done when its
        acknowledgement (`ack_id`) came back. Refills in bursts once half the window is free and
        otherwise sleeps `sleep_s` (timed, not on the socket: an ECU does not wait for the
        replies, and a waiting reader would make every reply the service sends a cross-CPU
        wake-up that it pays for); sleep_s = 0 waits on the socket instead. Returns (s from the
        first send to the last acknowledgement, acknowledgements) -- a stall of 0.5 s with no
        acknowledgement ends the run (counted short)."""
        count, send, drain = self.count, self.send, self.drain
        drain()
        a0 = count[ack_id]
        n = len(dgrams)
        sent, limit = 0, max(1, window // per_frame)
        refill = max(1, limit // 2)
        t0 = time.perf_counter()
        t_last = t_ack = t0
        acked = 0
        while acked < n:
            free = limit - (sent - acked)
            if sent < n and free >= min(refill, n - sent):
                for g in dgrams[sent:sent + free]:
                    send(g)
                sent = min(n, sent + free)
            if sleep_s > 0:
                time.sleep(sleep_s)
            elif not drain():
                self.wait(0.05)
            drain()
            now = time.perf_counter()
            new = count[ack_id] - a0
            if new > acked:
                acked, t_ack = new, now
                t_last = now
            elif now - t_ack > 0.5 * _TIME_SCALE:  # slower in the emulated VM
                break
        return t_last - t0, acked

    def open_loop(self, dgrams: list[bytes], ack_id: int, per_frame: int, rate_hz: float) -> dict[str, float]:
        """Flood at `rate_hz` samples/s (bursts every 1 ms, the clock decides, replies do not);
        returns the offered and achieved rates and the lag of the last acknowledgement."""
        count, send, drain = self.count, self.send, self.drain
        drain()
        a0 = count[ack_id]
        frame_T = per_frame / rate_hz
        t0 = time.perf_counter()
        k = 0
        n = len(dgrams)
        while k < n:
            due = min(n, int((time.perf_counter() - t0) / frame_T) + 1)
            while k < due:
                send(dgrams[k])
                k += 1
            drain()
            time.sleep(0.001)
        t_sent = time.perf_counter()
        t_last = t_sent
        while count[ack_id] - a0 < n:
            if not drain():
                if not self.wait(0.5):
                    break
            t_last = time.perf_counter()
        acks = count[ack_id] - a0
        return {"offered": n * per_frame / (t_sent - t0), "achieved": acks * per_frame / (t_last - t0),
                "acked": acks, "frames": n, "lag_ms": (t_last - t_sent) * 1e3}

    def drain_stamped(self, reply_id: int, stamps: list[float], reads: list[float]) -> None:
        """drain(), and for each `reply_id` frame its kernel receive time (SO_TIMESTAMPNS,
        CLOCK_REALTIME: when it reached this socket) appended to `stamps` and the time this
        process read it to `reads` (both time.time()'s clock)."""
        recvmsg, count, id_of = self.sock.recvmsg, self.count, self._id_of
        while True:
            try:
                raw, anc, _flags, _addr = recvmsg(4096, _ANC, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            fid = id_of(raw)
            if fid in count:
                count[fid] += 1
                if fid == reply_id:
                    now = time.time()
                    reads.append(now)
                    stamps.append(_kernel_time(anc) or now)

    def paced(self, dgrams: list[bytes], rate_hz: float, reply_id: int) -> list[float]:
        """One frame per period, sleeping on the socket meanwhile (not spinning: the machine has
        2 cores); the k-th `reply_id` frame answers the k-th frame (EST_LOAD: one per sample, in
        order), so late replies are matched too, not censored at the period. Returns the round
        trips (us) of the answered frames: from just before the send to the reply's kernel
        receive time at this socket, as an ECU timestamps reception in hardware -- so that a
        feeder descheduled on the shared 2 cores (or behind its own schedule, when it sends
        without waiting) does not add its own delay to the service's. The round trips to the
        time this process read each reply are kept in `rtt_read` (same run, for comparison)."""
        drain = self.drain
        drain()
        sends: list[float] = []
        stamps: list[float] = []
        reads: list[float] = []
        sock = self.sock

        def collect(until: float) -> None:
            while True:
                self.drain_stamped(reply_id, stamps, reads)
                left = until - time.perf_counter()
                if left <= 0 or not select.select([sock], [], [], left)[0]:
                    return

        period = 1.0 / rate_hz
        t_next = time.perf_counter()
        for g in dgrams:
            collect(t_next)
            t_next += period
            sends.append(time.time())
            if isinstance(g, tuple):  # one sample in several frames (DRIVE_SAMPLE + DRIVE_ENCODER)
                for d in g:
                    self.send(d)
            else:
                self.send(g)
        deadline = time.perf_counter() + 0.5
        while len(stamps) < len(sends) and time.perf_counter() < deadline:
            collect(min(deadline, time.perf_counter() + 0.05))
        self.rtt_read = [(a - t) * 1e6 for t, a in zip(sends, reads)]
        return [(a - t) * 1e6 for t, a in zip(sends, stamps)]


def _kernel_time(ancdata: list) -> float:
    """The SO_TIMESTAMPNS receive time (s, CLOCK_REALTIME) in a recvmsg's ancillary data; 0 if none."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TS.size:
            sec, nsec = _TS.unpack_from(data)
            return sec + nsec * 1e-9
    return 0.0


@contextlib.contextmanager
def feeder_off_loop_cpu(realtime: bool):
    """This thread (the feeder) off the CPU that a real-time `serve` started from this process
    gives its loop (fluxtrack.core.cpus, loop_cpu = "auto": the same plan on the same allowed
    CPUs), for the time of a measurement; yields that CPU (None: no placement). The feeder stands
    in for the drive's ECU, another machine on a real bench: here a normal task, it would otherwise
    share the loop's CPU, which no normal task of a deployment should (Linux lends it up to 50 ms
    of every second there). Enter it after the service has started: serve inherits the affinity."""
    loop_cpu, others = cpus.plan("auto", realtime=realtime)
    if loop_cpu is None:
        yield None
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, others)
    try:
        yield loop_cpu
    finally:
        os.sched_setaffinity(0, before)


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, s) of a process so far."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def run_counts(expected: int, acknowledged: int, samples_lost: int = 0, rejected: int = 0) -> str | None:
    """The rule a measured run must keep to count as a rate (README, "How the service figures are
    measured"): every one of the `expected` samples acknowledged and the service reporting 0
    samples lost and 0 rejected. None when the run counts, else the one-line reason it failed."""
    why = []
    if acknowledged < expected:
        why.append(f"{expected - acknowledged} of {expected} samples not acknowledged")
    if samples_lost:
        why.append(f"service lost {samples_lost}")
    if rejected:
        why.append(f"service rejected {rejected}")
    return "; ".join(why) or None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(tmp: Path, tag: str, zenoh: bool) -> Path:
    """The shipped fluxtrack.toml as it is, zenoh on a private loopback port (scouting stays off)
    or off."""
    from fluxtrack.runtime.config import DEFAULT_CONFIG

    text = Path(DEFAULT_CONFIG).read_text()
    old = 'listen             = ["tcp/127.0.0.1:7447"]'
    assert old in text, "the shipped config's zenoh listen line changed"
    text = text.replace(old, f'listen             = ["tcp/127.0.0.1:{_free_port()}"]')
    if not zenoh:
        text = text.replace("enabled            = true", "enabled            = false", 1)
    path = tmp / f"{tag}.toml"  # the shipped machine is named, not a path: any folder will do
    path.write_text(text)
    return path


def _start_serve(tr: Any, tmp: Path, fd: bool, tag: str, prefix: list[str] | None = None,
                 algorithm: str = "stf", zenoh: bool = False) -> tuple[subprocess.Popen, Path]:
    if isinstance(tr, PrivateNetns):  # a caller with its own namespace: udp_multicast in it
        tr = UdpTransport(tr)
    summary, ready = tmp / f"{tag}.json", tmp / f"{tag}.ready"
    cfg = _config(tmp, tag, zenoh)
    argv = list(prefix or []) + [sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(cfg),
                                 "-i", tr.name, "-c", tr.channel, "--algorithm", algorithm,
                                 "--summary", str(summary), "--ready-file", str(ready)]
    if not zenoh:
        argv.append("--no-zenoh")
    if fd:
        argv.append("--fd")
    err = open(tmp / f"{tag}.err", "w")
    proc = tr.popen(argv, cwd=tmp, stdout=subprocess.DEVNULL, stderr=err)
    err.close()
    deadline = time.monotonic() + 60 * _TIME_SCALE
    while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    if not ready.exists():
        proc.kill()
        tail = (tmp / f"{tag}.err").read_text().strip().splitlines()[-3:]
        raise RuntimeError(f"fluxtrack serve did not start: {' | '.join(tail)}")
    return proc, summary


def _stop_serve(proc: subprocess.Popen, summary: Path) -> dict[str, Any]:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(20 * _TIME_SCALE)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
    if not summary.exists():
        err = summary.with_suffix(".err")
        tail = err.read_text().strip().splitlines()[-3:] if err.exists() else []
        raise RuntimeError(f"fluxtrack serve exited {proc.returncode} without a summary: {' | '.join(tail)}")
    return json.loads(summary.read_text())["drives"]["0"]


_TIME_SCALE = float(os.environ.get("FLUXTRACK_VCAN_TIME_SCALE") or
                    (10.0 if os.environ.get("FLUXTRACK_IN_VCAN_VM") == "1" else 1.0))


def _pct(v: list[float], q: float) -> float:
    v = sorted(v)
    return v[int(q * (len(v) - 1))] if v else float("nan")


def bench_service(n: int = 20000, repeats: int = 3, window: int = 64, latency_samples: int = 5000,
                  fd_window: int | None = None, rt_priority: int | None = None,
                  open_loop_s: float = 1.0, open_loop_fraction: float = 0.9,
                  feeder_sleep_s: float = 0.0002, transport: str = "udp_multicast", channel: str = "vcan0",
                  parts: tuple[str, ...] = ("minimal", "fd", "shipped", "zenoh", "latency", "echo"),
                  rt_latency: int | None = 10, latency_10khz_samples: int = 20000) -> dict[str, Any]:
    """Run the measurements described in the module docstring; medians over `repeats`."""
    if transport == "udp_multicast":
        if not netns_usable():
            return _bench_virtual(n, window)
        tr: Any = UdpTransport()
    elif transport == "socketcan":
        tr = SocketcanTransport(channel)
    else:
        raise ValueError(f"unknown transport {transport!r}")
    fd_window = fd_window or 7 * window
    prefix = ["chrt", "-f", str(rt_priority)] if rt_priority else None
    rt_ok = rt_latency and os.geteuid() == 0 and shutil.which("chrt")
    prefix_lat = ["chrt", "-f", str(rt_latency)] if rt_ok else prefix
    load0 = os.getloadavg()[0]
    out: dict[str, list[float]] = {}

    def put(k: str, v: float) -> None:
        out.setdefault(k, []).append(v)

    lost = 0
    unclean: dict[str, list[str]] = {}  # runs that broke the rule, with the reasons
    ol_kept = 0
    pso_rounds: list[int] = []
    id_load = _load_id()
    # one continuous stream per run: the warm-up (through the estimator's INIT) and then the
    # measured part, so that counters and SEQ continue as from a real drive
    W = 301
    n_ol = 0
    try:
        with tempfile.TemporaryDirectory(prefix="fluxtrack-bench-") as td:
            tmp = Path(td)
            bus = tr.bus()
            try:
                feeder = Feeder(bus, {ID_STATE, ID_STATE_FD, id_load})
                n_ol_max = int(40000 * open_loop_s) if "minimal" in parts else 0
                classic_all = feeder.pack(_frames(W + n + n_ol_max, False))
                warm, classic, ol_frames = classic_all[:W], classic_all[W:W + n], classic_all[W + n:]
                fd_all = feeder.pack(_frames(W + n, True)) if "fd" in parts else []
                warm_fd, fd_frames = fd_all[:W // 7], fd_all[W // 7:]
                n_fd = sum(len(range(k, min(k + 7, W + n))) for k in range(0, W + n, 7)[W // 7:])
                need_enc = "shipped" in parts or "latency" in parts
                n_enc = max(n, latency_10khz_samples) if "latency" in parts else n
                enc_all = feeder.pack(_frames(W + n_enc, False, encoder=True)) if need_enc else []
                warm_enc, enc_frames = enc_all[:W], enc_all[W:]
                lockstep = _drive_status(feeder, "lockstep")

                def serve_run(tag: str, key: str, fd: bool = False, **kw: Any) -> float | None:
                    """One closed-loop run; the rate if it was clean, else None (counted)."""
                    nonlocal lost
                    proc, summary = _start_serve(tr, tmp, fd, tag, prefix, **kw)
                    feeder.send(lockstep)
                    win, per = (fd_window, 7) if fd else (window, 1)
                    shipped = key == "shipped"
                    frames, n_s = (fd_frames, n_fd) if fd else ((enc_frames[:n], n) if shipped else (classic, n))
                    state_id = ID_STATE_FD if fd else ID_STATE
                    feeder.windowed(warm_fd if fd else (warm_enc if shipped else warm), id_load, per, win)
                    s0 = feeder.count[state_id]
                    c0, f0 = _cpu_s(proc.pid), time.process_time()
                    dt, acks = feeder.windowed(frames, id_load, per, win, feeder_sleep_s)
                    c1, f1 = _cpu_s(proc.pid), time.process_time()
                    states = feeder.count[state_id] - s0
                    rate_r = n_s / dt if dt > 0 else 0.0
                    if key == "minimal" and open_loop_s > 0 and acks >= len(frames):
                        # without flow control, at a fraction of the rate just measured
                        nonlocal n_ol, ol_kept
                        rate_ol = open_loop_fraction * rate_r
                        n_ol = min(len(ol_frames), max(100, int(rate_ol * open_loop_s)))
                        ol = feeder.open_loop(ol_frames[:n_ol], id_load, 1, rate_ol)
                        put("ol_offered", ol["offered"])
                        put("ol_achieved", ol["achieved"])
                        put("ol_lag", ol["lag_ms"])
                        ol_kept += ol["acked"] == ol["frames"] and ol["lag_ms"] < 20.0
                    d = _stop_serve(proc, summary)
                    c = d["counters"]
                    done = n_s if acks >= len(frames) else acks * per
                    lost += c["samples_lost"] + c["rejected"] + (n_s - done)
                    why = run_counts(n_s, done, c["samples_lost"], c["rejected"])
                    if shipped:
                        pso = d.get("pso") or {}
                        pso_rounds.append(int(pso.get("rounds_done", pso.get("rounds", -1))))
                    put(f"cpu_{key}", (c1 - c0) / n_s * 1e6)
                    if key == "minimal":
                        put("cpu_feed", (f1 - f0) / n_s * 1e6)
                        put("state_per_sample", states / n_s)
                    if why is not None:  # the run rule: no rate from a run that lost or left a sample
                        unclean.setdefault(key, []).append(f"repeat {tag[1:]}: {why}")
                        return None
                    put(key, rate_r)
                    return rate_r

                def echo_run(script: str, key: str) -> float | None:
                    echo = tr.popen(list(prefix or []) + [sys.executable, "-c", script, tr.name, tr.channel],
                                    stdout=subprocess.PIPE, text=True)
                    if echo.stdout.readline().strip() != "ready":
                        echo.kill()
                        raise RuntimeError(f"{key} did not start")
                    feeder.windowed(warm, ID_STATE, 1, window)
                    c0 = _cpu_s(echo.pid)
                    dt, acks = feeder.windowed(classic, ID_STATE, 1, window, feeder_sleep_s)
                    put(f"cpu_{key}", (_cpu_s(echo.pid) - c0) / n * 1e6)
                    bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
                    try:
                        echo.communicate(timeout=10 * _TIME_SCALE)
                    except subprocess.TimeoutExpired:
                        echo.kill()
                        echo.communicate()
                    why = run_counts(n, acks) or (None if dt > 0 else "no time measured")
                    if why is not None:
                        unclean.setdefault(key, []).append(why)
                        return None
                    put(key, n / dt)
                    return n / dt

                for r in range(repeats):
                    rate: dict[str, float | None] = {}
                    if "minimal" in parts:
                        rate["minimal"] = serve_run(f"m{r}", "minimal")
                    if "fd" in parts:
                        rate["fd"] = serve_run(f"f{r}", "fd", fd=True)
                    if "shipped" in parts:
                        rate["shipped"] = serve_run(f"s{r}", "shipped", algorithm="stf-pso", zenoh=True)
                    if "zenoh" in parts:
                        rate["zenoh"] = serve_run(f"z{r}", "zenoh_on", zenoh=True)
                    if "latency" in parts:
                        # minimal at 1 kHz: the service's own latency ring and the feeder's round trip
                        proc, summary = _start_serve(tr, tmp, False, f"l{r}", prefix)
                        feeder.paced(warm, 2000.0, id_load)
                        rtt = feeder.paced(classic[:latency_samples], 1000.0, id_load)  # > the latency ring
                        d = _stop_serve(proc, summary)
                        put("p50", d["latency_us"].get("p50", float("nan")))
                        put("p99", d["latency_us"].get("p99", float("nan")))
                        if len(rtt) == latency_samples:
                            put("rtt50", _pct(rtt, 0.5))
                            put("rtt99", _pct(rtt, 0.99))
                        else:
                            unclean.setdefault("latency_1khz", []).append(run_counts(latency_samples, len(rtt)))
                        # the shipped configuration at 10 kHz, SCHED_FIFO as the systemd unit
                        proc, summary = _start_serve(tr, tmp, False, f"k{r}", prefix_lat,
                                                     algorithm="stf-pso", zenoh=True)
                        k = latency_10khz_samples
                        with feeder_off_loop_cpu(bool(rt_ok)):
                            feeder.paced(warm_enc, 2000.0, id_load)
                            rtt = feeder.paced(enc_frames[:k], 10000.0, id_load)
                        d = _stop_serve(proc, summary)
                        if len(rtt) == k and d["counters"]["samples_lost"] == 0:
                            put("rtt50_10k", _pct(rtt, 0.5))
                            put("rtt99_10k", _pct(rtt, 0.99))
                            put("rtt50_10k_read", _pct(feeder.rtt_read, 0.5))
                            put("rtt99_10k_read", _pct(feeder.rtt_read, 0.99))
                        else:
                            unclean.setdefault("latency_10khz", []).append(
                                run_counts(k, len(rtt), d["counters"]["samples_lost"]))
                    if "echo" in parts:
                        rate["echo"] = echo_run(_ECHO, "echo")
                        rate["fast_echo"] = echo_run(_FAST_ECHO, "fast_echo")
                    for a, b, key in (("minimal", "echo", "ratio"), ("minimal", "fast_echo", "ratio_fast"),
                                      ("shipped", "fast_echo", "ratio_shipped_fast"), ("zenoh", "minimal", "zenoh_ratio"),
                                      ("shipped", "echo", "ratio_shipped_echo")):
                        if rate.get(a) and rate.get(b):
                            put(key, rate[a] / rate[b])
            finally:
                bus.shutdown()
    finally:
        tr.close()
    med = {k: statistics.median(v) for k, v in out.items() if v}

    fails = {"minimal": ("minimal", "cpu_feed", "state_per_sample", "ol_offered", "ol_achieved", "ol_lag"),
             "fd": ("fd",), "shipped": ("shipped",), "zenoh_on": ("zenoh_ratio",), "echo": ("echo",),
             "fast_echo": ("fast_echo",), "latency_1khz": ("rtt50", "rtt99"), "latency_10khz": ("rtt50_10k", "rtt99_10k", "rtt50_10k_read", "rtt99_10k_read")}
    dead = {k for part in unclean for k in fails.get(part, ())}
    dead |= {"ratio"} if {"minimal", "echo"} & set(unclean) else set()
    dead |= {"ratio_fast"} if {"minimal", "fast_echo"} & set(unclean) else set()
    dead |= {"ratio_shipped_fast"} if {"shipped", "fast_echo"} & set(unclean) else set()
    dead |= {"ratio_shipped_echo"} if {"shipped", "echo"} & set(unclean) else set()
    dead |= {"zenoh_ratio"} if "minimal" in unclean else set()

    def m(k: str, nd: int | None = None) -> float | None:
        """The median; None (FAILED) when a run of this figure broke the rule, never a rate."""
        if k in dead:
            return None
        v = med.get(k, float("nan"))
        return round(v, nd) if nd is not None else (round(v) if math.isfinite(v) else v)

    res = {
        "transport": f"{tr.name} ({'between processes in a private netns' if tr.name == 'udp_multicast' else tr.channel})",
        "samples_lost": lost, "service_runs_failed": dict(unclean),
        "loadavg": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "n": n, "repeats": repeats, "window": window, "fd_window": fd_window, "rt_priority": rt_priority,
    }
    if "minimal" in parts:
        res.update({"service_samples_per_s": m("minimal"), "service_cpu_us_per_sample": m("cpu_minimal", 1),
                    "feeder_cpu_us_per_sample": m("cpu_feed", 1),
                    "service_est_state_per_sample": m("state_per_sample", 3)})
        if open_loop_s > 0:
            res.update({"open_loop_offered_per_s": m("ol_offered"), "open_loop_samples_per_s": m("ol_achieved"),
                        "open_loop_lag_ms": m("ol_lag", 1), "open_loop_kept": f"{ol_kept}/{repeats}",
                        "open_loop_samples": n_ol})
    if "fd" in parts:
        res.update({"service_fd_samples_per_s": m("fd"), "service_fd_cpu_us_per_sample": m("cpu_fd", 1)})
    if "shipped" in parts:
        res.update({"service_shipped_samples_per_s": m("shipped"),
                    "service_shipped_cpu_us_per_sample": m("cpu_shipped", 1),
                    "service_shipped_pso_rounds": pso_rounds})
    if "zenoh" in parts:
        res["zenoh_on_vs_off"] = m("zenoh_ratio", 3)
    if "latency" in parts:
        res.update({"service_latency_p50_us": m("p50", 1), "service_latency_p99_us": m("p99", 1),
                    "roundtrip_p50_us": m("rtt50", 1), "roundtrip_p99_us": m("rtt99", 1),
                    "roundtrip_p50_10khz_us": m("rtt50_10k", 1), "roundtrip_p99_10khz_us": m("rtt99_10k", 1),
                    "roundtrip_p50_10khz_read_us": m("rtt50_10k_read", 1),
                    "roundtrip_p99_10khz_read_us": m("rtt99_10k_read", 1),
                    "roundtrip_10khz_sched": f"SCHED_FIFO {rt_latency}" if rt_ok else "SCHED_OTHER"})
    if "echo" in parts:
        res.update({"echo_samples_per_s": m("echo"), "fast_echo_samples_per_s": m("fast_echo"),
                    "echo_cpu_us_per_sample": m("cpu_echo", 1), "fast_echo_cpu_us_per_sample": m("cpu_fast_echo", 1),
                    "throughput_vs_echo": m("ratio", 2), "service_vs_fast_echo": m("ratio_fast", 2),
                    "shipped_vs_fast_echo": m("ratio_shipped_fast", 2),
                    "shipped_vs_echo": m("ratio_shipped_echo", 2)})
    return res


def _bench_virtual(n: int, window: int) -> dict[str, Any]:
    """Fallback without root: virtual bus, service in a thread of this process."""
    import threading
    from dataclasses import replace

    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.config import apply_overrides, load_config

    cfg = apply_overrides(load_config(), bus={"interface": "virtual", "channel": "bench"}, algorithm="stf")
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False))
    feeder = can.Bus(interface="virtual", channel="bench")
    svc = Service(cfg, bus=can.Bus(interface="virtual", channel="bench"), publishers=[])
    svc.open()
    stop = threading.Event()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    id_load = _load_id()

    def windowed(frames) -> tuple[float, int]:  # python-can on both sides (no raw socket on a virtual bus)
        sent = got = stalled = 0
        t0 = time.perf_counter()
        for fid, data, _fd in frames:
            while sent - got >= window:
                m = feeder.recv(0.5)
                if m is None:
                    stalled += sent - got  # a stall: do not wait forever; these were never answered
                    got = sent
                elif m.arbitration_id == id_load:
                    got += 1
            feeder.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            sent += 1
        while got < sent and (m := feeder.recv(0.5)) is not None:
            got += m.arbitration_id == id_load
        return time.perf_counter() - t0, got - stalled

    try:
        windowed(_frames(301, False))
        dt, acked = windowed(_frames(n, False))
    finally:
        stop.set()
        th.join(5)
        svc.close()
        feeder.shutdown()
    d = svc.summary()["drives"]["0"]
    why = run_counts(n, acked, d["counters"]["samples_lost"], d["counters"]["rejected"])
    return {"transport": "virtual, one process (fallback: no root for a private netns)",
            "service_samples_per_s": round(n / dt) if why is None else None,
            "service_runs_failed": {"classic": [why]} if why else {}, "service_latency_p50_us": d["latency_us"].get("p50"),
            "service_latency_p99_us": d["latency_us"].get("p99"), "echo_samples_per_s": None,
            "samples_lost": d["counters"]["samples_lost"], "n": n}


if __name__ == "__main__":
    print(json.dumps(bench_service(int(sys.argv[1]) if len(sys.argv) > 1 else 20000,
                                   repeats=int(sys.argv[2]) if len(sys.argv) > 2 else 3,
                                   rt_priority=int(sys.argv[3]) if len(sys.argv) > 3 else None), indent=1))


def _frames_encoder(n: int) -> list[tuple[tuple[int, bytes, bool], tuple[int, bytes, bool]]]:
    """n samples of one continuous IM run (im-load-step, held at its last operating point past
    its 4 s) as (DRIVE_SAMPLE, DRIVE_ENCODER) frame pairs."""
    from dataclasses import replace

    from fluxtrack.dbc.codec import Codec
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import load_scenario

    sc = load_scenario("im-load-step")
    tr = run(replace(sc, duration=(n + 10) * sc.T_s, segments=()))
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    i_b = 0.5 * (-i_al + math.sqrt(3) * i_be)
    codec = Codec.load(0)
    enc, enc_w = codec.encoder("DRIVE_SAMPLE"), codec.encoder("DRIVE_ENCODER")
    w = tr.w_M_enc
    return [((enc.frame_id, enc.encode(i_al[k], i_b[k], u[k, 0], u[k, 1]), False),
             (enc_w.frame_id, enc_w.encode(w[k], 0.0), False)) for k in range(n)]


def bench_serve_pso(seconds: float = 20.0, quick: bool = False) -> dict[str, Any]:
    """`fluxtrack serve` fed in real time at the machine's rate (im-paper: 10 kHz), DRIVE_SAMPLE +
    DRIVE_ENCODER per sample, for `seconds`: once with ``stf``, once with ``stf-pso`` (its PSO
    rounds in the worker process, as serve runs them). Reports, from serve's own summary, the
    rounds due and done over the run (``stf_pso_serve_rounds_due`` / ``_done``), the median CPU
    time of a round in the worker (``stf_pso_round_cpu_ms``), and the loop's latency percentiles
    (frame reception -> EST_STATE, the service's own ring over its last 4096 samples) for both,
    with ``stf_pso_serve_p99_vs_stf`` their ratio. serve runs as the systemd unit ships it where
    the bench may (root): SCHED_FIFO 10, its loop alone on a CPU (``[realtime] loop_cpu``), the
    feeder kept off that CPU (`feeder_off_loop_cpu`); ``stf_pso_serve_sched`` says which. Needs
    the private netns (root)."""
    if not netns_usable():
        return {"stf_pso_serve": f"skipped: {netns_unavailable()}"}
    from fluxtrack.core.machines import load_machine

    if quick:
        seconds = min(seconds, 3.0)
    T_s = float(load_machine("im-paper").T_s)  # the shipped config's machine: its sample period
    n = int(round(seconds / T_s))
    W = 301
    id_load = _load_id()
    load0 = os.getloadavg()[0]
    res: dict[str, Any] = {}
    # as the systemd unit ships it (SCHED_FIFO 10, the loop on a CPU of its own) where root may
    rt = ["chrt", "-f", "10"] if os.geteuid() == 0 and shutil.which("chrt") else None
    res["stf_pso_serve_sched"] = "SCHED_FIFO 10" if rt else "SCHED_OTHER"
    ns = PrivateNetns()
    try:
        with tempfile.TemporaryDirectory(prefix="fluxtrack-bench-pso-") as td:
            tmp = Path(td)
            with ns.entered():
                bus = can.Bus(interface="udp_multicast", channel=UDP_CHANNEL, fd=True)
            try:
                feeder = Feeder(bus, {ID_STATE, id_load})
                pairs = _frames_encoder(W + n)
                dgrams = [tuple(feeder.pack(list(p))) for p in pairs]
                for alg in ("stf", "stf-pso"):
                    key = alg.replace("-", "_")
                    proc, summary = _start_serve(ns, tmp, False, f"pso-{key}", rt, algorithm=alg)
                    with feeder_off_loop_cpu(bool(rt)):
                        feeder.paced(dgrams[:W], 1.0 / T_s, id_load)
                        rtt = feeder.paced(dgrams[W:], 1.0 / T_s, id_load)
                    d = _stop_serve(proc, summary)
                    lat = d["latency_us"]
                    res[f"{key}_serve_p50_us"] = lat.get("p50")
                    res[f"{key}_serve_p99_us"] = lat.get("p99")
                    res[f"{key}_serve_answered"] = len(rtt)
                    res[f"{key}_serve_samples_lost"] = d["counters"]["samples_lost"]
                    tr = d.get("pso")
                    if alg == "stf-pso" and tr:
                        res["stf_pso_serve_rounds_due"] = tr["rounds_due"]
                        res["stf_pso_serve_rounds_done"] = tr["rounds_done"]
                        res["stf_pso_serve_rounds_dropped"] = tr["rounds_dropped"]
                        res["stf_pso_round_cpu_ms"] = tr["round_cpu_ms_median"]
                        # the rounds until health (or a command) switched stf-pso away, if it did
                        res["stf_pso_serve_replaced_by"] = tr.get("replaced_by")
            finally:
                bus.shutdown()
    finally:
        ns.close()
    due = res.get("stf_pso_serve_rounds_due") or 0
    res["stf_pso_serve_done_vs_due"] = round(res.get("stf_pso_serve_rounds_done", 0) / due, 3) if due else None
    if res.get("stf_serve_p99_us") and res.get("stf_pso_serve_p99_us"):
        res["stf_pso_serve_p99_vs_stf"] = round(res["stf_pso_serve_p99_us"] / res["stf_serve_p99_us"], 2)
    res["stf_pso_serve_seconds"] = seconds
    res["stf_pso_serve_loadavg"] = [round(load0, 2), round(os.getloadavg()[0], 2)]  # keys are unique per run
    return res
