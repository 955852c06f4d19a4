"""Machine parameter types and the machine TOML format.

One family of frozen dataclasses, SI units throughout, shared by the plant models
(`sim_ecu`), the estimators (`fluxtrack.estimators`) and every CLI command. Only the
*parameters* are shared: the plant and the estimators each write their own equations,
so that a test never compares a model with itself.

Machine TOML (the replay/serve `--params` format)::

    [machine]
    type = "induction"          # or "pmsm"
    n_p  = 2                    # pole pairs
    R_s  = 1.54                 # ohm
    L_s  = 0.1004               # H   (induction: stator self inductance, T-model)
    R_r  = 1.294                # ohm (induction only)
    L_r  = 0.0969               # H   (induction only)
    L_m  = 0.0915               # H   (induction only)
    # psi_f = 0.175             # Wb  (pmsm only: permanent-magnet flux linkage)
    J    = 0.15                 # kg m^2
    B    = 0.0                  # N m s/rad, viscous friction

    An induction machine may be given in any of its equivalent circuits (`model`, default "T"):

    model = "T"              R_s, L_s, R_r, L_r, L_m     the T-model; one leakage may be zero
                                                         (L_m = L_s or L_m = L_r), not both
    model = "gamma"          R_s, R_R, L_M, L_l          zero stator leakage: L_M magnetising
                                                         (= stator) inductance, L_l rotor leakage
    model = "inverse-gamma"  R_s, R_R, L_sgm, L_M        zero rotor leakage: L_sgm stator leakage
                                                         (total leakage), L_M magnetising

    All three become one `ImParams` (a T-model) here, in `im_from_circuit`, with the rotor side
    scaled by a = 1, so the rotor flux the estimators carry and publish (`PSI_R`) is the rotor
    flux *of the circuit the file gives*. The forms of one machine are related by the T-model's
    free rotor-side scaling a: (L_s, L_r, L_m, R_r) ~ (L_s, a^2 L_r, a L_m, a^2 R_r), flux a psi_r:
      gamma, a = L_s / L_m:         L_M = L_s, L_l = a^2 L_r - L_s, R_R = a^2 R_r,
                                    psi_R(gamma) = (L_s / L_m) psi_r(T);
      inverse-gamma, a = L_m / L_r: L_M = L_m^2 / L_r, L_sgm = L_s - L_M (= sigma L_s),
                                    R_R = a^2 R_r, psi_R(inverse-gamma) = (L_m / L_r) psi_r(T).
    Speed, angle of the rotor flux, torque and currents are the same in every form.

    [rating]                    # optional; derived from the parameters when absent
    i_n   = 10.0                # A, peak phase current
    u_n   = 325.0               # V, peak phase voltage
    w_M_n = 157.0               # rad/s, mechanical
    tau_n = 20.0                # N m

    [sample]
    T_s = 1e-4                  # s
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Union

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import REQUIRED, Key, Table

MachineType = Literal["induction", "pmsm"]


@dataclass(frozen=True)
class Rating:
    """Nominal operating point, used to derive default tunings (noise, bounds, gains).

    i_n: peak phase current (A); u_n: peak phase voltage (V);
    w_M_n: nominal mechanical speed (rad/s); tau_n: nominal torque (N m).
    """

    i_n: float
    u_n: float
    w_M_n: float
    tau_n: float


@dataclass(frozen=True)
class ImParams:
    """Induction machine, T-model equivalent circuit, referred to the stator.

    n_p pole pairs; R_s, R_r in ohm; L_s, L_r, L_m in H (self inductances, L_s = L_ls + L_m);
    J in kg m^2; B in N m s/rad.
    """

    n_p: int
    R_s: float
    L_s: float
    R_r: float
    L_r: float
    L_m: float
    J: float
    B: float = 0.0
    rating: Rating | None = None
    type: MachineType = field(default="induction", init=False)

    def __post_init__(self) -> None:
        _check_positive(self, ("R_s", "L_s", "R_r", "L_r", "L_m", "J"))
        _check_pole_pairs(self.n_p)
        if self.B < 0:
            raise ConfigError(f"machine.B must be >= 0, got {self.B}")
        # one leakage may be zero (Gamma: L_m = L_s, inverse-Gamma: L_m = L_r), not both (sigma = 0)
        if self.L_m > min(self.L_s, self.L_r):
            raise ConfigError(
                f"machine.L_m ({self.L_m}) must not exceed L_s ({self.L_s}) or L_r ({self.L_r})"
            )
        if not self.L_m**2 < self.L_s * self.L_r:
            raise ConfigError(
                f"machine: L_m = L_s = L_r ({self.L_m}) leaves no leakage (sigma = 0); at most one of "
                "the stator and rotor leakages may be zero"
            )

    @property
    def sigma(self) -> float:
        """Leakage factor 1 - L_m^2 / (L_s L_r)."""
        return 1.0 - self.L_m**2 / (self.L_s * self.L_r)

    @property
    def T_r(self) -> float:
        """Rotor time constant L_r / R_r (s)."""
        return self.L_r / self.R_r

    def nominal(self) -> Rating:
        """The rating, or one derived from the parameters when the TOML gives none.

        Without a `[rating]` table we assume a typical low-voltage design point: 0.9 Wb rotor
        flux in the inverse-Gamma form (psi_R = L_M i_d, L_M = L_m^2 / L_r), torque current 1.7x
        the magnetising current, 50 Hz electrical at nominal speed. Written with the
        circuit-invariant L_M and L_s only, so every equivalent circuit of one machine derives
        the same rating. Give `[rating]` for anything unusual.
        """
        if self.rating is not None:
            return self.rating
        psi_n = 0.9  # Wb, typical low-voltage IM rotor flux; overridable through [rating]
        L_M = self.L_m**2 / self.L_r
        i_d = psi_n / L_M
        i_n = 2.0 * i_d  # typical torque current about 1.7x magnetising current
        w_m_n = 2.0 * math.pi * 50.0
        u_n = w_m_n * self.L_s * i_d + self.R_s * i_n  # no-load stator flux L_s i_d
        tau_n = 1.5 * self.n_p * psi_n * (i_n * math.sqrt(3) / 2)
        return Rating(i_n=i_n, u_n=u_n, w_M_n=w_m_n / self.n_p, tau_n=tau_n)


@dataclass(frozen=True)
class PmsmParams:
    """Surface permanent-magnet synchronous machine (L_d = L_q = L_s).

    n_p pole pairs; R_s in ohm; L_s in H; psi_f (magnet flux linkage) in Wb;
    J in kg m^2; B in N m s/rad.
    """

    n_p: int
    R_s: float
    L_s: float
    psi_f: float
    J: float
    B: float = 0.0
    rating: Rating | None = None
    type: MachineType = field(default="pmsm", init=False)

    def __post_init__(self) -> None:
        _check_positive(self, ("R_s", "L_s", "psi_f", "J"))
        _check_pole_pairs(self.n_p)
        if self.B < 0:
            raise ConfigError(f"machine.B must be >= 0, got {self.B}")

    @property
    def K_t(self) -> float:
        """Torque constant 1.5 n_p psi_f (N m / A, amplitude-invariant scaling)."""
        return 1.5 * self.n_p * self.psi_f

    def nominal(self) -> Rating:
        """The rating, or one derived from the parameters when the TOML gives none.

        Without a `[rating]` table: 3000 r/min, u_n = back-EMF there plus 15 % headroom, and i_n
        at which the stator resistance drops 5 % of u_n (a typical copper-loss share).
        """
        if self.rating is not None:
            return self.rating
        w_M_n = 3000.0 * 2.0 * math.pi / 60.0
        u_n = self.n_p * w_M_n * self.psi_f * 1.15
        i_n = 0.05 * u_n / self.R_s
        return Rating(i_n=i_n, u_n=u_n, w_M_n=w_M_n, tau_n=self.K_t * i_n)


MachineParams = Union[ImParams, PmsmParams]


@dataclass(frozen=True)
class MachineSpec:
    """What a machine TOML holds: the parameters and the sample period T_s (s)."""

    params: MachineParams
    T_s: float


def _check_positive(obj: Any, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"machine.{name} must be a positive finite number, got {value!r}")


def _check_pole_pairs(n_p: Any) -> None:
    if not isinstance(n_p, int) or isinstance(n_p, bool) or n_p < 1:
        raise ConfigError(f"machine.n_p must be a positive integer, got {n_p!r}")


_MACHINE_KEYS: dict[str, type] = {"induction": ImParams, "pmsm": PmsmParams}

IM_CIRCUITS: dict[str, tuple[str, ...]] = {
    "T": ("R_s", "L_s", "R_r", "L_r", "L_m"),
    "gamma": ("R_s", "R_R", "L_M", "L_l"),
    "inverse-gamma": ("R_s", "R_R", "L_sgm", "L_M"),
}
"""The electrical keys of each induction-machine equivalent circuit (`[machine] model`)."""


def im_from_circuit(model: str, v: dict[str, float]) -> dict[str, float]:
    """The T-model values (R_s, L_s, R_r, L_r, L_m) of one equivalent circuit, rotor side scaled
    by a = 1 (so the rotor flux stays that of the circuit given; see the module docstring).
    The one place where the circuits are converted."""
    if model == "T":
        return {k: v[k] for k in IM_CIRCUITS["T"]}
    if model == "gamma":  # no stator leakage: L_s = L_m = L_M, the leakage sits in the rotor
        return {"R_s": v["R_s"], "L_s": v["L_M"], "R_r": v["R_R"], "L_r": v["L_M"] + v["L_l"], "L_m": v["L_M"]}
    if model == "inverse-gamma":  # no rotor leakage: L_r = L_m = L_M, the leakage sits in the stator
        return {"R_s": v["R_s"], "L_s": v["L_sgm"] + v["L_M"], "R_r": v["R_R"], "L_r": v["L_M"], "L_m": v["L_M"]}
    raise ConfigError(f"machine.model must be one of {', '.join(IM_CIRCUITS)}, got {model!r}")


def im_circuit(params: ImParams, model: str) -> dict[str, float]:
    """The inverse of `im_from_circuit` for a T-model: `params` as the `model` circuit
    (a = L_s / L_m for gamma, L_m / L_r for inverse-gamma); its rotor flux is a psi_r."""
    p = params
    if model == "T":
        return {k: getattr(p, k) for k in IM_CIRCUITS["T"]}
    if model == "gamma":
        a = p.L_s / p.L_m
        return {"R_s": p.R_s, "R_R": a * a * p.R_r, "L_M": p.L_s, "L_l": a * a * p.L_r - p.L_s}
    if model == "inverse-gamma":
        a = p.L_m / p.L_r
        return {"R_s": p.R_s, "R_R": a * a * p.R_r, "L_sgm": p.L_s - a * p.L_m, "L_M": a * p.L_m}
    raise ConfigError(f"machine.model must be one of {', '.join(IM_CIRCUITS)}, got {model!r}")


def _ohm(name: str, doc: str) -> Key:
    return Key(name, "float", REQUIRED, doc, unit="ohm", gt=0)


def _henry(name: str, doc: str) -> Key:
    return Key(name, "float", REQUIRED, doc, unit="H", gt=0)


_COMMON = (
    Key("type", "str", REQUIRED, "machine type", choices=("induction", "pmsm")),
    Key("n_p", "int", REQUIRED, "pole pairs", ge=1),
)
_MECH = (
    Key("J", "float", REQUIRED, "inertia", unit="kg m^2", gt=0),
    Key("B", "float", 0.0, "viscous friction", unit="N m s/rad", ge=0),
)
_MODEL = Key("model", "str", "T", "induction machine equivalent circuit", choices=tuple(IM_CIRCUITS))
_IM_KEYS = {
    "R_s": _ohm("R_s", "stator resistance"),
    "R_r": _ohm("R_r", "rotor resistance (T-model)"),
    "R_R": _ohm("R_R", "rotor resistance (gamma / inverse-gamma)"),
    "L_s": _henry("L_s", "stator self inductance (T-model)"),
    "L_r": _henry("L_r", "rotor self inductance (T-model)"),
    "L_m": _henry("L_m", "magnetising inductance (T-model)"),
    "L_M": _henry("L_M", "magnetising inductance (gamma: = stator inductance)"),
    "L_l": _henry("L_l", "rotor leakage inductance (gamma)"),
    "L_sgm": _henry("L_sgm", "stator (total) leakage inductance (inverse-gamma)"),
}
MACHINE_TABLES: dict[tuple[str, str | None], Table] = {
    **{("induction", model): Table("machine", (*_COMMON, _MODEL, *(_IM_KEYS[k] for k in keys), *_MECH),
                                   doc=f"induction machine, {model} circuit")
       for model, keys in IM_CIRCUITS.items()},
    ("pmsm", None): Table("machine", (*_COMMON, _ohm("R_s", "stator resistance"),
                                      _henry("L_s", "stator inductance (L_d = L_q)"),
                                      Key("psi_f", "float", REQUIRED, "magnet flux linkage", unit="Wb", gt=0),
                                      *_MECH), doc="surface PMSM"),
}
"""`[machine]` per (type, model): the keys a machine TOML may hold."""

RATING = Table("rating", (
    Key("i_n", "float", REQUIRED, "peak phase current", unit="A", gt=0),
    Key("u_n", "float", REQUIRED, "peak phase voltage", unit="V", gt=0),
    Key("w_M_n", "float", REQUIRED, "nominal mechanical speed", unit="rad/s", gt=0),
    Key("tau_n", "float", REQUIRED, "nominal torque", unit="N m", gt=0),
))
SAMPLE = Table("sample", (Key("T_s", "float", REQUIRED, "sample period", unit="s", gt=0, lt=1),))
MACHINE_FILE = Table("machine file", (
    Key("machine", "table", REQUIRED, "the machine parameters"),
    Key("rating", "table", None, "nominal operating point (derived when absent)"),
    Key("sample", "table", REQUIRED, "the sample period"),
), doc_keys=False, document=True)


def machine_from_dict(data: dict[str, Any], where: str = "machine") -> MachineParams:
    """Build parameters from the `[machine]` table (plus an optional `rating` table)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table")
    data = dict(data)
    rating_data = data.pop("rating", None)
    if "type" not in data:
        raise ConfigError(f"{where}: missing key 'type' (induction or pmsm)")
    mtype = _COMMON[0].value(data["type"], where)
    model = _MODEL.value(data.get("model", "T"), where) if mtype == "induction" else None
    what = f"a {mtype} machine" if model is None else f"an induction machine, model {model!r}"
    values = MACHINE_TABLES[(mtype, model)].check(data, where, what=what)
    del values["type"]
    values.pop("model", None)
    rating = rating_from_dict(rating_data) if rating_data is not None else None
    if model is not None and model != "T":  # the circuit's keys, checked above under their own names
        values.update(im_from_circuit(model, {k: values.pop(k) for k in IM_CIRCUITS[model]}))
    return _MACHINE_KEYS[mtype](**values, rating=rating)


