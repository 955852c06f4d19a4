"""Timeout supervision: the ECU stalls for N sample periods in the middle of a run.

A real `Service` (shipped config: paper IM, stf, T_s = 100 us, supervision defaults) on a
python-can `virtual` bus, driven on a reception clock of the harness's own: frame k of a sim-ECU
trajectory (im-load-step), codec-encoded DRIVE_SAMPLE, goes into the loop's frame handler
(`DrivePipe.on_sample(fid, data, is_fd, t_rx)`, what `Service.run` calls per received frame) with
t_rx = t_start + (k + 1) T_s, and the status tick (EST_STATUS, EST_PARAMS) runs every status
cycle of that clock, at t_start + m * status_T + T_s / 2 (between two receptions; a tick with no
frame in hand judges silence on the bus clock "now", as the loop's does with an empty queue).
A stall of N periods is thus exactly N T_s of silence, whatever the machine's load; the stall
position k0 places it against the status ticks. Every frame the service sends goes through
`Service.send` -> BusGuard -> python-can `send` and is stamped with the harness clock. Two kinds:

- "lost": the ECU kept sampling but the N frames never arrived (its E2E counter advanced, so
  the service sees a counter gap as well as the silence);
- "frozen": the ECU's software stopped (counter frozen, the frames resume with the next counter
  value) while the motor went on turning: only the silence shows the stall.

Measured per run, from every frame on the bus (an observer on the same channel) and every
estimate published (a `Publisher` on the service, as zenoh gets them):
  state reached      worst state of the EST_STATUS frames / published estimates from the stall
                     until VALID again
  time to flag       first EST_STATUS with STATE >= DEGRADED after the stall began (ms), and
                     the supervisor's own verdict on the return (coast / degraded hold / reset)
  stale valid        EST_STATE / EST_LOAD frames sent during the silence (nothing new to say)
                     plus EST_STATUS frames still CONVERGING/VALID after coast_cycles of silence
  recovery           samples (x T_s) from the return to the first VALID estimate again
  speed error        mean |w_M - w_M_true| over the last 0.1 s of the run
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace
from typing import Any

import can
from can.interfaces.virtual import VirtualBus
import numpy as np

from fluxtrack.core.signals import EstimatorState
from fluxtrack.tools.faults.harness import RecordingPublisher, sample_payloads, trajectory

VALIDISH = (int(EstimatorState.CONVERGING), int(EstimatorState.VALID))
# how far from VALID a state is (for "state reached"): a reset estimator's INIT is further than CONVERGING
_SEVERITY = {EstimatorState.VALID: 0, EstimatorState.CONVERGING: 1, EstimatorState.INIT: 2,
             EstimatorState.DEGRADED: 3, EstimatorState.FAULT: 4}
_BY_SEVERITY = {v: k for k, v in _SEVERITY.items()}


@dataclass(frozen=True)
class StallResult:
    stall: int                 # periods
    kind: str                  # "lost" | "frozen"
    action: str                # the supervisor's verdict on the return
    state_reached: str
    t_flag_ms: float | None    # first EST_STATUS >= DEGRADED after the stall began
    stale_valid: int
    recovery_ms: float | None  # return -> first VALID estimate (0: never left VALID)
    speed_err: float           # rad/s, last 0.1 s
    frames_checked: int
    status_in_stall: int       # EST_STATUS frames sent inside the silence


class ClockedBus(VirtualBus):
    """The service's bus: every frame it sends, stamped with the harness clock (`now`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.now = 0.0
        self.sent: list[tuple[float, int, bytes]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.now, msg.arbitration_id, bytes(msg.data)))
        super().send(msg, timeout)


