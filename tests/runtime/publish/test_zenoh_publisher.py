"""ZenohPublisher against real zenoh sessions on 127.0.0.1 (free port per test, scouting off)."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from typing import Any, Callable, Iterator

import pytest
import zenoh

from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference
from fluxtrack.runtime.publish.base import StatusSnapshot
from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

T_S = 1.0 / 8000.0
WAIT_S = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], bool], timeout: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def strict_loads(data: bytes) -> Any:
    def no_constant(name: str) -> Any:
        raise AssertionError(f"non-JSON constant {name} in payload")

    return json.loads(data, parse_constant=no_constant)


def estimate(k: int, **kw: Any) -> Estimate:
    base = dict(
        t=k * T_S, seq=k, w_M=50.0 + 0.001 * k, w_m=100.0 + 0.002 * k, theta_e=0.3, psi_r_ab=(0.6, -0.8),
        tau_L=2.5, R_s=1.54, L_s=0.1004, J=0.15, lam=1.02, nis=1.7, state=EstimatorState.VALID,
        speed_ref=SpeedReference.ESTIMATE,
    )
    base.update(kw)
    return Estimate(**base)


class Listener:
    """A client session subscribed to fluxtrack/** that records (key, encoding, body)."""

    def __init__(self, port: int) -> None:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(cfg)
        self.lock = threading.Lock()
        self.got: list[tuple[str, str, Any]] = []
        self.alive: list[tuple[str, bool]] = []
        self.sub = self.session.declare_subscriber("fluxtrack/**", self._on)
        self.live = self.session.liveliness().declare_subscriber("fluxtrack/*/alive", self._on_live, history=True)

    def _on(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.got.append((str(s.key_expr), str(s.encoding), strict_loads(s.payload.to_bytes())))

    def _on_live(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.alive.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT))

    def bodies(self, key: str) -> list[Any]:
        with self.lock:
            return [b for k, _, b in self.got if k == key]

    def samples(self, drive: int = 0) -> list[dict]:
        return [s for b in self.bodies(f"fluxtrack/{drive}/estimate") for s in b["samples"]]

    def close(self) -> None:
        self.session.close()


def sync(pub: ZenohPublisher, lis: Listener, drive: int) -> None:
    """Wait until data really flows on the drive's three keys, then forget the probes.

    A publisher's matching status turns true before zenoh's data route to a newly connected
    subscriber is complete (the first put right after it is often lost on a loaded machine), so
    probe each key through the publisher's own session until the listener has seen it.
    """
    keys = [f"fluxtrack/{drive}/{k}" for k in ("estimate", "params", "status")]

    def probed() -> bool:
        with lis.lock:
            seen = {k for k, _, b in lis.got if isinstance(b, dict) and b.get("probe")}
        for k in set(keys) - seen:
            pub.session.put(k, b'{"probe": true}')
        return seen >= set(keys)

    assert wait_for(probed), f"no data route to the listener for drive {drive}"
    with lis.lock:
        lis.got.clear()


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def make(port: int) -> Iterator[Callable[..., tuple[ZenohPublisher, Listener]]]:
    """make(table_overrides, **publisher_kwargs) -> (publisher, listener), both closed afterwards."""
    opened: list[Any] = []

    def _make(table: dict | None = None, drives=(0,), **kw: Any) -> tuple[ZenohPublisher, Listener]:
        settings = zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{port}"], **(table or {})})
        pub = ZenohPublisher(settings, drives=drives, **kw)
        opened.append(pub)
        lis = Listener(port)
        opened.append(lis)
        for d in drives:
            sync(pub, lis, d)
        return pub, lis

    try:
        yield _make
    finally:
        for o in reversed(opened):
            o.close()


