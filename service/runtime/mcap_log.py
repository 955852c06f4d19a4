"""MCAP files with fluxtrack's topics and JSON schemas, through the `mcap` package's writer.

Topics and schemas: `fluxtrack.runtime.publish.schemas` (json_schema.md, "Foxglove and MCAP"):
`/<prefix>/<drive>/estimate|params|status` and `/can`. Messages are JSON, schemas `jsonschema`,
chunks zstd-compressed. One writer thread at a time (the mcap writer is not thread-safe).
`fluxtrack.tools.mcap_io` reads them back.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.publish import schemas


class McapLog:
    """`write(topic, kind, log_time_ns, obj)`; `close()` writes the summary (the file is complete
    only then, like BLF)."""

    def __init__(self, path: str | Path, what: str = "--mcap") -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")
        except OSError as exc:
            raise ConfigError(f"{what}: cannot write {self.path}: {exc.strerror}") from None
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="fluxtrack")
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        self._closed = False

    def channel(self, topic: str, kind: str) -> int:
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get(kind)
            if sid is None:
                sid = self._schema_ids[kind] = self._w.register_schema(
                    name=schemas.name(kind), encoding="jsonschema", data=schemas.schema_bytes(kind))
            cid = self._channel_ids[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._seq[cid] = 0
        return cid

    def write_bytes(self, topic: str, kind: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        cid = self.channel(topic, kind)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        self._w.add_message(channel_id=cid, log_time=log_time_ns,
                            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                            data=data, sequence=seq)
        self.messages += 1

    def write(self, topic: str, kind: str, log_time_ns: int, obj: Any, publish_time_ns: int | None = None) -> None:
        self.write_bytes(topic, kind, log_time_ns, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode(),
                         publish_time_ns)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._w.finish()
        finally:
            self._f.close()


def ns(t_s: float) -> int:
    """Seconds -> integer nanoseconds (MCAP times are u64: negative times clamp to 0)."""
    return max(0, round(t_s * 1e9))
