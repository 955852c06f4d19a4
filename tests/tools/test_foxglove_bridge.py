"""`fluxtrack foxglove` as a real process between a real service (virtual CAN bus, real codec,
real zenoh on 127.0.0.1) and a real WebSocket client speaking foxglove.websocket.v1: what the
client decodes equals the zenoh estimates exactly and the EST_STATE frames within one LSB."""

from __future__ import annotations

import json
import math
import os
import queue
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import can
import cantools
import pytest

from fluxtrack.runtime.publish.schemas import ESTIMATE, PARAMS, STATUS
from fluxtrack.runtime.supervision import may_publish_on_can
from fluxtrack.tools.foxglove_client import FoxgloveClient

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_bridge(zport: int, *extra: str) -> tuple[subprocess.Popen, int]:
    """The bridge process; returns it and its WebSocket port (from its first line)."""
    proc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "foxglove", "--connect", f"tcp/127.0.0.1:{zport}",
                             "--port", "0", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        first = lines.get(timeout=30)
    except queue.Empty:
        proc.kill()
        raise AssertionError(f"the bridge printed nothing: {proc.stderr.read()}")
    assert first.startswith("foxglove: ws://127.0.0.1:"), first
    proc.lines = lines  # type: ignore[attr-defined]
    return proc, int(first.split(":")[3].split()[0])


def wait_subscribed(proc: subprocess.Popen, topics: list[str], timeout: float = 20) -> None:
    """Until the bridge's stdout says each topic's subscription is in force (the server takes a
    client's subscribe asynchronously: a message logged before that is not sent to the client)."""
    want = set(topics)
    deadline = time.monotonic() + timeout
    while want:
        try:
            line = proc.lines.get(timeout=max(0.0, deadline - time.monotonic()))  # type: ignore[attr-defined]
        except queue.Empty:
            raise AssertionError(f"the bridge did not report subscriptions to {sorted(want)}") from None
        if " subscribed to " in line:
            want.discard(line.split(" subscribed to ", 1)[1].strip())


def stop_bridge(proc: subprocess.Popen) -> dict:
    proc.terminate()
    proc.wait(timeout=10)
    out = []
    while not proc.lines.empty():  # type: ignore[attr-defined]
        out.append(proc.lines.get())  # type: ignore[attr-defined]
    return json.loads(out[-1]) if out else {}


def _service_cfg(channel: str, zport: int):
    from fluxtrack.runtime.config import DEFAULT_CONFIG, apply_overrides, config_from_dict

    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    data["supervision"]["fault_cycles"] = 10**6  # a stall of the loaded test machine is not a fault here
    data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{zport}"]
    data["zenoh"]["batch_interval_s"] = 0.01
    cfg = config_from_dict(data, source="t.toml", base_dir=DEFAULT_CONFIG.parent)
    return apply_overrides(cfg, bus={"interface": "virtual", "channel": channel})


