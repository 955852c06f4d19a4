"""The zenoh output of the service: estimates, parameters, status, liveliness, config and commands.

Per drive d (decimal drive id) under `key_prefix` (default "fluxtrack"):

    <prefix>/<d>/estimate   put, JSON batch of decimated estimates   (CongestionControl.DROP)
    <prefix>/<d>/params     put, JSON parameter message               (DROP)
    <prefix>/<d>/status     put, JSON status message                  (DROP)
    <prefix>/<d>/alive      liveliness token, withdrawn by close()
    <prefix>/<d>/config     queryable: running configuration + current parameters (JSON)
    <prefix>/<d>/command    queryable (only with `commands = true` and a handler): JSON command in
                            the query payload; reply JSON on success, one-line error otherwise

Formats: `service/runtime/publish/json_schema.md`. All payloads are `application/json`.

Threads. The service loop calls `publish_*`; these only decimate and append references to the
(immutable) estimates to bounded deques: O(1), no serialisation, no zenoh call, no lock. A worker
thread flushes every `batch_interval_s`: it serialises one message per drive and kind, then
puts them all in a tight loop, so zenoh sends a flush as one TCP batch and a subscriber wakes
once per flush, not once per message (half the receive CPU of a bare subscriber at 16 drives).
When the worker falls behind, the oldest queued estimates are dropped and counted
(`dropped`); params/status keep only the newest (`conflated`). The config and command
queryables run on zenoh's threads: `config_provider` and `command_handler` must be safe to call
from another thread (e.g. read a snapshot / put the command on the loop's own queue).
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Any, Callable, Iterable, Mapping

from fluxtrack.core.signals import Estimate
from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.publish import zenoh_payloads as payloads
from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot
from fluxtrack.runtime.zenoh_config import ZenohConfig, to_zenoh_config

log = logging.getLogger(__name__)

ConfigProvider = Callable[[int], Mapping[str, Any]]
CommandHandler = Callable[[int, dict[str, Any]], Mapping[str, Any] | None]


class _Drive:
    """Per-drive state. Hot-path fields are written by the loop thread only."""

    __slots__ = (
        "drive_id", "count", "t_last", "latest", "params", "status",
        "published", "declared", "pubs", "token", "queryables",
    )

    def __init__(self, drive_id: int) -> None:
        self.drive_id = drive_id
        self.count = 0                  # samples since the last one kept by decimation
        self.t_last = float("-inf")     # sample time of the last estimate kept by the rate limit
        self.latest: Estimate | None = None
        self.params: collections.deque = collections.deque(maxlen=1)
        self.status: collections.deque = collections.deque(maxlen=1)
        self.published = 0
        self.declared = False
        self.pubs: dict[str, Any] = {}
        self.token: Any = None
        self.queryables: list[Any] = []


class ZenohPublisher(Publisher):
    """One zenoh session for the whole service, entities per drive.

    settings: validated `ZenohConfig` (`zenoh_config_from_dict(table)`);
    drives: drive ids to declare at once (liveliness shows up before the first sample); other ids
        are declared by the worker the first time they are published;
    config_provider(drive_id) -> dict: the running configuration, for the config queryable;
    command_handler(drive_id, command) -> dict | None: receives validated commands (see
        `zenoh_payloads.validate_command`); may raise ValueError/ConfigError to reject one.
    session: an already open zenoh session to use (not closed by `close()`); default: open one.
    """

    def __init__(
        self,
        settings: ZenohConfig,
        drives: Iterable[int] = (),
        config_provider: ConfigProvider | None = None,
        command_handler: CommandHandler | None = None,
        session: Any = None,
    ) -> None:
        import zenoh

        self._zenoh = zenoh
        self.settings = settings
        self._prefix = settings.key_prefix
        self._decimation = settings.decimation
        # Minimum sample-time spacing; the 1e-6 slack absorbs float error on t = k*T_s.
        self._min_dt = (1.0 - 1e-6) / settings.max_rate_hz if settings.max_rate_hz > 0 else 0.0
        self._qmax = settings.queue_size
        self._queue: collections.deque = collections.deque(maxlen=settings.queue_size)
        self._config_provider = config_provider
        self._command_handler = command_handler if settings.commands else None
        self._drives: dict[int, _Drive] = {}
        self.dropped = 0        # estimates dropped from the full queue (loop thread)
        self.conflated = 0      # params/status replaced by a newer one before being sent
        self.put_errors = 0
        self.messages = 0
        self._closed = False
        self._lock = threading.Lock()   # declarations and close(), never on the hot path
        self._own_session = session is None
        if session is None:
            try:
                session = zenoh.open(to_zenoh_config(settings))
            except ConfigError:
                raise
            except Exception as exc:
                first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise ConfigError(f"zenoh: cannot open the session: {first.split(' at /')[0]}") from None
        self.session = session
        with self._lock:
            for d in drives:
                self._declare(self._slot(int(d)))
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="zenoh-publisher", daemon=True)
        self._worker.start()

    # ---- the service loop's side (cheap, never blocks) -------------------------------------

    def publish_estimate(self, drive_id: int, estimate: Estimate) -> None:
        d = self._drives.get(drive_id)
        if d is None:
            d = self._slot(drive_id)
        d.latest = estimate
        d.count += 1
        if d.count < self._decimation:
            return
        d.count = 0
        if self._min_dt:
            t = estimate.t
            if not t - d.t_last >= self._min_dt:   # too early, or t is NaN ...
                if not t < d.t_last:               # ... unless time went backwards (replay restart)
                    return
            d.t_last = t
        q = self._queue
        if len(q) == self._qmax:
            self.dropped += 1
        q.append((d, estimate))

    def publish_params(self, drive_id: int, estimate: Estimate) -> None:
        d = self._drives.get(drive_id) or self._slot(drive_id)
        if d.params:
            self.conflated += 1
        d.params.append(estimate)

    def publish_status(self, status: StatusSnapshot) -> None:
        d = self._drives.get(status.drive_id) or self._slot(status.drive_id)
        if d.status:
            self.conflated += 1
        d.status.append(status)

    # ---- counters, helpers ------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        return {
            "published": sum(d.published for d in list(self._drives.values())),
            "dropped": self.dropped,
            "conflated": self.conflated,
            "put_errors": self.put_errors,
            "messages": self.messages,
        }

    def published_by_drive(self) -> dict[int, int]:
        """Estimates put on zenoh so far, per drive (what a subscriber should have received)."""
        return {d.drive_id: d.published for d in list(self._drives.values())}

    def key(self, drive_id: int, leaf: str) -> str:
        return f"{self._prefix}/{int(drive_id)}/{leaf}"

    def matched(self, drive_id: int, kind: str = "estimate") -> bool:
        """Whether a subscriber for this drive's `kind` messages is known (False if undeclared)."""
        d = self._drives.get(drive_id)
        pub = d.pubs.get(kind) if d is not None else None
        return bool(pub is not None and pub.matching_status)

    def flush(self) -> None:
        """Send what is queued now (the worker does this every batch_interval_s)."""
        with self._lock:
            if not self._closed:
                self._flush()

    # ---- declarations ------------------------------------------------------------------------

    def _slot(self, drive_id: int) -> _Drive:
        if isinstance(drive_id, bool) or not isinstance(drive_id, int) or drive_id < 0:
            raise ValueError(f"drive id must be a non-negative int, got {drive_id!r}")
        d = self._drives.get(drive_id)
        if d is None:
            d = _Drive(drive_id)
            self._drives[drive_id] = d   # a single dict store: atomic for the worker's reads
        return d

    def _declare(self, d: _Drive) -> None:
        # Called with self._lock held (from __init__ or the worker), never from the loop.
        z = self._zenoh
        if d.declared or self._closed:
            return
        s = self.session
        for kind in ("estimate", "params", "status"):
            d.pubs[kind] = s.declare_publisher(
                self.key(d.drive_id, kind),
                encoding=z.Encoding.APPLICATION_JSON,
                congestion_control=z.CongestionControl.DROP,
            )
        d.token = s.liveliness().declare_token(self.key(d.drive_id, "alive"))
        d.queryables.append(
            s.declare_queryable(self.key(d.drive_id, "config"), lambda q, d=d: self._on_config(d, q))
        )
        if self._command_handler is not None:
            d.queryables.append(
                s.declare_queryable(self.key(d.drive_id, "command"), lambda q, d=d: self._on_command(d, q))
            )
        d.declared = True

    # ---- queryables (zenoh threads) ----------------------------------------------------------

    def _on_config(self, d: _Drive, query: Any) -> None:
        z = self._zenoh
        try:
            body: dict[str, Any] = {"v": payloads.SCHEMA_VERSION, "drive": d.drive_id}
            body["config"] = payloads.sanitize(self._config_provider(d.drive_id)) if self._config_provider else {}
            latest = d.latest
            body["params"] = payloads.params_record(d.drive_id, latest) if latest is not None else None
            body["estimate"] = payloads.estimate_record(latest) if latest is not None else None
            body["zenoh"] = payloads.sanitize(self.settings.as_dict())
            body["zenoh"]["counters"] = self.counters()
            query.reply(query.key_expr, payloads.dumps(body), encoding=z.Encoding.APPLICATION_JSON)
        except Exception as exc:  # never let a provider bug kill zenoh's thread silently
            log.warning("zenoh config query for drive %d failed: %s", d.drive_id, exc)
            query.reply_err(_one_line(f"config unavailable: {exc}"), encoding=z.Encoding.TEXT_PLAIN)

    def _on_command(self, d: _Drive, query: Any) -> None:
        z = self._zenoh
        payload = query.payload
        try:
            cmd = payloads.validate_command(payload.to_bytes() if payload is not None else None)
        except ValueError as exc:
            query.reply_err(_one_line(str(exc)), encoding=z.Encoding.TEXT_PLAIN)
            return
        try:
            result = self._command_handler(d.drive_id, cmd) if self._command_handler else None
        except Exception as exc:  # ConfigError is a ValueError; anything else is reported too
            query.reply_err(_one_line(f"{cmd['cmd']} command rejected: {exc}"), encoding=z.Encoding.TEXT_PLAIN)
            return
        body = {"v": payloads.SCHEMA_VERSION, "ok": True, "drive": d.drive_id, "command": cmd,
                "result": payloads.sanitize(result or {})}
        query.reply(query.key_expr, payloads.dumps(body), encoding=z.Encoding.APPLICATION_JSON)

    # ---- worker --------------------------------------------------------------------------------

    def _run(self) -> None:
        interval = self.settings.batch_interval_s
        while not self._stop.wait(interval):
            try:
                self.flush()
            except Exception as exc:  # keep publishing whatever happens to one message
                log.warning("zenoh publisher flush failed: %s", exc)

    def _put_all(self, out: list[tuple[_Drive, str, bytes]]) -> None:
        # Put in a tight loop, after all serialisation: zenoh packs what is queued back to back into
        # one TCP batch, so a flush of N drives wakes each subscriber about once, not N times.
        for d, kind, payload in out:
            try:
                d.pubs[kind].put(payload)
                self.messages += 1
            except Exception as exc:
                self.put_errors += 1
                log.debug("zenoh put on %s failed: %s", self.key(d.drive_id, kind), exc)

    def _flush(self) -> None:
        # Called with self._lock held. Drain the estimate queue into one batch per drive.
        q = self._queue
        batches: dict[_Drive, list[Estimate]] = {}
        for _ in range(len(q)):
            try:
                d, e = q.popleft()
            except IndexError:
                break
            batches.setdefault(d, []).append(e)
        dumps = payloads.dumps
        out: list[tuple[_Drive, str, bytes]] = []
        for d in list(self._drives.values()):
            if not d.declared:
                self._declare(d)
            ests = batches.get(d)
            if ests:
                d.published += len(ests)
                out.append((d, "estimate", dumps(payloads.estimate_batch(d.drive_id, ests, self.dropped))))
            try:
                e = d.params.popleft()
            except IndexError:
                pass
            else:
                out.append((d, "params", dumps(payloads.params_record(d.drive_id, e))))
            try:
                s = d.status.popleft()
            except IndexError:
                pass
            else:
                out.append((d, "status", dumps(payloads.status_record(s, self.counters()))))
        self._put_all(out)

    def close(self) -> None:
        """Flush what is queued, withdraw liveliness, undeclare everything; idempotent."""
        if self._closed:
            return
        self._stop.set()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout=2.0)
        with self._lock:
            if self._closed:
                return
            try:
                self._flush()
            finally:
                self._closed = True
                for d in self._drives.values():
                    for ent in [*d.queryables, d.token, *d.pubs.values()]:
                        if ent is not None:
                            try:
                                ent.undeclare()
                            except Exception:
                                pass
                    d.queryables.clear()
                    d.pubs.clear()
                    d.token = None
                if self._own_session:
                    try:
                        self.session.close()
                    except Exception:
                        pass

    def __enter__(self) -> "ZenohPublisher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    return " ".join(str(text).split())
