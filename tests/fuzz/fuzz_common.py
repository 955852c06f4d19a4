"""Shared strategies for the fuzz tests: arbitrary TOML-able values, mutations of valid dicts,
a small TOML writer (tomllib only reads), and the one-line-error assertion."""

from __future__ import annotations

import copy
import json
import math
import os
import string
from typing import Any

from hypothesis import strategies as st

from fluxtrack.core.errors import ConfigError

EXAMPLES = int(os.environ.get("FLUXTRACK_FUZZ_EXAMPLES", "150"))
"""Examples per fuzz test (raise it for a long run: FLUXTRACK_FUZZ_EXAMPLES=5000)."""

KEYS = st.one_of(st.sampled_from(["type", "n_p", "R_s", "L_s", "R_r", "L_r", "L_m", "J", "B", "psi_f", "T_s", "i_n",
                                  "u_n", "w_M_n", "tau_n", "machine", "rating", "sample", "id", "algorithm", "bus",
                                  "drive", "input", "publish", "zenoh", "log", "supervision", "tuning", "duration",
                                  "speed", "load", "steps", "ramps", "t", "value", "factor", "param", "noise", "seed",
                                  "message", "signal", "kind", "scale", "dbc", "level", "interface", "channel"]),
                 st.text(string.ascii_letters + "_", min_size=1, max_size=8))

SCALARS = st.one_of(
    st.integers(min_value=-2**63, max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["induction", "pmsm", "im-paper", "stf", "ekf", "phase", "alphabeta", "virtual", "", "../x.toml"]),
)
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(KEYS, inner, max_size=4)), max_leaves=10)


def assert_one_line(exc: ConfigError) -> None:
    msg = str(exc)
    assert msg and "\n" not in msg, repr(msg)


def _paths(d: Any, prefix=()):
    yield prefix
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated(draw, base: dict) -> dict:
    """`base` with 1..3 mutations: a value replaced, a key deleted, or a key added."""
    d = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        if not paths:
            break
        p = draw(st.sampled_from(paths))
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if op == "replace":
            parent[p[-1]] = draw(VALUES)
        elif op == "delete":
            del parent[p[-1]]
        elif isinstance(parent, dict):
            parent[draw(KEYS)] = draw(VALUES)
    return d


@st.composite
def mutated_once(draw, base: dict) -> tuple[dict, set[str]]:
    """(`base` with one mutation, the names an error about it must mention): a value replaced
    (the names on its path), a key deleted (that key) or a key added (that key)."""
    d = copy.deepcopy(base)
    p = draw(st.sampled_from([p for p in _paths(d) if p]))
    parent = d
    for k in p[:-1]:
        parent = parent[k]
    op = draw(st.sampled_from(["replace", "delete", "add"] if isinstance(parent, dict) else ["replace", "delete"]))
    if op == "replace":
        parent[p[-1]] = draw(VALUES)
        names = {str(k) for k in p if isinstance(k, str)}
    elif op == "delete":
        del parent[p[-1]]
        names = {str(k) for k in p if isinstance(k, str)} if isinstance(p[-1], int) else {str(p[-1])}
    else:
        key = draw(KEYS.filter(lambda k: k not in parent))
        parent[key] = draw(VALUES)
        names = {key}
    return d, names


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are valid TOML basic-string escapes (\uXXXX aside from surrogates)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(d: dict) -> str:
    """Top-level keys as `key = value` lines, tables inline (good enough for fuzzing)."""
    return "\n".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in d.items()) + "\n"
