"""Input mapping: which CAN messages and signals carry the estimator's inputs, and how to
turn them into `Sample`s (stationary-frame current and voltage, SI units).

The `[input]` table of the service configuration (documented key by key in service/CONFIG.md)::

    [input]
    dbc   = []                 # DBC file(s); [] = the built-in dbc/fluxtrack.dbc (fast codec path)
    T_s   = 1e-4               # optional: sample period (s); default: the machine file's [sample] T_s
    align = "counter"          # "counter" | "timestamp" | "arrival" (see below)
    counter = { DRIVE_SAMPLE = "COUNTER" }  # align = "counter": counter signal per message
    counter_modulo = 15        # counter wraps to 0 at this value (default: 2**bits of the signal)
    timestamp_tolerance_s = 5e-5   # align = "timestamp": parts of one sample within this (default T_s/2)

    [input.current]            # kind = "phase": a, b[, c] (c omitted: i_c = -i_a - i_b)
    kind = "phase"             #      = "alphabeta": alpha, beta
    a = { message = "DRIVE_SAMPLE", signal = "I_A" }          # optional scale = 1.0, sign = 1
    b = { message = "DRIVE_SAMPLE", signal = "I_B" }

    [input.voltage]            # kind = "alphabeta" | "phase" (a, b, c) | "duty" (a, b, c + u_dc)
    kind  = "alphabeta"
    alpha = { message = "DRIVE_SAMPLE", signal = "U_ALPHA" }
    beta  = { message = "DRIVE_SAMPLE", signal = "U_BETA" }
    # u_dc = 560.0  or  u_dc = { message = "...", signal = "..." }   (kind = "duty" only)

    [input.speed]              # optional encoder speed for the PSO speed reference (mechanical rad/s)
    w_M = { message = "DRIVE_ENCODER", signal = "W_M" }

    [input.e2e]                # foreign DBC only: messages protected by AUTOSAR E2E profile 1
    INV_CURRENTS = { data_id = 0x123 }   # optional data_id (default: the frame id), data_id_mode

Every signal reference may carry `scale` and `sign`: SI value = DBC physical value * scale * sign
(e.g. a current in mA with inverted sign: scale = 0.001, sign = -1).

Conversions (amplitude-invariant Clarke, `fluxtrack.core.transforms`):
  phase currents:  i_alpha = i_a, i_beta = (i_a + 2 i_b)/sqrt(3); with c given, i_a, i_b are first
                   made zero-sequence free: i_x - (i_a + i_b + i_c)/3.
  phase voltages:  u_alpha = (2 u_a - u_b - u_c)/3, u_beta = (u_b - u_c)/sqrt(3).
  duty cycles:     d_x in 0..1 per phase over the sample period; phase voltage
                   u_x = (d_x - (d_a + d_b + d_c)/3) * U_DC, then the phase-voltage Clarke above
                   (the common-mode part never reaches a star-connected machine).

Alignment, when the inputs come from more than one message:
  counter    each message carries a sample counter (signal named per message); the parts with the
             same counter value form one sample; gaps are detected from the counter.
  timestamp  parts whose receive timestamps lie within `timestamp_tolerance_s` of the first part
             form one sample; the sample number is round((t - t_0)/T_s), so gaps are detected from time.
  arrival    a sample is complete when the message carrying current `a` (alpha) arrives; the other
             parts contribute their latest values; no gap detection beyond supervision timeouts.

The built-in DBC goes through the compiled codec (dbc/codec.py, E2E always on); a foreign DBC goes
through cantools decoding (slower) with optional E2E P01 checks per message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import REQUIRED, Key, Table
from fluxtrack.core.transforms import clarke, clarke3
from fluxtrack.dbc import DBC_DIR
from fluxtrack.dbc.e2e import COUNTER_MODULO, CounterSupervisor, E2EStatus, RejectKind, check_any_counter

DEFAULT_DBC = DBC_DIR / "fluxtrack.dbc"
DEFAULT_DBCS = (DEFAULT_DBC, DEFAULT_DBC.with_name("fluxtrack_fd.dbc"))
ALIGN_MODES = ("counter", "timestamp", "arrival")
CURRENT_KINDS = {"phase": ("a", "b", "c"), "alphabeta": ("alpha", "beta")}
VOLTAGE_KINDS = {"alphabeta": ("alpha", "beta"), "phase": ("a", "b", "c"), "duty": ("a", "b", "c")}


@dataclass(frozen=True)
class SignalRef:
    """One input signal: SI value = DBC physical value * scale * sign."""

    message: str
    signal: str
    scale: float = 1.0
    sign: float = 1.0

    @property
    def gain(self) -> float:
        return self.scale * self.sign


@dataclass(frozen=True)
class E2ECheck:
    """AUTOSAR E2E profile 1 on a foreign message: CRC in byte 0, counter in the low nibble of byte 1.
    data_id None: the frame id on the wire."""

    data_id: int | None = None
    data_id_mode: str = "both"


@dataclass(frozen=True)
class InputMapping:
    """The `[input]` table, validated (see the module docstring for each field)."""

    dbc: tuple[Path, ...] = ()
    T_s: float | None = None
    align: str = "counter"
    counter: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({"DRIVE_SAMPLE": "COUNTER"}))
    counter_modulo: int | None = None
    timestamp_tolerance_s: float | None = None
    current_kind: str = "phase"
    current: Mapping[str, SignalRef] = field(default_factory=lambda: MappingProxyType({
        "a": SignalRef("DRIVE_SAMPLE", "I_A"), "b": SignalRef("DRIVE_SAMPLE", "I_B")}))
    voltage_kind: str = "alphabeta"
    voltage: Mapping[str, SignalRef] = field(default_factory=lambda: MappingProxyType({
        "alpha": SignalRef("DRIVE_SAMPLE", "U_ALPHA"), "beta": SignalRef("DRIVE_SAMPLE", "U_BETA")}))
    u_dc: SignalRef | float | None = None
    w_M: SignalRef | None = None
    e2e: Mapping[str, E2ECheck] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def builtin(self) -> bool:
        """True when the inputs come from the built-in fluxtrack DBC (fast codec path)."""
        return not self.dbc

    def refs(self) -> list[SignalRef]:
        """Every signal the mapping reads (current, voltage, u_dc, speed)."""
        out = list(self.current.values()) + list(self.voltage.values())
        if isinstance(self.u_dc, SignalRef):
            out.append(self.u_dc)
        if self.w_M is not None:
            out.append(self.w_M)
        return out

    def sample_messages(self) -> tuple[str, ...]:
        """Messages that make up one sample (encoder speed excluded: it is attached as latest)."""
        names: list[str] = []
        for r in self.refs():
            if r is self.w_M:
                continue
            if r.message not in names:
                names.append(r.message)
        return tuple(names)

    def trigger_message(self) -> str:
        """The message whose arrival completes a sample in `arrival` mode."""
        first = "a" if self.current_kind == "phase" else "alpha"
        return self.current[first].message


# ----------------------------------------------------------------------------- parsing

INPUT = Table("input", (
    Key("dbc", ("str", "list"), [], "DBC file(s); [] the built-in fluxtrack DBCs", expect="a path or a list of paths"),
    Key("T_s", "float", None, "sample period", unit="s", gt=0, lt=1, doc_default="machine"),
    Key("align", "str", "counter", "how the parts of one sample are joined", choices=ALIGN_MODES),
    Key("counter", "table", None, "the counter signal of each sample message",
        doc_default='{DRIVE_SAMPLE = "COUNTER"}', expect='a table { MESSAGE = "COUNTER_SIGNAL" }'),
    Key("counter_modulo", "int", None, "the counter wraps to 0 at this value", ge=3, doc_default="2^bits"),
    Key("timestamp_tolerance_s", "float", None, "align = timestamp: parts within this form one sample",
        unit="s", gt=0, doc_default="T_s/2"),
    Key("current", "table", None, "the current signals", doc_default="DRIVE_SAMPLE I_A, I_B"),
    Key("voltage", "table", None, "the voltage signals", doc_default="DRIVE_SAMPLE U_ALPHA, U_BETA"),
    Key("speed", "table", None, "the encoder speed"),
    Key("e2e", "table", {}, "foreign DBC: the E2E-protected messages",
        expect="a table { MESSAGE = { data_id = ... } }"),
))
"""`[input]` (service/CONFIG.md); `current` and `voltage` have a key set per `kind` (`_refs_table`)."""

INPUT_SPEED = Table("input.speed", (
    Key("w_M", "table", None, "encoder speed (mechanical) for the PSO speed reference", unit="rad/s",
        doc_default="DRIVE_ENCODER W_M"),
))
SIGNAL_REF = Table("signal reference", (
    Key("message", "str", REQUIRED, "DBC message name"),
    Key("signal", "str", REQUIRED, "DBC signal name"),
    Key("scale", "float", 1.0, "SI value = DBC physical value x scale x sign"),
    Key("sign", "int", 1, "1 or -1", expect="1 or -1"),
), doc_keys=False)
E2E_ENTRY = Table("e2e message", (
    Key("data_id", "int", None, "E2E data id (default: the frame id)", ge=0, le=0xFFFF),
    Key("data_id_mode", "str", "both", "E2E P01 data id mode", choices=("both", "alt", "low", "nibble")),
), doc_keys=False)


def _signal_ref(where: str, value: Any) -> SignalRef:
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a table {{ message = ..., signal = ... }}, got {value!r}")
    v = SIGNAL_REF.check(value, where)
    for k in ("message", "signal"):
        if not v[k]:
            raise ConfigError(f"{where}.{k} must be a non-empty string")
    if v["sign"] not in (1, -1):
        raise ConfigError(f"{where}.sign must be 1 or -1, got {v['sign']!r}")
    if v["scale"] == 0:
        raise ConfigError(f"{where}.scale must not be 0")
    return SignalRef(v["message"], v["signal"], v["scale"], float(v["sign"]))


def _refs_table(where: str, table: Any, kinds: dict[str, tuple[str, ...]], default_kind: str,
                optional: tuple[str, ...] = (), extra: tuple[str, ...] = ()) -> tuple[str, dict[str, Any]]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    kind = table.get("kind", default_kind)
    if not isinstance(kind, str) or kind not in kinds:
        raise ConfigError(f"{where}.kind must be one of {', '.join(kinds)}, got {kind!r}")
    allowed = set(kinds[kind]) | {"kind"} | set(extra)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} for kind {kind!r} "
                          f"(expected {', '.join(kinds[kind] + extra)})")
    refs: dict[str, Any] = {}
    for name in kinds[kind]:
        if name not in table:
            if name in optional:
                continue
            raise ConfigError(f"{where}: missing {name!r} for kind {kind!r}")
        refs[name] = _signal_ref(f"{where}.{name}", table[name])
    return kind, refs


def mapping_from_dict(table: Mapping[str, Any] | None, base_dir: Path, where: str = "input") -> InputMapping:
    """Parse and check the `[input]` table's shape (names against the DBC: `check_against_dbc`)."""
    if table is None:
        return InputMapping()
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    v = INPUT.check(table, where)
    default = InputMapping()
    dbc_val = [v["dbc"]] if isinstance(v["dbc"], str) else v["dbc"]
    if not all(isinstance(p, str) for p in dbc_val):
        raise ConfigError(f"{where}.dbc must be a path or a list of paths")
    dbc = tuple((base_dir / p).resolve() if not Path(p).is_absolute() else Path(p) for p in dbc_val)
    T_s, align, modulo, tol = v["T_s"], v["align"], v["counter_modulo"], v["timestamp_tolerance_s"]
    counter = v["counter"] if v["counter"] is not None else (dict(default.counter) if not dbc else {})
    for msg, sig in counter.items():
        if not isinstance(sig, str):
            raise ConfigError(f"{where}.counter.{msg} must be the name of its counter signal, got {sig!r}")

    if "current" in table:
        current_kind, current = _refs_table(f"{where}.current", table["current"], CURRENT_KINDS, "phase",
                                            optional=("c",))
    elif dbc:
        raise ConfigError(f"{where}: a foreign DBC needs an [input.current] table")
    else:
        current_kind, current = default.current_kind, dict(default.current)
    u_dc: SignalRef | float | None = None
    if "voltage" in table:
        vt = table["voltage"]
        voltage_kind, voltage = _refs_table(f"{where}.voltage", vt, VOLTAGE_KINDS, "alphabeta",
                                            extra=("u_dc",) if isinstance(vt, dict) and vt.get("kind") == "duty" else ())
        if voltage_kind == "duty":
            if "u_dc" not in vt:
                raise ConfigError(f"{where}.voltage: kind 'duty' needs u_dc (a signal table or a constant in V)")
            raw = vt["u_dc"]
            u_dc = _signal_ref(f"{where}.voltage.u_dc", raw) if isinstance(raw, dict) else \
                _U_DC.value(raw, f"{where}.voltage")
    elif dbc:
        raise ConfigError(f"{where}: a foreign DBC needs an [input.voltage] table")
    else:
        voltage_kind, voltage = default.voltage_kind, dict(default.voltage)
    w_M = None
    if v["speed"] is not None:
        st = INPUT_SPEED.check(v["speed"], f"{where}.speed")
        if st["w_M"] is not None:
            w_M = _signal_ref(f"{where}.speed.w_M", st["w_M"])
    e2e: dict[str, E2ECheck] = {}
    if v["e2e"] and not dbc:
        raise ConfigError(f"{where}.e2e is for foreign DBCs; the built-in DBC is always E2E-checked")
    for msg, spec in v["e2e"].items():
        e = E2E_ENTRY.check(spec, f"{where}.e2e.{msg}")
        e2e[msg] = E2ECheck(e["data_id"], e["data_id_mode"])
    m = InputMapping(
        dbc=dbc, T_s=T_s, align=align, counter=MappingProxyType(dict(counter)), counter_modulo=modulo,
        timestamp_tolerance_s=tol, current_kind=current_kind, current=MappingProxyType(current),
        voltage_kind=voltage_kind, voltage=MappingProxyType(voltage), u_dc=u_dc, w_M=w_M,
        e2e=MappingProxyType(e2e))
    return m


