"""One drive's pipeline on the service loop: frame -> sample -> estimator -> estimate -> outputs.

`DrivePipe` holds a drive's codec receiver (or its foreign-DBC source), estimator, supervisor,
health monitor and CAN encoders. The bus loop (`fluxtrack.runtime.loop.Service`) hands it
frames by id; it decodes them, steps (or coasts, or resets) the estimator as supervision
says, and publishes the estimate (EST_STATE, EST_LOAD, every `Publisher`). Commands (CAN
EST_COMMAND, zenoh) and health actions reach the estimator only through it, between samples.
"""

from __future__ import annotations

import math
import time
from dataclasses import fields, replace
from operator import attrgetter
import logging
from typing import Any, Callable, Protocol, Sequence

import numpy as _np

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.signals import ALGORITHM_IDS, Estimate, EstimatorState, Sample, SampleBatch, SpeedReference
from fluxtrack.runtime.config import DriveConfig, ServiceConfig
from fluxtrack.runtime.health import FALLBACK as _H_FALLBACK, HealthMonitor, covariance_of
from fluxtrack.runtime.logs import event
from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot
from fluxtrack.runtime.supervision import COAST, RESET, DriveSupervisor, finite_estimate, may_publish_on_can

_ALGO_BY_ID = {v: k for k, v in ALGORITHM_IDS.items()}
_HEALTH = tuple(EstimatorState)  # by value
_MODE_LOCKSTEP = 4  # DRIVE_STATUS.MODE value table: "lockstep"
_hypot = math.hypot
_SPEED_REFS = tuple(SpeedReference)
Handler = Callable[[int, bytes, bool, float], None]  # (arbitration_id, data, is_fd, t_rx)
_EST_FIELDS = tuple(f.name for f in fields(Estimate))
_est_values = attrgetter(*_EST_FIELDS)
_I_STATE = _EST_FIELDS.index("state")


class PipelineHost(Protocol):
    """What a drive pipeline needs of the bus loop that owns it (`fluxtrack.runtime.loop.Service`)."""

    cfg: ServiceConfig
    log: logging.Logger
    publishers: list[Publisher]
    can_out: bool  # EST_* frames go on the bus ([publish] can)
    load_out: bool  # EST_LOAD per processed sample ([publish] load)
    service_counters: dict[str, int]

    def send(self, frame_id: int, data: bytes, is_fd: bool) -> None:
        """Put one frame on the bus (errors counted by the loop, never raised)."""


def _with_state(e: Estimate, state: EstimatorState) -> Estimate:
    """`replace(e, state=state)` without dataclasses.replace's per-call field walk (~2.5x faster;
    it runs on every sample whose published state differs from the estimator's)."""
    v = list(_est_values(e))
    v[_I_STATE] = state
    return Estimate(*v)


# ------------------------------------------------------------------------------ estimators

def make_tuning(params: Any, T_s: float, overrides: dict[str, Any]) -> Any:
    """Tuning overrides from the config -> the estimator's tuning object (None: its default)."""
    if not overrides:
        return None
    if params.type == "pmsm":
        return dict(overrides)  # resolve_tuning takes a table of overrides (checked by PMSM_TUNING)
    from fluxtrack.estimators.im.tuning import IM_TUNING, default_im_tuning, with_changes

    IM_TUNING.check(overrides, "tuning", what="the induction-machine filters", only=())  # values: with_changes
    conv = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return with_changes(default_im_tuning(params, T_s), **conv)


