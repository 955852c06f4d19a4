"""The service loop over a real python-can virtual bus: every kind of bad frame is counted and
never published as valid; two drives in one service; estimates follow the sim ECU's truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fluxtrack.runtime.config import load_config


EST_STATE_0 = 0x140


def _est_states(received, frame_id):
    from fluxtrack.dbc.codec import Codec

    rx = Codec.load(frame_id & 0xF).receiver()
    out = []
    for m in received:
        if m.arbitration_id == frame_id:
            r = rx.decode(m.arbitration_id, m.data, False)
            assert r.ok, r.detail
            out.append(r.values)
    return out


def _serving(kit, serve_virtual, tr, n: int, stop: int):
    """A service that has taken the first n of the trajectory's first `stop` sample frames:
    (service, drive 0, frames)."""
    s = serve_virtual()
    frames = kit.sample_frames(tr, stop=stop)
    s.send(frames[:n])
    d = s.drive(0)
    assert kit.wait_for(lambda: d.sup.samples == n)
    return s, d, frames


def test_bad_frames_are_counted_and_never_published(kit, serve_virtual, im_trajectory):
    s, d, frames = _serving(kit, serve_virtual, im_trajectory, 300, 400)
    published_before = d.sup.published
    assert published_before > 100  # past INIT: estimates go out

    fid, good = frames[300]
    bad = [
        (fid, bytes([good[0] ^ 0x01]) + good[1:]),     # corrupted CRC
        (fid, good[:7]),                               # wrong length
        (0x7F3, good),                                 # unknown id
        (0x105, good),                                 # DRIVE_SAMPLE of drive 5 (not served)
    ]
    s.send(bad)
    s.send([frames[300]])
    s.send([frames[300]])                              # repeated
    s.send([frames[302]])    # skipped 301: one lost
    s.send([frames[301]])                              # out of order (old counter)
    assert kit.wait_for(lambda: d.sup.samples == 302 and sum(d.sup.rejected.values()) == 4
                    and s.svc.service_counters["foreign_drive"] == 1)
    s.drain()
    r = d.sup.rejected
    assert r == {"BAD_CRC": 1, "BAD_LENGTH": 1, "REPEATED": 1, "WRONG_SEQUENCE": 1}, r
    assert s.svc.service_counters["unknown_id"] == 1
    assert d.sup.samples_lost == 1 and d.sup.coasted == 1
    # exactly one EST_STATE per accepted sample, none for the bad ones
    assert d.sup.published + d.sup.suppressed == d.sup.samples
    assert len(_est_states(s.received, EST_STATE_0)) == d.sup.published
    st = d.status(0.0)
    assert st.counters["e2e_errors"] == 4 and st.counters["foreign_drive"] == 1


def test_estimates_follow_the_drive(kit, serve_virtual, im_trajectory):
    import tomllib

    from fluxtrack.runtime.config import DEFAULT_CONFIG, config_from_dict

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["supervision"]["fault_cycles"] = 10**6  # a stall of the loaded test machine is not a fault here
    s = serve_virtual(config_from_dict(data, source="t.toml", base_dir=DEFAULT_CONFIG.parent))
    n = 6000
    s.send(kit.sample_frames(im_trajectory, stop=n))
    s.drain()
    w = np.array([v[0] for v in _est_states(s.received, EST_STATE_0)])
    assert len(w) > n - 200  # all but the INIT phase
    true_w = im_trajectory.w_M[n - 500:n]
    assert np.mean(true_w) > 40
    assert np.max(np.abs(w[-500:] - true_w)) < 0.05 * np.mean(true_w)


def test_two_drives_in_one_service(kit, serve_virtual, im_trajectory, pmsm_trajectory):
    from fluxtrack.runtime.config import config_from_dict
    import tomllib
    from fluxtrack.runtime.config import DEFAULT_CONFIG

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["drive"].append({"id": 3, "machine": str(kit.ROOT / "sim_ecu/machines/pmsm-paper.toml")})
    data["supervision"]["fault_cycles"] = 10**6  # a stall of the loaded test machine is not a fault here
    cfg = config_from_dict(data, source="two.toml", base_dir=DEFAULT_CONFIG.parent)
    s = serve_virtual(cfg)
    n = 5000
    fa = kit.sample_frames(im_trajectory, 0, stop=n)
    fb = kit.sample_frames(pmsm_trajectory, 3, stop=n)
    for k in range(n):
        s.send([fa[k]])
        s.send([fb[k]])
    s.drain()
    assert s.drive(3).algorithm.startswith("pmsm")
    for fid, tr in ((EST_STATE_0, im_trajectory), (0x143, pmsm_trajectory)):
        w = np.array([v[0] for v in _est_states(s.received, fid)])
        true_w = tr.w_M[n - 300:n]
        assert abs(np.mean(true_w)) > 10
        assert np.max(np.abs(w[-300:] - true_w)) < 0.1 * abs(np.mean(true_w)), hex(fid)
    assert s.drive(0).sup.samples == n and s.drive(3).sup.samples == n
    assert s.svc.service_counters["foreign_drive"] == 0


def test_counter_discontinuity_flags_degraded_then_recovers(kit, serve_virtual, im_trajectory):
    s, d, frames = _serving(kit, serve_virtual, im_trajectory, 400, 700)
    sup_before = d.sup.suppressed
    # 40 samples lost: beyond what the 4-bit counter can tell; the receiver resynchronises
    s.send(frames[440:700])
    assert kit.wait_for(lambda: d.sup.samples >= 400 + 257)
    assert d.sup.discontinuities == 1
    hold = load_config().supervision.recover_samples
    assert d.sup.suppressed - sup_before == hold  # degraded estimates never go out as valid
    assert d.last.state.name in ("VALID", "CONVERGING")  # recovered


def test_commands_reset_and_switch_algorithm(kit, serve_virtual, im_trajectory):
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.core.signals import ALGORITHM_IDS

    s = serve_virtual()
    s.send(kit.sample_frames(im_trajectory, stop=200))
    d = s.drive(0)
    cmd = Codec.load(0).encoder("EST_COMMAND")
    s.send([(cmd.frame_id, cmd.encode(ALGORITHM_IDS["ekf"], 0, 0))])
    assert kit.wait_for(lambda: d.algorithm == "ekf")
    s.send([(cmd.frame_id, cmd.encode(ALGORITHM_IDS["pmsm-ekf"], 0, 0))])  # wrong machine type
    assert kit.wait_for(lambda: d.sup.commands_rejected == 1)
    assert d.algorithm == "ekf"
    bad = cmd.encode(ALGORITHM_IDS["stf"], 1, 0)
    s.send([(cmd.frame_id, bytes([bad[0] ^ 0xFF]) + bad[1:])])  # E2E-failed command: ignored
    assert kit.wait_for(lambda: d.sup.rejected.get("BAD_CRC") == 1)
    assert d.algorithm == "ekf"


def test_commands_can_be_switched_off(kit, serve_virtual):
    import tomllib
    from fluxtrack.runtime.config import DEFAULT_CONFIG, config_from_dict
    from fluxtrack.dbc.codec import Codec

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["publish"]["commands"] = False
    s = serve_virtual(config_from_dict(data, "c.toml", DEFAULT_CONFIG.parent))
    cmd = Codec.load(0).encoder("EST_COMMAND")
    s.send([(cmd.frame_id, cmd.encode(1, 1, 0))])
    assert kit.wait_for(lambda: s.svc.service_counters["ignored"] == 1)
    assert s.drive(0).algorithm == "stf-pso" and s.drive(0).sup.commands == 0  # the shipped config's


@pytest.mark.parametrize("line, bad_line, message", [
    ("coast_cycles    = 10", "coast = 3", "unknown key 'coast'"),
    ("t_detect       = 0.02", "t_detekt = 0.02", "supervision.health: unknown key 't_detekt'"),
], ids=["supervision", "health"])
def test_cli_reports_config_errors_with_exit_2(kit, tmp_path, capsys, line, bad_line, message):
    from fluxtrack.cli import main
    from fluxtrack.runtime.config import DEFAULT_CONFIG

    bad = tmp_path / "bad.toml"
    text = DEFAULT_CONFIG.read_text()
    assert line in text  # the shipped line this case breaks
    bad.write_text(text.replace(line, bad_line))
    machine = str(kit.ROOT / "sim_ecu/machines/im-paper.toml")
    assert main(["serve", "--config", str(bad), "--params", machine, "-i", "virtual"]) == 2
    err = capsys.readouterr().err
    assert "fluxtrack serve: error:" in err and message in err


def _fd_frames(tr, n, drive_id=0, skip=()):
    """DRIVE_SAMPLE_FD batches of 7 (row k = sample k); batches starting at a seq in `skip` left out."""
    from fluxtrack.dbc.codec import Codec

    enc = Codec.load(drive_id).encoder("DRIVE_SAMPLE_FD")
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    i_b = 0.5 * (-i_al + math.sqrt(3) * i_be)
    out = []
    for k in range(0, n, 7):
        rows = [(i_al[j], i_b[j], u[j, 0], u[j, 1]) for j in range(k, min(k + 7, n))]
        data = enc.encode_batch(k, rows)
        if k not in skip:
            out.append((enc.frame_id, data))
    return out


def _announce_lockstep(kit, s, drive_id=0):
    """DRIVE_STATUS MODE = lockstep, as the sim ECU sends it: the feeder below waits for each
    frame to be handled, so a pause of this (possibly loaded) process is no wall-clock gap."""
    from fluxtrack.sim_ecu.ecu import MODE_IDS

    d = s.drive(drive_id)
    enc = d.codec.encoder("DRIVE_STATUS")
    s.ecu.send(kit.msg(enc.frame_id, enc.encode(560.0, d.T_s, 0, MODE_IDS["lockstep"], 0)))
    assert kit.wait_for(lambda: d.sup.lockstep, 5.0, step=0.0002)


def _send_fd(kit, s, frames):
    for fid, data in frames:
        n = s.handled()
        s.ecu.send(kit.msg(fid, data, is_fd=True))
        assert kit.wait_for(lambda: s.handled() > n, 30.0, step=0.0002)  # bounded; a loaded machine is slow


@pytest.mark.parametrize("machine", ["im", "pmsm"])
def test_fd_batches_through_run_batch_equal_one_step_per_row(kit, serve_virtual, im_trajectory,
                                                              pmsm_trajectory, machine):
    """The FD path runs a batch through Estimator.run_batch: every estimate (and what supervision
    counts) is the same as stepping row by row, across a gap that is coasted."""
    params = None if machine == "im" else str(kit.ROOT / "sim_ecu/machines/pmsm-paper.toml")
    tr = im_trajectory if machine == "im" else pmsm_trajectory
    frames = _fd_frames(tr, 2100, skip=(700,))  # one batch (7 samples) lost: coasted
    runs = []
    for batched in (True, False):
        s = serve_virtual(load_config(params=params), algorithm="stf" if machine == "im" else "pmsm-ekf")
        rec = kit.EstimateCollector()
        s.svc.publishers.append(rec)
        s.drive(0).use_run_batch = batched
        _announce_lockstep(kit, s)  # the compared runs must not differ by a wall-clock timeout
        _send_fd(kit, s, frames)
        assert kit.wait_for(lambda: len(rec.estimates) >= 2093)
        c = s.drive(0).sup.counters()
        c.pop("late")  # wall-clock dependent
        runs.append((rec.estimates, c))
    (a, ca), (b, cb) = runs
    assert len(a) == len(b) == 2100 - 7
    assert a == b  # dataclass equality: every field, every row
    assert ca == cb and ca["coasted"] == 7 and ca["samples"] == 2093


# an estimator registered only here: the STF, with a non-finite estimate for chosen samples
_NAN_SEQS: set[int] = set()


def _nan_estimator():
    from fluxtrack.estimators.base import register
    from fluxtrack.estimators.im.filters import ImStf

    class NanAt(ImStf):
        name = "test-nan-at"

        def step(self, sample):
            e = super().step(sample)
            return replace(e, w_M=math.nan) if sample.seq in _NAN_SEQS else e

        def run_batch(self, batch):
            b = super().run_batch(batch)
            seq = np.rint(b.t / self.T_s).astype(int)
            b.w_M[np.isin(seq, list(_NAN_SEQS))] = math.nan
            return b

    from fluxtrack.estimators import base

    return base._REGISTRY.get("test-nan-at") or register(NanAt)


@pytest.mark.parametrize("fd", [False, True])
def test_a_non_finite_estimate_is_never_published(kit, serve_virtual, im_trajectory, monkeypatch, fd):
    from fluxtrack.core.signals import ALGORITHM_IDS

    _nan_estimator()
    monkeypatch.setitem(ALGORITHM_IDS, "test-nan-at", 99)
    bad = 1003  # inside a batch (1001..1007) on the FD path
    _NAN_SEQS.clear()
    _NAN_SEQS.add(bad)
    import tomllib
    from fluxtrack.runtime.config import DEFAULT_CONFIG, config_from_dict

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["supervision"]["fault_cycles"] = 10**6  # a stall of the test machine is not a fault here
    s = serve_virtual(config_from_dict(data, "nan.toml", DEFAULT_CONFIG.parent), algorithm="test-nan-at")
    rec = kit.EstimateCollector()
    s.svc.publishers.append(rec)
    n = 1400
    if fd:
        _send_fd(kit, s, _fd_frames(im_trajectory, n))
    else:
        s.send(kit.sample_frames(im_trajectory, stop=n))
    assert kit.wait_for(lambda: len(rec.estimates) >= n - 1)
    s.drain()
    d = s.drive(0)
    assert d.sup.samples == n and d.sup.nonfinite == 1 and d.sup.resets == 1
    seqs = [e.seq for e in rec.estimates]
    assert bad not in seqs and len(seqs) == n - 1  # every other sample has its estimate
    assert all(math.isfinite(e.w_M) and math.isfinite(e.theta_e) for e in rec.estimates)
    # on CAN: nothing for the bad sample; the estimator restarts (INIT suppressed) after it
    after = [e for e in rec.estimates if e.seq > bad]
    assert after[0].state.name == "INIT" and after[0].seq == bad + 1
    published = [e for e in rec.estimates if e.state.name in ("VALID", "CONVERGING")]
    if fd:
        from fluxtrack.dbc.codec import Codec

        rx = Codec.load(0).receiver()
        rows = [row for m in s.received if m.arbitration_id == 0x150
                for row in rx.decode(m.arbitration_id, m.data, True).rows]
        assert len(rows) == len(published) == d.sup.published
    else:
        assert len(_est_states(s.received, EST_STATE_0)) == len(published) == d.sup.published
    assert rec.estimates[-1].state.name in ("CONVERGING", "VALID")  # recovered after the reset


def test_zenoh_params_commands_are_validated_and_applied_on_the_loop(kit, serve_virtual, im_trajectory):
    """What zenoh's thread does with {"cmd": "params"}: validate (JSON schema, then against the
    drive's machine), queue; the loop applies it between samples and the estimates use it."""
    from fluxtrack.core.errors import ConfigError
    from fluxtrack.runtime.publish.zenoh_payloads import validate_command

    s = serve_virtual()
    d = s.drive(0)
    frames = kit.sample_frames(im_trajectory, stop=260)
    s.send(frames[:200])
    R_s0, L_s0 = d.est.params.R_s, d.est.params.L_s
    # rejected before queueing: a PMSM-only name, a machine the rules reject, an unserved drive
    with pytest.raises(ValueError, match="psi_f"):
        s.svc._zenoh_command(0, validate_command(b'{"cmd": "params", "values": {"psi_f": 0.2}}'))
    with pytest.raises(ConfigError, match="L_m"):
        s.svc._zenoh_command(0, validate_command(b'{"cmd": "params", "values": {"L_s": 0.01}}'))
    with pytest.raises(ValueError, match="drive 7"):
        s.svc._zenoh_command(7, validate_command(b'{"cmd": "params", "values": {"R_s": 1.0}}'))
    assert s.svc.commands.empty()
    new_R_s = round(R_s0 * 1.3, 6)
    reply = s.svc._zenoh_command(0, validate_command(
        f'{{"cmd": "params", "values": {{"R_s": {new_R_s}}}}}'.encode()))
    assert reply == {"queued": "params", "values": {"R_s": new_R_s}}
    assert kit.wait_for(lambda: d.est.params.R_s == new_R_s)  # applied by the loop at its next tick
    assert d.est.params.L_s == L_s0 and d.params_overrides == {"R_s": new_R_s}
    assert s.svc._config_for(0)["params_overrides"] == {"R_s": new_R_s}
    rec = kit.EstimateCollector()
    s.svc.publishers.append(rec)
    s.send(frames[200:])
    assert kit.wait_for(lambda: len(rec.estimates) >= 60)
    assert all(e.R_s == new_R_s for e in rec.estimates)
    # an algorithm switched to afterwards keeps the override
    s.svc.commands.put((0, {"cmd": "algorithm", "name": "ekf"}))
    assert kit.wait_for(lambda: d.algorithm == "ekf")
    assert d.est.params.R_s == new_R_s
    assert d.sup.commands_rejected == 0


