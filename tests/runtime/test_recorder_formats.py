"""`serve --record` in MCAP (frames and estimates) and MF4 (frames, python-can + asammdf): the
service on a virtual bus records, the file is read back with the mcap reader / python-can and
checked message by message against what was sent and what the service published."""

from __future__ import annotations

import tomllib
import threading
import time

import can
import pytest

from fluxtrack.runtime.publish import zenoh_payloads as payloads


def _run_service(kit, trajectory, record, channel, n):
    from fluxtrack.runtime.config import DEFAULT_CONFIG, apply_overrides, config_from_dict
    from fluxtrack.runtime.loop import Service

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["supervision"]["fault_cycles"] = 10**6
    data["zenoh"]["enabled"] = False
    cfg = config_from_dict(data, source="t.toml", base_dir=DEFAULT_CONFIG.parent)
    cfg = apply_overrides(cfg, bus={"interface": "virtual", "channel": channel}, record=str(record))
    coll = kit.EstimateCollector()
    svc = Service(cfg, bus=can.Bus(interface="virtual", channel=channel), publishers=[coll])
    ecu = can.Bus(interface="virtual", channel=channel)
    svc.open()
    stop = threading.Event()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    sent = []
    try:
        for fid, d in kit.sample_frames(trajectory, stop=n):
            m = kit.msg(fid, d)
            ecu.send(m)
            sent.append(m)
        assert kit.wait_for(lambda: svc.drives[0].sup.samples == n, 60)
    finally:
        stop.set()
        th.join(5)
        svc.close()
        ecu.shutdown()
    return svc, coll, sent


def test_serve_records_frames_and_estimates_in_mcap(kit, im_trajectory, tmp_path):
    from fluxtrack.runtime.publish.schemas import CAN_FRAME
    from fluxtrack.tools.mcap_io import read_messages

    path = tmp_path / "session.mcap"
    n = 3000
    svc, coll, sent = _run_service(kit, im_trajectory, path, "rec-mcap", n)
    msgs = list(read_messages(path))
    frames = [(lt, m) for tp, sn, lt, _, m in msgs if tp == "/can"]
    assert all(sn == CAN_FRAME["title"] for tp, sn, *_ in msgs if tp == "/can")
    # every frame, in order, with its bytes and id; log time = its reception timestamp
    assert len(frames) == n == svc.recorder.written
    for (lt, rec), m in zip(frames, sent):
        assert rec["id"] == m.arbitration_id and bytes(rec["data"]) == bytes(m.data) and rec["dlc"] == 8
        assert lt == round(rec["timestamp"] * 1e9) and not rec["is_fd"] and not rec["is_error"]
    # estimates: those zenoh would carry (100 Hz in sample time), each equal to the published one
    est = [(lt, pt, m) for tp, sn, lt, pt, m in msgs if tp == "/fluxtrack/0/estimate"]
    by_seq = {e.seq: e for e in coll.estimates}
    assert len(coll.estimates) == n
    expected = [e for e in coll.estimates if e.seq % 100 == 0]  # T_s = 1e-4 s: one per 10 ms of sample time
    assert [m["seq"] for _, _, m in est] == [e.seq for e in expected]
    for lt, pt, m in est:
        assert m == {**payloads.estimate_record(by_seq[m["seq"]]), "drive": 0}
        assert pt == round(m["t"] * 1e9)  # publish time = sample time
    # log times share the frames' clock: within the recording's span
    assert frames[0][0] <= est[-1][0] <= frames[-1][0] + 5 * 10**9
    lts = [lt for _, _, lt, _, _ in msgs]
    assert lts == sorted(lts)
    status = [m for tp, _, _, _, m in msgs if tp == "/fluxtrack/0/status"]
    params = [m for tp, _, _, _, m in msgs if tp == "/fluxtrack/0/params"]
    assert status and status[-1]["algorithm"] == "stf-pso" and params and params[-1]["R_s"] == pytest.approx(1.54)


