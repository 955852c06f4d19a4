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
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Union

from fluxtrack.core.errors import ConfigError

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


def _init_field_names(cls: type) -> set[str]:
    return {f.name for f in fields(cls) if f.init and f.name != "rating"}


def machine_from_dict(data: dict[str, Any], where: str = "machine") -> MachineParams:
    """Build parameters from the `[machine]` table (plus an optional `rating` table)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table")
    data = dict(data)
    mtype = data.pop("type", None)
    if not isinstance(mtype, str) or mtype not in _MACHINE_KEYS:
        raise ConfigError(f"{where}.type must be 'induction' or 'pmsm', got {mtype!r}")
    cls = _MACHINE_KEYS[mtype]
    allowed = _init_field_names(cls)
    required = {f.name for f in fields(cls) if f.init and f.default is MISSING}
    rating_data = data.pop("rating", None)
    model = data.pop("model", "T") if mtype == "induction" else None
    what = f"a {mtype} machine"
    if model is not None:
        if not isinstance(model, str) or model not in IM_CIRCUITS:
            raise ConfigError(f"{where}.model must be one of {', '.join(IM_CIRCUITS)}, got {model!r}")
        circuit = set(IM_CIRCUITS[model])
        allowed = (allowed - set(IM_CIRCUITS["T"])) | circuit
        required = (required - set(IM_CIRCUITS["T"])) | circuit
        what = f"an induction machine, model {model!r}"
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} for {what}")
    missing = sorted(required - set(data))
    if missing:
        raise ConfigError(f"{where}: missing key {missing[0]!r} for {what}")
    values: dict[str, Any] = {}
    for key, value in data.items():
        if key == "n_p":
            if not isinstance(value, int) or isinstance(value, bool):
                raise ConfigError(f"{where}.n_p must be an integer, got {value!r}")
            values[key] = value
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}.{key} must be a number, got {value!r}")
            values[key] = float(value)
    rating = rating_from_dict(rating_data) if rating_data is not None else None
    if model is not None and model != "T":
        circuit = {k: values.pop(k) for k in IM_CIRCUITS[model]}
        for k, v in circuit.items():  # before the conversion, so the message names the file's key
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{where}.{k} must be a positive finite number, got {v!r}")
        values.update(im_from_circuit(model, circuit))
    return cls(**values, rating=rating)


def rating_from_dict(data: Any) -> Rating:
    if not isinstance(data, dict):
        raise ConfigError("rating: expected a table")
    names = {f.name for f in fields(Rating)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"rating: unknown key {unknown[0]!r}")
    missing = sorted(names - set(data))
    if missing:
        raise ConfigError(f"rating: missing key {missing[0]!r}")
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise ConfigError(f"rating.{k} must be a positive number, got {v!r}")
    return Rating(**{k: float(v) for k, v in data.items()})


def spec_from_dict(data: dict[str, Any], source: str = "<dict>") -> MachineSpec:
    """Parse a whole machine document: `[machine]`, optional `[rating]`, `[sample]`."""
    unknown = sorted(set(data) - {"machine", "rating", "sample"})
    if unknown:
        raise ConfigError(f"{source}: unknown table {unknown[0]!r} (expected machine, rating, sample)")
    if "machine" not in data:
        raise ConfigError(f"{source}: missing [machine] table")
    if not isinstance(data["machine"], dict):
        raise ConfigError(f"{source}: [machine] must be a table, got {data['machine']!r}")
    machine = dict(data["machine"])
    if "rating" in data:
        machine["rating"] = data["rating"]
    try:
        params = machine_from_dict(machine)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    sample = data.get("sample")
    if not isinstance(sample, dict) or "T_s" not in sample:
        raise ConfigError(f"{source}: missing [sample] table with T_s")
    extra = sorted(set(sample) - {"T_s"})
    if extra:
        raise ConfigError(f"{source}: sample: unknown key {extra[0]!r}")
    T_s = sample["T_s"]
    if isinstance(T_s, bool) or not isinstance(T_s, (int, float)) or not (0 < T_s < 1):
        raise ConfigError(f"{source}: sample.T_s must be a period in seconds (0 < T_s < 1), got {T_s!r}")
    return MachineSpec(params=params, T_s=float(T_s))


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