def test_lockstep_with_the_ecu_survives_a_reset_and_a_pause_every_sample_answered(serve_virtual):
    """The demo's livelock: a lockstep ECU waits for the answer to sample k; the service used to
    send nothing while its estimator was in INIT (after a reset) and to fault on wall-time silence,
    so the ECU waited again. Now every sample is answered by EST_LOAD (whatever the state), and in
    lockstep (DRIVE_STATUS.MODE) a pause of the ECU is no gap. A mid-run EST_COMMAND reset and a
    0.3 s pause (3x the 0.1 s fault bound) must leave the run complete, quick and unreset by
    supervision; EST_LOAD says converging/valid exactly for the samples with an EST_STATE."""
    import time

    import can

    from fluxtrack.dbc.codec import Codec
    from fluxtrack.sim_ecu.ecu import EcuConfig, SimEcu
    from fluxtrack.sim_ecu.scenario import load_scenario

    s = serve_virtual(algorithm="stf", wall_clock=True)  # the 0.1 s bound that lockstep must lift
    d = s.drive(0)
    sc = load_scenario("im-load-step").shortened(0.08)
    n = sc.n_samples
    codec = Codec.load(0)
    ch = s.svc.cfg.bus["channel"]
    ecu_bus, tool = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    cmd = codec.encoder("EST_COMMAND")
    resets_seen = []

    def progress(k, n_, sm):
        if k == 300:
            time.sleep(0.3)  # the ECU pauses: in lockstep no gap
            resets_seen.append(d.sup.resets)
        if k == 500:
            tool.send(can.Message(arbitration_id=cmd.frame_id, is_extended_id=False,
                                  data=cmd.encode_dict({"RESET": 1})))
    try:
        ecu = SimEcu(sc, ecu_bus, EcuConfig(clock="lockstep", feedback="sensorless", record=True,
                                               lockstep_timeout_s=30.0, ready_timeout_s=30.0, progress_every=100),
                     progress=progress)
        summ = ecu.run()
    finally:
        ecu_bus.shutdown()
        tool.shutdown()
    s.drain()
    assert summ.samples == n and summ.lockstep_timeouts == 0 and not summ.no_service
    assert summ.load_received == n  # every sample answered: no 30 s lockstep timeout was waited out
    assert d.sup.lockstep and d.sup.resets == 0 and resets_seen == [0] and d.sup.commands == 1
    # the reset put the estimator back into INIT: samples after 500 without EST_STATE, then again with
    no_est = np.isnan(ecu.record.est[:, 0])
    assert no_est[:50].all() and not no_est[200:500].any()
    assert no_est[501:560].all() and not no_est[-50:].any()
    # EST_LOAD's STATE is converging/valid exactly when that sample's EST_STATE was sent
    rx = codec.receiver()
    id_state, id_load = codec.frame_id("EST_STATE"), codec.frame_id("EST_LOAD")
    state_i = codec.signal_names("EST_LOAD").index("STATE")
    had_state, pairs = False, []
    for m in s.received:
        if m.arbitration_id == id_state:
            had_state = True
        elif m.arbitration_id == id_load:
            r = rx.decode(m.arbitration_id, m.data, False)
            assert r.ok
            pairs.append((had_state, r.values[state_i]))
            had_state = False
    assert len(pairs) == n
    assert all((st in (1, 2)) == sent for sent, st in pairs)
    assert any(not sent for sent, _ in pairs[501:]) and sum(sent for sent, _ in pairs) == n - int(no_est.sum())