def test_foxglove_client_sees_the_zenoh_estimates_and_est_state(kit, im_trajectory, tmp_path):
    import zenoh

    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
    from fluxtrack.tools.zenoh_view import close_session, open_session, subscribe

    zport = free_port()
    cfg = _service_cfg("fox-e2e", zport)
    zpub = ZenohPublisher(cfg.zenoh, drives=[0])
    coll = kit.EstimateCollector()
    svc = Service(cfg, bus=can.Bus(interface="virtual", channel="fox-e2e"), publishers=[zpub, coll])
    ecu = can.Bus(interface="virtual", channel="fox-e2e")
    # an independent zenoh subscriber: what the services publish
    zsamples: dict[int, dict] = {}
    zalive = threading.Event()

    def on_z(sample):
        if str(sample.key_expr) == "fluxtrack/0/estimate":
            for s in json.loads(sample.payload.to_bytes())["samples"]:
                zsamples[s["seq"]] = s

    def on_alive(sample):
        if sample.kind == zenoh.SampleKind.PUT:
            zalive.set()

    session = open_session([f"tcp/127.0.0.1:{zport}"])
    subs = subscribe(session, "fluxtrack", 0, on_z, on_alive)
    bridge, wsport = start_bridge(zport, "--mcap", str(tmp_path / "bridge.mcap"))
    client = FoxgloveClient(f"ws://127.0.0.1:{wsport}")
    stop = threading.Event()
    svc.open()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    try:
        assert zalive.wait(10)
        topics = [f"/fluxtrack/0/{k}" for k in ("estimate", "params", "status")]
        # advertised once the bridge saw drive 0's liveliness token (its subscriptions are then up)
        assert client.pump_until(lambda: all(t in client.channels for t in topics), 20), client.channels
        assert client.server_info is not None and client.server_info["name"] == "fluxtrack"
        for k, schema in zip(("estimate", "params", "status"), (ESTIMATE, PARAMS, STATUS)):
            ch = client.channels[f"/fluxtrack/0/{k}"]
            assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
            assert ch["schemaName"] == schema["title"] and json.loads(ch["schema"]) == schema
        client.subscribe(topics)
        wait_subscribed(bridge, topics)
        n = 6000
        for fid, data in kit.sample_frames(im_trajectory, stop=n):
            ecu.send(kit.msg(fid, data))
        d = svc.drives[0]
        assert kit.wait_for(lambda: d.sup.samples == n, 60)
        zpub.flush()
        n_pub = zpub.counters()["published"]
        assert n_pub >= 50  # 100 Hz in sample time over 0.6 s
        assert kit.wait_for(lambda: len(zsamples) == n_pub, 10)
        got = client.messages
        assert client.pump_until(lambda: len(got.get("/fluxtrack/0/estimate", [])) == n_pub
                                 and got.get("/fluxtrack/0/params") and got.get("/fluxtrack/0/status"), 20)
    finally:
        stop.set()
        th.join(5)
        svc.close()  # withdraws the liveliness token
    try:
        # the bridge shows the drive as down
        assert client.pump_until(lambda: any(m["state"] == "down" for _, m in got["/fluxtrack/0/status"]), 10)
    finally:
        client.close()
        counters = stop_bridge(bridge)
        close_session(session, subs)
    # EST_STATE frames on the bus, in order, one per estimate in a publishable state
    est_state = []
    while (m := ecu.recv(0.05)) is not None:
        if m.arbitration_id == 0x140:
            r = d.codec.receiver().decode(m.arbitration_id, bytes(m.data), False)
            est_state.append(r.values)
    ecu.shutdown()
    on_can = [e for e in coll.estimates if may_publish_on_can(e.state)]
    assert len(est_state) == len(on_can) > n - 500
    can_by_seq = {e.seq: v for e, v in zip(on_can, est_state)}
    db = cantools.database.load_file(str(REPO / "dbc" / "fluxtrack.dbc"))
    lsb = {s.name: s.scale for s in db.get_message_by_name("EST_STATE").signals}

    fox = got["/fluxtrack/0/estimate"]
    assert [m["seq"] for _, m in fox] == sorted(zsamples)  # every one, in order, none twice
    compared = 0
    for log_time, m in fox:
        z = zsamples[m["seq"]]
        assert m == {**z, "drive": 0}                 # exactly what zenoh carried
        assert log_time == round(z["t"] * 1e9)        # log time = the sample time
        assert set(m) <= set(ESTIMATE["properties"]) and set(ESTIMATE["required"]) <= set(m)
        if m["seq"] in can_by_seq:
            w, th_e, psi = can_by_seq[m["seq"]][:3]  # then SAMPLE_COUNTER
            assert abs(m["w_M"] - w) <= lsb["W_M"]
            assert abs(math.remainder(m["theta_e"] - th_e, 2 * math.pi)) <= lsb["THETA_E"]
            assert abs(m["psi_r"] - psi) <= lsb["PSI_R"]
            compared += 1
    assert compared > 0.9 * len(fox)
    w_true = {e.seq: e for e in coll.estimates}
    assert all(w_true[m["seq"]].w_M == m["w_M"] for _, m in fox)  # and the service's own floats
    params = [m for _, m in got["/fluxtrack/0/params"]]
    assert params[-1]["R_s"] == pytest.approx(d.settings.spec.params.R_s)  # no encoder frames: the rounds held, the machine's own R_s
    status = [m for _, m in got["/fluxtrack/0/status"]]
    assert status[-1] == {"v": 1, "drive": 0, "state": "down", "alive": False}
    assert all(s["alive"] is True for s in status[:-1]) and status[0]["algorithm"] == "stf-pso"
    assert counters["drives"]["0"]["received"] == n_pub and counters["drives"]["0"]["alive"] is False
    # --mcap: the SDK's writer recorded what was served, message by message (read with the mcap reader)
    from fluxtrack.tools.mcap_io import read_messages

    rec = [(lt, m) for tp, sn, lt, _, m in read_messages(tmp_path / "bridge.mcap") if tp == "/fluxtrack/0/estimate"]
    assert rec == fox


