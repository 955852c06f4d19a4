"""service/CONFIG.md against the schema tables that validate the service config: every declared
key is documented, every documented key is declared, and the defaults are the same."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

import pytest

from fluxtrack.core.schema import REQUIRED, Key, Table
from fluxtrack.runtime import config, inputs, zenoh_config

ROOT = Path(__file__).resolve().parents[2]
CONFIG_MD = ROOT / "service" / "CONFIG.md"
SCHEMA: dict[str, Table] = {t.name: t for t in (*config.TABLES, inputs.INPUT, inputs.INPUT_SPEED, zenoh_config.ZENOH)
                            if t.doc_keys}


def documented(text: str) -> dict[str, dict[str, str]]:
    """{table: {key: default cell}} from the `| key | default | meaning |` tables under the
    `## [table]` headings; a dotted key `a.b` under [t] is key b of table t.a."""
    out: dict[str, dict[str, str]] = {}
    table = None
    for line in text.splitlines():
        m = re.match(r"^## `\[+([\w.]+)\]+`", line)
        if m:
            table = m.group(1)
            continue
        if line.startswith("## "):
            table = None
        m = re.match(r"^\| `([\w.]+)` \| ([^|]*) \|", line)
        if m and table is not None:
            key, default = m.group(1), m.group(2).strip()
            t = table
            if "." in key:
                sub, key = key.rsplit(".", 1)
                t = f"{table}.{sub}"
            assert key not in out.setdefault(t, {}), f"[{t}] {key} documented twice"
            out[t][key] = default
    return out


DOC = documented(CONFIG_MD.read_text())


def _subtable(table: str, key: Key) -> bool:
    """A table-valued key documented under its own heading ([supervision.health], [input.speed])."""
    return key.kinds == ("table",) and f"{table}.{key.name}" in SCHEMA


def _same(cell: str, key: Key) -> bool:
    text = cell.replace("`", "").strip()
    if key.doc_default is not None:
        return text == key.doc_default.replace("`", "")
    if key.required:
        return text == "required"
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return False
    want = key.default
    if isinstance(want, float) or isinstance(value, float):
        return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isclose(value, want, rel_tol=1e-12)
    return value == want


def test_every_heading_with_a_key_table_is_a_schema_table():
    assert set(DOC) <= set(SCHEMA), sorted(set(DOC) - set(SCHEMA))
    assert {"drive", "input", "publish", "zenoh", "log", "supervision", "supervision.health"} <= set(DOC)


@pytest.mark.parametrize("name", sorted(SCHEMA))
def test_every_declared_key_is_documented_and_every_documented_key_declared(name):
    table = SCHEMA[name]
    declared = {k.name for k in table.keys if not _subtable(name, k)}
    doc = set(DOC.get(name, {}))
    assert declared - doc == set(), f"[{name}]: declared but not in CONFIG.md: {sorted(declared - doc)}"
    assert doc - declared == set(), f"[{name}]: in CONFIG.md but not declared: {sorted(doc - declared)}"


@pytest.mark.parametrize("name", sorted(SCHEMA))
def test_documented_defaults_are_the_declared_ones(name):
    table = SCHEMA[name]
    wrong = [(k.name, DOC[name][k.name], k.doc_default or k.default) for k in table.keys
             if k.name in DOC.get(name, {}) and not _same(DOC[name][k.name], k)]
    assert not wrong, f"[{name}] CONFIG.md default vs schema: {wrong}"


def test_declared_defaults_are_what_the_config_loads_to():
    """The schema defaults are the runtime defaults (one source): an empty table loads to them."""
    from fluxtrack.runtime.health import HealthConfig

    assert config.PublishConfig(**config.PUBLISH.check({})) == config.PublishConfig()
    assert config.LogConfig(**config.LOG.check({})) == config.LogConfig()
    sv = config.SUPERVISION.check({})
    del sv["health"]
    assert config.SupervisionConfig(**sv, health=HealthConfig()) == config.SupervisionConfig()
    h = config.HEALTH.check({})
    assert {k: v for k, v in h.items() if k not in ("enabled", "fallback")} == \
        {k: getattr(HealthConfig(), k) for k in h if k not in ("enabled", "fallback")}
    assert h["fallback"] == dict(HealthConfig().fallback)
    assert zenoh_config.zenoh_config_from_dict({}) == zenoh_config.ZenohConfig()
    z = zenoh_config.ZENOH.check({})
    assert {k: v for k, v in z.items() if v is not None} == \
        {k: getattr(zenoh_config.ZenohConfig(), k) for k, v in z.items() if v is not None}


def test_a_drift_would_be_found():
    """The check is not vacuous: a changed default or an undocumented key fails it."""
    key = config.PUBLISH["load"]
    assert _same(DOC["publish"]["load"], key)
    assert not _same(DOC["publish"]["load"], Key("load", "bool", False))
    assert not _same(DOC["supervision"]["coast_cycles"], Key("coast_cycles", "int", 11))
    text = CONFIG_MD.read_text().replace("| `late_cycles` |", "| `late_cyclez` |")
    assert "late_cyclez" in documented(text)["supervision"] and "late_cycles" not in documented(text)["supervision"]