def test_with_state_equals_dataclasses_replace():
    """The hot path's fast `replace(e, state=...)` keeps every other field (fails if Estimate
    gains a field the positional rebuild would misplace)."""
    from fluxtrack.runtime.pipeline import _with_state
    from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference

    e = Estimate(0.5, 7, 1.5, 3.0, -0.25, (0.75, -0.125), 2.5, 1.25, 0.0625, 0.03125, 0.96875, 4.5,
                 EstimatorState.VALID, SpeedReference.ENCODER)
    for s in EstimatorState:
        got = _with_state(e, s)
        assert got == replace(e, state=s) and got.state is s and got.speed_ref is SpeedReference.ENCODER


@pytest.mark.parametrize("load", [True, False])
def test_est_load_per_sample_unless_switched_off(kit, serve_virtual, im_trajectory, load):
    """[publish] load: one EST_LOAD per processed sample by default (the lockstep ECU's
    acknowledgement); with load = false none, and EST_STATE exactly as before."""
    import tomllib

    from fluxtrack.dbc.codec import Codec
    from fluxtrack.runtime.config import DEFAULT_CONFIG, ConfigError, config_from_dict

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["supervision"]["fault_cycles"] = 10**6  # a stall of the loaded test machine is not a fault here
    data["publish"]["load"] = load
    s = serve_virtual(config_from_dict(data, source="t.toml", base_dir=DEFAULT_CONFIG.parent))
    n = 400
    s.send(kit.sample_frames(im_trajectory, stop=n))
    s.drain()
    id_load = Codec.load(0).frame_id("EST_LOAD")
    loads = sum(m.arbitration_id == id_load for m in s.received)
    states = len(_est_states(s.received, EST_STATE_0))
    d = s.drive(0)
    assert loads == (n if load else 0)
    assert states == d.sup.published > 0 and d.sup.samples == n
    data["publish"]["load"] = "no"
    with pytest.raises(ConfigError, match="publish.load must be true or false"):
        config_from_dict(data, source="t.toml", base_dir=DEFAULT_CONFIG.parent)