def test_estimate_params_status_arrive_with_keys_encoding_and_values(make):
    pub, lis = make({"max_rate_hz": 0.0})
    sent = [estimate(k) for k in range(5)]
    for e in sent:
        pub.publish_estimate(0, e)
    pub.publish_params(0, sent[-1])
    pub.publish_status(StatusSnapshot(0, 0.5, "valid", "stf-pso", "estimate", {"frames_in": 40, "e2e_crc": 1},
                                      {"samples": 7999.5}, {"p50": 11.0, "p99": 48.0}))
    pub.flush()
    assert wait_for(lambda: len(lis.samples()) == 5 and lis.bodies("fluxtrack/0/status") and lis.bodies("fluxtrack/0/params"))
    with lis.lock:
        encodings = {k: enc for k, enc, _ in lis.got}
    assert encodings == {f"fluxtrack/0/{k}": "application/json" for k in ("estimate", "params", "status")}
    batch = lis.bodies("fluxtrack/0/estimate")[0]
    assert batch["drive"] == 0 and batch["dropped"] == 0
    for e, s in zip(sent, lis.samples()):
        assert s["seq"] == e.seq and s["t"] == pytest.approx(e.t)
        assert s["w_M"] == pytest.approx(e.w_M) and s["w_m"] == pytest.approx(e.w_m)
        assert s["theta_e"] == pytest.approx(0.3) and s["tau_L"] == pytest.approx(2.5)
        assert s["psi_r_alpha"] == pytest.approx(0.6) and s["psi_r_beta"] == pytest.approx(-0.8)
        assert s["psi_r"] == pytest.approx(1.0)  # |(0.6, -0.8)|
        assert s["lambda"] == pytest.approx(1.02) and s["state"] == "valid" and s["speed_ref"] == "estimate"
    params = lis.bodies("fluxtrack/0/params")[-1]
    assert (params["drive"], params["seq"]) == (0, 4)
    assert params["R_s"] == pytest.approx(1.54) and params["L_s"] == pytest.approx(0.1004) and params["J"] == pytest.approx(0.15)
    status = lis.bodies("fluxtrack/0/status")[-1]
    assert status["algorithm"] == "stf-pso" and status["state"] == "valid" and status["speed_ref"] == "estimate"
    assert status["counters"] == {"frames_in": 40, "e2e_crc": 1}
    assert status["latency_us"]["p99"] == pytest.approx(48.0)
    assert status["zenoh"]["dropped"] == 0


def test_decimation_publishes_every_nth_sample(make):
    pub, lis = make({"decimation": 4, "max_rate_hz": 0.0})
    for k in range(400):
        pub.publish_estimate(0, estimate(k))
    pub.flush()
    assert wait_for(lambda: len(lis.samples()) >= 100)
    seqs = [s["seq"] for s in lis.samples()]
    assert len(seqs) == 100
    assert all(b - a == 4 for a, b in zip(seqs, seqs[1:]))


def test_max_rate_is_honoured_in_sample_time(make):
    pub, lis = make({"max_rate_hz": 100.0})
    for k in range(8000):  # one second of samples at 8 kS/s
        pub.publish_estimate(0, estimate(k))
    pub.flush()
    assert wait_for(lambda: len(lis.samples()) >= 100)
    ts = [s["t"] for s in lis.samples()]
    assert len(ts) == 100
    assert min(b - a for a, b in zip(ts, ts[1:])) >= 0.01 * (1 - 1e-6)
    # Time going backwards (a replay restarting) starts the limiter afresh, it does not go quiet.
    pub.publish_estimate(0, estimate(0, seq=10_000))
    pub.flush()
    assert wait_for(lambda: any(s["seq"] == 10_000 for s in lis.samples()))


def test_non_finite_never_published_as_valid(make):
    pub, lis = make({"max_rate_hz": 0.0})
    bad = [
        estimate(1, w_M=math.nan),
        estimate(2, psi_r_ab=(math.inf, 0.0)),
        estimate(3, lam=-math.inf, state=EstimatorState.DEGRADED),
        estimate(4, tau_L=math.nan, state=EstimatorState.INIT),
    ]
    for e in bad:
        pub.publish_estimate(0, e)
    pub.publish_params(0, estimate(5, R_s=math.nan))
    pub.publish_status(StatusSnapshot(0, math.nan, "degraded", "stf", "none", {"n": 1}, {"samples": math.inf}, {}))
    pub.flush()
    assert wait_for(lambda: len(lis.samples()) == 4 and lis.bodies("fluxtrack/0/status") and lis.bodies("fluxtrack/0/params"))
    s = lis.samples()
    assert s[0]["w_M"] is None and s[0]["state"] != "valid"
    assert s[1]["psi_r"] is None and s[1]["psi_r_alpha"] is None and s[1]["state"] != "valid"
    assert s[2]["lambda"] is None and s[2]["state"] not in ("valid", "degraded")
    assert s[3]["tau_L"] is None and s[3]["state"] == "init"
    assert all(x["w_m"] is not None for x in s)  # only the bad fields are blanked
    params = lis.bodies("fluxtrack/0/params")[0]
    assert params["R_s"] is None and params["state"] != "valid"
    status = lis.bodies("fluxtrack/0/status")[0]
    assert status["t"] is None and status["rates"]["samples"] is None


def test_liveliness_token_appears_and_is_withdrawn_on_close(make):
    pub, lis = make(drives=(0, 2))
    assert wait_for(lambda: {k for k, up in lis.alive if up} == {"fluxtrack/0/alive", "fluxtrack/2/alive"})

    def alive_by_get() -> list[str]:
        return sorted(str(r.ok.key_expr) for r in lis.session.liveliness().get("fluxtrack/*/alive", timeout=0.5) if r.ok)

    # A liveliness get can race the client's interest set-up like data does: ask again within the deadline.
    assert wait_for(lambda: alive_by_get() == ["fluxtrack/0/alive", "fluxtrack/2/alive"])
    pub.close()
    pub.close()  # idempotent
    assert wait_for(lambda: {k for k, up in lis.alive if not up} == {"fluxtrack/0/alive", "fluxtrack/2/alive"})
    assert list(r for r in lis.session.liveliness().get("fluxtrack/*/alive", timeout=1.0) if r.ok) == []