_E2E_MODES = E2E_ENTRY["data_id_mode"].choices
_U_DC = Key("u_dc", "float", gt=0, expect="a signal table or a positive constant in V")


def load_dbc(paths: Sequence[Path], where: str = "input.dbc") -> Any:
    """Load one or more DBC files into one cantools database; ConfigError on a missing/bad file."""
    import cantools

    db = cantools.database.Database()
    for p in paths or tuple(d for d in DEFAULT_DBCS if d.is_file()):
        if not Path(p).is_file():
            raise ConfigError(f"{where}: DBC file not found: {p}")
        try:
            db.add_dbc_file(str(p))
        except Exception as exc:  # cantools raises a variety of parse errors
            raise ConfigError(f"{where}: cannot parse DBC {p}: {' '.join(str(exc).split())}") from None
    return db


def check_against_dbc(m: InputMapping, db: Any, where: str = "input") -> None:
    """Every message and signal the mapping names must exist in the DBC."""
    names = {msg.name: msg for msg in db.messages}
    checks: list[tuple[str, str]] = [(r.message, r.signal) for r in m.refs()]
    checks += [(msg, sig) for msg, sig in m.counter.items()]
    for msg_name, sig_name in checks:
        msg = names.get(msg_name)
        if msg is None:
            raise ConfigError(f"{where}: message {msg_name!r} is not in the DBC ({_dbc_name(m)})")
        if sig_name not in {s.name for s in msg.signals}:
            raise ConfigError(f"{where}: signal {sig_name!r} is not in message {msg_name!r} of the DBC ({_dbc_name(m)})")
    for msg_name in m.e2e:
        if msg_name not in names:
            raise ConfigError(f"{where}.e2e: message {msg_name!r} is not in the DBC ({_dbc_name(m)})")
    if m.align == "counter":
        missing = [msg for msg in m.sample_messages() if msg not in m.counter]
        if missing:
            raise ConfigError(f"{where}.counter: align = 'counter' needs a counter signal for message {missing[0]!r}")
        if m.counter_modulo is None:
            short = [(msg, sig) for msg, sig in m.counter.items() if names[msg].get_signal_by_name(sig).length < 2]
            if short:
                raise ConfigError(f"{where}.counter: {short[0][0]}.{short[0][1]} is one bit; a sample counter "
                                  "needs 2 bits or more (or set counter_modulo >= 3)")
    if m.builtin:
        extra = [n for n in m.sample_messages() if n != "DRIVE_SAMPLE"]
        if extra:
            raise ConfigError(f"{where}: with the built-in DBC the sample comes from DRIVE_SAMPLE, "
                              f"not {extra[0]!r}")