def test_a_drive_appearing_later_gets_its_channels():
    from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
    from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

    zport = free_port()
    first = ZenohPublisher(zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{zport}"]}), drives=(1,))
    bridge, wsport = start_bridge(zport)
    client = FoxgloveClient(f"ws://127.0.0.1:{wsport}")
    later = None
    try:
        assert client.pump_until(lambda: "/fluxtrack/1/estimate" in client.channels, 20)
        assert not any(t.startswith("/fluxtrack/7/") for t in client.channels)
        # a second service (a client of the first one's session) brings drive 7
        later = ZenohPublisher(zenoh_config_from_dict({"mode": "client", "listen": [],
                                                       "connect": [f"tcp/127.0.0.1:{zport}"]}), drives=(7,))
        assert client.pump_until(lambda: {f"/fluxtrack/7/{k}" for k in ("estimate", "params", "status")}
                                 <= set(client.channels), 20), client.channels
        client.subscribe(["/fluxtrack/7/status", "/fluxtrack/1/status"])
        wait_subscribed(bridge, ["/fluxtrack/7/status", "/fluxtrack/1/status"])
        later.close()
        assert client.pump_until(lambda: client.messages.get("/fluxtrack/7/status"), 10)
        assert client.messages["/fluxtrack/7/status"][-1][1]["state"] == "down"
        assert "/fluxtrack/1/status" not in client.messages  # drive 1 is still up
    finally:
        client.close()
        stop_bridge(bridge)
        if later is not None:
            later.close()
        first.close()


def test_bridge_port_in_use_is_a_one_line_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "fluxtrack.cli", "foxglove", "--port", str(port), "--duration", "0"],
                           capture_output=True, text=True, timeout=30, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fluxtrack foxglove: error: cannot serve on 127.0.0.1:"), r.stderr


def test_records_without_a_finite_time_are_dropped_and_counted(tmp_path):
    """A foreign publisher's estimates with "t" null / NaN / Infinity (fast and general path) and
    params with a non-finite "t": the bridge survives them, relays every good record at its own
    sample time, counts each bad one, and never logs a record it could not place."""
    import zenoh

    from fluxtrack.runtime.zenoh_config import to_zenoh_config, zenoh_config_from_dict
    from fluxtrack.tools import zenoh_view
    from fluxtrack.tools.foxglove_bridge import Relay
    from fluxtrack.tools.mcap_io import read_messages

    zport = free_port()
    pub = zenoh.open(to_zenoh_config(zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{zport}"]})))
    relay = Relay("fluxtrack")
    relay.add_mcap(tmp_path / "bad.mcap")
    session = zenoh_view.open_session([f"tcp/127.0.0.1:{zport}"])
    subs = zenoh_view.subscribe(session, "fluxtrack", None, relay.on_sample, relay.on_liveliness)
    try:
        # protocol, not sleeps: probe (drive 5) until the bridge's subscriber has it, then the payloads
        deadline = time.monotonic() + 30
        while not relay.received.get(5) and time.monotonic() < deadline:
            pub.put("fluxtrack/5/estimate", b'{"v":1,"drive":5,"samples":[{"t":0.5,"w_M":0.0}]}')
            time.sleep(0.05)
        assert relay.received.get(5), "the bridge never received the probe"
        pub.put("fluxtrack/6/estimate",   # the service's compact form: the fast path
                b'{"v":1,"drive":6,"dropped":0,"samples":[{"t":1.0,"w_M":1.0},{"t":Infinity,"w_M":9.0},'
                b'{"t":null,"w_M":9.0},{"t":2.0,"w_M":2.0}]}')
        pub.put("fluxtrack/6/estimate",   # another layout: the general path (json.loads reads NaN)
                b'{"samples": [{"w_M": 9.0, "t": NaN}, {"w_M": 3.0, "t": 3.0}, {"w_M": 9.0, "t": "4"}]}')
        pub.put("fluxtrack/6/params", b'{"v":1,"drive":6,"t":Infinity,"R_s":1.0}')
        pub.put("fluxtrack/6/params", b'{"drive": 6, "t": 1e999, "R_s": 2.0}')
        pub.put("fluxtrack/6/estimate", b'{"v":1,"drive":6,"samples":[{"t":4.25}]}')  # a record of "t" alone
        pub.put("fluxtrack/6/estimate", b'{"v":1,"drive":6,"samples":[{"t":5.0,"w_M":5.0}]}')  # the last
        while relay.last_t.get(6) != 5_000_000_000 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert relay.received[6] == 4 + 3 + 1 + 1
        assert relay.logged[6] == 5 and relay.bad == 4
    finally:
        zenoh_view.close_session(session, subs)
        relay.close()
        pub.close()
    got = [(tp, lt, m) for tp, _, lt, _, m in read_messages(tmp_path / "bad.mcap") if "/6/" in tp]
    est = [(lt, m.get("w_M")) for tp, lt, m in got if tp.endswith("/estimate")]
    assert est == [(1_000_000_000, 1.0), (2_000_000_000, 2.0), (3_000_000_000, 3.0), (4_250_000_000, None),
                   (5_000_000_000, 5.0)]
    # params whose own time is not finite are logged at the drive's latest sample time
    par = [(lt, m["R_s"]) for tp, lt, m in got if tp.endswith("/params")]
    assert par == [(3_000_000_000, 1.0), (3_000_000_000, 2.0)]
