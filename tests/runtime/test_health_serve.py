"""Estimator health in `serve`: a real Service on a python-can virtual bus, frames from the real
codec. A drive whose estimator is given a wrong pole-pair count (the encoder cross-check sees it)
is reset, switched to the fallback algorithm and flagged, and from the first alarm on nothing of it
goes out as valid; a healthy drive raises no alarm; `enabled = false` is the old behaviour; bad
`[supervision.health]` keys and values are one-line config errors."""

from __future__ import annotations

import math
import tomllib

import pytest

from fluxtrack.core.machines import machine_path
from fluxtrack.runtime.config import DEFAULT_CONFIG, config_from_dict
from fluxtrack.core.signals import ALGORITHM_IDS, EstimatorState, SpeedReference
from fluxtrack.core.errors import ConfigError

N = 8000  # 0.8 s: the conftest trajectory (im-load-step: 0 -> 50 rad/s mechanical in 0.5 s)


def _config(n_p: int | None = None, machine_file: str | None = None, change: dict | None = None,
            algorithm: str | None = None, **health):
    """The shipped config; the estimator's machine (default im-paper) with `change` factors or a
    wrong pole-pair count `n_p`."""
    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["supervision"]["fault_cycles"] = 10**6  # a stall of the loaded test machine is not a fault here
    if health:
        data["supervision"]["health"] = health
    drive = data["drive"][0]
    if machine_file is not None:
        drive["machine"] = machine_file
    if algorithm is not None:
        drive["algorithm"] = algorithm
    if n_p is not None or change:
        machine = tomllib.loads(machine_path(drive["machine"], DEFAULT_CONFIG.parent).read_text())
        if n_p is not None:
            machine["machine"]["n_p"] = n_p
        for k, f in (change or {}).items():
            machine["machine"][k] *= f
        drive["machine"] = machine
    return config_from_dict(data, source="health.toml", base_dir=DEFAULT_CONFIG.parent)


def _frames(tr, n: int, fd: bool = False, encoder: bool = True):
    """Per sample: DRIVE_ENCODER (true encoder speed) then DRIVE_SAMPLE, as the sim ECU sends them;
    fd: DRIVE_SAMPLE_FD batches of 7 with one DRIVE_ENCODER per batch (for its newest sample)."""
    from fluxtrack.dbc.codec import Codec

    c = Codec.load(0)
    enc_e, enc_s, enc_fd = c.encoder("DRIVE_ENCODER"), c.encoder("DRIVE_SAMPLE"), c.encoder("DRIVE_SAMPLE_FD")
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    i_b = 0.5 * (-i_al + math.sqrt(3) * i_be)
    out = []
    step = 7 if fd else 1
    for k in range(0, n, step):
        last = min(k + step, n) - 1
        if encoder:
            out.append((enc_e.frame_id, enc_e.encode(tr.w_M_enc[last], tr.theta_M_enc[last]), False))
        if fd:
            rows = [(i_al[j], i_b[j], u[j, 0], u[j, 1]) for j in range(k, last + 1)]
            out.append((enc_fd.frame_id, enc_fd.encode_batch(k, rows), True))
        else:
            out.append((enc_s.frame_id, enc_s.encode(i_al[k], i_b[k], u[k, 0], u[k, 1]), False))
    return out


def _ids():
    from fluxtrack.dbc.codec import Codec

    c = Codec.load(0)
    return c, {n: c.frame_id(n) for n in ("EST_STATE", "EST_STATE_FD", "EST_LOAD", "EST_STATUS")}


def _outputs(received):
    """Per EST_LOAD, in order: (published state, w_M of the EST_STATE sent just before it or None);
    and the EST_STATE_FD rows by sample seq. EST_LOAD goes for every sample (FD: every batch),
    EST_STATE of sample k just before its EST_LOAD."""
    c, ids = _ids()
    rx = c.receiver()
    per_load, pending, fd_rows = [], None, {}
    for m in received:
        fid = m.arbitration_id
        if fid not in (ids["EST_STATE"], ids["EST_STATE_FD"], ids["EST_LOAD"]):
            continue
        r = rx.decode(fid, m.data, m.is_fd)
        assert r.ok, r.detail
        if fid == ids["EST_STATE"]:
            pending = r.values[0]
        elif fid == ids["EST_LOAD"]:
            per_load.append((EstimatorState(int(r.values[0])), pending))
            pending = None
        else:
            for j, row in enumerate(r[5]):
                fd_rows[r.values[1] + j] = row
    return per_load, fd_rows