def _dbc_name(m: InputMapping) -> str:
    return ", ".join(str(p) for p in m.dbc) if m.dbc else f"built-in {DEFAULT_DBC.name}"


# ----------------------------------------------------------------------------- conversion

Converter = Callable[[Sequence[float]], tuple[tuple[float, float], tuple[float, float]]]


def _reader(refs: Sequence[SignalRef], slot: Callable[[SignalRef], int],
            combine: Callable[..., tuple[float, float]] | None) -> Callable[[Sequence[float]], tuple[float, float]]:
    """v -> combine(the refs' SI values) (None: the two values as they are); positions and
    gains folded in now."""
    (i0, g0), (i1, g1), *rest = [(slot(r), r.gain) for r in refs]
    if combine is None:
        return lambda v: (v[i0] * g0, v[i1] * g1)
    if not rest:
        return lambda v: combine(v[i0] * g0, v[i1] * g1)
    ((i2, g2),) = rest
    return lambda v: combine(v[i0] * g0, v[i1] * g1, v[i2] * g2)


def build_converter(m: InputMapping, slot: Callable[[SignalRef], int]) -> Converter:
    """A function values -> (i_s_ab, u_s_ab) for this mapping. `slot(ref)` is the position of the
    ref's raw physical value in the sequence the function will get. Gains folded in at build time
    so the per-sample cost is a handful of float operations."""
    c = m.current
    if m.current_kind == "alphabeta":
        cur = _reader((c["alpha"], c["beta"]), slot, None)
    elif "c" in c:
        cur = _reader((c["a"], c["b"], c["c"]), slot, clarke3)
    else:
        cur = _reader((c["a"], c["b"]), slot, clarke)

    u = m.voltage
    if m.voltage_kind == "alphabeta":
        volt = _reader((u["alpha"], u["beta"]), slot, None)
    elif m.voltage_kind == "phase":
        volt = _reader((u["a"], u["b"], u["c"]), slot, clarke3)
    else:
        # (d_x - mean d) * U_DC, then Clarke of the phase voltages: the mean is the common
        # mode clarke3 drops, so it need not be formed.
        duty = _reader((u["a"], u["b"], u["c"]), slot, clarke3)
        if isinstance(m.u_dc, SignalRef):
            dc_i, dc_g = slot(m.u_dc), m.u_dc.gain
        else:
            dc_i, dc_g = -1, float(m.u_dc)  # type: ignore[arg-type]

        def volt(v: Sequence[float]) -> tuple[float, float]:
            u_dc = v[dc_i] * dc_g if dc_i >= 0 else dc_g
            d_al, d_be = duty(v)
            return (d_al * u_dc, d_be * u_dc)

    def convert(v: Sequence[float]) -> tuple[tuple[float, float], tuple[float, float]]:
        return cur(v), volt(v)

    return convert