def run_stall(n_stall: int, kind: str = "lost", k0: int = 3000, after: int = 2500,
              scenario: str = "im-load-step") -> StallResult:
    tr = trajectory(scenario, 0.8)
    T_s = tr.T_s
    k1 = k0 + 1 + n_stall  # the first index after the stall
    end = min(len(tr), k1 + after)
    idx = list(range(0, k0 + 1)) + list(range(k1, end))
    if kind == "lost":
        frames = [f for f in sample_payloads(tr, range(end)) if f[0] <= k0 or f[0] >= k1]
    elif kind == "frozen":
        frames = sample_payloads(tr, idx)
    else:
        raise ValueError(f"kind must be 'lost' or 'frozen', got {kind!r}")
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.runtime.config import apply_overrides, load_config
    from fluxtrack.runtime.loop import Service

    cfg = load_config()
    cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": f"timeouts-{os.getpid()}-{time.monotonic_ns()}"})
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False), log=replace(cfg.log, level="error"))
    bus = ClockedBus(channel=cfg.bus["channel"])
    pub = RecordingPublisher()
    svc = Service(cfg, bus=bus, publishers=[pub])
    svc.open()
    try:
        codec = Codec.load(0)
        d = svc.drives[0]
        sup = d.sup
        status_T = cfg.publish.status_period_s or codec.cycle_time_s("EST_STATUS") or 0.1
        t_start = sup.last_rx  # the supervisor's start: the harness clock's origin
        tick = 1  # status tick m at m * status_T + T_s / 2 (harness time; absolute: + t_start)
        handler = svc._handlers[codec.frame_id("DRIVE_SAMPLE")]
        pairs: list[tuple[int, Any]] = []
        before: dict[str, int] = {}
        for k, fid, data in frames:
            t_k = (k + 1) * T_s
            while tick * status_T + 0.5 * T_s < t_k:  # the loop's status ticks before this reception (queue empty)
                bus.now = tick * status_T + 0.5 * T_s
                d.send_params()
                d.send_status(d.status(t_start + bus.now, t_start + bus.now))
                tick += 1
            if k == k1:
                before = {c: getattr(sup, c) for c in ("coasted", "resets", "discontinuities", "samples_lost")}
                before["hold_rejects"] = sum(sup.rejected.values())
            bus.now = t_k
            n_est = len(pub.estimates)
            handler(fid, data, False, t_start + t_k)
            if len(pub.estimates) > n_est:
                pairs.append((k, pub.estimates[-1]))
        t_last = (k0 + 1) * T_s  # harness time (s since t_start), as the frames' stamps
        t_ret = (k1 + 1) * T_s
        outs = bus.sent
        after_counts = {c: getattr(sup, c) for c in ("coasted", "resets", "discontinuities", "samples_lost")}
        rejected_after = sum(sup.rejected.values())
        coast_s = sup.coast_s
    finally:
        svc.close()
        bus.shutdown()
    if n_stall == 0:
        action = "none"
    elif after_counts["resets"] > before.get("resets", 0):
        action = "reset"
    elif after_counts["coasted"] > before.get("coasted", 0):
        action = f"coast {after_counts['coasted'] - before['coasted']}"
    elif after_counts["discontinuities"] > before.get("discontinuities", 0) or rejected_after > before.get("hold_rejects", 0):
        action = "degraded hold"
    else:
        action = "step (not seen)"

    names = {codec.frame_id(n): n for n in ("EST_STATE", "EST_LOAD", "EST_STATUS")}
    rx = codec.receiver()
    stale = 0
    flag = None
    flag_state = 0
    worst = 0  # severity
    checked = 0
    in_stall = 0
    for t, fid, data in outs:
        name = names.get(fid)
        if name is None:
            continue
        checked += 1
        in_silence = t_last < t < t_ret
        if name in ("EST_STATE", "EST_LOAD"):
            if in_silence:
                stale += 1
            continue
        in_stall += in_silence
        r = rx.decode(fid, data)
        if not r.ok:
            continue
        st = int(dict(zip(codec.signal_names("EST_STATUS"), r[1]))["STATE"])
        if t > t_last and n_stall:
            if st >= int(EstimatorState.DEGRADED) and flag is None and t <= t_ret:
                flag = (t - t_last) * 1e3
                flag_state = st
            if flag is not None and t <= t_ret:
                flag_state = max(flag_state, st)
            if t_last + coast_s <= t < t_ret and st in VALIDISH:
                stale += 1
    # published estimates after the return
    post = [(k, e) for k, e in pairs if k >= k1]
    rec = None
    for k, e in post:
        worst = max(worst, _SEVERITY[e.state])
        if e.state is EstimatorState.VALID:
            rec = (k - k1) * T_s * 1e3
            break
    if n_stall == 0:
        worst = max(_SEVERITY[e.state] for k, e in pairs if k > k0)
    if flag is not None:
        worst = max(worst, _SEVERITY[EstimatorState(flag_state)])
    tail = [(k, e) for k, e in pairs if k >= end - int(round(0.1 / T_s))]
    err = float(np.mean([abs(e.w_M - tr.w_M[k]) for k, e in tail])) if tail else math.nan
    return StallResult(n_stall, kind, action, _BY_SEVERITY[worst].name.lower(), None if flag is None else round(flag, 3),
                       stale, None if rec is None else round(rec, 2), round(err, 3), checked, in_stall)