def test_params_of_another_machine_type_replaces_the_config_algorithm(kit, serve_virtual, pmsm_trajectory):
    """`serve --params pmsm.toml` with the shipped config (algorithm = "stf"): the drive runs the
    PMSM default instead, one warning says so, and its estimates follow the PMSM drive."""
    from dataclasses import replace

    from fluxtrack.runtime.config import load_config

    cfg = load_config(params=str(kit.ROOT / "sim_ecu/machines/pmsm-paper.toml"))
    assert cfg.drives[0].algorithm == "pmsm-ekf"
    assert len(cfg.warnings) == 1 and "'stf-pso' does not fit the pmsm machine" in cfg.warnings[0]
    cfg = replace(cfg, supervision=replace(cfg.supervision, fault_cycles=10**6))  # a stalled test host is no fault
    s = serve_virtual(cfg)
    n = 4000
    s.send(kit.sample_frames(pmsm_trajectory, stop=n))
    s.drain()
    assert s.drive(0).algorithm == "pmsm-ekf" and s.drive(0).sup.samples == n
    w = np.array([v[0] for v in _est_states(s.received, EST_STATE_0)])
    true_w = pmsm_trajectory.w_M[n - 300:n]
    assert abs(np.mean(true_w)) > 10
    assert np.max(np.abs(w[-300:] - true_w)) < 0.1 * abs(np.mean(true_w))


