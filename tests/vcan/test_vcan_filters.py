"""The service's SocketCAN kernel filters keep foreign frames out of user space.

`two_drive_run` (conftest.py): while both closed loops run, a third process sends, in 12
rounds (276 frames), 11-bit ids outside the DBC, 29-bit ids (some with the low bits of our
input ids), drive 2's input messages and drive 2's outputs. Also on the bus: both ECUs' SIM_TRUTH, each
service's EST_STATE / EST_PARAMS / EST_STATUS. A service only ever handles what its filters
(input messages of all 16 drive ids, mask 0x7F0) let through; its software counters then show
what reached user space: `unknown_id` and `ignored` must stay 0 (on python-can's virtual or
udp_multicast buses, which do not filter, `ignored` counts thousands).

`test_service_filters_on_a_socket` installs the very filters `Service.open()` installs on a
socket of this process and sends each kind of frame once, including remote frames."""
from __future__ import annotations

import time
from dataclasses import replace

import pytest

can = pytest.importorskip("can")

pytestmark = pytest.mark.vcan


def test_foreign_frames_never_reach_the_service(two_drive_run):
    spec, sent = two_drive_run.flood_spec, two_drive_run.flood_sent
    for kind in ("foreign_std", "extended", "drive2_output"):  # all of it went out
        assert sent[kind] == spec["rounds"] * sum(f[0] == kind for f in spec["frames"]) > 0
    assert sent["drive2_input"] == spec["rounds"] * sum(f[0] == "drive2_input" for f in spec["frames"]) + 1
    runs = two_drive_run.drives
    for d, r in runs.items():
        # the flood ran while the loops did (and the services were stopped only after their
        # recordings held its last frame: they had handled all of it)
        assert two_drive_run.flood_start < r.record.t_send[-1]
        assert r.ecu["lockstep_timeouts"] == 0
        sc = r.service["service"]
        assert sc["unknown_id"] == 0, sc       # no foreign or extended id reached user space
        assert sc["ignored"] == 0, sc          # nor any SIM_TRUTH, EST_* or drive 2 output
        assert sc["foreign_drive"] >= sent["drive2_input"]  # what the filters pass did arrive
        assert r.counters["rejected"] == 0 and r.counters["e2e_errors"] == 0


def test_service_filters_on_a_socket(vcan_channel, time_scale):
    """The filters of `Service.open()` (shipped config, drive 0) on a real socket: per frame
    kind, what the kernel delivers."""
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.config import apply_overrides, load_config

    cfg = apply_overrides(load_config(None), bus={"interface": "socketcan", "channel": vcan_channel})
    cfg = replace(cfg, zenoh=replace(cfg.zenoh, enabled=False))
    svc = Service(cfg)
    svc.open()  # the service's own socket, with its kernel filters
    tx = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        rx = svc.bus
        assert rx._is_filtered  # python-can: filters in the kernel, no software fallback
        c0 = Codec.load(0)
        inputs = ("DRIVE_SAMPLE", "DRIVE_ENCODER", "DRIVE_STATUS", "EST_COMMAND")
        outputs = ("SIM_TRUTH", "EST_STATE", "EST_PARAMS", "EST_STATUS", "EST_LOAD")
        want = [(Codec.load(d).frame_id(n), False) for d in (0, 5, 15) for n in inputs]
        drop = [(Codec.load(d).frame_id(n), False) for d in (0, 3) for n in outputs]
        drop += [(0x000, False), (0x1B0, False), (0x7FF, False)]
        drop += [(c0.frame_id(n), True) for n in inputs]  # same number, 29-bit
        frames = [can.Message(arbitration_id=i, is_extended_id=x, data=bytes(8)) for i, x in want + drop]
        remote = [can.Message(arbitration_id=c0.frame_id(n), is_extended_id=False, is_remote_frame=True, dlc=8)
                  for n in ("DRIVE_SAMPLE", "DRIVE_STATUS")]
        end = can.Message(arbitration_id=c0.frame_id("EST_COMMAND"), is_extended_id=False, data=b"\xff" * 8)
        for m in frames + remote + [end]:
            tx.send(m, timeout=1.0)
        got = []
        deadline = time.monotonic() + 10 * time_scale
        while time.monotonic() < deadline:
            m = rx.recv(0.5)
            if m is None:
                continue
            if m.data == end.data and m.arbitration_id == end.arbitration_id:
                break
            got.append(m)
        else:
            pytest.fail("the end marker never arrived")
        data_frames = [(m.arbitration_id, m.is_extended_id) for m in got if not m.is_remote_frame]
        assert data_frames == want  # all 16 drive ids of every input message pass, in order, nothing else
        remote_got = [hex(m.arbitration_id) for m in got if m.is_remote_frame]
        assert remote_got == [], f"remote (RTR) frames with input ids reached the service: {remote_got}"
    finally:
        tx.shutdown()
        svc.close()
