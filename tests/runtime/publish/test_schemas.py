"""The JSON schemas (fluxtrack.runtime.publish.schemas) agree with json_schema.md and with the real
payloads of zenoh_payloads: every field the document names is in a schema, every payload
validates, and the schema names no field the payloads never carry."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import can
import pytest

from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference
from fluxtrack.runtime.publish import schemas, zenoh_payloads as P
from fluxtrack.runtime.publish.base import StatusSnapshot

DOC = Path(schemas.__file__).with_name("json_schema.md").read_text()
_TYPES = {"number": (int, float), "integer": int, "string": str, "boolean": bool, "object": dict, "array": list,
          "null": type(None)}


def validate(value, schema, where="$"):
    """The subset of JSON Schema the fluxtrack schemas use: type, enum, properties, required,
    additionalProperties, items, minimum/maximum."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        ok = any(isinstance(value, _TYPES[t]) and not (t in ("number", "integer") and isinstance(value, bool))
                 for t in types)
        assert ok, f"{where}: {value!r} is not {types}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        assert value >= schema.get("minimum", -math.inf) and value <= schema.get("maximum", math.inf), where
    if isinstance(value, dict):
        for r in schema.get("required", ()):
            assert r in value, f"{where}: missing {r!r}"
        props = schema.get("properties", {})
        for k, v in value.items():
            if k in props:
                validate(v, props[k], f"{where}.{k}")
            elif "additionalProperties" in schema:
                validate(v, schema["additionalProperties"], f"{where}.{k}")
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            validate(v, schema["items"], f"{where}[{i}]")


def doc_examples() -> dict[str, dict]:
    blocks = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", DOC, re.S) if "..." not in b]
    return {"estimate": blocks[0], "params": blocks[1], "status": blocks[2]}


def table_fields(section: str) -> set[str]:
    """Backticked names in the first column of the field tables of one `## section`."""
    text = DOC.split(f"## {section}")[1].split("\n## ")[0]
    out = set()
    for line in text.splitlines():
        if line.startswith("|") and not line.startswith("|---") and not line.startswith("| field"):
            out |= set(re.findall(r"`([A-Za-z_]+)`", line.split("|")[1]))
    return out


ESTIMATE = Estimate(t=0.25, seq=2500, w_M=78.5, w_m=157.0, theta_e=-2.91, psi_r_ab=(-0.9, -0.21), tau_L=4.2,
                    R_s=1.54, L_s=0.1004, J=0.15, lam=1.0, nis=1.8, state=EstimatorState.VALID,
                    speed_ref=SpeedReference.ESTIMATE)


def test_the_documented_examples_carry_exactly_the_schema_fields():
    ex = doc_examples()
    assert tuple(ex["estimate"]["samples"][0]) == schemas.ESTIMATE_FIELDS
    assert tuple(ex["params"]) == schemas.PARAMS_FIELDS
    assert tuple(ex["status"]) == (*schemas.STATUS_FIELDS, "zenoh")
    validate({**ex["estimate"]["samples"][0], "drive": 0}, schemas.ESTIMATE)
    validate(ex["params"], schemas.PARAMS)
    validate(ex["status"], schemas.STATUS)


def test_every_field_the_document_names_is_in_a_schema():
    est = table_fields("estimate") - {"dropped"}  # `dropped` is the batch envelope's, not a sample's
    assert est and est <= set(schemas.ESTIMATE["properties"]), est - set(schemas.ESTIMATE["properties"])
    health = table_fields("status")
    health_props = schemas.STATUS["properties"]["extra"]["properties"]["health"]["properties"]
    assert health and health <= set(health_props), health - set(health_props)
    for state in ("init", "converging", "valid", "degraded", "fault"):
        assert f"`{state}`" in DOC and state in schemas.ESTIMATE["properties"]["state"]["enum"]


@pytest.mark.parametrize("state", list(EstimatorState))
def test_real_payloads_validate_and_use_every_required_field(state):
    from dataclasses import replace

    e = replace(ESTIMATE, state=state)
    rec = P.estimate_record(e)
    assert tuple(rec) == schemas.ESTIMATE_FIELDS
    validate({**rec, "drive": 3}, schemas.ESTIMATE)
    nan = P.estimate_record(replace(e, w_M=math.nan))
    validate({**nan, "drive": 3}, schemas.ESTIMATE)  # null where NaN, state not valid
    assert nan["w_M"] is None and nan["state"] != "valid"
    par = P.params_record(3, e)
    assert tuple(par) == schemas.PARAMS_FIELDS
    validate(par, schemas.PARAMS)


def test_status_payload_validates():
    s = StatusSnapshot(2, 1.5, "valid", "stf-pso", "encoder", {"frames_in": 9600, "samples_lost": 0},
                       {"samples": 8000.0}, {"p50": 11.0, "p99": float("nan")},
                       {"tracking": True, "health": {"health": "ok", "reason": "", "algorithm": "stf-pso",
                                                     "nis_mean": None, "nis_band": [1.5, 2.5], "checks": 3}})
    rec = P.status_record(s, {"published": 1, "dropped": 0})
    assert set(rec) - {"zenoh"} == set(schemas.STATUS_FIELDS)
    validate({**rec, "alive": True}, schemas.STATUS)
    with pytest.raises(AssertionError):
        validate({**rec, "state": "sleeping"}, schemas.STATUS)  # the validator does reject


def test_can_frame_record_validates_and_keeps_the_bytes():
    m = can.Message(timestamp=12.5, arbitration_id=0x140, data=bytes([1, 2, 255, 0, 7, 8, 9, 10]), is_extended_id=False)
    rec = schemas.can_frame_record(m)
    assert tuple(rec) == schemas.CAN_FRAME_FIELDS
    validate(rec, schemas.CAN_FRAME)
    assert bytes(rec["data"]) == bytes(m.data) and rec["id"] == 0x140 and rec["dlc"] == 8


def test_topics_are_the_zenoh_keys_with_a_slash():
    assert schemas.topic("fluxtrack", 12, "status") == "/fluxtrack/12/status"
    assert [schemas.name(k) for k in schemas.KINDS] == ["fluxtrack.Estimate", "fluxtrack.Params", "fluxtrack.Status"]
    assert json.loads(schemas.schema_bytes("estimate")) == schemas.ESTIMATE