# ----------------------------------------------------------------------------- foreign DBC source

_E2E_MODE_IDS: dict[str, int] = {}


def _e2e_mode_id(name: str) -> int:
    if not _E2E_MODE_IDS:
        from e2e import p01

        _E2E_MODE_IDS.update(both=p01.E2E_P01_DATAID_BOTH, alt=p01.E2E_P01_DATAID_ALT,
                             low=p01.E2E_P01_DATAID_LOW, nibble=p01.E2E_P01_DATAID_NIBBLE)
    return _E2E_MODE_IDS[name]


class _MessagePart:
    __slots__ = ("msg", "name", "length", "slots", "counter_signal", "e2e_id", "e2e_mode", "alive")

    def __init__(self, msg: Any, slots: list[tuple[str, int]], counter_signal: str | None,
                 e2e: E2ECheck | None, e2e_modulo: int) -> None:
        self.msg = msg
        self.name = msg.name
        self.length = msg.length
        self.slots = slots
        self.counter_signal = counter_signal
        self.e2e_id = None if e2e is None else (msg.frame_id if e2e.data_id is None else e2e.data_id)
        self.e2e_mode = None if e2e is None else _e2e_mode_id(e2e.data_id_mode)
        # the E2E alive counter, by the configured rule ([e2e] counter: P01 0..14 or nibble16 0..15)
        self.alive = CounterSupervisor(modulo=e2e_modulo) if e2e is not None else None


