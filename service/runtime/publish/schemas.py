"""JSON schemas of what fluxtrack publishes, for Foxglove channels and MCAP files.

Written from `json_schema.md` (the zenoh payloads; the two are kept together here and
`tests/runtime/publish/test_schemas.py` checks that every field the document names is in the
schema and that real payloads carry exactly the schema's keys). One schema per topic kind:

    fluxtrack.Estimate   one estimate per message (a zenoh batch is split into its samples, each
                         logged at its sample time t) plus the drive id; optional error fields
                         where the source knows the truth (`fluxtrack replay` of a sim log)
    fluxtrack.Params     the `params` payload
    fluxtrack.Status     the `status` payload, plus `alive` (zenoh liveliness, added by the
                         Foxglove bridge and the monitor; a drive that went away is logged once
                         with `"alive": false, "state": "down"`)
    fluxtrack.CanFrame   one raw CAN frame (`fluxtrack serve --record x.mcap`)

Topics: `/<prefix>/<drive>/estimate`, `/params`, `/status` (the zenoh key with a leading slash),
and `/can` for raw frames.
"""

from __future__ import annotations

import json
from typing import Any

_NUM = {"type": ["number", "null"]}
_STATES = ["init", "converging", "valid", "degraded", "fault"]


def _obj(title: str, props: dict[str, Any], required: list[str], doc: str) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": doc,
            "type": "object", "properties": props, "required": required}


ESTIMATE_FIELDS = ("t", "seq", "w_M", "w_m", "theta_e", "psi_r", "psi_r_alpha", "psi_r_beta", "tau_L",
                   "lambda", "nis", "state", "speed_ref")
# optional, only where truth is known (replay of a log with SIM_TRUTH): estimate minus truth
ESTIMATE_ERROR_FIELDS = ("w_M_err", "theta_e_err", "psi_r_err_pct", "tau_L_err")

ESTIMATE = _obj("fluxtrack.Estimate", {
    "drive": {"type": "integer", "minimum": 0, "description": "drive id"},
    "t": {**_NUM, "description": "sample time t_k (s)"},
    "seq": {"type": "integer", "description": "sample counter"},
    "w_M": {**_NUM, "description": "mechanical speed (rad/s)"},
    "w_m": {**_NUM, "description": "electrical speed (rad/s)"},
    "theta_e": {**_NUM, "description": "electrical angle (rad), rotor (PMSM) or rotor flux (induction)"},
    "psi_r": {**_NUM, "description": "rotor flux magnitude (Wb)"},
    "psi_r_alpha": {**_NUM, "description": "rotor flux, alpha (Wb)"},
    "psi_r_beta": {**_NUM, "description": "rotor flux, beta (Wb)"},
    "tau_L": {**_NUM, "description": "load torque (N m)"},
    "lambda": {**_NUM, "description": "fading factor"},
    "nis": {**_NUM, "description": "normalised innovation squared"},
    "state": {"type": "string", "enum": _STATES},
    "speed_ref": {"type": "string", "enum": ["none", "encoder", "estimate", "unknown"]},
    "w_M_err": {**_NUM, "description": "w_M minus truth (rad/s), where truth exists"},
    "theta_e_err": {**_NUM, "description": "theta_e minus truth, wrapped (rad), where truth exists"},
    "psi_r_err_pct": {**_NUM, "description": "flux magnitude error (%), where truth exists"},
    "tau_L_err": {**_NUM, "description": "tau_L minus truth (N m), where truth exists"},
}, ["drive", *ESTIMATE_FIELDS], "One estimate of one drive (json_schema.md, estimate samples)")

PARAMS_FIELDS = ("v", "drive", "t", "seq", "R_s", "L_s", "J", "tau_L", "lambda", "V_dt", "state")
PARAMS = _obj("fluxtrack.Params", {
    "v": {"type": "integer"},
    "drive": {"type": "integer", "minimum": 0},
    "t": {**_NUM, "description": "sample time (s)"},
    "seq": {"type": "integer"},
    "R_s": {**_NUM, "description": "stator resistance in use (ohm)"},
    "L_s": {**_NUM, "description": "stator inductance in use (H)"},
    "J": {**_NUM, "description": "inertia in use (kg m^2)"},
    "tau_L": {**_NUM, "description": "load torque (N m)"},
    "lambda": {**_NUM, "description": "fading factor"},
    "V_dt": {**_NUM, "description": "inverter voltage error the model subtracts along the current (V per phase; 0: none modelled)"},
    "state": {"type": "string", "enum": _STATES},
}, list(PARAMS_FIELDS), "The parameters the estimator uses (json_schema.md, params)")

