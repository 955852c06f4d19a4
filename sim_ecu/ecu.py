"""The simulated drive ECU on a CAN bus: `DriveSimulation` + the fluxtrack codec + a clock.

    ecu = SimEcu(load_scenario("im-load-step"), bus, EcuConfig(clock="lockstep", feedback="sensorless"))
    summary = ecu.run(stop_event)          # EcuSummary; ecu.record holds the per-sample arrays

Per sample k (the project's timing convention, see sim_ecu/drive.py): `measure()`, then the
frames of sample k go out in this order: DRIVE_ENCODER, SIM_TRUTH, DRIVE_SAMPLE (the sample
last: it is what makes the estimator step, and the encoder speed must already be there).
With `fd` and `batch` N (1..7) the samples go in DRIVE_SAMPLE_FD frames of N rows (16-bit
resolution, with SEQ = k of the first row); DRIVE_ENCODER and SIM_TRUTH then go once per
frame, for its newest sample, so a 10 kHz stream costs 3 frames per N samples instead of 3N.
DRIVE_STATUS (U_DC, T_S, MACHINE, MODE, FAULT) goes before sample 0 and then every
GenMsgCycleTime (100 ms) of *sample* time. Then `actuate(feedback)` computes the voltage of
[t_k, t_k + T_s):

- sensored: the true plant state (feedback None);
- sensorless: the latest accepted EST_STATE / EST_STATE_FD row of this drive (W_M, THETA_E and,
  induction only, PSI_R), decoded and E2E-checked by the codec; rejected frames are counted and
  never used. Until the first estimate arrives (the estimator is in INIT and the service does
  not publish), the drive runs on its start-up assumption: the scenario's initial speed, the
  initial flux / rotor angle, induction flux = the controller's psi_ref (premagnetised);
- compensation: tau_L feed-forward = TAU_L of EST_LOAD (per sample) when its STATE is converging
  or valid (else the last such value is held); before the first EST_LOAD (or with a DBC without
  it) TAU_L of EST_PARAMS page 1 (every 100 ms only).

Clocks (`EcuConfig.clock`):

- fast: no pacing; frames as fast as the loop runs; received estimates are used as they come.
- realtime: sample k is due at t0 + k T_s on the wall clock (T_s: the scenario's, or the
  `T_s` override, which re-samples plant and controller); a frame goes out when its newest
  sample is due, so FD batches go every N T_s. The voltage after sample k uses the freshest
  estimate received by then (normally of sample k-1: the one-period delay a real drive with a
  remote estimator has; with batches, of the previous batch). Lateness = send time - due time;
  a deadline miss is a frame sent more than one frame period (N T_s) late. The schedule is
  absolute: a late frame is followed by the next ones at once (catch-up), never skipped.
  Classic CAN carries one sample per frame: use FD batching above ~5-8 kS/s.
- lockstep: first the ECU waits for the service: nothing is sent until an E2E-valid EST_STATUS
  of this drive has arrived (the service sends it every 100 ms from its loop, once its estimator
  is built and warmed up and the bus is open), so start order never matters and sample 0 is
  answered like every other. Then after sending sample k the ECU waits for the service's answer
  to sample k before it actuates and sends k+1, so the closed loop is the offline runner's,
  whatever the speed of the machines. The answer is the EST_LOAD that names sample k (SAMPLE_COUNTER, below): the service
  sends one for every processed sample whatever its state (EST_STATE only while converging/valid),
  so a healthy service answers every sample, also in INIT and after a reset. The feedback comes
  from EST_STATE (classic: matched by SAMPLE_COUNTER, it precedes k's EST_LOAD; EST_STATE_FD by
  SEQ) when one came for k, else the last one is held (before the first: the
  start-up assumption). With a DBC without EST_LOAD, EST_STATE(_FD) is the answer. Bounded
  (they only catch a dead service or a lost frame, a healthy service always answers):
  `ready_timeout_s` for the first EST_STATUS (then the run ends before sample 0, `no_service`),
  `lockstep_timeout_s` per answer (a timeout is counted, the last estimate held). Lockstep
  needs batch = 1.
  Matching: EST_STATE and EST_LOAD carry SAMPLE_COUNTER, the COUNTER of the DRIVE_SAMPLE they
  answer (FD: the low nibble of the sample number); a reply is attributed to the newest sample
  sent with that counter, so after a lost, corrupted, repeated or late frame (a stalled service
  answering after the ECU timed out and moved on) no reply is taken for a neighbouring sample:
  an answer to a sample the ECU stopped waiting for is kept for that sample (`load_late`),
  repeated or older ones are counted (`load_stale`, `est_stale`) and unused.
  At most `modulo - 1` samples may be outstanding (4-bit counter).
- delay compensation (sensorless): the feedback estimate is of sample j <= k; its angle is
  advanced by the electrical speed over the delay, theta_e + n_p w_M (k - j) T_s (lockstep with
  the answer in: j = k, nothing to add; realtime: normally one period).

Stop: at the end of the scenario (or `duration`), or when `stop` is set (SIGINT/SIGTERM in the
CLI). The bus belongs to the caller. Frames go through `fluxtrack.dbc.frame_io` (on socketcan and
udp_multicast its fast path, with the ECU's own frames dropped in the kernel; python-can's
recv/send on any other bus).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import numpy as np

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.transforms import inverse_clarke
from fluxtrack.dbc.frame_io import frame_io
from fluxtrack.sim_ecu.drive import MEAS_FIELDS, N_MEAS, DriveSimulation
from fluxtrack.sim_ecu.foc import Feedback
from fluxtrack.sim_ecu.scenario import Scenario

CLOCKS = ("fast", "realtime", "lockstep")
FEEDBACKS = ("sensored", "sensorless")
MODE_IDS = {"sensored": 2, "sensorless": 3, "lockstep": 4}  # DRIVE_STATUS.MODE value table
MACHINE_IDS = {"induction": 0, "pmsm": 1}
FAULT_NONE, FAULT_ESTIMATE_LOST = 0, 7
_LOAD_USABLE = (1, 2)  # EST_LOAD.STATE converging, valid
_M = {name: i for i, name in enumerate(MEAS_FIELDS)}


@dataclass(frozen=True)
class EcuConfig:
    """Runtime settings of the sim ECU (SI: seconds).

    drive_id 0..15; clock fast|realtime|lockstep; feedback sensored|sensorless; compensation:
    tau_L feed-forward from the estimator; fd: CAN FD bus (DRIVE_SAMPLE_FD); batch: rows per FD
    frame (1..7, 1 on classic); truth: send SIM_TRUTH; lockstep_timeout_s / ready_timeout_s: see
    the module doc (lockstep_timeout_s also bounds the wait for the answer to the last sample in
    realtime and fast); stale_s: sensorless, no estimate for this long -> DRIVE_STATUS.FAULT =
    estimate_lost; record: keep per-sample arrays (`SimEcu.record`); progress_every: call the
    progress callback every this many samples; e2e_counter: the E2E alive-counter rule, "p01"
    (AUTOSAR P01, 0..14, the default) or "nibble16" (0..15), as serve's `[e2e] counter`.
    """

    drive_id: int = 0
    clock: str = "fast"
    feedback: str = "sensored"
    compensation: bool = False
    fd: bool = False
    batch: int = 1
    truth: bool = True
    lockstep_timeout_s: float = 1.0
    ready_timeout_s: float = 30.0
    stale_s: float = 0.1
    record: bool = False
    progress_every: int = 0
    e2e_counter: str = "p01"

    @property
    def counter_modulo(self) -> int:
        from fluxtrack.dbc.e2e import COUNTER_RULES

        return COUNTER_RULES[self.e2e_counter]

    def validate(self) -> None:
        if not isinstance(self.drive_id, int) or not 0 <= self.drive_id <= 15:
            raise ConfigError(f"drive id must be 0..15, got {self.drive_id!r}")
        from fluxtrack.dbc.e2e import COUNTER_RULES

        if self.e2e_counter not in COUNTER_RULES:
            raise ConfigError(f"e2e counter must be one of {', '.join(COUNTER_RULES)}, got {self.e2e_counter!r}")
        if self.clock not in CLOCKS:
            raise ConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if self.feedback not in FEEDBACKS:
            raise ConfigError(f"feedback must be one of {', '.join(FEEDBACKS)}, got {self.feedback!r}")
        if not isinstance(self.batch, int) or not 1 <= self.batch <= 7:
            raise ConfigError(f"batch must be 1..7 samples per DRIVE_SAMPLE_FD frame, got {self.batch!r}")
        if self.batch > 1 and not self.fd:
            raise ConfigError("batch > 1 needs a CAN FD bus (--fd): classic CAN carries one sample per frame")
        if self.batch > 1 and self.clock == "lockstep":
            raise ConfigError("lockstep needs batch = 1 (the estimate of sample k is awaited before k+1 is computed)")
        for name in ("lockstep_timeout_s", "ready_timeout_s", "stale_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number of seconds, got {v!r}")


@dataclass
class EcuSummary:
    """Counts of one run. Times in s; lateness only in realtime; latency: receive time of an
    estimate minus the send time of its sample (FD: matched by SEQ; classic: the newest sample
    sent before it)."""

    samples: int = 0
    frames: int = 0
    est_received: int = 0
    est_rejected: int = 0
    est_stale: int = 0
    est_used: int = 0
    load_received: int = 0
    load_stale: int = 0
    load_late: int = 0
    delay_compensated: int = 0
    rejected_by_kind: dict[str, int] = field(default_factory=dict)
    lockstep_timeouts: int = 0
    service_wait_s: float = math.nan  # lockstep: from the start until the service's first EST_STATUS
    no_service: bool = False          # lockstep: no EST_STATUS within ready_timeout_s, nothing sent
    deadline_misses: int = 0
    worst_lateness_s: float = 0.0
    lateness_p50_s: float = math.nan
    lateness_p99_s: float = math.nan
    latency_p50_s: float = math.nan
    latency_p99_s: float = math.nan
    send_errors: int = 0
    saturated: int = 0
    feedback_rejected: int = 0
    service_e2e_errors: int | None = None
    service_state: int | None = None
    wall_s: float = 0.0
    interrupted: bool = False

    def line(self, clock: str = "") -> str:
        """The one-line summary the CLI prints."""
        parts = [f"samples {self.samples}", f"frames {self.frames}",
                 f"EST_STATE received {self.est_received}, EST_LOAD {self.load_received}, rejected {self.est_rejected}"]
        if self.est_stale:
            parts.append(f"stale {self.est_stale}")
        if clock == "realtime":
            parts.append(f"deadline misses {self.deadline_misses} (worst lateness {self.worst_lateness_s * 1e6:.0f} us)")
        if clock == "lockstep":
            parts.append(f"lockstep timeouts {self.lockstep_timeouts}")
            if self.no_service:
                parts.append("no service (no EST_STATUS)")
            else:
                parts.append(f"service ready after {self.service_wait_s:.2f} s")
        if self.send_errors:
            parts.append(f"send errors {self.send_errors}")
        if self.saturated:
            parts.append(f"saturated {self.saturated}")
        parts.append(f"{self.wall_s:.2f} s wall")
        if self.interrupted:
            parts.append("interrupted")
        return "sim-ecu: " + ", ".join(parts)

    def as_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items()}
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


@dataclass
class EcuRecord:
    """Per-sample arrays of a recorded run (N samples).

    meas: [N, N_MEAS] in fluxtrack.sim_ecu.drive.MEAS_FIELDS order (measurement and truth of sample k);
    est: [N, 3] the estimate of sample k as received (w_M rad/s, theta_e rad, psi_r Wb; NaN:
    none received for k); fb: [N, 4] the feedback actuate() used after sample k (w_M, theta_e,
    tau_L_ff, psi_r; NaN row: sensored); t_send: wall time (perf_counter) the sample's frame
    went out; t_rx: wall time its estimate was received (NaN: none); params [N, 3] true R_s,
    L_s, J in effect; load [N, 2]: STATE and TAU_L of the EST_LOAD that answered sample k
    (matched by its SAMPLE_COUNTER; NaN: no answer accepted)."""

    meas: np.ndarray
    est: np.ndarray
    fb: np.ndarray
    t_send: np.ndarray
    t_rx: np.ndarray
    params: np.ndarray
    load: np.ndarray | None = None
    n: int = 0

    @classmethod
    def empty(cls, n: int) -> "EcuRecord":
        nan = lambda *s: np.full(s, np.nan)  # noqa: E731
        return cls(meas=nan(n, N_MEAS), est=nan(n, 3), fb=nan(n, 4), t_send=nan(n), t_rx=nan(n), params=nan(n, 3),
                   load=nan(n, 2))

    def trimmed(self) -> "EcuRecord":
        n = self.n
        load = self.load[:n] if self.load is not None else None
        return EcuRecord(self.meas[:n], self.est[:n], self.fb[:n], self.t_send[:n], self.t_rx[:n], self.params[:n], load, n)

    def trajectory(self, scenario: Scenario):
        """The true trajectory of the recorded samples (fluxtrack.sim_ecu.drive.Trajectory)."""
        from fluxtrack.sim_ecu.drive import Trajectory

        r = self.trimmed()
        return Trajectory.from_rows(scenario, r.meas, r.params)

    def save(self, path) -> None:
        r = self.trimmed()
        extra = {"load": r.load} if r.load is not None else {}
        np.savez(path, meas=r.meas, est=r.est, fb=r.fb, t_send=r.t_send, t_rx=r.t_rx, params=r.params,
                 fields=np.array(MEAS_FIELDS), **extra)

    @classmethod
    def load(cls, path) -> "EcuRecord":
        with np.load(path) as z:
            load = z["load"] if "load" in z.files else None
            return cls(z["meas"], z["est"], z["fb"], z["t_send"], z["t_rx"], z["params"], load, int(z["meas"].shape[0]))


def startup_feedback(sim: DriveSimulation) -> Feedback:
    """What a sensorless drive assumes before its first estimate: the scenario's initial speed and
    angle (induction: premagnetised rotor flux on the alpha axis at the controller's psi_ref)."""
    sc = sim.scenario
    init = sc.initial
    if sim.machine_type == "induction":
        return Feedback(w_M=init.w_M, theta_e=0.0, psi_r=sim.gains.psi_ref)
    th = math.remainder(sc.params.n_p * init.theta_M, 2 * math.pi)
    return Feedback(w_M=init.w_M, theta_e=th)


class SimEcu:
    """One simulated drive on a bus (see the module doc). The bus is the caller's."""

    def __init__(self, scenario: Scenario, bus: can.BusABC, settings: EcuConfig = EcuConfig(), *,
                 seed: int | None = None, codec=None,
                 progress: Callable[[int, int, "EcuSummary"], None] | None = None) -> None:
        from fluxtrack.dbc.codec import Codec

        settings.validate()
        self.scenario = scenario
        self.bus = bus
        self.s = settings
        # load the compiled kernels before any clock starts (a throw-away sample)
        warm = DriveSimulation(scenario, seed=seed)
        warm.measure()
        warm.actuate(None)
        self.sim = DriveSimulation(scenario, seed=seed)
        self.n = self.sim.n_samples
        self.codec = codec if codec is not None else Codec.load(settings.drive_id, counter_modulo=settings.counter_modulo)
        if self.codec.drive_id != settings.drive_id:
            raise ConfigError(f"codec is for drive {self.codec.drive_id}, settings say drive {settings.drive_id}")
        self.rx = self.codec.receiver()
        self.summary = EcuSummary()
        self.record = EcuRecord.empty(self.n) if settings.record else None
        self._progress = progress
        self._is_im = self.sim.machine_type == "induction"
        c = self.codec
        self._enc = {name: c.encoder(name) for name in
                     ("DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "DRIVE_ENCODER", "SIM_TRUTH", "DRIVE_STATUS")}
        # (frame id, is FD) per output; the ECU's own frames never come back to it: the fast path
        # of socketcan / udp_multicast drops them in the kernel (on udp_multicast reading them back
        # through the multicast loop cost ~40 % of the ECU's time), other buses skip them
        self._out = {name: (c.frame_id(name), c.is_fd(name)) for name in self._enc}
        self.io_counters: dict[str, int] = {}
        self.io = frame_io(bus, {fid for fid, _ in self._out.values()}, self.io_counters, kernel_filter=True)
        self.id_state = c.frame_id("EST_STATE")
        self.id_state_fd = c.frame_id("EST_STATE_FD")
        self.id_params = c.frame_id("EST_PARAMS")
        self.id_status = c.frame_id("EST_STATUS")
        self.has_est_load = "EST_LOAD" in c.names
        self.id_load = c.frame_id("EST_LOAD") if self.has_est_load else -1
        self._load_seen = False  # EST_PARAMS' TAU_L is used until the first EST_LOAD arrives
        if self.has_est_load:
            ln = c.signal_names("EST_LOAD")
            self._load_state_i, self._load_tau_i = ln.index("STATE"), ln.index("TAU_L")
            self._load_k_i = ln.index("SAMPLE_COUNTER") if "SAMPLE_COUNTER" in ln else -1
        sn = c.signal_names("EST_STATE")
        self._state_k_i = sn.index("SAMPLE_COUNTER") if "SAMPLE_COUNTER" in sn else -1
        # SAMPLE_COUNTER of a reply: DRIVE_SAMPLE's COUNTER (0..modulo-1), or with FD input the
        # low nibble of the sample number
        self._modulo = 16 if settings.fd else c.counter_modulo
        self._c_sent = -1  # COUNTER of the newest DRIVE_SAMPLE sent (that of sample _k_sent)
        self._n_p = self.sim.scenario.params.n_p
        self._ack_seq = -1  # newest sample answered (lockstep): EST_LOAD, or EST_STATE(_FD) without it
        self._service_seen = False  # an E2E-valid EST_STATUS of this drive arrived
        self.awaiting_service = threading.Event()  # set while lockstep waits for the first EST_STATUS
        cyc = c.cycle_time_s("DRIVE_STATUS") or 0.1
        self._status_every = max(1, int(round(cyc / self.sim.T_s)))
        self._fault = FAULT_NONE
        # the estimate state (what sensorless control uses)
        self._fb0 = startup_feedback(self.sim)
        self._w = self._fb0.w_M
        self._th = self._fb0.theta_e
        self._psi = self._fb0.psi_r
        self._tau_ff = 0.0
        self._est_seq = -1          # sample the latest accepted estimate belongs to
        self._est_wall = -math.inf  # perf_counter of its arrival
        self._k_sent = -1           # newest sample sent
        self._t_sent: list[float] = [0.0] * self.n if self.record is None else []
        self._lat: list[float] = []
        self._late: list[float] = []

    # ------------------------------------------------------------------ sending
    def _send(self, name: str, data: bytes) -> None:
        fid, is_fd = self._out[name]
        try:
            self.io.send(fid, data, is_fd)
            self.summary.frames += 1
        except (can.CanError, OSError):
            self.summary.send_errors += 1

    def _send_status(self) -> None:
        sim = self.sim
        mode = MODE_IDS["lockstep"] if self.s.clock == "lockstep" else MODE_IDS[self.s.feedback]
        data = self._enc["DRIVE_STATUS"].encode(sim.scenario.U_DC, sim.T_s, MACHINE_IDS[sim.machine_type], mode,
                                                self._fault)
        self._send("DRIVE_STATUS", data)

    # ------------------------------------------------------------------ receiving
    def _on_frame(self, rx: tuple, now: float) -> bool:
        """Handle one received frame (`frame_io`'s tuple: id, data, is_fd, ...); True when it was
        an accepted estimate or EST_LOAD."""
        fid = rx[0]
        if rx[5] or rx[4] is not None and (rx[4].is_remote_frame or rx[4].is_error_frame):
            return False  # extended ids, remote and error frames carry nothing for the ECU
        if fid == self.id_state or fid == self.id_state_fd:
            r = self.rx.decode(fid, rx[1], rx[2])
            sm = self.summary
            if not r.ok:
                sm.est_rejected += 1
                k = r.kind.name
                sm.rejected_by_kind[k] = sm.rejected_by_kind.get(k, 0) + 1
                return False
            if fid == self.id_state:
                vals = r[1]
                seq = self._answered(vals[self._state_k_i]) if self._state_k_i >= 0 else self._k_sent
                w, th, psi = vals[0], vals[1], vals[2]
                n_rows = 1
            else:
                rows = r[5]
                n_rows = len(rows)
                seq = r[1][1] + n_rows - 1
                w, th, psi = rows[-1]
            sm.est_received += n_rows
            if seq <= self._est_seq:
                sm.est_stale += 1
                return False
            self._w, self._th = w, th
            self._psi = psi if self._is_im else None
            self._est_seq = seq
            self._est_wall = now
            if not self.has_est_load and seq > self._ack_seq:
                self._ack_seq = seq
            rec = self.record
            if 0 <= seq < self.n:
                t_sent = rec.t_send[seq] if rec is not None else self._t_sent[seq]
                self._lat.append(now - t_sent)
                if rec is not None:
                    if fid == self.id_state:
                        rec.est[seq] = (w, th, psi)
                    else:
                        s0 = seq - n_rows + 1
                        for j, row in enumerate(rows):
                            if 0 <= s0 + j < self.n:
                                rec.est[s0 + j] = row
                    rec.t_rx[seq] = now
            return True
        if fid == self.id_load:
            r = self.rx.decode(fid, rx[1], rx[2])
            if not r.ok:
                sm = self.summary
                sm.est_rejected += 1
                k = r.kind.name
                sm.rejected_by_kind[k] = sm.rejected_by_kind.get(k, 0) + 1
                return False
            self.summary.load_received += 1
            vals = r[1]
            # the sample it answers: by its SAMPLE_COUNTER (a DBC without it: the newest sent)
            seq = self._answered(vals[self._load_k_i]) if self._load_k_i >= 0 else self._k_sent
            if seq <= self._ack_seq:  # a late or stray answer to a sample already answered or passed
                self.summary.load_stale += 1
                return False
            if seq < self._k_sent:
                self.summary.load_late += 1  # answers a sample the ECU had given up waiting for
            self._ack_seq = seq
            self._load_seen = True
            if vals[self._load_state_i] in _LOAD_USABLE:  # TAU_L means something only then
                self._tau_ff = vals[self._load_tau_i]
            rec = self.record
            if rec is not None and 0 <= seq < self.n:
                rec.load[seq] = (vals[self._load_state_i], vals[self._load_tau_i])
            return True
        if fid == self.id_params and self.s.compensation and not self._load_seen:
            r = self.rx.decode(fid, rx[1], rx[2])
            if r.ok and r[1][3] is not None:
                self._tau_ff = r[1][3]
            return False
        if fid == self.id_status:
            r = self.rx.decode(fid, rx[1], rx[2])
            if r.ok:
                self._service_seen = True
                self.summary.service_state = int(r[1][0])
                self.summary.service_e2e_errors = int(r[1][2])
        return False

    def _answered(self, c: float) -> int:
        """The sample a reply answers, from its SAMPLE_COUNTER: the newest sample sent whose
        DRIVE_SAMPLE carried that counter (-1: none yet, or a counter no sample carries, e.g. 15
        with P01 counters). Replies older than `modulo` samples alias: lockstep keeps at most a
        few samples outstanding."""
        c = int(c)
        if self._c_sent < 0 or not 0 <= c < self._modulo:
            return -1
        return self._k_sent - (self._c_sent - c) % self._modulo

    def _drain(self) -> None:
        recv = self.io.recv
        pc = time.perf_counter
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            self._on_frame(msg, pc())

    def _wait_until(self, t_due: float) -> None:
        """Receive (and use) frames until perf_counter() >= t_due; already past it: what is
        queued (an ECU behind its schedule still hears the service, or it would run its loop on
        the last estimate it got while the replies pile up unread)."""
        recv = self.io.recv
        pc = time.perf_counter
        while True:
            rem = t_due - pc()
            if rem <= 0:
                self._drain()
                return
            msg = recv(rem)
            if msg is not None:
                self._on_frame(msg, pc())

    def _wait_last_answer(self, k_last: int, grace_s: float) -> None:
        """After the last sample: receive until the answer to sample `k_last` is in. A service
        heard from gets up to `lockstep_timeout_s` (the per-answer bound); none heard: `grace_s`
        (at most 50 ms), for a run with nobody answering should not end late."""
        recv = self.io.recv
        pc = time.perf_counter
        heard = self._service_seen or self._ack_seq >= 0
        t_end = pc() + (self.s.lockstep_timeout_s if heard else min(0.05, grace_s))
        while self._ack_seq < k_last:
            rem = t_end - pc()
            if rem <= 0:
                return
            msg = recv(rem)
            if msg is not None:
                self._on_frame(msg, pc())
                if not heard and (self._service_seen or self._ack_seq >= 0):
                    heard = True  # its first frame came in the grace: give it the full wait
                    t_end = max(t_end, pc() + self.s.lockstep_timeout_s)
        self._drain()  # what came with it (an EST_LOAD after the EST_STATE it waited for)

    def _wait_service(self) -> bool:
        """Lockstep, before sample 0: receive until the service's first EST_STATUS (bounded)."""
        recv = self.io.recv
        pc = time.perf_counter
        t0 = pc()
        t_end = t0 + self.s.ready_timeout_s
        self.awaiting_service.set()
        try:
            while not self._service_seen:
                rem = t_end - pc()
                if rem <= 0:
                    return False
                msg = recv(rem)
                if msg is not None:
                    self._on_frame(msg, pc())
            self.summary.service_wait_s = pc() - t0
            return True
        finally:
            self.awaiting_service.clear()

    def _wait_estimate(self, k: int) -> None:
        """Lockstep: receive until the service's answer to sample k is in, bounded."""
        recv = self.io.recv
        pc = time.perf_counter
        t_end = pc() + self.s.lockstep_timeout_s
        while self._ack_seq < k:
            rem = t_end - pc()
            if rem <= 0:
                self.summary.lockstep_timeouts += 1
                return
            msg = recv(rem)
            if msg is not None:
                self._on_frame(msg, pc())

    # ------------------------------------------------------------------ the loop
    def _feedback(self, m_vals, k: int) -> Feedback | None:
        s = self.s
        if s.feedback == "sensored":
            if not s.compensation:
                return None
            psi = math.hypot(m_vals[_M["psi_r_alpha"]], m_vals[_M["psi_r_beta"]]) if self._is_im else None
            return Feedback(m_vals[_M["w_M"]], m_vals[_M["theta_e"]], self._tau_ff, psi)
        th = self._th
        if self._est_seq >= 0:
            self.summary.est_used += 1
            # the estimate is of sample _est_seq, the control acts after sample k: advance the angle
            # by the electrical speed over the delay (lockstep with its answer in: delay 0)
            delay = (k - self._est_seq) * self.sim.T_s
            if delay > 0.0:
                th = math.remainder(th + self._n_p * self._w * delay, 2.0 * math.pi)
                self.summary.delay_compensated += 1
        return Feedback(self._w, th, self._tau_ff if s.compensation else 0.0, self._psi)

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> EcuSummary:
        """Run the scenario (or its first `duration` s) until done or `stop` is set."""
        s, sim, sm = self.s, self.sim, self.summary
        n = self.n if duration is None else min(self.n, int(round(duration / sim.T_s)))
        rec = self.record
        fd, batch = s.fd, s.batch
        clock = s.clock
        realtime, lockstep = clock == "realtime", clock == "lockstep"
        sensorless = s.feedback == "sensorless"
        enc_s = self._enc["DRIVE_SAMPLE"]
        enc_sample = enc_s.encode
        enc_fd = self._enc["DRIVE_SAMPLE_FD"].encode_batch
        enc_encoder = self._enc["DRIVE_ENCODER"].encode
        enc_truth = self._enc["SIM_TRUTH"].encode
        send = self._send
        truth = s.truth
        T_s = sim.T_s
        frame_T = T_s * batch
        status_every = self._status_every
        progress_every = s.progress_every if self._progress is not None else 0
        pidx = [sim._mod.PARAM_INDEX[p] for p in ("R_s", "L_s", "J")] if rec is not None else None
        stale_s = s.stale_s
        pc = time.perf_counter
        i_a_i, i_b_i, u_a_i, u_b_i = _M["i_alpha"], _M["i_beta"], _M["u_alpha"], _M["u_beta"]
        w_enc_i, th_enc_i = _M["w_M_enc"], _M["theta_M_enc"]
        psi_a_i, psi_b_i, th_i, tau_i = _M["psi_r_alpha"], _M["psi_r_beta"], _M["theta_e"], _M["tau_L"]
        rows: list[tuple[float, float, float, float]] = []
        stop_set = stop.is_set if stop is not None else (lambda: False)
        t_sent = self._t_sent
        wall0 = pc()
        t0 = wall0 + 0.001  # the first sample is due 1 ms from now
        k = 0
        try:
            if lockstep and not self._wait_service():
                sm.no_service = True
                n = 0
            while k < n:
                if stop_set():
                    sm.interrupted = True
                    break
                if k % status_every == 0:
                    if sensorless and self._est_seq >= 0 and pc() - self._est_wall > stale_s and not lockstep:
                        self._fault = FAULT_ESTIMATE_LOST
                    else:
                        self._fault = FAULT_NONE
                    self._send_status()
                v = sim._measure_values()  # the tuple behind measure(): no per-sample objects
                i_al, i_b = inverse_clarke(v[i_a_i], v[i_b_i])
                last_of_frame = not fd or len(rows) + 1 == batch or k == n - 1
                if fd:
                    rows.append((i_al, i_b, v[u_a_i], v[u_b_i]))
                if last_of_frame:
                    if realtime:
                        due = t0 + k * T_s
                        self._wait_until(due)
                        late = pc() - due
                        self._late.append(late)
                        if late > frame_T:
                            sm.deadline_misses += 1
                    send("DRIVE_ENCODER", enc_encoder(v[w_enc_i], v[th_enc_i]))
                    if truth:
                        send("SIM_TRUTH", enc_truth(v[psi_a_i], v[psi_b_i], v[th_i], v[tau_i]))
                    first = k
                    if fd:
                        first = k - len(rows) + 1
                        send("DRIVE_SAMPLE_FD", enc_fd(first, rows))
                        rows = []
                        self._c_sent = k & 15  # FD: replies name the low nibble of the sample number
                    else:
                        send("DRIVE_SAMPLE", enc_sample(i_al, i_b, v[u_a_i], v[u_b_i]))
                        self._c_sent = enc_s.counter  # its COUNTER: replies name it in SAMPLE_COUNTER
                    now = pc()
                    self._k_sent = k
                    if rec is not None:
                        rec.t_send[first:k + 1] = now
                    else:
                        t_sent[k] = now
                    if lockstep:
                        self._wait_estimate(k)
                    elif not realtime:
                        self._drain()
                fb = self._feedback(v, k)
                if rec is not None:
                    rec.meas[k] = v
                    rec.params[k] = sim._p[pidx]
                    if fb is not None:
                        rec.fb[k] = (fb.w_M, fb.theta_e, fb.tau_L_ff, math.nan if fb.psi_r is None else fb.psi_r)
                    rec.n = k + 1
                sim.actuate(fb)
                k += 1
                sm.samples = k
                if progress_every and k % progress_every == 0:
                    self._progress(k, n, sm)
            if not lockstep and not stop_set():
                # the answer to the last sample(s) is still on its way: wait for it (bounded), or
                # a slow service's last replies would count as never received
                self._wait_last_answer(k - 1, 50 * frame_T)
        finally:
            sm.wall_s = pc() - wall0
            self._finish()
        if self._progress is not None and progress_every:
            self._progress(sm.samples, n, sm)
        return sm

    def _finish(self) -> None:
        sm = self.summary
        sm.saturated = sum(e.saturated for e in self._enc.values())
        sm.feedback_rejected = self.sim.rejected_feedback
        if self._late:
            a = np.asarray(self._late)
            sm.worst_lateness_s = float(a.max())
            sm.lateness_p50_s = float(np.percentile(a, 50))
            sm.lateness_p99_s = float(np.percentile(a, 99))
        if self._lat:
            a = np.asarray(self._lat)
            sm.latency_p50_s = float(np.percentile(a, 50))
            sm.latency_p99_s = float(np.percentile(a, 99))
