"""The `[zenoh]` table of the service configuration -> `ZenohConfig` -> `zenoh.Config`.

One zenoh session per service process. The defaults are closed: peer mode, multicast
scouting off, listening on loopback only. A deployment opens them up explicitly::

    [zenoh]
    enabled            = true                      # false: no zenoh session at all
    mode               = "peer"                    # "peer" | "client" | "router"
    listen             = ["tcp/127.0.0.1:7447"]    # endpoints to listen on ([] for none)
    connect            = []                        # endpoints to connect to (routers/peers)
    multicast_scouting = false                     # UDP multicast discovery (off by default)
    config_file        = ""                        # a zenoh JSON5 config merged underneath
    access_control     = {}                        # inline zenoh `access_control` object
    config_overrides   = {}                        # {"zenoh/config/path" = value}, applied last
    key_prefix         = "fluxtrack"               # keys: <key_prefix>/<drive>/estimate ...
    decimation         = 1                         # publish every N-th estimate ...
    max_rate_hz        = 100.0                     # ... and at most this many per second per drive (0: no limit)
    batch_interval_s   = 0.02                      # worker flush period: one message per drive per flush
    queue_size         = 4096                      # estimates waiting for the worker; oldest dropped beyond
    commands           = false                     # declare <key_prefix>/<drive>/command (needs ACL in the field)

Precedence for `mode`, `listen`, `connect` and `multicast_scouting`: a key in the table wins;
otherwise a value the `config_file` sets explicitly; otherwise the closed default above. So a
JSON5 file can carry a whole deployment (auth, ACL, endpoints) while the table stays short.
`access_control` (a table, written as zenoh's JSON object) and `config_overrides` are inserted
after the file: this is where the "hardening" step (default-deny ACL, user/password auth) goes.

`decimation` counts samples; `max_rate_hz` uses the estimates' own time `t` (sample time, not
wall time), so a replay running faster than real time publishes the same samples.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import Key, Table

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
_KEY_CHARS = re.compile(r"^[A-Za-z0-9_\-.~]+(/[A-Za-z0-9_\-.~]+)*$")


@dataclass(frozen=True)
class ZenohConfig:
    """Runtime settings of the zenoh output (see the module docstring for each key).

    mode/listen/connect/multicast_scouting are None when not given in the table: the
    config file (if any) or the closed default then decides (`to_zenoh_config`).
    """

    enabled: bool = True
    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    multicast_scouting: bool | None = None
    config_file: str | None = None
    access_control: Mapping[str, Any] | None = None
    config_overrides: Mapping[str, Any] = field(default_factory=dict)
    key_prefix: str = "fluxtrack"
    decimation: int = 1
    max_rate_hz: float = 100.0
    batch_interval_s: float = 0.02
    queue_size: int = 4096
    commands: bool = False

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly view (what the config queryable reports)."""
        out = asdict(self)
        for k in ("listen", "connect"):
            if out[k] is not None:
                out[k] = list(out[k])
        return out


ZENOH = Table("zenoh", (
    Key("enabled", "bool", True, "false: no zenoh session at all"),
    Key("mode", "str", None, "zenoh session mode", choices=MODES, doc_default='"peer"'),
    Key("listen", "list", None, "endpoints to listen on ([] for none)", expect="a list of endpoint strings",
        doc_default=f'["{DEFAULT_ENDPOINT}"]'),
    Key("connect", "list", None, "endpoints to connect to (routers/peers)", expect="a list of endpoint strings",
        doc_default="[]"),
    Key("multicast_scouting", "bool", None, "UDP multicast discovery", doc_default="false"),
    Key("config_file", "str", None, "a zenoh JSON5 config merged underneath", doc_default='""'),
    Key("access_control", "table", None, "inline zenoh access_control object", doc_default="{}"),
    Key("config_overrides", "table", {}, '{"zenoh/config/path" = value}, applied last'),
    Key("key_prefix", "str", "fluxtrack", "keys: <key_prefix>/<drive>/estimate ..."),
    Key("decimation", "int", 1, "publish every N-th estimate", ge=1),
    Key("max_rate_hz", "float", 100.0, "at most this many per second per drive (0: no limit)", unit="Hz", ge=0),
    Key("batch_interval_s", "float", 0.02, "worker flush period", unit="s", ge=0.001, le=1.0),
    Key("queue_size", "int", 4096, "estimates waiting for the worker; oldest dropped beyond", ge=1, le=1_000_000),
    Key("commands", "bool", False, "declare <key_prefix>/<drive>/command"),
))
"""`[zenoh]`: defaults None (mode, listen, connect, multicast_scouting) are decided by the
config file or the closed defaults (`to_zenoh_config`); their doc_default is that closed default."""