def test_serve_records_mf4_that_replays_through_python_can(kit, im_trajectory, tmp_path):
    path = tmp_path / "session.mf4"
    n = 1500
    t0 = time.time()
    svc, coll, sent = _run_service(kit, im_trajectory, path, "rec-mf4", n)
    t1 = time.time()
    got = list(can.LogReader(str(path)))
    assert len(got) == n == svc.recorder.written
    for r, m in zip(got, sent):
        assert r.arbitration_id == m.arbitration_id and bytes(r.data) == bytes(m.data)
    ts = [r.timestamp for r in got]  # the reception times (the virtual bus stamps them)
    assert ts == sorted(ts) and t0 - 1e-3 <= ts[0] and ts[-1] <= t1 + 1e-3


def test_mf4_round_trip_through_python_can_keeps_every_frame_kind(tmp_path):
    """python-can's MF4Writer/MF4Reader (asammdf): classic, FD, extended, remote and error frames."""
    path = tmp_path / "kinds.mf4"
    msgs = [
        can.Message(timestamp=100.0, arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False, channel=0),
        can.Message(timestamp=100.001, arbitration_id=0x110, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    is_extended_id=False, channel=0),
        can.Message(timestamp=100.002, arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True, channel=0),
        can.Message(timestamp=100.003, arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False, channel=0),
        can.Message(timestamp=100.004, arbitration_id=0x0, is_error_frame=True, is_extended_id=False, channel=0),
    ]
    with can.Logger(str(path)) as w:
        for m in msgs:
            w.on_message_received(m)
    back = list(can.LogReader(str(path)))
    assert len(back) == len(msgs)
    for r, m in zip(back, msgs):
        assert (r.is_error_frame, r.is_remote_frame) == (m.is_error_frame, m.is_remote_frame)
        assert r.timestamp == pytest.approx(m.timestamp, abs=1e-6)
        if not m.is_error_frame:
            assert r.arbitration_id == m.arbitration_id and r.is_extended_id == m.is_extended_id
        if not (m.is_error_frame or m.is_remote_frame):
            assert bytes(r.data) == bytes(m.data) and r.is_fd == m.is_fd


def test_record_suffix_unknown_is_one_line():
    from fluxtrack.core.errors import ConfigError
    from fluxtrack.runtime.config import apply_overrides, load_config

    with pytest.raises(ConfigError, match=r"--record 'x.mp4': unknown format; use one of .*\.mf4, \.mcap"):
        apply_overrides(load_config(), record="x.mp4")


def test_mcap_and_mf4_recordings_replay_to_the_serve_estimates(kit, im_trajectory, tmp_path):
    """serve --record x.mcap, its /can frames rewritten as MF4 and as candump .log through python-can:
    all three replay to the same estimates, equal to those serve published (same estimator, same frames)."""
    import numpy as np

    from fluxtrack.sim_ecu.scenario import MACHINE_DIR
    from fluxtrack.tools import replay
    from fluxtrack.tools.mcap_io import can_messages

    path = tmp_path / "session.mcap"
    n = 2000
    _, coll, _ = _run_service(kit, im_trajectory, path, "rec-replay", n)
    frames = list(can_messages(path))
    assert len(frames) == n
    for suffix in (".mf4", ".log"):
        with can.Logger(str(tmp_path / f"session{suffix}")) as w:
            for m in frames:
                w.on_message_received(m)
    machine = MACHINE_DIR / "im-paper.toml"
    runs = {s: replay.replay(tmp_path / f"session{s}", machine, "stf", tmp_path / f"est{s}.csv")[0]
            for s in (".mcap", ".mf4", ".log")}
    for s, est in runs.items():
        assert len(est.t) == n, s
        assert np.array_equal(est.w_M, runs[".log"].w_M) and np.array_equal(est.psi_r_ab, runs[".log"].psi_r_ab), s
    served = np.array([e.w_M for e in coll.estimates])
    assert np.max(np.abs(runs[".mcap"].w_M - served)) < 1e-9
