"""What every zenoh viewer of fluxtrack shares (`fluxtrack monitor`, `fluxtrack foxglove`, the fleet
demo): the session (client mode, no listening, multicast scouting off), the subscriptions to the
drives' messages and liveliness tokens, and the parsing of their keys."""

from __future__ import annotations

from typing import Any

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.zenoh_config import DEFAULT_ENDPOINT, to_zenoh_config, zenoh_config_from_dict


def parse_key(prefix: str, key: str, drive: int | None = None) -> tuple[int, str] | None:
    """`<prefix>/<drive>/<leaf>` -> (drive, leaf); None for other keys or another drive than `drive`."""
    rest = key[len(prefix) + 1:] if key.startswith(prefix + "/") else None
    parts = rest.split("/") if rest else []
    if len(parts) != 2 or not parts[0].isdigit():
        return None
    d = int(parts[0])
    if drive is not None and d != drive:
        return None
    return d, parts[1]


def open_session(connect: list[str] | None, mode: str = "client", zenoh_config: str | None = None) -> Any:
    """A zenoh session for a viewer (monitor, Foxglove bridge): no listening, multicast scouting off."""
    import zenoh

    endpoints = connect or [DEFAULT_ENDPOINT]
    table: dict[str, Any] = {"mode": mode, "connect": endpoints, "listen": [], "multicast_scouting": False}
    if zenoh_config:
        table["config_file"] = zenoh_config
    cfg = to_zenoh_config(zenoh_config_from_dict(table))
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0].split(" at /")[0].strip()
        raise ConfigError(f"cannot open a zenoh session to {', '.join(endpoints)}: {first}") from None


def subscribe(session: Any, prefix: str, drive: int | None, on_sample: Any, on_liveliness: Any) -> list[Any]:
    """Subscribers to `<prefix>/<drive or *>/*` and to the drives' liveliness tokens (with history:
    drives already up are reported at once)."""
    d = "*" if drive is None else str(drive)
    return [session.declare_subscriber(f"{prefix}/{d}/*", on_sample),
            session.liveliness().declare_subscriber(f"{prefix}/{d}/alive", on_liveliness, history=True)]


def close_session(session: Any, subs: list[Any]) -> None:
    for s in subs:
        try:
            s.undeclare()
        except Exception:
            pass
    session.close()