def make_estimator(name: str | None, d: DriveConfig) -> Any:
    from fluxtrack.estimators.base import create

    try:
        return create(name, d.spec.params, d.T_s, make_tuning(d.spec.params, d.T_s, dict(d.tuning)))
    except ConfigError as exc:
        raise ConfigError(f"drive {d.id}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"drive {d.id}: tuning: {' '.join(str(exc).split())}") from None


def coast(est: Any, n: int, u_s_ab: tuple[float, float]) -> bool:
    """Predict-only over `n` missing samples with the last voltage. Uses `est.coast(n, u_s_ab)`
    where the estimator has it (proposed interface); returns False when it does not, so that the
    caller counts the gap as bridged only by the next correction."""
    fn = getattr(est, "coast", None)
    if fn is None:
        return False
    fn(n, u_s_ab)
    return True


# ------------------------------------------------------------------------------ one drive

class DrivePipe:
    """Codec/receiver, estimator, supervisor and CAN encoders of one drive."""

    def __init__(self, svc: PipelineHost, d: DriveConfig) -> None:
        from fluxtrack.dbc.codec import Codec, E2EStatus

        self.svc = svc
        self.settings = d
        self.id = d.id
        self.T_s = d.T_s
        self.codec = Codec.load(d.id, counter_modulo=svc.cfg.e2e.counter_modulo)  # [e2e] counter, both ways
        self.rx = self.codec.receiver()
        self.decode = self.rx.decode
        self.sup = DriveSupervisor(d.id, self.T_s, svc.cfg.supervision)
        self.algorithm = d.algorithm or _default_algorithm(d)
        self.est = make_estimator(self.algorithm, d)
        self._pso_retired: dict[str, Any] | None = None  # the counters of a replaced stf-pso
        _warm_up(self.est, self.T_s)
        self.tracking = bool(getattr(self.est, "_tracking", False))
        self.health_settings = svc.cfg.supervision.health  # None: [supervision.health] enabled = false
        self.health: HealthMonitor | None = None
        self._health_logged = "ok"
        self._new_health_monitor()
        self.decimation = d.decimation
        self._dec = 0
        self.seq = -1
        self.sample_counter = 0  # SAMPLE_COUNTER of EST_STATE / EST_LOAD: the answered sample's counter
        self.last_u = (0.0, 0.0)
        self.last: Estimate | None = None
        self.w_M_meas: float | None = None
        self.u_dc: float | None = None
        self._INITIAL = E2EStatus.INITIAL
        self._fd_seen = False
        self._e2e_base = 0
        self._lost_base = 0
        self._rej_base = 0
        enc = self.codec.encoder
        self.enc_state = enc("EST_STATE")
        self.enc_state_fd = enc("EST_STATE_FD")
        self.enc_params = enc("EST_PARAMS")
        self.enc_status = enc("EST_STATUS")
        # EST_LOAD: one per processed sample (FD: per batch), whatever the state -- the lockstep
        # ECU's acknowledgement; None with a DBC that has no EST_LOAD
        self.enc_load = enc("EST_LOAD") if "EST_LOAD" in self.codec.names else None
        self.id_load = self.enc_load.frame_id if self.enc_load is not None else -1
        self.last_i = (0.0, 0.0)  # i_s_ab of the last processed sample (A), for TAU_M
        self.k_tau = torque_constant(d.spec.params)
        self.fd_out = svc.cfg.publish.fd
        self.use_run_batch = True  # FD rows through Estimator.run_batch (False: one step per row)
        self.params_overrides: dict[str, float] = {}
        self.id_state, self.id_state_fd = self.enc_state.frame_id, self.enc_state_fd.frame_id
        self.id_params, self.id_status = self.enc_params.frame_id, self.enc_status.frame_id
        m = d.input
        self.source = None
        if m.builtin:
            names = self.codec.signal_names("DRIVE_SAMPLE")
            from fluxtrack.runtime.inputs import build_converter

            self.convert = build_converter(m, lambda r: names.index(r.signal))
            row = self.codec.row_names("DRIVE_SAMPLE_FD")
            self.convert_row = build_converter(m, lambda r: row.index(r.signal))
            self.w_M_gain = m.w_M.gain if m.w_M is not None else None
        else:
            from fluxtrack.runtime.inputs import ForeignSource, load_dbc

            self.source = ForeignSource(m, load_dbc(m.dbc), self.T_s, self.sup.reject,
                                        e2e_modulo=svc.cfg.e2e.counter_modulo)

    # ---- frame handlers (hot path) ---------------------------------------------------------
    def handlers(self, commands: bool) -> dict[int, Handler]:
        """Frame id -> handler(arbitration_id, data, is_fd, t_rx); t_rx: the reception timestamp (s)."""
        out: dict[int, Handler] = {}
        if self.source is None:
            fid = self.codec.frame_id
            out[fid("DRIVE_SAMPLE")] = self.on_sample
            out[fid("DRIVE_SAMPLE_FD")] = self.on_sample_fd
            if self.w_M_gain is not None:
                out[fid("DRIVE_ENCODER")] = self.on_encoder
            out[fid("DRIVE_STATUS")] = self.on_drive_status
        else:
            for f in self.source.frame_ids:
                out[f] = self.on_foreign
        if commands:
            out[self.codec.frame_id("EST_COMMAND")] = self.on_command
        return out

    def on_sample(self, fid: int, data: bytes, is_fd: bool, t_rx: float) -> None:
        sup = self.sup
        sup.frames_in += 1
        r = self.decode(fid, data, is_fd)
        if not r.ok:
            sup.reject(r.kind.name, r.detail)
            return
        sup.decoded += 1
        lost = r[3]
        disc = r[4] is self._INITIAL and self.seq >= 0
        if sup.realtime:
            lost = sup.resolve_gap(lost, t_rx, self.svc.service_counters.get("rx_overflows", 0))
            if sup.is_stale(t_rx, time.time()):  # a backlog: skip to the newest samples
                self.seq += 1 + lost
                self.sample_counter = r[2]  # the degraded EST_LOAD answers the shed sample
                if not sup.pending_shed:  # EST_LOAD says degraded once per shed run: shedding
                    self.send_load(shed=True)  # must cost far less than a step
                sup.on_shed(lost, t_rx)
                return
        self.seq += 1 + lost
        self.sample_counter = r[2]  # EST_STATE / EST_LOAD name the sample they answer
        i_s_ab, u_s_ab = self.convert(r[1])
        self.step(Sample(self.seq * self.T_s, self.seq, i_s_ab, u_s_ab, self.w_M_meas), lost, disc, t_rx)
        self.publish_last(t_rx)

    def on_sample_fd(self, fid: int, data: bytes, is_fd: bool, t_rx: float) -> None:
        sup = self.sup
        sup.frames_in += 1
        r = self.decode(fid, data, is_fd)
        if not r.ok:
            sup.reject(r.kind.name, r.detail)
            return
        sup.decoded += 1
        seq = r[1][1]
        if not self._fd_seen:
            # the first batch: its 32-bit SEQ numbers the samples from now on (a classic stream
            # before it was numbered from its 4-bit counters, which SEQ knows nothing about)
            self._fd_seen = True
            if seq <= self.seq:
                self.seq = seq - 1
        conv, T_s, w = self.convert_row, self.T_s, self.w_M_meas
        batch = self.fd_out != "off"
        rows = r[5]
        seq_before = self.seq
        if batch and self.use_run_batch and len(rows) > 1 and seq > self.seq:
            rows_out = self._step_rows(seq, rows, t_rx)
            self.sample_counter = self.seq & 15  # FD: the low nibble of the newest sample's number
            if rows_out:
                self.publish_batch(rows_out, t_rx)
            self.send_load()
            return
        rows_out = [] if batch else None
        for row in rows:
            if seq <= self.seq:  # a batch overlapping what we already have
                sup.reject("WRONG_SEQUENCE", f"DRIVE_SAMPLE_FD row {seq} after {self.seq}")
                seq += 1
                continue
            gap = seq - self.seq - 1 if self.seq >= 0 else 0
            self.seq = seq
            self.sample_counter = seq & 15
            i_s_ab, u_s_ab = conv(row)
            e = self.step(Sample(seq * T_s, seq, i_s_ab, u_s_ab, w), gap, False, t_rx)
            if e is not None:
                if batch:
                    rows_out.append(e)
                else:
                    self.publish_last(t_rx)
            seq += 1
        if batch:
            if rows_out:
                self.publish_batch(rows_out, t_rx)
            if self.seq != seq_before:  # one EST_LOAD per batch, for its newest sample
                self.send_load()

    def _step_rows(self, seq0: int, rows: Sequence[Sequence[float]], t_rx: float) -> list[Estimate]:
        """A batch of consecutive new samples seq0.. through `Estimator.run_batch` (one compiled
        call instead of one `step` per row; the same estimates). Supervision per row exactly as
        `step`: the first row carries the gap; a non-finite row resets the estimator and the rows
        after it are stepped one by one from the reset state, as they would have been."""
        sup, est, T_s, w = self.sup, self.est, self.T_s, self.w_M_meas
        n = len(rows)
        conv = self.convert_row
        pairs = [conv(row) for row in rows]
        gap = seq0 - self.seq - 1 if self.seq >= 0 else 0
        act = sup.on_sample(gap, False, t_rx)
        if act:
            if act == COAST:
                coast(est, gap, self.last_u)
            elif act == RESET:
                est.reset()
        t = [(seq0 + k) * T_s for k in range(n)]
        b = est.run_batch(SampleBatch(
            t=_np.array(t), i_s_ab=_np.array([p[0] for p in pairs]), u_s_ab=_np.array([p[1] for p in pairs]),
            w_M_meas=None if w is None else _np.full(n, w)))
        w_M, w_m, psi = b.w_M.tolist(), b.w_m.tolist(), b.psi_r_ab.tolist()
        tau_L, R_s, L_s, J = b.tau_L.tolist(), b.R_s.tolist(), b.L_s.tolist(), b.J.tolist()
        lam, nis, state = b.lam.tolist(), b.nis.tolist(), b.state.tolist()
        ref = b.extra.get("speed_ref")
        ref = ref.tolist() if ref is not None else [0] * n
        R_r = b.extra.get("R_r")  # the induction filters' rotor resistance in use (a PMSM has none)
        R_r = R_r.tolist() if R_r is not None else [math.nan] * n
        # the IM filters' step takes the angle of the rotor flux with math.atan2 (np.arctan2 may
        # differ in the last bit); the PMSM filters' angle is a state
        theta = None if est.params.type == "induction" else b.theta_e.tolist()
        out: list[Estimate] = []
        atan2 = math.atan2
        reset_after = False
        mon = self.health
        h_act = 0  # a health action is carried out after the batch (its rows came from one filter run)
        for k in range(n):
            seq = seq0 + k
            self.seq = seq
            if k:
                sup.on_sample(0, False, t_rx)  # consecutive, same reception: always STEP
            pa, pb = psi[k]
            e = Estimate(t[k], seq, w_M[k], w_m[k], atan2(pb, pa) if theta is None else theta[k], (pa, pb),
                         tau_L[k], R_s[k], L_s[k], J[k],
                         lam[k], nis[k], _HEALTH[state[k]], _SPEED_REFS[ref[k]], R_r=R_r[k])
            self.last_u = pairs[k][1]
            self.last_i = pairs[k][0]
            if not finite_estimate(e):
                sup.on_nonfinite()
                est.reset()
                self.last = None
                if h_act:
                    self._health_action(mon)
                for j in range(k + 1, n):  # from the reset state, as `step` would have gone on
                    self.seq = seq0 + j
                    i_s_ab, u_s_ab = pairs[j]
                    e = self.step(Sample(t[j], seq0 + j, i_s_ab, u_s_ab, w), 0, False, t_rx)
                    if e is not None:
                        out.append(e)
                return out
            if mon is not None and not h_act:
                if (act and not k) or sup.hold:  # ends a bridged gap, or recovering: not judged
                    mon.skip()
                else:
                    h_act = mon.observe(e, w)
            state_k = sup.publish_state(e.state)
            if mon is not None and mon.state:
                state_k = mon.publish_state(state_k)
            if state_k is not e.state:
                e = _with_state(e, state_k)
            if sup.reset_requested:  # stuck converging: reset at the end of this batch
                sup.reset_requested = False
                sup.resets += 1
                reset_after = True
            sup.state = state_k
            self.last = e
            out.append(e)
        if h_act:
            self._health_action(mon)  # resets or replaces the estimator
        elif reset_after:
            est.reset()
        return out

    def on_foreign(self, fid: int, data: bytes, is_fd: bool, t_rx: float) -> None:
        sup = self.sup
        sup.frames_in += 1
        s = self.source.feed(fid, data, t_rx)
        if s is None:
            return
        sup.decoded += 1
        gap = s.seq - self.seq - 1 if self.seq >= 0 else 0
        self.seq = s.seq
        self.sample_counter = s.seq & 15  # foreign input: the low nibble of the sample number
        self.step(s, gap, False, t_rx)
        self.publish_last(t_rx)

    def on_encoder(self, fid: int, data: bytes, is_fd: bool, t_rx: float) -> None:
        r = self.decode(fid, data, is_fd)
        self.sup.frames_in += 1
        if r.ok:
            self.sup.decoded += 1
            self.w_M_meas = r[1][0] * self.w_M_gain
        else:
            self.sup.reject(r.kind.name, r.detail)

    def on_drive_status(self, fid: int, data: bytes, is_fd: bool, t_rx: float) -> None:
        r = self.decode(fid, data, is_fd)
        self.sup.frames_in += 1
        if not r.ok:
            self.sup.reject(r.kind.name, r.detail)
            return
        self.sup.decoded += 1
        names = self.codec.signal_names("DRIVE_STATUS")
        vals = dict(zip(names, r[1]))
        self.u_dc = vals.get("U_DC")
        # lockstep: the ECU waits for our reply, wall-time silence is no gap (supervision.py)
        self.sup.lockstep = vals.get("MODE") == _MODE_LOCKSTEP
        self.sup.realtime = not self.sup.lockstep  # the ECU samples on its own clock
        T_s = vals.get("T_S")
        if T_s and abs(T_s - self.T_s) > 0.01 * self.T_s and not getattr(self, "_warned_T_s", False):
            self._warned_T_s = True
            event(self.svc.log, "t_s_mismatch", 30, drive=self.id, drive_T_s=T_s, configured_T_s=self.T_s)

    def on_command(self, fid: int, data: bytes, is_fd: bool, t_rx: float) -> None:
        r = self.decode(fid, data, is_fd)
        self.sup.frames_in += 1
        if not r.ok:
            self.sup.reject(r.kind.name, r.detail)
            return
        self.sup.decoded += 1
        algo, reset, tracking = (int(v) for v in r[1])
        self.command(algorithm=_ALGO_BY_ID.get(algo) if algo else None, bad_algorithm=algo and algo not in _ALGO_BY_ID,
                     reset=bool(reset), tracking={1: False, 2: True}.get(tracking), source="can")

    # ---- sample -> estimate ----------------------------------------------------------------
    def step(self, s: Sample, gap: int, disc: bool, t_rx: float) -> Estimate | None:
        sup = self.sup
        act = sup.on_sample(gap, disc, t_rx)
        if act:
            if act == COAST:
                coast(self.est, gap, self.last_u)
            elif act == RESET:
                self.est.reset()
        e = self.est.step(s)
        self.last_u = s.u_s_ab
        self.last_i = s.i_s_ab
        if not finite_estimate(e):
            sup.on_nonfinite()
            self.est.reset()
            self.last = None
            return None
        mon = self.health
        if mon is not None:
            if act or sup.hold:  # ends a gap supervision bridged, or recovering from one: not judged
                mon.skip()
            elif mon.observe(e, s.w_M_meas):  # checks decimated inside
                self._health_action(mon)
        state = sup.publish_state(e.state)
        if mon is not None and mon.state:  # not OK: never VALID from the first alarm on
            state = mon.publish_state(state)
        if state is not e.state:
            e = _with_state(e, state)
        if sup.reset_requested:  # stuck converging: start the filter afresh from the next sample
            sup.reset_requested = False
            sup.resets += 1
            self.est.reset()
        sup.state = state
        self.last = e
        return e

    def send_load(self, shed: bool = False) -> None:
        """EST_LOAD of the newest processed sample: STATE = its published state (FAULT when it
        gave no estimate), TAU_L / TAU_M only while that state is converging or valid (else 0);
        shed (a stale sample skipped, or an estimate withheld as too old): DEGRADED, no torques."""
        if self.enc_load is None or not self.svc.load_out:
            return
        if shed:
            self.svc.send(self.id_load, self.enc_load.encode(int(EstimatorState.DEGRADED), 0.0, 0.0, self.sample_counter), False)
            return
        e = self.last
        if e is None or e.seq != self.seq:
            self.svc.send(self.id_load, self.enc_load.encode(int(self.sup.state), 0.0, 0.0, self.sample_counter), False)
            return
        state = e.state
        tau_L = tau_M = 0.0
        if may_publish_on_can(state):
            tau_L = e.tau_L if math.isfinite(e.tau_L) else 0.0
            pa, pb = e.psi_r_ab
            i_a, i_b = self.last_i
            tau_M = self.k_tau * (pa * i_b - pb * i_a)
            if not math.isfinite(tau_M):
                tau_M = 0.0
        self.svc.send(self.id_load, self.enc_load.encode(int(state), tau_L, tau_M, self.sample_counter), False)

    def publish_last(self, t_rx: float) -> None:
        e = self.last
        if e is None or e.seq != self.seq:
            self.send_load()  # no estimate for this sample (non-finite): still acknowledged
            return
        self._dec += 1
        if self._dec < self.decimation:
            self.send_load()
            return
        self._dec = 0
        svc = self.svc
        sup = self.sup
        now = time.time()
        if sup.realtime and may_publish_on_can(e.state) and sup.is_stale(t_rx, now):
            # ready only after max_age: never out as current (a drive may close its loop on it)
            sup.stale_withheld += 1
            sup.suppressed += 1
            sup.state = EstimatorState.DEGRADED
            self.send_load(shed=True)
            return
        if may_publish_on_can(e.state):
            if svc.can_out:
                pa, pb = e.psi_r_ab
                svc.send(self.id_state, self.enc_state.encode(e.w_M, e.theta_e, _hypot(pa, pb), self.sample_counter),
                         False)
            sup.published += 1
        else:
            sup.suppressed += 1
        self.send_load()  # after EST_STATE of the same sample
        for p in svc.publishers:
            p.publish_estimate(self.id, e)
        dt = time.time() - t_rx
        sup.latency.add(dt)
        if dt > sup.late_s:
            sup.late += 1
        if may_publish_on_can(e.state) and (now - t_rx) * 1e6 > sup.published_age_max_us:
            sup.published_age_max_us = int((now - t_rx) * 1e6)  # its age when the decision to send it fell

    def publish_batch(self, rows: list[Estimate], t_rx: float) -> None:
        sup = self.sup
        k = self.decimation
        if k > 1:  # every k-th sample, counted across batches as on the classic path
            sel = []
            for e in rows:
                self._dec += 1
                if self._dec >= k:
                    self._dec = 0
                    sel.append(e)
            if not sel:
                return
            rows = sel
        ok = [e for e in rows if may_publish_on_can(e.state)]
        sup.suppressed += len(rows) - len(ok)
        if ok and self.svc.can_out:
            # EST_STATE_FD rows are consecutive samples: send runs of consecutive seqs (decimated
            # estimates are not consecutive: one row per frame)
            run: list[Estimate] = []
            for e in ok:
                if run and (e.seq != run[-1].seq + 1 or len(run) == self.enc_state_fd.n_rows):
                    self._send_fd(run)
                    run = []
                run.append(e)
            self._send_fd(run)
        sup.published += len(ok)
        for p in self.svc.publishers:
            for e in rows:
                p.publish_estimate(self.id, e)
        dt = time.time() - t_rx
        sup.latency.add(dt)
        if dt > sup.late_s:
            sup.late += 1
        if ok and dt * 1e6 > sup.published_age_max_us:
            sup.published_age_max_us = int(dt * 1e6)

    def _send_fd(self, run: list[Estimate]) -> None:
        data = self.enc_state_fd.encode_batch(run[0].seq, [(e.w_M, e.theta_e, _hypot(*e.psi_r_ab)) for e in run])
        self.svc.send(self.id_state_fd, data, True)

    def pso_status(self) -> dict[str, Any] | None:
        """The PSO tracker's counters (rounds due, done, ...): the running estimator's, else those
        of the last stf-pso it replaced, with ``replaced_by`` (the algorithm that took over) and
        ``replaced_source`` (can, zenoh, health); None when no stf-pso ran."""
        if hasattr(self.est, "tracker_status"):
            return self.est.tracker_status
        return self._pso_retired

    # ---- commands (CAN or zenoh, always on the loop thread) ----------------------------------
    def command(self, algorithm: str | None = None, bad_algorithm: bool = False, reset: bool = False,
                tracking: bool | None = None, source: str = "can") -> None:
        sup = self.sup
        if source != "health":
            sup.commands += 1
        log = self.svc.log
        if bad_algorithm:
            sup.commands_rejected += 1
            event(log, "command_rejected", 30, drive=self.id, source=source, reason="unknown algorithm id")
            return
        if algorithm is not None and algorithm != self.algorithm:
            try:
                new = make_estimator(algorithm, replace(self.settings, tuning={}))
                _warm_up(new, self.T_s)
            except ConfigError as exc:
                if source == "health":  # the fallback cannot be built: go on with a reset filter
                    self.est.reset()
                else:
                    sup.commands_rejected += 1
                event(log, "command_rejected", 30, drive=self.id, source=source, reason=str(exc))
                return
            if hasattr(self.est, "tracker_status"):  # its rounds stay in the summary after the switch
                self._pso_retired = {**self.est.tracker_status, "replaced_by": algorithm, "replaced_source": source}
            self.est.close()
            self.est, self.algorithm = new, algorithm
            self.tracking = bool(getattr(new, "_tracking", False))
            event(log, "algorithm", drive=self.id, source=source, algorithm=algorithm)
            if source == "health":
                self.health.switched(algorithm, covariance_of(new))
            elif not reset:
                self._new_health_monitor()
        if reset:
            self.est.reset()
            self._e2e_base, self._lost_base = sup.e2e_errors, sup.samples_lost
            self._rej_base = self.est.rejected
            self._new_health_monitor()  # an operator's reset: health judged afresh
            event(log, "reset", drive=self.id, source=source)
        if tracking is not None and tracking != self.tracking:
            fn = getattr(self.est, "set_tracking", None)
            # Estimator.set_tracking returns the state it is in afterwards (always False for an
            # estimator without a tracker)
            got = fn(tracking) if fn is not None else None
            if fn is None or (got is not None and bool(got) != tracking):
                sup.commands_rejected += 1
                event(log, "command_rejected", 30, drive=self.id, source=source,
                      reason=f"{self.algorithm} has no parameter tracking switch")
            else:
                self.tracking = tracking
                event(log, "tracking", drive=self.id, source=source, on=tracking)

    def _new_health_monitor(self) -> None:
        """A fresh monitor for the current estimator (start, and an operator's reset or switch)."""
        hs = self.health_settings
        if hs is not None:
            self.health = HealthMonitor(hs, self.T_s, self.algorithm, self.settings.spec.params.nominal().w_M_n,
                                        covariance=covariance_of(self.est))
            self._health_logged = "ok"

    def _health_action(self, mon: HealthMonitor) -> None:
        """RESET: reset the filter; FALLBACK: switch to the policy's algorithm (command path)."""
        state = mon.state.name.lower()
        self._health_logged = state
        if mon.last_action == _H_FALLBACK:
            new = mon.fallback_algorithm
            event(self.svc.log, "health", 30, drive=self.id, health=state, action="fallback",
                  algorithm=self.algorithm, to=new, reason=mon.reason, alarms=mon.alarms)
            self.command(algorithm=new, source="health")
        else:
            event(self.svc.log, "health", 30, drive=self.id, health=state, action="reset",
                  algorithm=self.algorithm, reason=mon.reason, alarms=mon.alarms, resets=mon.resets)
            self.est.reset()

    def set_params(self, values: dict[str, float], source: str = "zenoh") -> bool:
        """Machine parameter overrides (SI, names of the machine's fields) for this drive's
        estimator, between samples; also kept for an algorithm switched to later. False (counted,
        logged) when they do not make a valid machine."""
        sup = self.sup
        sup.commands += 1
        try:
            new = override_params(self.settings.spec.params, values)
        except (ConfigError, ValueError) as exc:
            sup.commands_rejected += 1
            event(self.svc.log, "command_rejected", 30, drive=self.id, source=source, reason=str(exc))
            return False
        self.est.set_params(new)
        self.k_tau = torque_constant(new)
        self.settings = replace(self.settings, spec=replace(self.settings.spec, params=new))
        self.params_overrides.update(values)
        event(self.svc.log, "params", drive=self.id, source=source, **values)
        return True

    # ---- periodic ----------------------------------------------------------------------------
    def send_params(self) -> None:
        e = self.last
        if e is None or not self.svc.can_out and not self.svc.publishers:
            return
        if self.svc.can_out:
            nis = e.nis if math.isfinite(e.nis) else 0.0
            for data in self.enc_params.encode_frames(e.R_s, e.L_s, e.J, e.tau_L, e.lam, nis, e.V_dt):
                self.svc.send(self.id_params, data, False)
        for p in self.svc.publishers:
            p.publish_params(self.id, e)

    def status(self, now_mono: float, t_bus: float | None = None) -> StatusSnapshot:
        """t_bus: reception time of the frame the loop just handled (None: the queue was empty,
        the bus clock is now): silence is judged on the reception clock, so a backlog after a
        stall of our own is not taken for a silent drive."""
        sup = self.sup
        sup.tick(time.time() if t_bus is None else t_bus)
        c = sup.counters()
        c.update(self.svc.service_counters)
        c["est_rejected"] = int(self.est.rejected)
        c["saturated"] = self.enc_state.saturated
        e = self.last
        extra = {"tracking": self.tracking, **sup.snapshot_extra()}
        mon = self.health
        if mon is not None:
            extra["health"] = h = mon.status()
            if h["health"] != self._health_logged:  # transitions without an action (recovered)
                self._health_logged = h["health"]
                event(self.svc.log, "health", drive=self.id, health=h["health"], algorithm=self.algorithm,
                      recoveries=h["recoveries"])
        return StatusSnapshot(
            drive_id=self.id, t=time.time(), state=sup.current_state.name.lower(), algorithm=self.algorithm,
            speed_ref=(e.speed_ref if e is not None else SpeedReference.NONE).name.lower(),
            counters=c, rates=sup.rates(now_mono), latency_us=sup.latency.percentiles_us(),
            extra=extra)

    def send_status(self, snap: StatusSnapshot) -> None:
        if self.svc.can_out:
            sup = self.sup
            e = self.last
            data = self.enc_status.encode(
                int(EstimatorState[snap.state.upper()]), ALGORITHM_IDS.get(self.algorithm, 0),
                min(255, sup.e2e_errors - self._e2e_base), min(65535, sup.samples_lost - self._lost_base),
                min(255, max(0, int(self.est.rejected) - self._rej_base) + sup.nonfinite),
                int(e.speed_ref) if e is not None else 0, int(self.tracking))
            self.svc.send(self.id_status, data, False)
        for p in self.svc.publishers:
            p.publish_status(snap)


def torque_constant(params: Any) -> float:
    """k with tau_M = k (psi_r_alpha i_beta - psi_r_beta i_alpha) (N m per Wb A): 1.5 n_p for a
    PMSM (its psi_r_ab is psi_f on the rotor axis, so this is 1.5 n_p psi_f i_q), 1.5 n_p L_m / L_r
    for an induction machine (rotor flux and stator current)."""
    if params.type == "induction":
        return 1.5 * params.n_p * params.L_m / params.L_r
    return 1.5 * params.n_p


def override_params(params: Any, values: dict[str, float]) -> Any:
    """`params` (frozen machine parameters) with `values` replaced; ValueError for a name the
    machine type does not have, ConfigError (a ValueError) for a result the machine rules reject
    (e.g. L_m >= L_s)."""
    from dataclasses import fields

    names = {f.name for f in fields(params) if f.init and f.name not in ("n_p", "rating")}
    bad = sorted(set(values) - names)
    if bad:
        raise ValueError(f"{bad[0]!r} is not a parameter of a {params.type} machine "
                         f"(expected one of {', '.join(sorted(names))})")
    return replace(params, **{k: float(v) for k, v in values.items()})


def _warm_up(est: Any, T_s: float) -> None:
    """A step, a coast and a two-sample batch on zero samples, then reset: every compiled path
    the loop can take (a lost sample coasts, an FD frame runs a batch) is loaded -- or, with a
    stale numba cache, compiled -- before the bus opens, not inside the loop on the first lost
    sample or FD frame (tens of seconds on a loaded host, frames queue meanwhile)."""
    est.step(Sample(0.0, 0, (0.0, 0.0), (0.0, 0.0), None))
    coast(est, 1, (0.0, 0.0))
    zeros = _np.zeros((2, 2))
    est.run_batch(SampleBatch(t=_np.array([T_s, 2.0 * T_s]), i_s_ab=zeros, u_s_ab=zeros.copy()))
    est.reset()


def _default_algorithm(d: DriveConfig) -> str:
    from fluxtrack.estimators.base import default_name

    return default_name(d.spec.params.type)
