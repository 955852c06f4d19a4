"""Timeout supervision: the ECU stalls for N sample periods in the middle of a run.

A real `Service` (shipped config: paper IM, stf, T_s = 100 us, supervision defaults) runs in a
thread on a python-can `virtual` bus; a sim-ECU trajectory (im-load-step) is fed as codec-encoded
DRIVE_SAMPLE frames in lockstep (each frame processed before the next is sent) with the wall
time as its bus timestamp, so timestamps and wall time agree and a stall is real silence:
after the frame at index k0 the feeder sleeps N T_s, then goes on with index k0 + N. Two kinds
of stall:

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
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fluxtrack.core.signals import EstimatorState
from fluxtrack.tools.faults.harness import Harness, sample_payloads, trajectory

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
    max_lag_ms: float          # slowest lockstep round trip (a bound on the feeder's own jitter)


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
    with Harness() as h:
        from fluxtrack.dbc.codec import Codec

        codec = Codec.load(0)
        d = h.drive
        sup = d.sup
        pairs: list[tuple[int, Any]] = []
        t_last = t_ret = math.nan
        before = {}
        lag = 0.0
        for k, fid, data in frames:
            if k == k1:
                before = {c: getattr(sup, c) for c in ("coasted", "resets", "discontinuities", "samples_lost")}
                before["hold_rejects"] = sum(sup.rejected.values())
                # the stall: real silence of N periods after the last frame was processed
                t_wake = t_last + n_stall * T_s
                while time.time() < t_wake:
                    time.sleep(max(0.0, min(0.0005, t_wake - time.time())))
                t_ret = time.time()
            n_est = len(h.pub.estimates)
            t0 = time.time()
            h.send(fid, data, timestamp=t0)
            lag = max(lag, time.time() - t0)
            if k == k0:
                t_last = time.time()
            if len(h.pub.estimates) > n_est:
                pairs.append((k, h.pub.estimates[-1]))
        outs = h.outputs()
        after_counts = {c: getattr(sup, c) for c in ("coasted", "resets", "discontinuities", "samples_lost")}
        rejected_after = sum(sup.rejected.values())
        coast_s = sup.coast_s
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
    for m in outs:
        name = names.get(m.arbitration_id)
        if name is None:
            continue
        checked += 1
        t = m.timestamp
        in_silence = t_last + 0.002 < t < t_ret
        if name in ("EST_STATE", "EST_LOAD"):
            if in_silence:
                stale += 1
            continue
        r = rx.decode(m.arbitration_id, bytes(m.data))
        if not r.ok:
            continue
        st = int(dict(zip(codec.signal_names("EST_STATUS"), r[1]))["STATE"])
        if t > t_last and n_stall:
            if st >= int(EstimatorState.DEGRADED) and flag is None and t <= t_ret:
                flag = (t - t_last) * 1e3
                flag_state = st
            if flag is not None and t <= t_ret:
                flag_state = max(flag_state, st)
            if t_last + coast_s + 0.001 < t < t_ret and st in VALIDISH:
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
    return StallResult(n_stall, kind, action, _BY_SEVERITY[worst].name.lower(), None if flag is None else round(flag, 1),
                       stale, None if rec is None else round(rec, 2), round(err, 3), checked, round(lag * 1e3, 2))


def run_stall_steady(n_stall: int, kind: str, k0: int, after: int, retries: int = 2) -> StallResult:
    """run_stall, repeated (up to `retries` times) when the feeder's own lockstep round trip
    exceeded half of fault_cycles: on a shared machine that is a silence the ECU did not mean
    (the supervisor would rightly reset), not the stall under test."""
    from fluxtrack.runtime.config import SupervisionConfig

    limit_ms = 0.5 * SupervisionConfig().fault_cycles * 0.1
    r = run_stall(n_stall, kind, k0=k0, after=after)
    for _ in range(retries):
        if r.max_lag_ms <= limit_ms:
            break
        r = run_stall(n_stall, kind, k0=k0, after=after)
    return r


def run_all(quick: bool) -> list[StallResult]:
    stalls = (0, 1, 10, 1000) if quick else (0, 1, 10, 1000, 3000)
    out = []
    for n in stalls:
        for kind in (("lost",) if n == 0 else ("lost", "frozen")):
            if quick and kind == "frozen" and n not in (10, 1000):
                continue
            k0 = 3000 if n <= 1000 else 2000
            out.append(run_stall_steady(n, kind, k0=k0, after=2600 if quick else 8000))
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
             "max lockstep round trip (ms)": r.max_lag_ms} for r in res]
    status_T_ms = 100
    notes = [
        "A real Service (shipped config: paper IM, stf, T_s = 100 us) on a python-can virtual bus, fed real DRIVE_SAMPLE "
        "frames of the im-load-step trajectory in lockstep, bus timestamp = wall time; the stall is real silence of N T_s "
        "after the frame at 0.3 s (3000 periods). 'lost': the ECU's counter advanced over the missing frames; 'frozen': "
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