def _last_status(kit, s):
    """(STATE, ALGORITHM) of an EST_STATUS sent after everything else: waited for, bounded."""
    c, ids = _ids()
    rx = c.receiver()
    n0 = len(s.received)
    got = []

    def seen():
        s.drain(0.01)
        got[:] = [m for m in s.received[n0:] if m.arbitration_id == ids["EST_STATUS"]]
        return bool(got)

    assert kit.wait_for(seen, 3.0)
    r = rx.decode(ids["EST_STATUS"], got[-1].data, False)
    assert r.ok, r.detail
    return EstimatorState(int(r.values[0])), int(r.values[1])


def _log_events(path, name):
    return [line for line in path.read_text().splitlines() if f"event={name} " in line]


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_wrong_pole_pairs_detected_reset_fallback_never_valid_after(kit, serve_virtual, im_trajectory,
                                                                   tmp_path, fd):
    from dataclasses import replace

    cfg = _config(n_p=3)  # the motor has 2: the filter's w_m is right, w_M = w_m / 3 is wrong
    log = tmp_path / "serve.log"
    cfg = replace(cfg, log=replace(cfg.log, file=str(log), format="kv"))
    s = serve_virtual(cfg)
    d = s.drive(0)
    mon = d.health
    assert mon is not None and d.algorithm == "stf-pso"  # the shipped config's
    tol = mon.speed_tol
    s.send(_frames(im_trajectory, N, fd))
    s.drain()

    per_sample, fd_rows = _outputs(s.received)
    if fd:  # EST_LOAD once per batch (its newest sample); the states of the others are in the rows' absence
        states = [st for st, _ in per_sample]
        published = sorted(fd_rows)
    else:
        assert len(per_sample) == N  # every sample acknowledged
        states = [st for st, _ in per_sample]
        published = [k for k, (_, w) in enumerate(per_sample) if w is not None]
    # from the first alarm on: no VALID state, no EST_STATE / EST_STATE_FD row at all
    first_valid = states.index(EstimatorState.VALID)
    bad = [k for k in range(first_valid, len(states)) if states[k] >= EstimatorState.DEGRADED]
    assert bad, "the wrong pole-pair count was never flagged"
    k_alarm = bad[0]
    assert all(st != EstimatorState.VALID for st in states[k_alarm:])
    step = 7 if fd else 1
    seq_alarm = min(k_alarm * step + step - 1, N - 1)  # the sample of that EST_LOAD
    assert not [k for k in published if k > seq_alarm]
    # detection delay: samples published with |w_M - w_M_true| > tol before the alarm are bounded
    # by the monitor's own settings: one window to fill, t_detect of failing checks, one check period
    hs = cfg.supervision.health
    n_detect = math.ceil(hs.t_detect / (hs.check_every * d.T_s) - 1e-9)
    bound = hs.window + n_detect * hs.check_every + hs.check_every + step
    w_true = im_trajectory.w_M
    if fd:
        wrong = [k for k in published if abs(fd_rows[k][0] - w_true[k]) > tol]
    else:
        wrong = [k for k, (_, w) in enumerate(per_sample) if w is not None and abs(w - w_true[k]) > tol]
    assert wrong and len(wrong) <= bound, (len(wrong), bound)

    # the policy: reset (degraded), then the fallback (the shipped stf-pso -> stf), then fault there
    mon = d.health
    fb = hs.fallback["stf-pso"]
    assert fb == "stf"
    assert mon.resets >= 1 and mon.fallbacks == 1 and d.algorithm == fb == mon.algorithm
    # the summary keeps the replaced stf-pso's rounds, and says who replaced it
    pso = s.svc.summary()["drives"]["0"]["pso"]
    assert pso["replaced_by"] == fb and pso["replaced_source"] == "health"
    assert 0 <= pso["rounds_done"] <= pso["rounds_due"] and pso["speed_ref"] == SpeedReference.ENCODER.value
    assert mon.state.name in ("FALLBACK", "FAULT") and mon.speed_mismatch >= 2
    assert d.sup.commands == 0  # health's switch is not an operator command
    st = d.status(0.0)
    h = st.extra["health"]
    assert h["health"] == mon.state.name.lower() and "encoder" in h["reason"] and h["algorithm"] == fb
    assert h["fallbacks"] == 1 and h["resets"] == mon.resets and st.algorithm == fb
    assert st.state in ("degraded", "fault")
    state, algo = _last_status(kit, s)  # EST_STATUS on the bus says so too
    assert state >= EstimatorState.DEGRADED and algo == ALGORITHM_IDS[fb]
    events = _log_events(log, "health")
    assert any("action=reset" in e for e in events) and any("action=fallback" in e and f"to={fb}" in e for e in events)

    # an operator's reset (EST_COMMAND) restarts the monitor cleanly, on the running algorithm
    from fluxtrack.dbc.codec import Codec

    cmd = Codec.load(0).encoder("EST_COMMAND")
    s.send([(cmd.frame_id, cmd.encode(0, 1, 0))])
    assert kit.wait_for(lambda: d.health is not mon and d.sup.commands == 1)
    assert d.health.state.name == "OK" and d.health.alarms == d.health.resets == 0
    assert d.health.algorithm == fb and d.sup.commands == 1
    # and an operator's switch likewise, for the new algorithm
    s.send([(cmd.frame_id, cmd.encode(ALGORITHM_IDS["ekf"], 0, 0))])
    assert kit.wait_for(lambda: d.health.algorithm == "ekf")  # the loop thread switches, then restarts
    assert d.algorithm == "ekf" and d.health.state.name == "OK" and d.health.fallbacks == 0