def run_all(quick: bool) -> list[StallResult]:
    stalls = (0, 1, 10, 1000) if quick else (0, 1, 10, 1000, 3000)
    out = []
    for n in stalls:
        for kind in (("lost",) if n == 0 else ("lost", "frozen")):
            if quick and kind == "frozen" and n not in (10, 1000):
                continue
            # the last frame before the stall at t_start + 0.3 s (0.2 s for the longest), 0.5 T_s
            # before a status tick; 10 periods: 10.5 T_s before one (a tick past coast_cycles)
            k0 = (2999 if n != 10 else 2989) if n <= 1000 else 1999
            out.append(run_stall(n, kind, k0=k0, after=2600 if quick else 8000))
    return out


def section(quick: bool):
    from fluxtrack.runtime.config import SupervisionConfig
    from fluxtrack.tools.faults.fault_report import SectionResult

    res = run_all(quick)
    st = SupervisionConfig()
    rows = [{"stall (periods)": r.stall, "kind": r.kind, "supervisor on return": r.action,
             "state reached": r.state_reached, "time to flag (ms)": "-" if r.t_flag_ms is None else r.t_flag_ms,
             "stale valid frames": r.stale_valid, "time to VALID again (ms)": "-" if r.recovery_ms is None else r.recovery_ms,
             "speed error after (rad/s)": r.speed_err, "frames checked": r.frames_checked,
             "EST_STATUS in the stall": r.status_in_stall} for r in res]
    status_T_ms = 100
    notes = [
        "A real Service (shipped config: paper IM, stf, T_s = 100 us) on a python-can virtual bus, fed real DRIVE_SAMPLE "
        "frames of the im-load-step trajectory through the loop's frame handler on the harness's own reception clock "
        "(frame k at (k + 1) T_s, status ticks every 100 ms at m * 100 ms + T_s / 2): the stall is exactly N T_s of silence "
        "after the frame at 0.3 s (0.2 s for 3000 periods; 10 periods: 1.05 ms before a tick). 'lost': the ECU's counter advanced over the missing frames; 'frozen': "
        "its counter stopped (the motor did not).",
        f"Supervision defaults: coast {st.coast_cycles} periods ({st.coast_cycles * 0.1:.0f} ms), fault {st.fault_cycles} periods "
        f"({st.fault_cycles * 0.1:.0f} ms), recover {st.recover_samples} samples; EST_STATUS every {status_T_ms} ms "
        "(DBC GenMsgCycleTime). During silence only the status tick can flag: DEGRADED at the first EST_STATUS after "
        f"coast_cycles of silence (<= {st.coast_cycles * 0.1:.0f} ms + 1 status cycle), FAULT at the first after fault_cycles "
        f"(<= {st.fault_cycles * 0.1:.0f} ms + 1 cycle); a stall shorter than a status cycle is usually over before any tick "
        "('-' = no EST_STATUS fell inside it).",
        "'stale valid frames': EST_STATE/EST_LOAD frames sent during the silence, plus EST_STATUS frames still CONVERGING/VALID "
        "after coast_cycles of silence; every EST_STATE/EST_LOAD/EST_STATUS frame on the bus was checked (must be 0).",
        "'frozen' stalls shorter than fault_cycles are invisible to the per-sample supervision (no counter gap; silence is "
        "only judged against fault_cycles): the estimator steps on as if no time had passed, and the jump in the motor's "
        "angle is corrected by the filter (see the speed error and whether it stays VALID). Judging silence against "
        "coast_cycles too would coast these (a supervision change, not made here).",
    ]
    return SectionResult("Timeout supervision: ECU stalls", rows, notes)