@pytest.mark.parametrize("extra, rc, algorithm, warned", [
    ([], 0, "pmsm-ekf", True),                               # the file's stf replaced, with a warning
    (["--algorithm", "pmsm-ekf-mech"], 0, "pmsm-ekf-mech", False),  # the command line chose: no warning
    (["--algorithm", "stf"], 2, None, False),                # the command line chose wrong: an error
], ids=["default", "explicit", "explicit-wrong"])
def test_serve_cli_with_pmsm_params_and_the_shipped_config(kit, tmp_path, capsys, extra, rc, algorithm, warned):
    import json

    from fluxtrack.cli import main

    summary = tmp_path / "summary.json"
    argv = ["serve", "--params", str(kit.ROOT / "sim_ecu/machines/pmsm-paper.toml"), "-i", "virtual",
            "-c", f"t-{tmp_path.name}", "--no-zenoh", "--duration", "0.05", "--summary", str(summary), *extra]
    assert main(argv) == rc
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [ln for ln in err if "config_warning" in ln]
    assert len(warnings) == (1 if warned else 0), err
    if warned:
        assert "'stf-pso' does not fit the pmsm machine of --params: using 'pmsm-ekf'" in warnings[0]
    if rc == 0:
        assert json.loads(summary.read_text())["drives"]["0"]["algorithm"] == algorithm
    else:
        assert len(err) == 1 and err[0].startswith("fluxtrack serve: error:")
        assert "--algorithm (drive 0) 'stf' is not for pmsm machines" in err[0]
        assert not summary.exists()


