"""`fluxtrack foxglove`: what fluxtrack services publish on zenoh, served to Foxglove.

    fluxtrack foxglove [--connect ENDPOINT] [--port 8765] [--mcap FILE] [DRIVE]

A zenoh subscriber (the monitor's session and subscriptions, `fluxtrack.tools.zenoh_view`) that
serves the Foxglove WebSocket protocol (foxglove-sdk 0.30: `foxglove.sdk.v1`, the renamed
`foxglove.websocket.v1`) on
127.0.0.1:PORT. Topics per drive d, JSON with the schemas of `fluxtrack.runtime.publish.schemas`:

    /<prefix>/d/estimate   one message per estimate (a zenoh batch is split), log time = its sample
                           time t: the bridge republishes at the rate the services publish
    /<prefix>/d/params     the params payload, log time = its t
    /<prefix>/d/status     the status payload plus "alive": true, log time = the drive's latest
                           sample time; when the drive's liveliness token goes away, one message
                           {"v": 1, "drive": d, "state": "down", "alive": false}

A drive gets its channels when its liveliness token (or first message) appears; a drive that
disappears keeps them, and is shown as down. `--mcap FILE` records every message logged (the
SDK's MCAP writer on the same context). `--port 0` picks a free port; the first line on stdout
names the address ("foxglove: ws://127.0.0.1:PORT"); then one line per subscription change
("foxglove: client 1 subscribed to /fluxtrack/0/estimate", "... unsubscribed from ..."), printed
once the server has it in force; the last line is the relay's counters (JSON).
Layout for Foxglove's app: deploy/foxglove/fluxtrack-layout.json.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.publish import schemas
from fluxtrack.runtime.zenoh_config import DEFAULT_ENDPOINT, zenoh_config_from_dict
from fluxtrack.tools import zenoh_view

_loads = json.loads
_dumps = json.dumps
_INF = float("inf")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("drive", nargs="?", type=int, metavar="DRIVE", help="only this drive (default: all)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--mode", choices=("client", "peer"), default="client", help="zenoh session mode (default client)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config merged underneath (credentials, TLS)")
    parser.add_argument("--key-prefix", default="fluxtrack", help="key prefix of the services (default fluxtrack)")
    parser.add_argument("--host", default="127.0.0.1", help="WebSocket address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0: any free port)")
    parser.add_argument("--mcap", metavar="FILE", help="record everything served into this MCAP file")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")


def _t_ns(t: Any) -> int | None:
    """A sample time (s, a number or its JSON bytes) as a log time (ns, >= 0); None for what is
    not a finite number (null, NaN, Infinity, a string from a foreign publisher): such a record
    has no place on the timeline. Bytes first: the fast split calls this once per estimate."""
    if isinstance(t, bytes):
        try:
            t = float(t)
        except ValueError:
            return None
    elif isinstance(t, bool) or not isinstance(t, (int, float)):
        return None
    if -_INF < t < _INF:
        return round(t * 1e9) if t > 0 else 0
    return None


class Relay:
    """zenoh samples -> Foxglove channels on one `foxglove.Context` (served and/or recorded).

    on_sample / on_liveliness are zenoh callbacks (zenoh's threads). Counters per drive:
    `received` (estimates in zenoh batches), `logged` (estimate messages logged)."""

    def __init__(self, prefix: str, context: Any = None, drive: int | None = None) -> None:
        import foxglove

        self._fg = foxglove
        self.prefix = prefix
        self.drive = drive
        self.context = context if context is not None else foxglove.Context()
        self.channels: dict[int, dict[str, Any]] = {}
        self.alive: dict[int, bool] = {}
        self.last_t: dict[int, int] = {}   # latest sample time per drive (ns)
        self.received: dict[int, int] = {}
        self.logged: dict[int, int] = {}
        self.bad = 0
        self._keys: dict[str, tuple[int, str] | None] = {}
        self._fast: dict[int, tuple[Any, bytes]] = {}   # per drive: its estimate channel's log, record head
        self._lock = threading.Lock()   # channel creation only
        self._sinks: list[Any] = []

    @classmethod
    def to_mcap(cls, prefix: str, path: str | Path, drive: int | None = None) -> "Relay":
        """A relay whose only sink is an MCAP file (`fluxtrack monitor --mcap`)."""
        r = cls(prefix, drive=drive)
        r.add_mcap(path)
        return r

    def add_mcap(self, path: str | Path) -> None:
        p = Path(path)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            self._sinks.append(self._fg.open_mcap(str(p), allow_overwrite=True, context=self.context))
        except Exception as exc:
            raise ConfigError(f"--mcap: cannot write {p}: {' '.join(str(exc).split())}") from None

    def _channels(self, d: int) -> dict[str, Any]:
        ch = self.channels.get(d)
        if ch is None:
            with self._lock:
                ch = self.channels.get(d)
                if ch is None:
                    Schema = self._fg.Schema
                    ch = {k: self._fg.Channel(schemas.topic(self.prefix, d, k), message_encoding="json",
                                              schema=Schema(name=schemas.name(k), encoding="jsonschema",
                                                            data=schemas.schema_bytes(k)),
                                              context=self.context)
                          for k in schemas.KINDS}
                    self.received[d] = self.logged[d] = 0
                    self.channels[d] = ch
        return ch

    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        where = self._keys.get(key, False)
        if where is False:  # parsed once per key
            where = self._keys[key] = zenoh_view.parse_key(self.prefix, key, self.drive)
        if where is None:
            return
        d, leaf = where
        if leaf not in schemas.KINDS:
            return
        if leaf == "estimate":
            raw = sample.payload.to_bytes()
            if self._estimates_fast(d, raw):
                return
            body = self._object(raw)
            if body is None:
                return
            ch = self._channels(d)
            samples = body.get("samples")
            if not isinstance(samples, list):
                self.bad += 1
                return
            log = ch["estimate"].base.log
            t_ns = self.last_t.get(d)
            logged = 0
            for s in samples:
                t = _t_ns(s.get("t")) if isinstance(s, dict) else None
                if t is None:
                    self.bad += 1
                    continue
                t_ns = t
                s["drive"] = d
                log(_dumps(s, separators=(",", ":")).encode(), t_ns)
                logged += 1
            self.received[d] += len(samples)
            self.logged[d] += logged
            if t_ns is not None:
                self.last_t[d] = t_ns
            return
        raw = sample.payload.to_bytes()
        if raw.startswith(b'{"v":1,"drive":%d,' % d) and raw.endswith(b"}"):
            # the service's own params/status (compact JSON): relayed as they are, no JSON round trip
            ch = self._channels(d)
            if leaf == "params":
                t_ns = self.last_t.get(d)
                j = raw.find(b',"t":')
                k = raw.find(b",", j + 5) if j > 0 else -1
                t_own = _t_ns(raw[j + 5:k]) if k > 0 else None
                if t_own is not None:
                    t_ns = t_own
                ch["params"].base.log(raw, t_ns)
            else:
                ch["status"].base.log(raw[:-1] + b',"alive":true}', self.last_t.get(d))
            return
        body = self._object(raw)
        if body is None:
            return
        ch = self._channels(d)
        if leaf == "params":
            t = body.get("t")
            t_ns = _t_ns(t)
            if t_ns is None:
                t_ns = self.last_t.get(d)
            ch["params"].base.log(_dumps(body, separators=(",", ":")).encode(), t_ns)
        else:
            body["alive"] = True
            ch["status"].base.log(_dumps(body, separators=(",", ":")).encode(), self.last_t.get(d))

    def _object(self, raw: bytes) -> dict[str, Any] | None:
        """A payload's JSON object; None (counted in `bad`) for anything else."""
        try:
            body = _loads(raw)
        except ValueError:
            body = None
        if not isinstance(body, dict):
            self.bad += 1
            return None
        return body

    def _estimates_fast(self, d: int, raw: bytes) -> bool:
        """The service's own batches (`zenoh_payloads.estimate_batch`: compact JSON, flat sample
        records starting with "t") split into their samples without a JSON round trip (a parse
        and a dump per sample cost ~10x more); anything else: False, the general path."""
        i = raw.find(b'"samples":[{"t":')
        if i < 0 or not raw.startswith(b'{"v":1,') or not raw.endswith(b"}]}"):
            return False
        body = raw[i + 16:-3]
        # every record boundary is followed by "t" (counted in C: no per-piece check in Python)
        if body.count(b"},{") != body.count(b'},{"t":'):
            return False
        fast = self._fast.get(d)
        if fast is None:
            fast = self._fast[d] = (self._channels(d)["estimate"].base.log, b'{"drive":%d,"t":' % d)
        log, head = fast
        bad = 0
        pieces = body.split(b'},{"t":')
        t_last = None
        for p in pieces:
            j = p.find(b",")
            t_ns = _t_ns(p[:j] if j >= 0 else p)   # no ",": the record is its "t" alone
            if t_ns is None:   # null, NaN, Infinity: a record without a time is not relayed
                bad += 1
            else:
                log(head + p + b"}", t_ns)
                t_last = t_ns
        self.bad += bad
        self.received[d] += len(pieces)
        self.logged[d] += len(pieces) - bad
        if t_last is not None:
            self.last_t[d] = t_last
        return True

    def on_liveliness(self, sample: Any) -> None:
        import zenoh

        where = zenoh_view.parse_key(self.prefix, str(sample.key_expr), self.drive)
        if where is None or where[1] != "alive":
            return
        d = where[0]
        up = sample.kind == zenoh.SampleKind.PUT
        ch = self._channels(d)
        was = self.alive.get(d)
        self.alive[d] = up
        if not up and was is not False:
            down = {"v": 1, "drive": d, "state": "down", "alive": False}
            ch["status"].log(down, log_time=self.last_t.get(d))

    def counters(self) -> dict[str, Any]:
        return {"drives": {str(d): {"alive": self.alive.get(d), "received": self.received.get(d, 0),
                                    "logged": self.logged.get(d, 0)} for d in sorted(self.channels)},
                "bad": self.bad}

    def close(self) -> None:
        for s in self._sinks:
            try:
                s.close()
            except Exception:
                pass
        self._sinks.clear()


def _announcer() -> Any:
    """A server listener that prints each subscription change on stdout, so a person (or a test)
    sees when a client's subscription is in force instead of guessing with a sleep."""
    from foxglove.websocket import ServerListener

    class Announce(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            print(f"foxglove: client {client.id} subscribed to {channel.topic}", flush=True)

        def on_unsubscribe(self, client: Any, channel: Any) -> None:
            print(f"foxglove: client {client.id} unsubscribed from {channel.topic}", flush=True)

    return Announce()


class Bridge:
    """The zenoh session, the relay and the WebSocket server; `close()` ends all three."""

    def __init__(self, connect: list[str] | None = None, host: str = "127.0.0.1", port: int = 8765,
                 mcap: str | None = None, prefix: str = "fluxtrack", drive: int | None = None,
                 mode: str = "client", zenoh_config: str | None = None) -> None:
        import foxglove

        if not 0 <= port <= 65535:
            raise ConfigError(f"--port must be 0..65535, got {port}")
        self.relay = Relay(prefix, drive=drive)
        self.server = None
        self.session = None
        self.subs: list[Any] = []
        try:
            if mcap:
                self.relay.add_mcap(mcap)
            try:
                self.server = foxglove.start_server(name="fluxtrack", host=host, port=port,
                                                    context=self.relay.context,
                                                    server_listener=_announcer())
            except Exception as exc:
                raise ConfigError(f"cannot serve on {host}:{port}: {' '.join(str(exc).split())}") from None
            self.session = zenoh_view.open_session(connect, mode, zenoh_config)
            self.subs = zenoh_view.subscribe(self.session, prefix, drive, self.relay.on_sample, self.relay.on_liveliness)
        except BaseException:
            self.close()
            raise

    @property
    def port(self) -> int:
        return self.server.port

    def close(self) -> None:
        if self.session is not None:
            zenoh_view.close_session(self.session, self.subs)
            self.session = None
        if self.server is not None:
            self.server.stop()
            self.server = None
        self.relay.close()


def run(args: argparse.Namespace) -> int:
    if args.drive is not None and args.drive < 0:
        raise ConfigError(f"drive id must be >= 0, got {args.drive}")
    prefix = zenoh_config_from_dict({"key_prefix": args.key_prefix}).key_prefix
    bridge = Bridge(args.connect, args.host, args.port, args.mcap, prefix, args.drive, args.mode, args.zenoh_config)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"foxglove: ws://{args.host}:{bridge.port} (zenoh {' '.join(args.connect or [DEFAULT_ENDPOINT])}"
              f"{', recording ' + args.mcap if args.mcap else ''})", flush=True)
        stop.wait(args.duration)
    finally:
        bridge.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(json.dumps(bridge.relay.counters()), flush=True)
    return 0