class ForeignSource:
    """Samples from a foreign DBC through cantools decoding, E2E P01 where the mapping says so.

    `feed(frame_id, data, timestamp)` returns a `Sample` when one is complete, else None;
    rejected frames are reported through `on_reject(kind, detail)` (kinds as the codec's
    RejectKind names: BAD_CRC, REPEATED, WRONG_SEQUENCE, BAD_LENGTH, DECODE_ERROR).
    `e2e_modulo`: the E2E counter rule of the messages in `[input.e2e]`, as the service's own
    (`[e2e] counter`): 15 = AUTOSAR P01 (0..14; a 15 is WRONG_SEQUENCE), 16 = nibble16 (0..15).
    """

    def __init__(self, m: InputMapping, db: Any, T_s: float,
                 on_reject: Callable[[str, str], None], e2e_modulo: int = COUNTER_MODULO) -> None:
        from fluxtrack.core.signals import Sample

        self._Sample = Sample
        self.mapping = m
        self.T_s = T_s
        self.on_reject = on_reject
        refs = [r for r in m.refs() if r is not m.w_M]
        flat: list[tuple[str, str]] = []
        for r in refs:
            if (r.message, r.signal) not in flat:
                flat.append((r.message, r.signal))
        self._n_slots = len(flat)
        self._convert = build_converter(m, lambda r: flat.index((r.message, r.signal)))
        by_name = {msg.name: msg for msg in db.messages}
        self._parts: dict[int, _MessagePart] = {}
        self._sample_msgs = m.sample_messages()
        for name in self._sample_msgs:
            msg = by_name[name]
            slots = [(sig, i) for i, (mn, sig) in enumerate(flat) if mn == name]
            cs = m.counter.get(name) if m.align == "counter" else None
            self._parts[msg.frame_id] = _MessagePart(msg, slots, cs, m.e2e.get(name), e2e_modulo)
        self._speed_part: _MessagePart | None = None
        if m.w_M is not None:
            msg = by_name[m.w_M.message]
            part = self._parts.get(msg.frame_id) or _MessagePart(msg, [], None, m.e2e.get(msg.name), e2e_modulo)
            self._speed_part = part
            self._parts.setdefault(msg.frame_id, part)
        self.frame_ids = frozenset(self._parts)
        self._w_M: float | None = None
        self._single = len(self._sample_msgs) == 1
        self._mask_full = (1 << len(self._sample_msgs)) - 1
        self._bit = {name: 1 << i for i, name in enumerate(self._sample_msgs)}
        self._trigger = m.trigger_message()
        # counter alignment: one supervisor per message, the E2E counter rules (dbc/e2e.py)
        self._sup: dict[str, Any] = {}
        for name in self._sample_msgs:
            if m.align == "counter":
                sig = by_name[name].get_signal_by_name(m.counter[name])
                mod = m.counter_modulo or (1 << sig.length)
                self._sup[name] = CounterSupervisor(max_delta=mod // 2, modulo=mod)
        self._ref_c: int | None = None
        self._ref_seq = 0
        self._seq: dict[str, int] = {}
        self._pending: dict[int, list[Any]] = {}  # seq -> [mask, values]
        self._latest = [0.0] * self._n_slots
        self._tol = m.timestamp_tolerance_s or T_s / 2.0
        self._t0: float | None = None
        self._group: list[Any] | None = None  # [t_first, mask, values]
        self._arrival_seq = -1
        self._arrival_mask = 0
        self._last_emitted = -1

    def _unwrap(self, name: str, c: int) -> int | None:
        """Counter value -> sample number, shared by all messages of a sample (the parts of
        sample k carry the same counter value); None (rejected) for repeats and backwards steps.

        Each message's counter is supervised by the E2E counter rules (`counter_step`, through a
        CounterSupervisor) with max_delta half the modulo: a step forward by d is sample + d
        (d - 1 lost), a repeat is REPEATED, a step back WRONG_SEQUENCE. A message's first frame,
        and its first after a resync, is placed at the nearest sample number with that counter
        value, from the newest sample seen on any message.
        """
        sup = self._sup[name]
        status, lost = sup.check(c)
        if status is RejectKind.REPEATED:
            self.on_reject("REPEATED", f"{name} counter {c} repeated")
            return None
        if status is RejectKind.WRONG_SEQUENCE:
            self.on_reject("WRONG_SEQUENCE", f"{name} counter {c} out of order")
            return None
        last = self._seq.get(name)
        if status is E2EStatus.INITIAL or last is None:
            if self._ref_c is None:
                self._ref_c, self._ref_seq = c, 0
            mod = sup.modulo
            d = (c - self._ref_c) % mod
            seq = self._ref_seq + d if d <= mod // 2 else self._ref_seq - (mod - d)
        else:
            seq = last + 1 + lost
        self._seq[name] = seq
        if seq > self._ref_seq:
            self._ref_c, self._ref_seq = c, seq
        return seq

    def feed(self, frame_id: int, data: bytes, timestamp: float):  # -> Sample | None
        part = self._parts.get(frame_id)
        if part is None:
            return None
        if len(data) != part.length:
            self.on_reject("BAD_LENGTH", f"{part.name}: {len(data)} bytes, expected {part.length}")
            return None
        if part.e2e_id is not None:
            # the CRC whatever the counter (the P01 library check also refuses 15); the counter
            # rule is the supervisor's: under P01 a 15 is WRONG_SEQUENCE, under nibble16 valid
            if not check_any_counter(data, part.e2e_id, part.e2e_mode):
                self.on_reject("BAD_CRC", f"{part.name}: E2E CRC mismatch")
                return None
            status, _lost = part.alive.check(data[1] & 0x0F)
            if isinstance(status, RejectKind):
                self.on_reject(status.name, f"{part.name}: E2E counter {data[1] & 0x0F}")
                return None
        try:
            values = part.msg.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:
            self.on_reject("DECODE_ERROR", f"{part.name}: {' '.join(str(exc).split())}")
            return None
        if part is self._speed_part:
            self._w_M = float(values[self.mapping.w_M.signal]) * self.mapping.w_M.gain
            if not part.slots:
                return None
        align = self.mapping.align
        if align == "counter":
            seq = self._unwrap(part.name, int(values[part.counter_signal]))
            if seq is None:
                return None
            if self._single:
                return self._emit(seq, [values[s] for s, _ in part.slots])
            return self._collect_counter(seq, part, values)
        if align == "timestamp":
            return self._collect_time(timestamp, part, values)
        return self._collect_arrival(part, values)

    def _emit(self, seq: int, v: Sequence[float]):
        if seq <= self._last_emitted:
            self.on_reject("WRONG_SEQUENCE", f"sample {seq} after {self._last_emitted}")
            return None
        self._last_emitted = seq
        try:
            i_s_ab, u_s_ab = self._convert(v)
        except (TypeError, ValueError) as exc:  # a choice string or None where a number should be
            self.on_reject("DECODE_ERROR", str(exc))
            return None
        return self._Sample(seq * self.T_s, seq, i_s_ab, u_s_ab, self._w_M)

    def _collect_counter(self, seq: int, part: _MessagePart, values: dict[str, Any]):
        slot = self._pending.get(seq)
        if slot is None:
            slot = self._pending[seq] = [0, [0.0] * self._n_slots]
            if len(self._pending) > 8:  # parts that never completed: drop the oldest (lost)
                oldest = min(self._pending)
                del self._pending[oldest]
        slot[0] |= self._bit[part.name]
        buf = slot[1]
        for sig, i in part.slots:
            buf[i] = values[sig]
        if slot[0] == self._mask_full:
            del self._pending[seq]
            for old in [k for k in self._pending if k < seq]:
                del self._pending[old]
            return self._emit(seq, buf)
        return None

    def _collect_time(self, t: float, part: _MessagePart, values: dict[str, Any]):
        g = self._group
        if g is None or abs(t - g[0]) > self._tol:
            g = self._group = [t, 0, [0.0] * self._n_slots]
        g[1] |= self._bit[part.name]
        for sig, i in part.slots:
            g[2][i] = values[sig]
        if g[1] != self._mask_full:
            return None
        self._group = None
        if self._t0 is None:
            self._t0 = g[0]
        seq = int(round((g[0] - self._t0) / self.T_s))
        return self._emit(seq, g[2])

    def _collect_arrival(self, part: _MessagePart, values: dict[str, Any]):
        for sig, i in part.slots:
            self._latest[i] = values[sig]
        self._arrival_mask |= self._bit[part.name]
        if part.name != self._trigger or self._arrival_mask != self._mask_full:
            return None
        self._arrival_seq = self._last_emitted + 1
        return self._emit(self._arrival_seq, self._latest)
