"""Recording of every received CAN frame in python-can's log formats, for `fluxtrack replay`.

The format follows the file suffix (python-can's `can.Logger`): .asc, .blf, .log (candump),
.csv, .trc (all replayable); .txt is python-can's print-only text (`can.Printer`), which no
reader parses: `fluxtrack replay` refuses it.

The loop thread only appends the received `can.Message` to a bounded queue (`add`: no
formatting, no I/O, never blocks); a writer thread formats and writes what is queued every
`interval_s` (and when `flush()` asks, at every status tick) and flushes the file to the OS each
time, so a SIGTERM (which ends the loop normally and calls `close()`) loses nothing received,
and a hard kill loses at most the last interval. A full queue (the writer more than
`max_pending` frames behind) drops the new frame and counts it (`dropped`): the loop is never
held up by the disk. BLF compresses whole containers: it is complete only after `close()`. (`.mcap`:
`McapRecorder` below, formatted at its flushes.)
"""

from __future__ import annotations

import collections
import os
import threading
from pathlib import Path

import can

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.signals import Estimate
from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot


class Recorder:
    """Append-only recording of received frames; `close()` writes the rest and closes the file."""

    def __init__(self, path: str | Path, max_pending: int = 1 << 16, interval_s: float = 0.02) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(str(self.path))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"log.record: cannot write {self.path}: {exc}") from None
        # deque append / popleft are atomic: the loop and the writer share it without a lock
        self._q: collections.deque[can.Message] = collections.deque()
        self.max_pending = max_pending
        self.interval_s = interval_s
        self.added = 0
        self.dropped = 0  # frames not recorded because the queue was full
        self.written = 0
        self.error: str | None = None  # the writer's first failure (it stops writing then)
        self._wake = threading.Event()
        self._stop = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="fluxtrack-recorder", daemon=True)
        self._thread.start()

    def add(self, msg: can.Message) -> None:
        """Hot path (loop thread): keep a reference (python-can messages are not reused by the bus)."""
        q = self._q
        if len(q) >= self.max_pending:
            self.dropped += 1
            return
        q.append(msg)
        self.added += 1

    def flush(self) -> None:
        """Ask the writer to write what is queued now (does not wait: the loop calls it)."""
        self._wake.set()

    def _write_pending(self) -> None:
        q, w = self._q, self._writer
        n = 0
        while q:
            w.on_message_received(q.popleft())
            n += 1
        if n:
            self.written += n
            f = getattr(w, "file", None)
            if f is not None and hasattr(f, "flush") and not f.closed:
                f.flush()  # to the OS: survives the process; fsync only at close (it costs ms)

    def _run(self) -> None:
        while True:
            self._wake.wait(self.interval_s)
            self._wake.clear()
            stop = self._stop
            try:
                self._write_pending()
            except Exception as exc:  # a full disk: keep the loop alive, say so at close
                self.error = f"{type(exc).__name__}: {exc}"
                self._q.clear()
                return
            if stop:
                return

    def close(self) -> None:
        """Write everything queued (in order), fsync and close the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop = True
        self._wake.set()
        self._thread.join()
        if self.error is None and self._q:  # the writer stopped before the last frames came
            self._write_pending()
        f = getattr(self._writer, "file", None)
        try:
            if f is not None and not f.closed:
                os.fsync(f.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        self._writer.stop()
        if self.error is not None:
            raise OSError(f"recording {self.path}: {self.error}")


class McapRecorder(Publisher):
    """`serve --record session.mcap`: every received frame on `/can` (`fluxtrack.CanFrame`) and the
    estimates, params and status of every drive (`/<prefix>/<drive>/...`, the schemas of
    `fluxtrack.runtime.publish.schemas`) in one MCAP file.

    Estimates are thinned as the zenoh output is (`[zenoh] decimation`, `max_rate_hz` in sample
    time): the file holds what zenoh subscribers get, while the frames hold every sample (replay
    re-creates every estimate). Log times share one clock, python-can's reception time
    (frames: their timestamp; estimates, params, status: the wall clock when the loop published
    them); an estimate's publish time is its sample time t. The loop thread only appends
    references; records are formatted and written at `flush()` (every `flush_every` frames and at
    each status tick). The file is complete after `close()` (the MCAP summary)."""

    def __init__(self, path: str | Path, prefix: str = "fluxtrack", decimation: int = 1, max_rate_hz: float = 100.0,
                 flush_every: int = 256) -> None:
        import time

        from fluxtrack.runtime.mcap_log import McapLog

        self.path = Path(path)
        self._log = McapLog(self.path, "log.record")
        self.prefix = prefix
        self.flush_every = flush_every
        self._decimation = max(1, int(decimation))
        self._min_dt = (1.0 - 1e-6) / max_rate_hz if max_rate_hz > 0 else 0.0
        self._count: dict[int, int] = {}
        self._t_last: dict[int, float] = {}
        self._frames: list[can.Message] = []
        self._est: list[tuple[int, int, Estimate]] = []
        self._other: list[tuple[str, int, int, object]] = []
        self._now_ns = time.time_ns
        self.written = 0
        self.estimates = 0
        self._closed = False

    # ---- the loop's side: references only -----------------------------------------------------
    def add(self, msg: can.Message) -> None:
        p = self._frames
        p.append(msg)
        if len(p) >= self.flush_every:
            self.flush()

    def publish_estimate(self, drive_id: int, estimate: Estimate) -> None:
        n = self._count.get(drive_id, 0) + 1
        if n < self._decimation:
            self._count[drive_id] = n
            return
        self._count[drive_id] = 0
        if self._min_dt:
            t, t_last = estimate.t, self._t_last.get(drive_id, float("-inf"))
            if not t - t_last >= self._min_dt and not t < t_last:   # the zenoh publisher's rule
                return
            self._t_last[drive_id] = t
        self._est.append((drive_id, self._now_ns(), estimate))

    def publish_params(self, drive_id: int, estimate: Estimate) -> None:
        self._other.append(("params", drive_id, self._now_ns(), estimate))

    def publish_status(self, status: StatusSnapshot) -> None:
        self._other.append(("status", status.drive_id, self._now_ns(), status))

    # ---- writing ----------------------------------------------------------------------------
    def flush(self) -> None:
        if self._closed:
            return
        from fluxtrack.runtime.mcap_log import ns
        from fluxtrack.runtime.publish import zenoh_payloads as payloads
        from fluxtrack.runtime.publish.schemas import CAN_TOPIC, can_frame_record, topic

        log = self._log
        for m in self._frames:
            log.write(CAN_TOPIC, "can", ns(m.timestamp), can_frame_record(m))
        self.written += len(self._frames)
        self._frames.clear()
        for d, t_ns, e in self._est:
            rec = payloads.estimate_record(e)
            rec["drive"] = d
            log.write(topic(self.prefix, d, "estimate"), "estimate", t_ns, rec, ns(e.t))
        self.estimates += len(self._est)
        self._est.clear()
        for kind, d, t_ns, obj in self._other:
            rec = payloads.params_record(d, obj) if kind == "params" else payloads.status_record(obj)
            log.write(topic(self.prefix, d, kind), kind, t_ns, rec)
        self._other.clear()
        log.flush()

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self._closed = True
        self._log.close()


def open_recorder(path: str | Path, zenoh: object | None = None) -> "Recorder | McapRecorder":
    """The recorder for `[log] record`, by suffix; `.mcap` thins estimates with the `[zenoh]`
    settings (`ZenohConfig`: key_prefix, decimation, max_rate_hz) when given."""
    if Path(path).suffix.lower() == ".mcap":
        kw = {}
        if zenoh is not None:
            kw = {"prefix": zenoh.key_prefix, "decimation": zenoh.decimation, "max_rate_hz": zenoh.max_rate_hz}
        return McapRecorder(path, **kw)
    return Recorder(path)
