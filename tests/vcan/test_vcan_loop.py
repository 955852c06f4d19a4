"""Sim ECU and estimator service as separate processes on vcan0: the closed sensorless loop.

Both machines at once (`two_drive_run`, conftest.py): induction (im-load-step, stf, drive 0) and
PMSM (pmsm-load-step, pmsm-ekf, drive 1), lockstep clock, sensorless feedback (the ECU's speed
loop runs on the EST_STATE it receives), 0.3 s at T_s = 1 ms, `fluxtrack serve` with the
shipped config. The ramps: induction 0 -> 50 rad/s over 0.5 s, PMSM 0 -> 100 rad/s over 0.2 s.
"""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.vcan

DRIVES = pytest.mark.parametrize("d", [0, 1], ids=["induction-stf", "pmsm-ekf"])
T_CONVERGED = 0.1   # s: from here on the estimate has to be good
W_ERR_MAX = 3.0     # rad/s: 6 % of the induction machine's 50 rad/s, 3 % of the PMSM's 100 rad/s


@DRIVES
def test_frames_flow_both_ways(two_drive_run, d):
    r = two_drive_run.drives[d]
    n = r.plan.scenario.n_samples
    e, c = r.ecu, r.counters
    assert e["samples"] == n == 300 and e["send_errors"] == 0
    # ECU -> service: every frame of an input message arrived and decoded; SIM_TRUTH (one per
    # sample) is no input: the kernel filter keeps it out
    assert c["frames_in"] == e["frames"] - n, (c, e)
    assert c["decoded"] == c["frames_in"] and c["samples"] == n
    assert c["samples_lost"] == 0 and c["e2e_errors"] == 0 and c["rejected"] == 0
    # service -> ECU: one E2E-valid EST_STATE per published estimate, an EST_LOAD per sample
    # (the lockstep answer), each in time
    assert e["est_rejected"] == 0 and e["lockstep_timeouts"] == 0 and not e["no_service"]
    assert e["est_received"] == c["published"] == n - c["suppressed"]
    assert e["load_received"] == n
    assert np.isfinite(r.record.est[:, 0]).sum() == c["published"]
    # EST_STATUS reaches the ECU too (cyclic, 100 ms): the service's state and its E2E count
    assert e["service_state"] is not None and e["service_e2e_errors"] == 0
    if r.machine_type == "pmsm":
        assert c["suppressed"] == 0  # the PMSM EKF publishes from sample 0
    else:
        assert 0 < c["suppressed"] < n // 10  # the STF's INIT samples are never published


@DRIVES
def test_sensorless_estimates_converge(two_drive_run, d):
    from fluxtrack.tools.demo import hil_signals
    from fluxtrack.sim_ecu.drive import MEAS_FIELDS

    r = two_drive_run.drives[d]
    t, est, truth, mask = hil_signals(r.record, r.machine_type)
    late = t >= T_CONVERGED
    assert mask[late].all(), "an estimate missing after convergence"
    err = est["w_M"][late] - truth["w_M"][late]
    assert np.max(np.abs(err)) <= W_ERR_MAX, f"max |w_M error| {np.max(np.abs(err)):.3f} rad/s"
    # the loop closed on these estimates really drives the machine up the ramp
    w_ref = r.record.meas[:, MEAS_FIELDS.index("w_M_ref")]
    assert truth["w_M"][-1] >= 0.6 * w_ref[-1] > 0
    # and the estimates are the machine's, not the other drive's (50 vs 100 rad/s ramps)
    assert abs(est["w_M"][-1] - truth["w_M"][-1]) <= W_ERR_MAX
