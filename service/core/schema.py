"""One declarative way to validate every TOML table fluxtrack reads (service config, machine,
scenario, tunings): a `Table` of `Key`s, each with its type, unit, range, default and doc.

`Table.check(data, where)` is the only validator of a table's keys: an unknown key, a missing
required key or a value of the wrong type or out of range is one `ConfigError` line naming the
table and key (`<where>.<key> must be <what>, got <value>`); the caller prefixes the file. What a
table cannot say key by key (relations between keys, files that must exist, names a DBC must
have) stays in the code that builds the runtime object, after the check.

The tables are module constants next to the code that uses them (`fluxtrack.runtime.config`,
`fluxtrack.runtime.inputs`, `fluxtrack.runtime.zenoh_config`, `fluxtrack.core.machines`,
`fluxtrack.sim_ecu.scenario`); `tests/runtime/test_config_doc.py` checks service/CONFIG.md
against them (every key documented, every documented key in a table, the same defaults).
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from typing import Any, Iterable, Mapping

from fluxtrack.core.errors import ConfigError


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()
"""Default of a key that must be given."""

KINDS = ("int", "float", "bool", "str", "table", "list", "any")
_PHRASE = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
           "table": "a table", "list": "a list", "any": "a value"}


@dataclass(frozen=True)
class Key:
    """One key of a table.

    kind: one of KINDS, or a tuple of them ("a string or a table"); default: the value when
    absent (REQUIRED: must be given; None: optional, no value); unit: SI unit ("" when none);
    gt/ge/lt/le: bounds of a number (exclusive/inclusive); choices: the allowed strings;
    doc: one line; doc_default: how the docs state a default that is not a literal (e.g.
    "machine" for a value taken from the machine file); expect: the "must be ..." phrase
    when the generated one would not say it well."""

    name: str
    kind: str | tuple[str, ...]
    default: Any = REQUIRED
    doc: str = ""
    unit: str = ""
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[str, ...] = ()
    doc_default: str | None = None
    expect: str | None = None

    def __post_init__(self) -> None:
        for k in self.kinds:
            if k not in KINDS:
                raise AssertionError(f"key {self.name}: unknown kind {k!r}")

    @property
    def kinds(self) -> tuple[str, ...]:
        return self.kind if isinstance(self.kind, tuple) else (self.kind,)

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def phrase(self) -> str:
        """What a valid value is, for the error message ("an integer >= 1", "one of a, b")."""
        if self.expect:
            return self.expect
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if len(self.kinds) > 1:
            return " or ".join(_PHRASE[k] for k in self.kinds)
        kind = self.kinds[0]
        if kind == "int":
            if self.ge is not None and self.le is not None:
                return f"an integer {_num(self.ge)}..{_num(self.le)}"
            return "an integer" + ("".join(f" {op} {_num(v)}" for op, v in self._bounds()) or "")
        if kind == "float":
            b = self._bounds()
            if b == [(">", 0)]:
                return "a positive number"
            if b == [(">=", 0)]:
                return "a non-negative number"
            if not b:
                return "a finite number"
            return "a number " + " and ".join(f"{op} {_num(v)}" for op, v in b)
        return _PHRASE[kind]

    def _bounds(self) -> list[tuple[str, float]]:
        return [(op, v) for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le)) if v is not None]

    def value(self, v: Any, where: str) -> Any:
        """`v` checked (an int stays an int, a float key gives a float); ConfigError otherwise."""
        for kind in self.kinds:
            ok, out = _convert(kind, v)
            if ok:
                break
        else:
            raise ConfigError(f"{where}.{self.name} must be {self.phrase()}, got {v!r}")
        if self.choices and out not in self.choices:
            raise ConfigError(f"{where}.{self.name} must be {self.phrase()}, got {v!r}")
        if isinstance(out, (int, float)) and not isinstance(out, bool):
            for op, bound in self._bounds():
                if not {">": out > bound, ">=": out >= bound, "<": out < bound, "<=": out <= bound}[op]:
                    raise ConfigError(f"{where}.{self.name} must be {self.phrase()}, got {v!r}")
        return out


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else repr(v)


def _convert(kind: str, v: Any) -> tuple[bool, Any]:
    if kind == "any":
        return True, v
    if kind == "bool":
        return isinstance(v, bool), v
    if kind == "int":
        return isinstance(v, int) and not isinstance(v, bool), v
    if kind == "float":
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        return ok, float(v) if ok else v
    if kind == "str":
        return isinstance(v, str), v
    if kind == "table":
        return isinstance(v, Mapping), v
    if kind == "list":
        return isinstance(v, list), v
    raise AssertionError(kind)


@dataclass(frozen=True)
class Table:
    """A TOML table: its name as the docs write it (`supervision.health`, `machine`), its keys.
    doc_keys=False: a table the docs describe in prose, not key by key. document=True: the
    top level of a file, whose keys are tables (messages say "table", name no table)."""

    name: str
    keys: tuple[Key, ...]
    doc: str = ""
    doc_keys: bool = True
    document: bool = False

    def __post_init__(self) -> None:
        names = [k.name for k in self.keys]
        if len(set(names)) != len(names):
            raise AssertionError(f"table {self.name}: duplicate key")

    def __getitem__(self, name: str) -> Key:
        for k in self.keys:
            if k.name == name:
                return k
        raise KeyError(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(k.name for k in self.keys)

    def defaults(self) -> dict[str, Any]:
        return {k.name: k.default for k in self.keys if not k.required}

    def check(self, data: Any, where: str | None = None, what: str | None = None,
              only: Iterable[str] | None = None) -> dict[str, Any]:
        """`data` validated: every key of the table, defaults filled in (None for an optional key
        without a default). where: the name in messages (default the table's); what: " for
        <what>" in the unknown/missing messages; only: check just these keys' values (the rest
        pass through unchecked: a caller that validates them itself)."""
        where = where or self.name
        if not isinstance(data, Mapping):
            raise ConfigError(f"[{where}] must be a table, got {data!r}")
        suffix = f" for {what}" if what else ""
        head, word = ("", "table") if self.document else (f"{where}: ", "key")
        extra = sorted(set(data) - set(self.names), key=str)
        if extra:
            raise ConfigError(f"{head}unknown {word} {extra[0]!r}{suffix} (expected one of {', '.join(sorted(self.names))})")
        out: dict[str, Any] = {}
        for k in self.keys:
            if k.name in data:
                if self.document and k.kinds == ("table",) and not isinstance(data[k.name], Mapping):
                    raise ConfigError(f"[{k.name}] must be a table, got {data[k.name]!r}")
                out[k.name] = k.value(data[k.name], where) if only is None or k.name in only else data[k.name]
            elif k.required:
                raise ConfigError(f"{head}missing {word} {'[' + k.name + ']' if self.document else repr(k.name)}{suffix}")
            else:
                out[k.name] = k.default
        return out

    @classmethod
    def from_dataclass(cls, name: str, dc: type, doc: str = "", skip: Iterable[str] = ()) -> "Table":
        """A table of a frozen dataclass's init fields (the tuning tables): the key set and
        defaults come from the class; the values are checked by the class's own validation."""
        keys = []
        for f in fields(dc):
            if not f.init or f.name in skip:
                continue
            default = f.default if f.default is not MISSING else REQUIRED
            keys.append(Key(f.name, "any", default if default is not REQUIRED else None, doc=str(f.type)))
        return cls(name, tuple(keys), doc=doc)


def toml_literal(v: Any) -> str:
    """A default as the docs write it (TOML literal)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, float):
        return _num(v) if v.is_integer() else repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k} = {toml_literal(x)}" for k, x in v.items()) + "}"
    return str(v)