def test_a_shed_sample_is_answered_by_one_degraded_est_load(kit, im_trajectory):
    """Realtime on a kernel-clock bus (udp_multicast, SocketCAN): samples older than max_age are
    shed; the run's one EST_LOAD says DEGRADED, no torques, and names the first shed sample
    (SAMPLE_COUNTER). It used to raise (the encoder's SAMPLE_COUNTER missing) and end serve --
    seen in `fluxtrack demo --fleet 1` on a loaded host. The pipe is called directly (the loop
    not running) with receive times 1 s old, as a backlog behind a stalled loop would give."""
    import time

    import can

    from fluxtrack.core.signals import EstimatorState
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.runtime.config import apply_overrides
    from fluxtrack.runtime.loop import Service

    cfg = apply_overrides(load_config(), bus={"interface": "virtual", "channel": "shed-load"})
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False))
    ecu = can.Bus(interface="virtual", channel="shed-load")
    svc = Service(cfg, bus=can.Bus(interface="virtual", channel="shed-load"), publishers=[])
    svc.open()
    try:
        pipe = next(d for d in svc.drives if d.id == 0)
        pipe.sup.realtime = pipe.sup.kernel_clock = True  # what DRIVE_STATUS (realtime) on a fast bus sets
        frames = kit.sample_frames(im_trajectory, stop=3)
        now = time.time()
        for fid, data in frames:
            pipe.on_sample(fid, bytes(data), False, now - 1.0)
        codec = Codec.load(0)
        id_load = codec.frame_id("EST_LOAD")
        loads = []
        while (m := ecu.recv(0.05)) is not None:
            if m.arbitration_id == id_load:
                loads.append(codec.db.decode_message(id_load, m.data, decode_choices=False))
        assert len(loads) == 1 and pipe.sup.samples_shed == 3 and pipe.sup.samples == 0
        assert loads[0]["STATE"] == int(EstimatorState.DEGRADED)
        assert loads[0]["TAU_L"] == 0 and loads[0]["TAU_M"] == 0
        assert loads[0]["SAMPLE_COUNTER"] == frames[0][1][1] & 0x0F  # DRIVE_SAMPLE's COUNTER: byte 1 low nibble
    finally:
        svc.close()
        ecu.shutdown()