def _check_endpoint(key: str, ep: str) -> None:
    # zenoh's own parser reports late and verbosely; catch the common slip (a bare host:port).
    if not re.match(r"^[a-z0-9\-]+/\S+$", ep):
        raise ConfigError(f"zenoh: {key!r} endpoint {ep!r} is not of the form proto/address, e.g. {DEFAULT_ENDPOINT!r}")


def zenoh_config_from_dict(table: Mapping[str, Any] | None) -> ZenohConfig:
    """Validate the `[zenoh]` table (None or {} -> defaults). Raises `ConfigError` (one line)."""
    if table is None:
        return ZenohConfig()
    if not isinstance(table, Mapping):
        raise ConfigError(f"zenoh: the [zenoh] section must be a table, got {type(table).__name__}")
    values = {k: v for k, v in ZENOH.check(table, "zenoh").items() if k in table}  # absent: the dataclass default
    for key in ("listen", "connect"):
        if key in values:
            if not all(isinstance(v, str) for v in values[key]):
                raise ConfigError(f"zenoh.{key} must be a list of endpoint strings, got {values[key]!r}")
            values[key] = tuple(values[key])
    for key in ("access_control", "config_overrides"):
        if key in values:
            values[key] = dict(values[key])
    for key in ("listen", "connect"):
        for ep in values.get(key, ()):
            _check_endpoint(key, ep)
    if values.get("config_file") == "":
        values["config_file"] = None
    if values.get("config_file") is not None and not Path(values["config_file"]).is_file():
        raise ConfigError(f"zenoh: config_file {values['config_file']!r} does not exist")
    prefix = values.get("key_prefix", "fluxtrack")
    if not _KEY_CHARS.match(prefix):
        raise ConfigError(
            f"zenoh: 'key_prefix' {prefix!r} must be plain key chunks separated by '/' "
            "(no wildcards, no leading or trailing '/')"
        )
    return ZenohConfig(**values)


def _zerr(context: str, exc: Exception) -> ConfigError:
    # zenoh errors look like `Json5Err(Message { msg: "...", location: ... }) at .../config.rs:86.`
    text = str(exc)
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text) or re.search(r'Str\("((?:[^"\\]|\\.)*)"\)', text)
    detail = m.group(1) if m else text.split(" at /")[0]
    return ConfigError(f"zenoh: {context}: {detail}".replace("\n", " "))


def _insert(cfg: Any, key: str, value: Any, context: str) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh.ZError
        raise _zerr(context, exc) from None


def to_zenoh_config(settings: ZenohConfig) -> Any:
    """Build the `zenoh.Config` for one session from validated settings."""
    import zenoh

    if settings.config_file:
        try:
            cfg = zenoh.Config.from_file(settings.config_file)
        except Exception as exc:
            raise _zerr(f"config_file {settings.config_file!r}", exc) from None
    else:
        cfg = zenoh.Config()
    pristine = zenoh.Config()

    def from_file(key: str) -> bool:
        # True when the file set `key` to something other than zenoh's built-in default.
        return settings.config_file is not None and cfg.get_json(key) != pristine.get_json(key)

    if settings.mode is not None or not from_file("mode"):
        _insert(cfg, "mode", settings.mode or "peer", "mode")
    mode = json.loads(cfg.get_json("mode"))
    if settings.listen is not None or not from_file("listen/endpoints"):
        # A client does not listen; a peer or router listens on loopback unless told otherwise.
        default_listen = [] if mode == "client" else [DEFAULT_ENDPOINT]
        listen = list(settings.listen) if settings.listen is not None else default_listen
        _insert(cfg, "listen/endpoints", listen, "listen")
    if settings.connect is not None or not from_file("connect/endpoints"):
        _insert(cfg, "connect/endpoints", list(settings.connect or ()), "connect")
    # zenoh's built-in default for multicast scouting is ON: only the table or an explicit file value opens it.
    if settings.multicast_scouting is not None or not from_file("scouting/multicast/enabled"):
        _insert(cfg, "scouting/multicast/enabled", bool(settings.multicast_scouting), "multicast_scouting")
    if settings.access_control is not None:
        _insert(cfg, "access_control", dict(settings.access_control), "access_control")
    for key, value in settings.config_overrides.items():
        _insert(cfg, key, value, f"config_overrides {key!r}")
    return cfg
