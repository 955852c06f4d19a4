"""A small Foxglove WebSocket client (through the `websockets` package).

foxglove-sdk 0.30 speaks `foxglove.sdk.v1` (the successor of `foxglove.websocket.v1`: the same
JSON ops and binary frames, renamed; the server refuses the old name with HTTP 400), so the
client offers both names and accepts either.

What a Foxglove app does with `fluxtrack foxglove`: read the server's `serverInfo` and
`advertise`/`unadvertise` ops, subscribe to channels, and decode the binary message-data frames
(opcode 0x01, subscription id u32 LE, log time u64 LE ns, payload). Used by the tests, the
fleet demo and the bench; not on any service path.
"""

from __future__ import annotations

import json
import struct
import time
from typing import Any, Callable

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_MESSAGE_DATA = 0x01
_HEAD = struct.Struct("<BIQ")


class FoxgloveClient:
    """`connect(url)`, then `pump()` to read; channels by topic in `channels`; messages decoded
    from JSON land in `messages[topic]` as (log_time_ns, dict), or go to `on_message`."""

    def __init__(self, url: str, open_timeout: float = 10.0) -> None:
        from websockets.sync.client import connect

        self._cm = connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=open_timeout, max_size=None)
        self.ws = self._cm.__enter__()
        if self.ws.subprotocol not in SUBPROTOCOLS:
            raise ConnectionError(f"server chose subprotocol {self.ws.subprotocol!r}, not one of {SUBPROTOCOLS}")
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}      # topic -> advertised channel
        self._by_sub: dict[int, str] = {}                  # subscription id -> topic
        self._subscribed: dict[str, int] = {}              # topic -> subscription id
        self._next_sub = 1
        self.messages: dict[str, list[tuple[int, dict[str, Any]]]] = {}
        self.on_message: Callable[[str, int, bytes], None] | None = None
        self.unadvertised: list[str] = []
        self.frames = 0

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for tp in topics:
            if tp in self._subscribed or tp not in self.channels:
                continue
            sid = self._next_sub
            self._next_sub += 1
            self._subscribed[tp] = sid
            self._by_sub[sid] = tp
            subs.append({"id": sid, "channelId": self.channels[tp]["id"]})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def pump(self, timeout: float) -> bool:
        """Handle one frame from the server; False when none came within `timeout`."""
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return False
        self.frames += 1
        if isinstance(frame, str):
            op = json.loads(frame)
            kind = op.get("op")
            if kind == "serverInfo":
                self.server_info = op
            elif kind == "advertise":
                for ch in op["channels"]:
                    self.channels[ch["topic"]] = ch
            elif kind == "unadvertise":
                for cid in op["channelIds"]:
                    for tp, ch in list(self.channels.items()):
                        if ch["id"] == cid:
                            self.unadvertised.append(tp)
                            del self.channels[tp]
            return True
        if frame[0] == _MESSAGE_DATA:
            _, sid, log_time = _HEAD.unpack_from(frame)
            tp = self._by_sub.get(sid)
            payload = bytes(frame[_HEAD.size:])
            if tp is not None:
                if self.on_message is not None:
                    self.on_message(tp, log_time, payload)
                else:
                    self.messages.setdefault(tp, []).append((log_time, json.loads(payload)))
        return True

    def pump_until(self, cond: Callable[[], bool], timeout: float) -> bool:
        """Read frames until cond() holds or `timeout` s pass (a bounded wait, never a sleep)."""
        deadline = time.monotonic() + timeout
        while not cond():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.pump(min(left, 0.1))
        return True

    def close(self) -> None:
        try:
            self._cm.__exit__(None, None, None)
        except Exception:
            pass