STATUS_FIELDS = ("v", "drive", "t", "state", "algorithm", "speed_ref", "counters", "rates", "latency_us", "extra")
_HEALTH = {"type": "object", "properties": {
    k: _NUM for k in ("nis_mean", "speed_err", "checks", "alarms", "resets", "fallbacks", "faults", "recoveries",
                      "skipped_after_gap", "nis_high", "nis_low", "cov_bad", "speed_mismatch", "not_converged")} | {
    "health": {"type": "string", "enum": ["ok", "degraded", "fallback", "fault"]},
    "reason": {"type": "string"}, "algorithm": {"type": "string"},
    "nis_band": {"type": "array", "items": _NUM}}}
STATUS = _obj("fluxtrack.Status", {
    "v": {"type": "integer"},
    "drive": {"type": "integer", "minimum": 0},
    "t": {**_NUM, "description": "wall time of the snapshot (s since the epoch)"},
    "state": {"type": "string", "enum": [*_STATES, "down"]},
    "algorithm": {"type": "string"},
    "speed_ref": {"type": "string"},
    "counters": {"type": "object", "additionalProperties": {"type": "integer"}},
    "rates": {"type": "object", "additionalProperties": _NUM},
    "latency_us": {"type": "object", "additionalProperties": _NUM},
    "extra": {"type": "object", "properties": {"tracking": {"type": "boolean"}, "last_reject": {"type": "string"},
                                               "health": _HEALTH}},
    "zenoh": {"type": "object", "additionalProperties": {"type": "integer"}},
    "alive": {"type": "boolean", "description": "zenoh liveliness of the drive (bridge/monitor)"},
}, ["v", "drive", "state"], "Health and counters of one drive (json_schema.md, status)")

CAN_FRAME_FIELDS = ("timestamp", "id", "is_extended", "is_fd", "is_error", "is_remote", "dlc", "data")
CAN_FRAME = _obj("fluxtrack.CanFrame", {
    "timestamp": {"type": "number", "description": "reception time from python-can (s)"},
    "id": {"type": "integer", "description": "arbitration id"},
    "is_extended": {"type": "boolean"},
    "is_fd": {"type": "boolean"},
    "is_error": {"type": "boolean"},
    "is_remote": {"type": "boolean"},
    "dlc": {"type": "integer"},
    "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255},
             "description": "payload bytes"},
}, list(CAN_FRAME_FIELDS), "One received CAN frame, as python-can delivered it")

BY_KIND: dict[str, dict[str, Any]] = {"estimate": ESTIMATE, "params": PARAMS, "status": STATUS, "can": CAN_FRAME}
KINDS = ("estimate", "params", "status")  # per drive
CAN_TOPIC = "/can"


def topic(prefix: str, drive: int, kind: str) -> str:
    """Foxglove / MCAP topic of a drive's messages: the zenoh key with a leading slash."""
    return f"/{prefix}/{int(drive)}/{kind}"


def schema_bytes(kind: str) -> bytes:
    return json.dumps(BY_KIND[kind], separators=(",", ":")).encode()


def name(kind: str) -> str:
    return BY_KIND[kind]["title"]


def can_frame_record(msg: Any) -> dict[str, Any]:
    """A python-can Message as a `fluxtrack.CanFrame` dict."""
    return {"timestamp": float(msg.timestamp), "id": int(msg.arbitration_id), "is_extended": bool(msg.is_extended_id),
            "is_fd": bool(msg.is_fd), "is_error": bool(msg.is_error_frame), "is_remote": bool(msg.is_remote_frame),
            "dlc": int(msg.dlc), "data": list(bytes(msg.data))}