def _est_params_pages(s, frame_id: int = 0x190) -> dict[int, dict[str, float]]:
    """The newest EST_PARAMS frame of each PAGE the service sent (drained so far), decoded by
    cantools on the real DBC."""
    import cantools

    from fluxtrack.dbc import DBC_DIR

    msg = cantools.database.load_file(DBC_DIR / "fluxtrack.dbc").get_message_by_frame_id(frame_id)
    pages: dict[int, dict[str, float]] = {}
    for m in s.received:
        if m.arbitration_id == frame_id:
            v = msg.decode(bytes(m.data), decode_choices=False)
            pages[int(v["PAGE"])] = v
    return pages


def test_est_params_page_3_carries_the_models_voltage_error(kit, serve_virtual, im_trajectory):
    """EST_PARAMS page 3 (V_DT) and the zenoh params record's V_dt are the inverter voltage
    error the running filter subtracts: 0 until a stf-pso round hands one over, then that value."""
    from fluxtrack.estimators.im.model import P_VDT
    from fluxtrack.runtime.publish import zenoh_payloads as P

    s, d, frames = _serving(kit, serve_virtual, im_trajectory, 300, 400)

    def page3(pred):
        def seen():
            s.drain(0.01)
            p = _est_params_pages(s).get(3)
            return p is not None and pred(p["V_DT"])
        return kit.wait_for(seen, 60.0)

    assert page3(lambda v: v == 0.0)  # nothing fitted yet (the window is not full)
    assert d.est.v_dt == 0.0 and P.params_record(0, d.last)["V_dt"] == 0.0
    d.est.p[P_VDT] = 2.875  # as a round hands its V_dt over (ImStfPso._adopt), between samples
    seq = d.last.seq
    s.send(frames[300:301])
    # the service's thread steps that sample: wait for its estimate (CI once read the one before)
    assert kit.wait_for(lambda: d.last.seq != seq, 60.0)
    assert d.last.V_dt == 2.875 and P.params_record(0, d.last)["V_dt"] == 2.875
    assert page3(lambda v: abs(v - 2.875) <= 1e-5)  # the DBC's 10 uV resolution
    pages = _est_params_pages(s)
    assert sorted(pages) == [0, 1, 2, 3] and pages[0]["R_S"] == pytest.approx(d.last.R_s, abs=1e-6)
