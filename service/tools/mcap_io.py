"""MCAP in and out for the tools: the reader (the `mcap` package's), estimates from and to MCAP.

Files written by `fluxtrack serve --record x.mcap`, `fluxtrack foxglove --mcap`, `fluxtrack
monitor --mcap` and `fluxtrack replay --out x.mcap` share the topics and schemas of
`fluxtrack.runtime.publish.schemas` (writer: `fluxtrack.runtime.mcap_log`, or foxglove-sdk's).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.signals import EstimateBatch
from fluxtrack.runtime.mcap_log import McapLog, ns
from fluxtrack.runtime.publish import schemas


def read_messages(path: str | Path, topics: list[str] | None = None,
                  progress: Callable[[int], None] | None = None) -> Iterator[tuple[str, str, int, int, Any]]:
    """(topic, schema name, log time ns, publish time ns, decoded JSON) in log-time order.
    progress(bytes_read) is called now and then (for a progress bar)."""
    from mcap.reader import make_reader

    p = Path(path)
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    with fh:
        try:
            reader = make_reader(fh)
            it = reader.iter_messages(topics=topics)
            n = 0
            for schema, channel, message in it:
                if channel.message_encoding != "json":
                    continue
                n += 1
                if progress is not None and n % 4096 == 0:
                    progress(fh.tell())
                yield (channel.topic, schema.name if schema is not None else "", message.log_time,
                       message.publish_time, json.loads(message.data))
        except ConfigError:
            raise
        except Exception as exc:  # the mcap reader raises assorted errors on damaged files
            raise ConfigError(f"{p}: cannot read as MCAP: {' '.join(str(exc).split()) or type(exc).__name__}") from None


def topics_of(path: str | Path) -> dict[str, str]:
    """topic -> schema name, from the file's summary (or a full scan without one)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None:
        return {t: s for t, s, *_ in read_messages(path)}
    return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "")
            for c in summary.channels.values()}


def can_messages(path: str | Path) -> Iterator[Any]:
    """The raw frames of a `serve --record x.mcap` file (`/can`, fluxtrack.CanFrame) as python-can
    messages, for `fluxtrack replay x.mcap`."""
    import can

    for _, sname, _, _, m in read_messages(path, topics=[schemas.CAN_TOPIC]):
        if sname != schemas.name("can"):
            continue
        yield can.Message(timestamp=m["timestamp"], arbitration_id=m["id"], is_extended_id=m["is_extended"],
                          is_fd=m["is_fd"], is_error_frame=m["is_error"], is_remote_frame=m["is_remote"],
                          dlc=m["dlc"], data=bytes(m["data"]) if not m["is_remote"] else None)


_NUMERIC = [f for f in (*schemas.ESTIMATE_FIELDS, *schemas.ESTIMATE_ERROR_FIELDS) if f not in ("state", "speed_ref")]


def estimates_of(path: str | Path, drive: int | None = None, prefix: str = "fluxtrack",
                 progress: Callable[[int], None] | None = None) -> dict[int, dict[str, np.ndarray]]:
    """Per drive: the estimate fields as arrays (numbers as float, null as NaN; `state` as str),
    plus `log_time` (s)."""
    rows: dict[int, list[dict]] = {}
    for tp, sname, log_time, _, obj in read_messages(path, progress=progress):
        if sname != schemas.name("estimate") or not isinstance(obj, dict):
            continue
        d = obj.get("drive")
        if not isinstance(d, int) or (drive is not None and d != drive):
            continue
        obj["log_time"] = log_time * 1e-9
        rows.setdefault(d, []).append(obj)
    out: dict[int, dict[str, np.ndarray]] = {}
    for d, rs in rows.items():
        cols: dict[str, np.ndarray] = {}
        for f in (*_NUMERIC, "log_time"):
            if any(f in r for r in rs):
                cols[f] = np.array([math.nan if r.get(f) is None else float(r[f]) for r in rs])
        cols["state"] = np.array([str(r.get("state")) for r in rs])
        out[d] = cols
    return out


def write_estimates(path: str | Path, est: EstimateBatch, errors: Mapping[str, np.ndarray] | None = None,
                    drive: int = 0, prefix: str = "fluxtrack") -> int:
    """`fluxtrack replay --out x.mcap`: every estimate on `/<prefix>/<drive>/estimate` at log time t,
    with the error columns the schema knows (w_M_err, theta_e_err, psi_r_err_pct, tau_L_err);
    the params every 100 ms of sample time on `/params`. Returns the number of messages."""
    from fluxtrack.core.signals import Estimate
    from fluxtrack.runtime.publish import zenoh_payloads as payloads

    errs = {k: np.asarray(v, dtype=float) for k, v in (errors or {}).items() if k in schemas.ESTIMATE_ERROR_FIELDS}
    log = McapLog(path, "--out")
    try:
        t_est = schemas.topic(prefix, drive, "estimate")
        t_par = schemas.topic(prefix, drive, "params")
        next_params = -math.inf
        for k in range(len(est.t)):
            e = Estimate(t=float(est.t[k]), seq=k, w_M=float(est.w_M[k]), w_m=float(est.w_m[k]),
                         theta_e=float(est.theta_e[k]), psi_r_ab=(float(est.psi_r_ab[k, 0]), float(est.psi_r_ab[k, 1])),
                         tau_L=float(est.tau_L[k]), R_s=float(est.R_s[k]), L_s=float(est.L_s[k]), J=float(est.J[k]),
                         lam=float(est.lam[k]), nis=float(est.nis[k]),
                         state=int(est.state[k]), speed_ref=0)
            rec = payloads.estimate_record(e)
            rec["drive"] = drive
            for name, v in errs.items():
                rec[name] = float(v[k]) if math.isfinite(v[k]) else None
            log.write(t_est, "estimate", ns(e.t), rec)
            if e.t >= next_params:
                next_params = e.t + 0.1
                log.write(t_par, "params", ns(e.t), payloads.params_record(drive, e))
        return log.messages
    finally:
        log.close()
