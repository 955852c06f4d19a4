"""Frame layouts derived from cantools' signal objects, and the Python source compiled from them.

Nothing here is written per message: `layout_of(message)` reads start bit, length, sign, byte
order, scale, offset and range of every signal from cantools, and `decode_source` /
`encode_source` turn a layout into straight-line Python (no loops, no dict lookups) that the
codec `exec`s once at load time. Two shapes:

- struct: every signal is byte aligned (8/16/32/64 bits, little endian) or lies inside one
  byte: one precompiled `struct.Struct` unpacks / packs the frame, nibbles are shifted out of
  their byte (the FD batch messages);
- int: otherwise the frame is one little-endian integer and each signal a shift, mask, sign
  extension and scale (the 13-bit classic DRIVE_SAMPLE).

Messages with big-endian or float signals or a multiplexer get no layout (None): the codec
serves them through cantools. The scaling is cantools' own arithmetic (raw * scale + offset;
round((phys - offset) / scale)), so the results are bit-for-bit cantools'.

Batches: signals named BASE_k (k = 0..K-1, the same BASEs for every k) are rows; a scalar
N_SAMPLES, if present, says how many rows are valid.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

import cantools.database.can as can_db

E2E_SIGNALS = ("CRC", "COUNTER")
COUNT_SIGNAL = "N_SAMPLES"
_ROW_RE = re.compile(r"^(?P<base>.+)_(?P<k>\d+)$")
_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


class LayoutError(ValueError):
    """The DBC breaks a rule the codec relies on (one-line message)."""


@dataclass(frozen=True)
class FieldLayout:
    """One signal: LSB bit `start` in little-endian numbering, `length` bits, cantools scaling.

    `minimum`/`maximum` are the physical saturation bounds: the DBC range clipped to what the
    raw bits can hold. `integer`: the conversion yields ints (scale and offset are integers).
    """

    name: str
    start: int
    length: int
    signed: bool
    scale: float | int
    offset: float | int
    minimum: float | int
    maximum: float | int
    integer: bool

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def aligned(self) -> bool:
        return self.start % 8 == 0 and self.length in (8, 16, 32, 64)

    @property
    def in_one_byte(self) -> bool:
        return self.start // 8 == (self.start + self.length - 1) // 8


@dataclass(frozen=True)
class MessageLayout:
    """A compiled view of one message (drive 0 ids; the codec offsets them)."""

    name: str
    frame_id: int
    length: int
    is_fd: bool
    e2e: bool
    fields: tuple[FieldLayout, ...]  # value signals: scalars, then rows (row-major)
    scalar_names: tuple[str, ...]
    row_names: tuple[str, ...]  # per-row signal bases; () when not a batch
    n_rows: int
    shape: str  # "struct" or "int"

    @property
    def signal_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    @property
    def has_count(self) -> bool:
        return bool(self.row_names) and COUNT_SIGNAL in self.scalar_names


def e2e_header(message: can_db.Message) -> bool:
    """True when the message carries the P01 header (CRC 0|8, COUNTER 8|4); error if misplaced."""
    names = {s.name: s for s in message.signals}
    if "CRC" not in names and "COUNTER" not in names:
        return False
    crc, ctr = names.get("CRC"), names.get("COUNTER")
    ok = (crc is not None and ctr is not None
          and crc.start == 0 and crc.length == 8 and crc.byte_order == "little_endian"
          and ctr.start == 8 and ctr.length == 4 and ctr.byte_order == "little_endian"
          and not crc.is_signed and not ctr.is_signed and not crc.multiplexer_ids and not ctr.multiplexer_ids)
    if not ok:
        raise LayoutError(f"{message.name}: the E2E header must be CRC at 0|8 and COUNTER at 8|4, little endian")
    return True


def _field(sig: can_db.Signal) -> FieldLayout:
    scale, offset = sig.scale, sig.offset
    integer = isinstance(scale, int) and isinstance(offset, int)
    raw_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    raw_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    ends = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
    lo = ends[0] if sig.minimum is None else max(sig.minimum, ends[0])
    hi = ends[1] if sig.maximum is None else min(sig.maximum, ends[1])
    return FieldLayout(sig.name, sig.start, sig.length, sig.is_signed, scale, offset, lo, hi, integer)


def layout_of(message: can_db.Message) -> MessageLayout | None:
    """The compiled layout of `message`, or None when the fast path does not apply."""
    e2e = e2e_header(message)
    sigs = [s for s in message.signals if not (e2e and s.name in E2E_SIGNALS)]
    if message.is_multiplexed() or any(s.byte_order != "little_endian" or s.is_float for s in sigs):
        return None
    fields = [_field(s) for s in sigs]
    scalars, rows = [], {}
    for f in fields:
        m = _ROW_RE.match(f.name)
        if m:
            rows.setdefault(int(m["k"]), []).append((m["base"], f))
        else:
            scalars.append(f)
    row_names: tuple[str, ...] = ()
    ordered = list(fields)
    if rows:
        bases = [tuple(b for b, _ in rows[k]) for k in sorted(rows)]
        if sorted(rows) == list(range(len(rows))) and len(rows) >= 2 and len(set(bases)) == 1:
            row_names = bases[0]
            ordered = scalars + [f for k in range(len(rows)) for _, f in rows[k]]
        else:  # not a regular batch: plain signals that happen to end in digits
            scalars = fields
    shape = "struct" if all(f.aligned or f.in_one_byte for f in fields) else "int"
    return MessageLayout(
        name=message.name, frame_id=message.frame_id, length=message.length, is_fd=message.is_fd,
        e2e=e2e, fields=tuple(ordered), scalar_names=tuple(f.name for f in scalars),
        row_names=row_names, n_rows=len(rows) if row_names else 0, shape=shape,
    )


# ---------------------------------------------------------------- source generation

def _scaled(f: FieldLayout, raw: str) -> str:
    """cantools' raw_to_scaled: raw * scale + offset (ints stay ints for integer conversions)."""
    if f.integer and f.scale == 1 and f.offset == 0:
        return raw
    expr = f"{raw} * {f.scale!r}"
    if f.offset != 0 or f.scale < 0:  # + 0 only matters for -0.0
        expr += f" + {f.offset!r}"
    return f"({expr})"


