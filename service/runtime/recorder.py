"""Recording of every received CAN frame in python-can's log formats, for `fluxtrack replay`.

The format follows the file suffix (python-can's `can.Logger`): .asc, .blf, .log (candump),
.csv, .trc (all replayable); .txt is python-can's print-only text (`can.Printer`), which no
reader parses: `fluxtrack replay` refuses it. The loop only appends the received `can.Message` to a list (no formatting on
the hot path); the list is written out every `flush_every` frames and at every status tick, and
the file is flushed to the OS each time, so a SIGTERM (which ends the loop normally) loses
nothing already received, and a hard kill loses at most the last batch. BLF compresses whole
containers: it is complete only after `close()`.
"""

from __future__ import annotations

import os
from pathlib import Path

import can

from fluxtrack.core.errors import ConfigError


class Recorder:
    """Append-only recording of received frames; `close()` writes the rest and closes the file."""

    def __init__(self, path: str | Path, flush_every: int = 256) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(str(self.path))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"log.record: cannot write {self.path}: {exc}") from None
        self._pending: list[can.Message] = []
        self.flush_every = flush_every
        self.written = 0
        self._closed = False

    def add(self, msg: can.Message) -> None:
        """Hot path: keep a reference (python-can messages are not reused by the bus)."""
        p = self._pending
        p.append(msg)
        if len(p) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Write what is pending and push it to the OS."""
        if self._closed:
            return
        w = self._writer
        for m in self._pending:
            w.on_message_received(m)
        self.written += len(self._pending)
        self._pending.clear()
        f = getattr(w, "file", None)
        if f is not None and hasattr(f, "flush") and not f.closed:
            f.flush()  # to the OS: survives the process; fsync only at close (it costs ms)

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self._closed = True
        f = getattr(self._writer, "file", None)
        try:
            if f is not None and not f.closed:
                os.fsync(f.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        self._writer.stop()
