"""The [zenoh] table: closed defaults, strict validation, merging with a zenoh JSON5 file."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
import zenoh

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.zenoh_config import to_zenoh_config, zenoh_config_from_dict

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def test_defaults_are_closed_peer_on_loopback_without_multicast():
    cfg = to_zenoh_config(zenoh_config_from_dict(None))
    assert get(cfg, "mode") == "peer"
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(cfg, "connect/endpoints") == []
    assert get(cfg, "scouting/multicast/enabled") is False
    # zenoh's own default would scout by multicast and listen on every interface
    assert get(zenoh.Config(), "listen/endpoints") != ["tcp/127.0.0.1:7447"]


def test_client_mode_does_not_listen_by_default():
    cfg = to_zenoh_config(zenoh_config_from_dict({"mode": "client", "connect": ["tcp/127.0.0.1:7000"]}))
    assert get(cfg, "mode") == "client" and get(cfg, "listen/endpoints") == []
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7000"]


@pytest.mark.parametrize(
    "table, words",
    [
        ({"listne": ["tcp/127.0.0.1:1"]}, "zenoh: unknown key 'listne'"),
        ({"mode": "server"}, "zenoh.mode must be one of peer, client, router, got 'server'"),
        ({"listen": "tcp/127.0.0.1:1"}, "zenoh.listen must be a list of endpoint strings"),
        ({"connect": ["127.0.0.1:7447"]}, "not of the form proto/address"),
        ({"decimation": 0}, "zenoh.decimation must be an integer >= 1, got 0"),
        ({"decimation": 2.5}, "zenoh.decimation must be an integer >= 1, got 2.5"),
        ({"max_rate_hz": -1}, "zenoh.max_rate_hz must be a non-negative number, got -1"),
        ({"max_rate_hz": float("nan")}, "zenoh.max_rate_hz must be a non-negative number, got nan"),
        ({"batch_interval_s": 5.0}, "zenoh.batch_interval_s must be a number >= 0.001 and <= 1, got 5.0"),
        ({"queue_size": 0}, "zenoh.queue_size must be an integer 1..1000000, got 0"),
        ({"enabled": "yes"}, "zenoh.enabled must be true or false"),
        ({"key_prefix": "fluxtrack/*"}, "'key_prefix'"),
        ({"key_prefix": "/fluxtrack"}, "'key_prefix'"),
        ({"config_file": "/nonexistent/zenoh.json5"}, "does not exist"),
    ],
)
def test_invalid_tables_are_one_line_config_errors(table, words):
    with pytest.raises(ConfigError) as exc:
        zenoh_config_from_dict(table)
    assert words in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "table, words",
    [
        ({"access_control": {"enabled": True, "bogus": 1}}, "unknown field `bogus`"),
        ({"config_overrides": {"no/such/key": 1}}, "config_overrides 'no/such/key'"),
    ],
)
def test_invalid_zenoh_sections_are_reported_by_name(table, words):
    with pytest.raises(ConfigError) as exc:
        to_zenoh_config(zenoh_config_from_dict(table))
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_config_file_values_survive_unless_the_table_sets_them(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] },'
                 ' scouting: { multicast: { enabled: true } } }')
    cfg = to_zenoh_config(zenoh_config_from_dict({"config_file": str(f)}))
    assert get(cfg, "mode") == "client"
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(cfg, "scouting/multicast/enabled") is True  # an explicit choice in the file
    assert get(cfg, "listen/endpoints") == []  # a client: no default listener added
    cfg = to_zenoh_config(zenoh_config_from_dict(
        {"config_file": str(f), "mode": "peer", "connect": [], "multicast_scouting": False}))
    assert get(cfg, "mode") == "peer" and get(cfg, "connect/endpoints") == []
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]


def test_file_silent_on_scouting_still_gets_it_off(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer" }')
    cfg = to_zenoh_config(zenoh_config_from_dict({"config_file": str(f)}))
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]


def test_broken_config_file_is_a_one_line_error(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ mode: peer ")
    with pytest.raises(ConfigError) as exc:
        to_zenoh_config(zenoh_config_from_dict({"config_file": str(f)}))
    assert "config_file" in str(exc.value) and "\n" not in str(exc.value)


def test_inline_access_control_is_passed_through():
    acl = {"enabled": True, "default_permission": "deny", "rules": [
        {"id": "r", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["fluxtrack/**"]}],
        "subjects": [{"id": "s", "usernames": ["svc"]}], "policies": [{"rules": ["r"], "subjects": ["s"]}]}
    cfg = to_zenoh_config(zenoh_config_from_dict({"access_control": acl}))
    got = get(cfg, "access_control")
    assert got["enabled"] is True and got["default_permission"] == "deny"
    assert got["rules"][0]["key_exprs"] == ["fluxtrack/**"]


@pytest.mark.parametrize("name", ["router.json5", "router-acl.json5", "peer.json5"])
def test_deploy_zenoh_configs_load_with_multicast_off(name):
    cfg = zenoh.Config.from_file(str(DEPLOY / name))
    assert get(cfg, "scouting/multicast/enabled") is False
    if name == "router-acl.json5":
        acl = get(cfg, "access_control")
        assert acl["enabled"] is True and acl["default_permission"] == "deny"


@pytest.mark.parametrize("name", ["service-client.toml", "service-client-acl.toml"])
def test_deploy_service_tables_validate(name, tmp_path):
    table = tomllib.loads((DEPLOY / name).read_text())["zenoh"]
    if "config_file" in table:  # points into /etc on a real host
        auth = tmp_path / "auth.json5"
        auth.write_text('{ transport: { auth: { usrpwd: { user: "fluxtrack-svc", password: "x" } } } }')
        table["config_file"] = str(auth)
    settings = zenoh_config_from_dict(table)
    cfg = to_zenoh_config(settings)
    assert get(cfg, "mode") == "client" and get(cfg, "listen/endpoints") == []
    assert get(cfg, "scouting/multicast/enabled") is False