def _sign(f: FieldLayout, raw: str) -> str:
    if not f.signed:
        return raw
    h = 1 << (f.length - 1)
    return f"(({raw} ^ {h}) - {h})"


def _struct_plan(lay: MessageLayout) -> tuple[str, list[tuple[str, int | FieldLayout]]]:
    """struct format and, per item, ('field', f) for aligned fields or ('byte', index)."""
    items: dict[int, tuple[str, int | FieldLayout]] = {}
    codes: dict[int, tuple[str, int]] = {}
    for f in lay.fields:
        if f.aligned:
            b = f.start // 8
            codes[b] = (_STRUCT_CODES[(f.length, f.signed)], f.length // 8)
            items[b] = ("field", f)
        else:
            b = f.start // 8
            codes[b] = ("B", 1)
            items[b] = ("byte", b)
    if lay.e2e:
        codes.setdefault(1, ("B", 1))
        items.setdefault(1, ("byte", 1))
    fmt, pos, plan = "<", 0, []
    for b in sorted(codes):
        if b < pos:
            raise LayoutError(f"{lay.name}: signals overlap at byte {b}")
        fmt += "x" * (b - pos) + codes[b][0]
        pos = b + codes[b][1]
        plan.append(items[b])
    fmt += "x" * (lay.length - pos)
    return fmt, plan


TABLE_BITS = 13
"""Signals up to this many bits that need scaling decode through a lookup table (one subscript
instead of sign extension and scaling; at most 2^13 floats per distinct table)."""


def scale_table(f: FieldLayout) -> tuple[float | int, ...]:
    """Physical value of every raw bit pattern of `f`, computed with cantools' arithmetic."""
    return _table(f.length, f.signed, f.scale, f.offset)


@functools.lru_cache(maxsize=64)
def _table(length: int, signed: bool, scale: float | int, offset: float | int) -> tuple[float | int, ...]:
    h = 1 << (length - 1)
    raws = [((r ^ h) - h) if signed else r for r in range(1 << length)]
    if offset == 0 and scale > 0:  # as _scaled: + 0 only matters for -0.0
        return tuple(r * scale for r in raws)
    return tuple(r * scale + offset for r in raws)


def _lookup(f: FieldLayout, raw: str, tables: dict[str, tuple] | None) -> str:
    """Table subscript for small scaled fields (when `tables` collects them), else arithmetic."""
    if tables is None or f.length > TABLE_BITS or (f.integer and f.scale == 1 and f.offset == 0):
        return _scaled(f, _sign(f, raw))
    key = f"_T_{f.length}_{int(f.signed)}_{f.scale!r}_{f.offset!r}"
    name = "_T" + str(abs(hash(key)))
    tables.setdefault(name, scale_table(f))
    return f"{name}[{raw}]"


def decode_source(lay: MessageLayout, tables: dict[str, tuple] | None = None
                  ) -> tuple[list[str], str | None, str, str]:
    """(statement lines computing locals from `data`, struct format or None, values expr, rows expr).

    The lines read only `data` (and `_unpack` / `_from_bytes` from the enclosing scope). With
    `tables` (a dict), small scaled fields decode through lookup tables, which are added to it
    under the names the expressions use.
    """
    exprs: dict[str, str] = {}
    lines: list[str] = []
    fmt = None
    if lay.shape == "struct":
        fmt, plan = _struct_plan(lay)
        names = []
        for kind, item in plan:
            if kind == "field":
                assert isinstance(item, FieldLayout)
                names.append(f"s_{item.name}")
                exprs[item.name] = _scaled(item, f"s_{item.name}")
            else:
                names.append(f"b{item}")
        lines.append(f"{', '.join(names)}, = _unpack(data)")
        for f in lay.fields:
            if not f.aligned:
                raw = f"((b{f.start // 8} >> {f.start % 8}) & {f.mask})"
                exprs[f.name] = _lookup(f, raw, tables)
    else:
        lines.append("v = _from_bytes(data, 'little')")
        top = 8 * lay.length
        for f in lay.fields:  # the top field needs no mask
            raw = f"(v >> {f.start})" if f.start + f.length == top else f"((v >> {f.start}) & {f.mask})"
            exprs[f.name] = _lookup(f, raw, tables)
    scalars = [exprs[n] for n in lay.scalar_names]
    values = "(" + "".join(e + ", " for e in scalars) + ")"
    if not lay.row_names:
        return lines, fmt, values, "None"
    per = len(lay.row_names)
    row_fields = lay.fields[len(lay.scalar_names):]
    rows = []
    for k in range(lay.n_rows):
        rows.append("(" + "".join(exprs[f.name] + ", " for f in row_fields[k * per:(k + 1) * per]) + ")")
    return lines, fmt, values, "(" + "".join(r + ", " for r in rows) + ")"


def _pyname(i: int) -> str:
    return f"a{i}"


def encode_source(lay: MessageLayout, func: str, counter: str, epilogue: list[str]) -> tuple[str, str | None]:
    """Source of `def <func>(a0, a1, ...)` that packs a frame into the local `buf`, then runs `epilogue`.

    `counter` (an expression) goes into the low nibble of byte 1 (the codec puts the previous
    counter there and lets e2e_p01_protect increment it). Values are saturated to the field
    bounds (the count is the local `n`), then rounded like cantools' scaled_to_raw. A NaN raises
    ValueError naming the message. Names used from the enclosing scope: _round, _bytearray,
    _pack_into.
    """
    args = [_pyname(i) for i in range(len(lay.fields))]
    body = [f"def {func}({', '.join(args)}):", "    n = 0"]
    raws: dict[str, str] = {}
    for a, f in zip(args, lay.fields):
        body += [f"    if {a} > {f.maximum!r}:", f"        {a} = {f.maximum!r}", "        n += 1",
                 f"    elif {a} < {f.minimum!r}:", f"        {a} = {f.minimum!r}", "        n += 1"]
        x = a if f.offset == 0 else f"({a} - {f.offset!r})"
        raws[f.name] = x if (f.integer and f.scale == 1) else f"{x} / {f.scale!r}"
    body.append("    try:")
    for a, f in zip(args, lay.fields):
        body.append(f"        r_{a} = _round({raws[f.name]})")
    msg = f"{lay.name}: cannot encode a NaN ({', '.join(lay.signal_names)})"
    body += ["    except ValueError:", f"        raise ValueError({msg!r}) from None"]
    rname = {f.name: f"r_{a}" for a, f in zip(args, lay.fields)}
    fmt = None
    if lay.shape == "struct":
        fmt, plan = _struct_plan(lay)
        parts = []
        for kind, item in plan:
            if kind == "field":
                assert isinstance(item, FieldLayout)
                parts.append(rname[item.name])
            else:
                terms = [f"({counter})"] if (lay.e2e and item == 1) else []
                terms += [f"(({rname[f.name]} & {f.mask}) << {f.start % 8})"
                          for f in lay.fields if not f.aligned and f.start // 8 == item]
                parts.append(" | ".join(terms) or "0")
        body += [f"    buf = _bytearray({lay.length})", f"    _pack_into(buf, 0, {', '.join(parts)})"]
    else:
        terms = [f"(({counter}) << 8)"] if lay.e2e else []
        terms += [f"(({rname[f.name]} & {f.mask}) << {f.start})" for f in lay.fields]
        body.append(f"    buf = _bytearray(({' | '.join(terms)}).to_bytes({lay.length}, 'little'))")
    body += ["    " + line for line in epilogue]
    return "\n".join(body) + "\n", fmt
