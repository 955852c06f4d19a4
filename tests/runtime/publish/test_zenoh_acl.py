"""deploy/zenoh/router-acl.json5 enforced by a real router session on 127.0.0.1:
user/password authentication and default-deny access control in front of the services."""

from __future__ import annotations

import itertools
import json
import socket
import time
from pathlib import Path
from typing import Any, Iterator

import pytest
import zenoh

from fluxtrack.core.signals import Estimate, EstimatorState
from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
from fluxtrack.runtime.zenoh_config import to_zenoh_config, zenoh_config_from_dict

DEPLOY = Path(__file__).resolve().parents[3] / "deploy" / "zenoh"
USERS = {"fluxtrack-svc": "svc-pw", "monitor": "mon-pw", "operator": "op-pw"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_table(port: int, user: str | None, password: str | None, **extra: Any) -> dict[str, Any]:
    table: dict[str, Any] = {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], **extra}
    if user is not None:
        table["config_overrides"] = {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}
    return table


@pytest.fixture
def deployment(tmp_path) -> Iterator[tuple[int, list[dict]]]:
    """Router from router-acl.json5 (loopback port, temp users file) + one service with commands on."""
    port = free_port()
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    cfg = zenoh.Config.from_file(str(DEPLOY / "router-acl.json5"))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    router = zenoh.open(cfg)
    commands: list[dict] = []
    pub = None
    try:
        pub = ZenohPublisher(
            zenoh_config_from_dict(client_table(port, "fluxtrack-svc", USERS["fluxtrack-svc"],
                                                  commands=True, max_rate_hz=0.0, batch_interval_s=0.005)),
            drives=(0,), config_provider=lambda d: {"algorithm": "stf"},
            command_handler=lambda d, c: commands.append(c) or {"accepted": True},
        )
        yield port, commands, pub
    finally:
        if pub is not None:
            pub.close()
        router.close()


_seq = itertools.count(1)


def feed(pub: ZenohPublisher) -> None:
    k = next(_seq)
    pub.publish_estimate(0, Estimate(t=k * 1e-3, seq=k, w_M=12.0, w_m=24.0, theta_e=0.0, psi_r_ab=(0.9, 0.0),
                                     tau_L=0.0, R_s=1.5, L_s=0.1, J=0.15, lam=1.0, nis=1.0,
                                     state=EstimatorState.VALID))


def open_as(port: int, user: str | None, password: str | None) -> zenoh.Session:
    return zenoh.open(to_zenoh_config(zenoh_config_from_dict(client_table(port, user, password))))


@pytest.mark.parametrize("user", ["monitor", "operator"])
def test_authenticated_readers_get_telemetry_liveliness_and_config(deployment, user):
    port, _, pub = deployment
    s = open_as(port, user, USERS[user])
    try:
        got: list[Any] = []
        s.declare_subscriber("fluxtrack/*/estimate", lambda x: got.append(json.loads(x.payload.to_bytes())))
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            feed(pub)
            time.sleep(0.005)
        assert got and got[0]["samples"][0]["w_M"] == pytest.approx(12.0)
        alive = [str(r.ok.key_expr) for r in s.liveliness().get("fluxtrack/*/alive", timeout=2.0) if r.ok]
        assert alive == ["fluxtrack/0/alive"]
        cfg = [json.loads(r.ok.payload.to_bytes()) for r in s.get("fluxtrack/0/config", timeout=2.0) if r.ok]
        assert len(cfg) == 1 and cfg[0]["config"] == {"algorithm": "stf"}
    finally:
        s.close()


def test_only_operators_reach_the_command_queryable(deployment):
    port, commands, _ = deployment
    mon = open_as(port, "monitor", USERS["monitor"])
    op = open_as(port, "operator", USERS["operator"])
    try:
        assert list(mon.get("fluxtrack/0/command", payload='{"cmd": "reset"}', timeout=1.0)) == []
        assert commands == []  # denied at the router: the service never saw it
        replies = list(op.get("fluxtrack/0/command", payload='{"cmd": "reset"}', timeout=2.0))
        assert len(replies) == 1 and replies[0].ok is not None
        assert commands == [{"cmd": "reset"}]
        bad = list(op.get("fluxtrack/0/command", payload='{"cmd": "reset", "now": 1}', timeout=2.0))
        assert len(bad) == 1 and bad[0].err is not None and "unexpected key" in bad[0].err.payload.to_string()
        assert commands == [{"cmd": "reset"}]
    finally:
        mon.close()
        op.close()


@pytest.mark.parametrize("user, password", [("monitor", "wrong"), (None, None), ("intruder", "x")])
def test_unauthenticated_clients_cannot_connect(deployment, user, password):
    port, _, _ = deployment
    with pytest.raises(zenoh.ZError):
        open_as(port, user, password).close()


def test_service_with_bad_credentials_fails_with_one_line_config_error(deployment):
    port, _, _ = deployment
    with pytest.raises(ConfigError) as exc:
        ZenohPublisher(zenoh_config_from_dict(client_table(port, "fluxtrack-svc", "nope")), drives=(1,))
    assert "cannot open the session" in str(exc.value) and "\n" not in str(exc.value)
