"""Bus faults on real SocketCAN: error frames from a raw socket and the interface going down and
up while `fluxtrack serve` runs (needs root for `ip link`; the VM tier has it). serve must
survive, count the error frames without decoding them, report bus_down in its log, reconnect
and go on estimating."""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
CAN_ERR_FLAG = 0x20000000
_FRAME = struct.Struct("=IB3x8s")


def _samples(n: int):
    from fluxtrack.dbc.codec import Codec

    enc = Codec.load(0).encoder("DRIVE_SAMPLE")
    return [(enc.frame_id, enc.encode(1.0, -0.5, 10.0, 0.0)) for _ in range(n)]


def _send_samples(channel: str, frames, gap: float) -> int:
    import can

    sent = 0
    with can.Bus(interface="socketcan", channel=channel) as bus:
        for fid, data in frames:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            sent += 1
            time.sleep(gap)
    return sent


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", *args], check=True, capture_output=True, timeout=10)


def test_serve_survives_error_frames_and_interface_down_up(kit, vcan_channel, time_scale, tmp_path):
    if os.geteuid() != 0:
        pytest.skip("needs root for ip link set down/up")
    ready, summary, log = tmp_path / "ready", tmp_path / "summary.json", tmp_path / "serve.log"
    argv = [sys.executable, "-m", "fluxtrack.cli", "serve", "-i", "socketcan", "-c", vcan_channel, "--no-zenoh",
            "--algorithm", "stf", "--ready-file", str(ready), "--summary", str(summary)]
    with open(log, "w") as logf:
        p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=logf, start_new_session=True)
    try:
        assert kit.wait_for(lambda: ready.exists() or p.poll() is not None, 120 * time_scale, step=0.05), "serve did not start"
        assert p.poll() is None, log.read_text()[-3000:]
        import can

        # EST_LOAD: serve's reply to every processed sample; waiting for them keeps serve's receive
        # queue short (the emulated guest is slow), so the kernel drops nothing we count on
        listen = can.Bus(interface="socketcan", channel=vcan_channel,
                         can_filters=[{"can_id": 0x160, "can_mask": 0x7FF, "extended": False}])

        def replies(n: int) -> int:
            seen, deadline = 0, time.monotonic() + 30 * time_scale
            while seen < n and time.monotonic() < deadline:
                if listen.recv(0.2) is not None:
                    seen += 1
            return seen

        try:
            n1 = _send_samples(vcan_channel, _samples(100), 0.001)
            assert replies(n1) == n1
            # error frames from a raw socket (the kernel delivers them to every socket with an error mask)
            n_err = 25
            with socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
                s.bind((vcan_channel,))
                for k in range(n_err):
                    cls = (0x004, 0x100, 0x008)[k % 3]  # controller, RESTARTED (== DRIVE_SAMPLE's id 0x100), protocol
                    s.send(_FRAME.pack(CAN_ERR_FLAG | cls, 8, bytes([0, 0x01 if cls == 0x004 else 0, 0, 0, 0, 0, 0, 0])))
                    time.sleep(0.002)
            n1 += _send_samples(vcan_channel, _samples(1), 0.0)  # processed after the error frames
            assert replies(1) == 1
            # the interface goes down and up
            _ip(vcan_channel, "down")
            try:
                assert kit.wait_for(lambda: "bus_down" in log.read_text(), 30 * time_scale, step=0.05), log.read_text()[-3000:]
                time.sleep(0.3)
            finally:
                _ip(vcan_channel, "up")
            assert kit.wait_for(lambda: "bus_up" in log.read_text(), 30 * time_scale, step=0.05), log.read_text()[-3000:]
            assert p.poll() is None, "serve died while the interface was down"
            listen.shutdown()
            listen = can.Bus(interface="socketcan", channel=vcan_channel,
                             can_filters=[{"can_id": 0x160, "can_mask": 0x7FF, "extended": False}])
            n2 = _send_samples(vcan_channel, _samples(100), 0.001)
            # after the outage the counter resynchronises: up to 2 frames rejected (no reply)
            assert replies(n2 - 2) == n2 - 2
            time.sleep(0.2 * time_scale)
        finally:
            listen.shutdown()
        p.send_signal(signal.SIGTERM)
        assert p.wait(60 * time_scale) == 0, log.read_text()[-3000:]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
        _ip(vcan_channel, "up")
    s = json.loads(summary.read_text())
    print(json.dumps(s))
    sc, c = s["service"], s["drives"]["0"]["counters"]
    assert sc["error_frames"] == n_err and sc["rx_overflows"] == n_err // 3 + (1 if n_err % 3 else 0)
    assert sc["reconnects"] >= 1 and sc["bus_down"] == 0 and sc["bus_down_ms"] >= 300
    assert c["unknown_id"] == 0 and sc["unknown_id"] == 0  # no error frame went to a handler
    # every sample before the outage and (after resync) nearly every one after it was taken
    assert c["frames_in"] == n1 + n2 and c["decoded"] >= n1 + n2 - 3