def test_pmsm_wrong_flux_seen_in_the_nis_no_fallback_ends_in_fault(kit, serve_virtual, pmsm_trajectory):
    """psi_f -50 % on pmsm-ekf, no encoder (beyond the 1.5x its magnet-flux state may adapt):
    the innovations show it (mean NIS above the band); pmsm-ekf has no fallback, so the second
    alarm is a fault; nothing valid from the first on."""
    cfg = _config(machine_file="pmsm-paper", change={"psi_f": 0.5}, algorithm="pmsm-ekf")
    s = serve_virtual(cfg)
    d = s.drive(0)
    s.send(_frames(pmsm_trajectory, N, encoder=False))
    s.drain()
    per_sample, _ = _outputs(s.received)
    assert len(per_sample) == N
    states = [st for st, _ in per_sample]
    first_valid = states.index(EstimatorState.VALID)
    bad = [k for k in range(first_valid, N) if states[k] >= EstimatorState.DEGRADED]
    assert bad
    assert all(st != EstimatorState.VALID for st in states[bad[0]:])
    assert all(w is None for _, w in per_sample[bad[0]:])  # no EST_STATE from the alarm on
    mon = d.health
    assert mon.nis_high >= 2 and mon.speed_mismatch == 0 and mon.speed_err != mon.speed_err  # NaN: no encoder
    assert mon.fallbacks == 0 and mon.faults == 1 and mon.state.name == "FAULT" and d.algorithm == "pmsm-ekf"
    assert "mean NIS" in mon.reason
    state, algo = _last_status(kit, s)
    assert state == EstimatorState.FAULT and algo == ALGORITHM_IDS["pmsm-ekf"]


@pytest.mark.parametrize("machine", ["im", "pmsm"])
def test_healthy_drive_raises_no_alarm(kit, serve_virtual, im_trajectory, pmsm_trajectory, machine):
    if machine == "im":
        cfg, tr, algo = _config(), im_trajectory, "stf-pso"  # the shipped config's
    else:
        cfg = _config(machine_file="pmsm-paper", algorithm="pmsm-ekf")
        tr, algo = pmsm_trajectory, "pmsm-ekf"
    s = serve_virtual(cfg)
    d = s.drive(0)
    s.send(_frames(tr, N))
    s.drain()
    mon = d.health
    assert mon.checks >= N // mon.every - 1 and mon.speed_err == mon.speed_err  # the encoder check ran
    assert mon.state.name == "OK" and mon.alarms == mon.resets == mon.fallbacks == 0
    assert mon.speed_mismatch == mon.nis_high == mon.cov_bad == 0 and d.algorithm == algo
    per_sample, _ = _outputs(s.received)
    states = [st for st, _ in per_sample]
    first_valid = states.index(EstimatorState.VALID)
    assert first_valid < N // 2
    assert all(st == EstimatorState.VALID for st in states[first_valid:])  # never withheld
    assert all(w is not None for _, w in per_sample[first_valid:])
    st = d.status(0.0)
    h = st.extra["health"]
    assert h["health"] == "ok" and h["alarms"] == 0 and h["speed_err"] < mon.speed_tol
    # the zenoh status record carries it as documented (service/runtime/publish/json_schema.md)
    import json

    from fluxtrack.runtime.publish.zenoh_payloads import status_record

    z = json.loads(json.dumps(status_record(st)))["extra"]["health"]
    assert set(z) >= {"health", "reason", "algorithm", "nis_mean", "nis_band", "speed_err", *mon.COUNTERS}
    assert z["health"] == "ok" and z["checks"] == mon.checks and z["algorithm"] == algo