def test_config_queryable_returns_configuration_and_current_params(make):
    running = {"algorithm": "stf-pso", "T_s": T_S, "machine": {"R_s": 1.5, "bad": math.nan}}
    pub, lis = make(config_provider=lambda d: {**running, "drive_seen": d})
    pub.publish_estimate(0, estimate(0, R_s=1.61, L_s=0.099, J=0.151))
    pub.publish_estimate(0, estimate(1, R_s=1.62, L_s=0.098, J=0.152))
    replies = [r for r in lis.session.get("fluxtrack/0/config", timeout=2.0)]
    assert len(replies) == 1 and replies[0].ok is not None
    assert str(replies[0].ok.encoding) == "application/json"
    body = strict_loads(replies[0].ok.payload.to_bytes())
    assert body["config"]["algorithm"] == "stf-pso" and body["config"]["drive_seen"] == 0
    assert body["config"]["machine"] == {"R_s": 1.5, "bad": None}
    assert body["params"]["R_s"] == pytest.approx(1.62) and body["params"]["J"] == pytest.approx(0.152)
    assert body["estimate"]["seq"] == 1
    assert body["zenoh"]["key_prefix"] == "fluxtrack" and body["zenoh"]["max_rate_hz"] == 100.0


def test_commands_validated_before_reaching_the_handler(make):
    received: list[tuple[int, dict]] = []

    def handler(drive: int, cmd: dict) -> dict:
        if cmd["cmd"] == "algorithm" and cmd["name"] == "ekf":
            raise ValueError("ekf is not allowed while tracking")
        received.append((drive, cmd))
        return {"accepted": True}

    pub, lis = make({"commands": True}, command_handler=handler)

    def ask(payload: str) -> tuple[bool, Any]:
        replies = list(lis.session.get("fluxtrack/0/command", payload=payload, timeout=2.0))
        assert len(replies) == 1
        r = replies[0]
        return (True, strict_loads(r.ok.payload.to_bytes())) if r.ok else (False, r.err.payload.to_string())

    ok, body = ask('{"cmd": "params", "values": {"R_s": 1.7, "J": 0.2}}')
    assert ok and body["ok"] is True and body["result"] == {"accepted": True}
    ok, _ = ask('{"cmd": "reset"}')
    assert ok
    assert received == [(0, {"cmd": "params", "values": {"R_s": 1.7, "J": 0.2}}), (0, {"cmd": "reset"})]
    for payload, words in [
        ('{"cmd": "explode"}', "unknown cmd"),
        ("not json", "not valid JSON"),
        ('{"cmd": "params", "values": {"R_s": -1}}', "R_s must be > 0"),
        ('{"cmd": "params", "values": {"omega": 1}}', "unknown parameter 'omega'"),
        ('{"cmd": "algorithm", "name": "magic"}', "unknown name 'magic'"),
        ('{"cmd": "reset", "hard": true}', "unexpected key"),
        ('{"cmd": "algorithm", "name": "ekf"}', "ekf is not allowed"),
    ]:
        ok, msg = ask(payload)
        assert not ok and words in msg and "\n" not in msg, (payload, msg)
    assert len(received) == 2  # nothing invalid reached the handler


def test_no_command_queryable_unless_enabled(make):
    calls: list[Any] = []
    pub, lis = make(command_handler=lambda d, c: calls.append(c))
    assert list(lis.session.get("fluxtrack/0/command", payload='{"cmd": "reset"}', timeout=0.5)) == []
    assert calls == []


def test_full_queue_drops_oldest_and_counts(make):
    pub, lis = make({"max_rate_hz": 0.0, "queue_size": 16, "batch_interval_s": 1.0})
    for k in range(100):
        pub.publish_estimate(0, estimate(k))
    assert pub.dropped == 84
    pub.flush()
    assert wait_for(lambda: len(lis.samples()) >= 16)
    assert [s["seq"] for s in lis.samples()] == list(range(84, 100))
    assert lis.bodies("fluxtrack/0/estimate")[0]["dropped"] == 84


def test_undeclared_drive_is_declared_by_the_worker(make, port):
    pub, lis = make({"max_rate_hz": 0.0, "batch_interval_s": 0.005})
    pub.publish_estimate(7, estimate(3))
    assert wait_for(lambda: ("fluxtrack/7/alive", True) in lis.alive)
    k = iter(range(4, 10_000))
    # Keep publishing: the first puts on a freshly declared key may precede the data route.
    assert wait_for(lambda: pub.publish_estimate(7, estimate(next(k))) or bool(lis.samples(7)))
    assert lis.bodies("fluxtrack/7/estimate")[0]["drive"] == 7