def rating_from_dict(data: Any) -> Rating:
    if not isinstance(data, dict):
        raise ConfigError("rating: expected a table")
    return Rating(**RATING.check(data, "rating"))


def spec_from_dict(data: dict[str, Any], source: str = "<dict>") -> MachineSpec:
    """Parse a whole machine document: `[machine]`, optional `[rating]`, `[sample]`."""
    try:
        doc = MACHINE_FILE.check(data, "machine file")
        machine = dict(doc["machine"])
        if doc["rating"] is not None:
            machine["rating"] = doc["rating"]
        params = machine_from_dict(machine)
        T_s = SAMPLE.check(doc["sample"], "sample")["T_s"]
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return MachineSpec(params=params, T_s=T_s)


def read_toml(path: Path, kind: str) -> dict[str, Any]:
    """The parsed TOML document at `path`; ConfigError (one line, naming the file) when it is
    missing, unreadable or malformed. `kind` names the file in the messages ("machine",
    "scenario", "config")."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: {kind} file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {kind} file: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None


def builtin_machine_dir() -> Path:
    """The machine files shipped with fluxtrack (`sim_ecu/machines/`, the sim ECU's motors):
    found through the installed package, so a wheel finds them as a checkout does."""
    return Path(str(importlib.resources.files("fluxtrack.sim_ecu"))) / "machines"


def builtin_machines() -> list[str]:
    """Names of the shipped machine files (`im-paper`, `pmsm-paper`, ...)."""
    return sorted(p.stem for p in builtin_machine_dir().glob("*.toml"))


def machine_path(ref: str | Path, base_dir: Path | None = None) -> Path:
    """Where a machine reference points: a name without a suffix or folder (`im-paper`) is a
    shipped machine file; anything else is a path, relative to `base_dir` (the referring file's
    folder; default the working directory). ConfigError for an unknown name."""
    text = str(ref)
    if isinstance(ref, str) and not text.endswith(".toml") and "/" not in text and "\\" not in text:
        p = builtin_machine_dir() / f"{text}.toml"
        if not p.is_file():
            raise ConfigError(f"unknown machine {text!r}; shipped: {', '.join(builtin_machines())} "
                              "(or give a path to a .toml file)")
        return p
    p = Path(ref)
    return p if p.is_absolute() or base_dir is None else base_dir / p


def load_machine(ref: str | Path, base_dir: Path | None = None) -> MachineSpec:
    """Load a machine TOML file, or a shipped machine by name (`machine_path`); raises
    ConfigError with a one-line message."""
    p = machine_path(ref, base_dir)
    return spec_from_dict(read_toml(p, "machine"), source=str(p))


def machine_to_dict(params: MachineParams) -> dict[str, Any]:
    """The `[machine]` table for a parameter set (round-trips through machine_from_dict)."""
    out: dict[str, Any] = {"type": params.type}
    for f in fields(params):
        if f.init and f.name != "rating":
            out[f.name] = getattr(params, f.name)
    return out
