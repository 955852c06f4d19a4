"""Structured logging for the service: one event per line, as JSON or key=value.

    log = setup_logging(level="info", fmt="kv", file="")   # "" = stderr
    event(log, "started", drive=0, interface="socketcan")

Events carry a name and fields; nothing on the per-frame hot path logs (supervision counts,
and a status event per drive is written every `report_interval_s`).
"""

from __future__ import annotations

import json
import logging
import sys
from typing import Any

LOGGER_NAME = "fluxtrack.serve"


class _Formatter(logging.Formatter):
    def __init__(self, fmt: str) -> None:
        super().__init__()
        self.fmt = fmt

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = {"ts": round(record.created, 6), "level": record.levelname.lower(),
                                  "event": getattr(record, "event", None) or record.getMessage()}
        extra = getattr(record, "fields", None)
        if extra:
            fields.update(extra)
        elif getattr(record, "event", None) is None:
            pass
        if record.exc_info:
            fields["error"] = " ".join(self.formatException(record.exc_info).split()[-6:])
        if self.fmt == "json":
            return json.dumps(fields, default=str, separators=(",", ":"))
        return " ".join(f"{k}={_kv(v)}" for k, v in fields.items())


def _kv(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, dict):
        return ",".join(f"{k}:{_kv(x)}" for k, x in v.items()) or "-"
    s = str(v)
    return json.dumps(s) if (not s or any(c in s for c in " =\"")) else s


def setup_logging(level: str = "info", fmt: str = "kv", file: str = "") -> logging.Logger:
    """Configure the service logger (idempotent: replaces its handlers)."""
    log = logging.getLogger(LOGGER_NAME)
    for h in list(log.handlers):
        log.removeHandler(h)
        h.close()
    handler: logging.Handler = logging.FileHandler(file, encoding="utf-8") if file else logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(fmt))
    log.addHandler(handler)
    log.setLevel(level.upper())
    log.propagate = False
    return log


def event(log: logging.Logger, name: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log one structured event."""
    if log.isEnabledFor(level):
        log.log(level, name, extra={"event": name, "fields": fields})


def flush(log: logging.Logger) -> None:
    for h in log.handlers:
        h.flush()