def test_health_disabled_is_the_old_behaviour(kit, serve_virtual, im_trajectory):
    s = serve_virtual(_config(n_p=3, enabled=False))
    d = s.drive(0)
    assert d.health is None and s.svc.cfg.supervision.health is None
    s.send(_frames(im_trajectory, N))
    s.drain()
    per_sample, _ = _outputs(s.received)
    states = [st for st, _ in per_sample]
    first_valid = states.index(EstimatorState.VALID)
    # nothing withheld, nothing switched: the wrong speed goes out as valid (what health prevents)
    assert all(st == EstimatorState.VALID for st in states[first_valid:]) and d.algorithm == "stf-pso"
    w_true = im_trajectory.w_M
    wrong = [k for k, (_, w) in enumerate(per_sample) if w is not None and abs(w - w_true[k]) > 7.5]
    assert len(wrong) > 1000
    st = d.status(0.0)
    assert "health" not in st.extra and s.svc.summary()["drives"]["0"]["health"] is None


@pytest.mark.parametrize("table, message", [
    ({"bogus": 1}, "supervision.health: unknown key 'bogus'"),
    ({"enabled": "yes"}, "supervision.health.enabled must be true or false"),
    ({"window": 120}, "supervision.health.window must be a multiple of check_every (50)"),
    ({"check_every": 0}, "supervision.health.check_every must be an integer >= 1"),
    ({"t_detect": -0.1}, "supervision.health.t_detect must be a positive number"),
    ({"nis_alpha": 1.0}, "supervision.health.nis_alpha must lie in (0, 1)"),
    ({"fallback": {"stf": "nope"}}, "supervision.health.fallback: 'nope' is not an algorithm"),
    ({"fallback": {"stf": "stf"}}, "supervision.health.fallback: 'stf' falls back to itself"),
    ({"fallback": {"stf": "pmsm-ekf"}}, "'stf' -> 'pmsm-ekf' crosses machine types"),
])
def test_bad_health_config_is_one_line_error(table, message):
    with pytest.raises(ConfigError) as exc:
        _config(**table)
    text = str(exc.value)
    assert message in text and "\n" not in text and text.startswith("health.toml: ")


def test_shipped_config_documents_every_health_key():
    from dataclasses import fields

    from fluxtrack.runtime.health import HealthConfig

    shipped = tomllib.loads(DEFAULT_CONFIG.read_text())["supervision"]["health"]
    keys = {f.name for f in fields(HealthConfig)} | {"enabled"}
    assert set(shipped) == keys
    cfg = _config(**shipped)
    assert cfg.supervision.health == HealthConfig(**{k: v for k, v in shipped.items() if k != "enabled"})
    doc = (DEFAULT_CONFIG.parent / "CONFIG.md").read_text()
    assert all(f"| `{k}` |" in doc for k in keys)


def test_the_measurements_ending_bridged_gaps_are_left_out_of_the_checks(kit, serve_virtual, im_trajectory):
    """Runs of 70 missing samples (longer than coast_cycles: DRIVE_SAMPLE_FD batches dropped, their
    32-bit SEQ gives each gap's length): the loop coasts over each and holds the next
    recover_samples estimates DEGRADED; health leaves exactly those out of its windows (the
    measurement ending the gap and the hold), judges the rest, and raises no alarm on the
    healthy drive."""
    s = serve_virtual(_config())
    d = s.drive(0)
    sup_cfg = s.svc.cfg.supervision
    frames = _frames(im_trajectory, N, fd=True)  # (DRIVE_ENCODER, DRIVE_SAMPLE_FD) per batch of 7
    gap, period = 70, 420  # samples (whole batches)
    assert sup_cfg.coast_cycles < gap < sup_cfg.fault_cycles and sup_cfg.recover_samples < period - gap
    kept, runs, dropping = [], 0, False
    for j in range(0, len(frames), 2):
        k = (j // 2) * 7  # the batch's first sample
        drop = k >= 8 * period and k % period < gap  # whole gaps, after the filter converged
        if dropping and not drop:
            runs += 1  # a gap that a received sample ends
        dropping = drop
        if not drop:
            kept += frames[j:j + 2]
    s.send(kept)
    s.drain()
    mon, sup = d.health, d.sup
    assert runs >= 10 and sup.coasted == sup.samples_lost >= runs * gap
    # a gap met while the filter was not locked resets it (INIT: nothing to judge, no hold)
    held = runs - sup.gap_resets
    assert held >= runs - 2 and mon.skipped_after_gap == held * sup_cfg.recover_samples + sup.gap_resets
    assert mon.alarms == mon.resets == mon.fallbacks == 0 and mon.state.name == "OK", mon.status()
    assert mon.checks >= (sup.samples - mon.skipped_after_gap) // mon.every - 1  # the rest was judged
    assert d.status(0.0).extra["health"]["skipped_after_gap"] == mon.skipped_after_gap
