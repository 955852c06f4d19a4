"""JSON payloads of the zenoh output, and validation of incoming commands.

The formats are documented in `service/runtime/publish/json_schema.md`; key names are stable.
JSON has no NaN: every non-finite number is written as null, and an estimate carrying one is
never marked valid (its state becomes "fault" unless it was still "init").
"""

from __future__ import annotations

import json
import math
from typing import Any, Iterable, Mapping

from fluxtrack.core.signals import ALGORITHM_IDS, Estimate, EstimatorState, SpeedReference
from fluxtrack.runtime.publish.base import StatusSnapshot

SCHEMA_VERSION = 1

# Machine parameters a `params` command may override, with their lower bound (exclusive unless 0).
OVERRIDABLE_PARAMS: dict[str, float] = {
    "R_s": 0.0, "L_s": 0.0, "R_r": 0.0, "L_r": 0.0, "L_m": 0.0, "psi_f": 0.0, "J": 0.0, "B": 0.0,
}
_NONNEG = {"B"}
COMMANDS = ("reset", "algorithm", "params")


def _num(x: Any) -> float | None:
    """A finite float, or None (JSON null) for NaN/inf/garbage."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _enum_name(value: Any, enum_type: type) -> str:
    try:
        return enum_type(int(value)).name.lower()
    except (TypeError, ValueError):
        return "unknown"


def estimate_record(e: Estimate) -> dict[str, Any]:
    """One estimate as a JSON-ready dict (no drive id: that is in the envelope)."""
    psi_a, psi_b = e.psi_r_ab
    psi_r = math.hypot(psi_a, psi_b) if math.isfinite(psi_a) and math.isfinite(psi_b) else math.nan
    rec: dict[str, Any] = {
        "t": _num(e.t),
        "seq": int(e.seq),
        "w_M": _num(e.w_M),
        "w_m": _num(e.w_m),
        "theta_e": _num(e.theta_e),
        "psi_r": _num(psi_r),
        "psi_r_alpha": _num(psi_a),
        "psi_r_beta": _num(psi_b),
        "tau_L": _num(e.tau_L),
        "lambda": _num(e.lam),
        "nis": _num(e.nis),
        "state": _enum_name(e.state, EstimatorState),
        "speed_ref": _enum_name(e.speed_ref, SpeedReference),
    }
    # The state speaks for all numbers of the record: one null and it is not valid.
    if rec["state"] != "init" and any(v is None for v in rec.values()):
        rec["state"] = "fault"
    return rec


def params_record(drive_id: int, e: Estimate) -> dict[str, Any]:
    """The parameter message: the parameters the estimator currently uses, plus tau_L, lambda and
    the inverter voltage error V_dt its model subtracts (V per phase; 0 where it has none)."""
    rec: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "drive": int(drive_id),
        "t": _num(e.t),
        "seq": int(e.seq),
        "R_s": _num(e.R_s),
        "L_s": _num(e.L_s),
        "J": _num(e.J),
        "tau_L": _num(e.tau_L),
        "lambda": _num(e.lam),
        "V_dt": _num(e.V_dt),
        "state": _enum_name(e.state, EstimatorState),
    }
    if rec["state"] != "init" and any(rec[k] is None for k in ("t", "R_s", "L_s", "J", "tau_L", "lambda", "V_dt")):
        rec["state"] = "fault"
    return rec


def sanitize(obj: Any) -> Any:
    """Deep copy with non-finite floats -> None, tuples -> lists, unknown objects -> str."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    try:  # numpy scalars and the like
        return sanitize(obj.item())
    except AttributeError:
        return str(obj)


def status_record(s: StatusSnapshot, publisher_counters: Mapping[str, int] | None = None) -> dict[str, Any]:
    rec = {
        "v": SCHEMA_VERSION,
        "drive": int(s.drive_id),
        "t": _num(s.t),
        "state": str(s.state),
        "algorithm": str(s.algorithm),
        "speed_ref": str(s.speed_ref),
        "counters": sanitize(s.counters),
        "rates": sanitize(s.rates),
        "latency_us": sanitize(s.latency_us),
        "extra": sanitize(s.extra),
    }
    if publisher_counters is not None:
        rec["zenoh"] = dict(publisher_counters)
    return rec


def estimate_batch(drive_id: int, estimates: Iterable[Estimate], dropped: int) -> dict[str, Any]:
    """The estimate message: every published sample since the last message of this drive."""
    return {
        "v": SCHEMA_VERSION,
        "drive": int(drive_id),
        "dropped": int(dropped),
        "samples": [estimate_record(e) for e in estimates],
    }


def dumps(obj: Any) -> bytes:
    # allow_nan=False: a NaN that slipped through is a bug, not a payload.
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def validate_command(payload: bytes | str | None) -> dict[str, Any]:
    """Parse and check one command; returns the normalised dict or raises ValueError (one line).

    {"cmd": "reset"}
    {"cmd": "algorithm", "name": "stf"}               name: a registered algorithm
    {"cmd": "params", "values": {"R_s": 1.5, ...}}    finite, > 0 (B >= 0)
    """
    if payload is None or len(payload) == 0:
        raise ValueError("empty command: send a JSON object such as {\"cmd\": \"reset\"}")
    try:
        cmd = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"command is not valid JSON: {str(exc).splitlines()[0]}") from None
    if not isinstance(cmd, dict):
        raise ValueError("command must be a JSON object")
    kind = cmd.get("cmd")
    if kind not in COMMANDS:
        raise ValueError(f"unknown cmd {kind!r}; expected one of {', '.join(COMMANDS)}")
    allowed = {"reset": {"cmd"}, "algorithm": {"cmd", "name"}, "params": {"cmd", "values"}}[kind]
    extra = sorted(set(cmd) - allowed)
    if extra:
        raise ValueError(f"{kind} command: unexpected key(s) {', '.join(map(repr, extra))}")
    if kind == "reset":
        return {"cmd": "reset"}
    if kind == "algorithm":
        name = cmd.get("name")
        if name not in ALGORITHM_IDS:
            raise ValueError(f"algorithm command: unknown name {name!r}; expected one of {', '.join(ALGORITHM_IDS)}")
        return {"cmd": "algorithm", "name": name}
    values = cmd.get("values")
    if not isinstance(values, dict) or not values:
        raise ValueError("params command: 'values' must be a non-empty object of parameter -> number")
    out: dict[str, float] = {}
    for key, value in values.items():
        if key not in OVERRIDABLE_PARAMS:
            raise ValueError(f"params command: unknown parameter {key!r}; expected one of {', '.join(OVERRIDABLE_PARAMS)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"params command: {key} must be a finite number, got {value!r}")
        if value < 0 or (value == 0 and key not in _NONNEG):
            raise ValueError(f"params command: {key} must be {'>= 0' if key in _NONNEG else '> 0'}, got {value!r}")
        out[key] = float(value)
    return {"cmd": "params", "values": out}
