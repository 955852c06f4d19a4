"""Drive scenarios as data: TOML files under `sim_ecu/scenarios/`, loaded into a frozen `Scenario`.

Format (all speeds mechanical rad/s, torques N m, times s; every key is checked)::

    [scenario]
    description = "..."
    machine = "im-paper"        # sim_ecu/machines/<name>.toml, or a path (relative to this file);
                                # or give an inline [machine] table (+ optional [rating]) instead
    T_s = 1e-4                  # optional: overrides the machine file's [sample] T_s
    duration = 9.0
    U_DC = 560.0                # V
    seed = 1                    # noise seed
    feedback = "sensored"       # default control feedback: "sensored" | "estimator"
    mechanics = "dynamic"       # "imposed": w_M follows [speed] exactly, the load profile is
                                # the torque command (a dynamometer holds the speed)
    n_sub = 4                   # RK4 sub-steps per sample

    [initial]                   # optional
    w_M = 0.0
    theta_M = 0.0
    premagnetise = false        # IM: start at rotor flux psi_ref on the alpha axis
    magnetise = 0.0             # IM: DC magnetisation for this long (s) before the control
                                # starts: the flux current psi_ref / L_m on the alpha axis, no
                                # speed loop (a drive's start sequence); [speed] starts after it
    magnetise_boost = 1.0       # IM: the flux current's factor over the first half of it (a
                                # flux boost: two DC levels, which tell R_s from the inverter's error)

    [speed]                     # w_M reference, piecewise: held, stepped, ramped
    initial = 2.0
    steps = [{ t = 2.0, value = 80.0 }]
    ramps = [{ t0 = 1.0, t1 = 3.0, value = -10.0 }]   # linear from the value held at t0

    [load]                      # tau_L, same shape, plus
    k_w = 0.0                   # speed-proportional load tau_L += k_w w_M (N m s/rad)

    [[parameter_steps]]         # the *true* plant parameter jumps by `factor` at t
    param = "R_s"               # induction: R_s R_r L_s L_r L_m J B; pmsm: R_s L_s psi_f J B
    t = 3.0
    factor = 1.2                # x the plant's initial value

    [[parameter_ramps]]         # ... or moves linearly to factor x initial over [t0, t1]
    param = "R_s"               # (thermal drift); steps and ramps of one parameter must not overlap
    t0 = 0.5
    t1 = 10.5
    factor = 1.3

    [parameter_file]            # the drive's parameter file (estimators and FOC) against the plant:
    R_s = 1.25                  # factor x the plant's value (default 1). IM: scaling L_m keeps the
    L_m = 0.9                   # leakage inductances L_s - L_m and L_r - L_m (L_s, L_r move by dL_m)

    [saturation]                # IM plant main-flux saturation L_m0 / (1 + (a |psi_m|)^b), see
    a_pu = 0.873                # plants/im.py; a = a_pu / psi_n with the rated stator flux
    b = 7.0                     # psi_n = u_n / (n_p w_M_n); defaults: motulator's / Qu 2012 curve

    [sensors]                   # phase-current sensors on phases a and b (c = -a - b), per unit of
    noise = 0.003               # the rated peak current i_n: gaussian sigma,
    offset = [0.005, -0.005]    # offsets,
    gain = [0.005, -0.005]      # gain errors (1 % mismatch between the phases),
    bits = 12                   # ADC resolution over
    full_scale = 2.0            # +- full_scale x i_n (LSB = 2 full_scale i_n / 2^bits)

    [noise]
    i_sigma = 0.0               # A, gaussian current-sensor noise (per phase-frame axis)
    i_lsb = 0.0                 # A, current quantisation step (0: none)
    dead_time_voltage = 0.0     # V per phase
    dead_time_band = 0.0        # A, linear zone of the dead-time sign
    dead_time_compensation = 0.0  # V per phase the inverter adds back along the *measured*
                                # current's sign (same linear zone): the residual is
                                # dead_time_voltage - dead_time_compensation, larger at zero crossings
    tau_L_sigma = 0.0           # N m, white load-torque noise per sample (process noise)

    [controller]                # optional FOC overrides, names of fluxtrack.sim_ecu.foc.FocGains

    [segments]                  # named metric windows [t0, t1]
    "2 rad/s" = [0.5, 2.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import REQUIRED, Key, Table
from fluxtrack.core.machines import (ImParams, MachineParams, builtin_machine_dir, load_machine,
                                     machine_from_dict, read_toml)
from fluxtrack.sim_ecu.foc import OVERRIDABLE, derive_gains

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
MACHINE_DIR = builtin_machine_dir()

# Qu et al. 2012 / motulator 2.2 kW machine: L_s(psi) = 0.34 / (1 + (0.84 psi)^7) at the rated
# stator flux 400 V sqrt(2/3) / (2 pi 50 Hz) = 1.04 Wb: a_pu = 0.84 x 1.04
SAT_A_PU_DEFAULT = 0.84 * 400.0 * math.sqrt(2.0 / 3.0) / (2.0 * math.pi * 50.0)
SAT_B_DEFAULT = 7.0

STEPPABLE = {
    "induction": ("R_s", "R_r", "L_s", "L_r", "L_m", "J", "B"),
    "pmsm": ("R_s", "L_s", "psi_f", "J", "B"),
}


@dataclass(frozen=True)
class Profile:
    """Piecewise signal: `initial`, then steps (t, value) and ramps (t0, t1, value), in time order."""

    initial: float = 0.0
    steps: tuple[tuple[float, float], ...] = ()
    ramps: tuple[tuple[float, float, float], ...] = ()

    def breakpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, value) corners of the piecewise-linear signal; a step is two corners at one t."""
        events = [(t, t, v) for t, v in self.steps] + list(self.ramps)
        events.sort(key=lambda e: e[0])
        ts, vs = [0.0], [self.initial]
        for t0, t1, v in events:
            ts += [t0, t1]
            vs += [vs[-1], v]
        return np.array(ts), np.array(vs)

    def sample(self, t: np.ndarray) -> np.ndarray:
        """Values at times t (s)."""
        bt, bv = self.breakpoints()
        t = np.asarray(t, dtype=np.float64)
        i = np.searchsorted(bt, t, side="right") - 1
        i = np.clip(i, 0, len(bt) - 1)
        j = np.minimum(i + 1, len(bt) - 1)
        dt = bt[j] - bt[i]
        frac = np.where(dt > 0, (t - bt[i]) / np.where(dt > 0, dt, 1.0), 0.0)
        frac = np.where(j == i, 0.0, np.clip(frac, 0.0, 1.0))
        return bv[i] + frac * (bv[j] - bv[i])

    def __call__(self, t: float) -> float:
        return float(self.sample(np.array([t]))[0])


@dataclass(frozen=True)
class ParameterStep:
    """At time t (s) the true plant parameter `param` becomes factor x its initial value."""

    param: str
    t: float
    factor: float


@dataclass(frozen=True)
class ParameterRamp:
    """Over [t0, t1] (s) the true plant parameter `param` moves linearly to factor x its initial
    value (from the value it has at t0)."""

    param: str
    t0: float
    t1: float
    factor: float


@dataclass(frozen=True)
class NoiseParams:
    """i_sigma (A), i_lsb (A), dead_time_voltage (V), dead_time_band (A), tau_L_sigma (N m),
    dead_time_compensation (V)."""

    i_sigma: float = 0.0
    i_lsb: float = 0.0
    dead_time_voltage: float = 0.0
    dead_time_band: float = 0.0
    tau_L_sigma: float = 0.0
    dead_time_compensation: float = 0.0


@dataclass(frozen=True)
class SensorParams:
    """Phase-current sensors on phases a and b, in A: noise sigma, offsets, gain errors
    (per unit), quantisation step lsb (0: none)."""

    sigma: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    gain: tuple[float, float] = (0.0, 0.0)
    lsb: float = 0.0


@dataclass(frozen=True)
class Saturation:
    """IM plant main-flux saturation L_m0 / (1 + (a |psi_m|)^b): a (1/Wb), b."""

    a: float = 0.0
    b: float = 0.0


@dataclass(frozen=True)
class InitialState:
    w_M: float = 0.0
    theta_M: float = 0.0
    premagnetise: bool = False
    magnetise: float = 0.0
    """IM: seconds of DC magnetisation (the flux current on the alpha axis) before control."""
    magnetise_boost: float = 1.0
    """IM: the flux current's factor over the first half of the magnetisation."""


@dataclass(frozen=True)
class Segment:
    name: str
    t0: float
    t1: float


@dataclass(frozen=True)
class Scenario:
    """A whole drive scenario; see the module docstring for the TOML it comes from."""

    name: str
    params: MachineParams
    T_s: float
    duration: float
    U_DC: float
    speed: Profile
    load: Profile = field(default_factory=Profile)
    load_k_w: float = 0.0
    parameter_steps: tuple[ParameterStep, ...] = ()
    parameter_ramps: tuple[ParameterRamp, ...] = ()
    parameter_file: tuple[tuple[str, float], ...] = ()
    saturation: Saturation = field(default_factory=Saturation)
    sensors: SensorParams | None = None
    noise: NoiseParams = field(default_factory=NoiseParams)
    initial: InitialState = field(default_factory=InitialState)
    feedback: str = "sensored"
    mechanics: str = "dynamic"
    n_sub: int = 4
    seed: int = 0
    controller: tuple[tuple[str, Any], ...] = ()
    segments: tuple[Segment, ...] = ()
    description: str = ""
    machine: str = "inline"
    source: str = ""

    @property
    def machine_type(self) -> str:
        return self.params.type

    @property
    def estimator_params(self) -> MachineParams:
        """The drive's parameter file: what the estimators and the FOC are given (the plant's
        parameters times the [parameter_file] factors; the unsaturated values)."""
        return file_params(self.params, dict(self.parameter_file))

    def parameter_profile(self, name: str) -> Profile | None:
        """The true plant parameter `name` as factor x its initial value over time (steps and
        ramps), or None when it stays constant."""
        steps = tuple((s.t, s.factor) for s in self.parameter_steps if s.param == name)
        ramps = tuple((r.t0, r.t1, r.factor) for r in self.parameter_ramps if r.param == name)
        if not steps and not ramps:
            return None
        return Profile(1.0, tuple(sorted(steps)), tuple(sorted(ramps)))

    @property
    def n_samples(self) -> int:
        return int(round(self.duration / self.T_s))

    @property
    def controller_overrides(self) -> dict[str, Any]:
        return dict(self.controller)

    def segment(self, name: str) -> Segment:
        for s in self.segments:
            if s.name == name:
                return s
        raise ConfigError(f"scenario {self.name!r}: no segment {name!r}; known: {', '.join(s.name for s in self.segments)}")

    def shortened(self, duration: float) -> "Scenario":
        """The same scenario cut to `duration` (s); segments are clipped or dropped."""
        segs = tuple(Segment(s.name, s.t0, min(s.t1, duration)) for s in self.segments if s.t0 < duration)
        return replace(self, duration=float(duration), segments=segs)


# ---------------------------------------------------------------------------------------------
# loading

def scenario_names() -> list[str]:
    """Names of the built-in scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario TOML by path; ConfigError on any problem."""
    s = str(name_or_path)
    path = Path(s)
    if not (s.endswith(".toml") or "/" in s or path.exists()):
        path = SCENARIO_DIR / f"{s}.toml"
        if not path.exists():
            raise ConfigError(f"unknown scenario {s!r}; known: {', '.join(scenario_names())}")
    data = read_toml(path, "scenario")
    try:
        return scenario_from_dict(data, name=path.stem, base_dir=path.parent, source=str(path))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except (TypeError, KeyError, AttributeError, IndexError) as exc:  # a value of the wrong shape
        raise ConfigError(f"{path}: invalid scenario ({type(exc).__name__}: {exc})") from None


SCENARIO_FILE = Table("scenario file", (
    Key("scenario", "table", {}, "the run"),
    Key("machine", "table", None, "an inline machine (instead of scenario.machine)"),
    Key("rating", "table", None, "the inline machine's rating"),
    Key("initial", "table", {}, "initial state"),
    Key("speed", "table", None, "w_M reference profile (required; checked after [scenario])"),
    Key("load", "table", {}, "load torque profile"),
    Key("parameter_steps", "list", [], "true plant parameter jumps", expect="an array of tables [[parameter_steps]]"),
    Key("parameter_ramps", "list", [], "true plant parameter drifts", expect="an array of tables [[parameter_ramps]]"),
    Key("parameter_file", "table", {}, "the drive's parameter file against the plant (factors)"),
    Key("saturation", "table", None, "IM plant main-flux saturation"),
    Key("sensors", "table", None, "phase-current sensor model"),
    Key("noise", "table", {}, "sensor noise and inverter error"),
    Key("controller", "table", {}, "FOC gain overrides"),
    Key("segments", "table", {}, "named metric windows [t0, t1]"),
), doc_keys=False, document=True)
SCENARIO = Table("scenario", (
    Key("name", "str", None, "name (default: the file name)"),
    Key("description", "str", "", "one line"),
    Key("machine", "str", None, "shipped machine name or machine TOML path", expect="a name or path"),
    Key("T_s", "float", None, "sample period (overrides the machine file's)", unit="s", gt=0, lt=1),
    Key("duration", "float", REQUIRED, "simulated time", unit="s", gt=0),
    Key("U_DC", "float", REQUIRED, "DC-link voltage", unit="V", gt=0),
    Key("seed", "int", 0, "noise seed", ge=0),
    Key("feedback", "str", "sensored", "default control feedback", choices=("sensored", "estimator")),
    Key("mechanics", "str", "dynamic", "imposed: a dynamometer holds w_M", choices=("dynamic", "imposed")),
    Key("n_sub", "int", 4, "RK4 sub-steps per sample", ge=1, le=100),
), doc_keys=False)
INITIAL = Table("initial", (
    Key("w_M", "float", 0.0, "initial speed", unit="rad/s"),
    Key("theta_M", "float", 0.0, "initial angle", unit="rad"),
    Key("premagnetise", "bool", False, "IM: start at rotor flux psi_ref"),
    Key("magnetise", "float", 0.0, "IM: DC magnetisation before the control starts", unit="s", ge=0),
    Key("magnetise_boost", "float", 1.0, "IM: flux-current factor over the first half of it", gt=0, le=3),
), doc_keys=False)
_PROFILE = (
    Key("initial", "float", 0.0, "value from t = 0"),
    Key("steps", "list", [], "[{ t, value }]", expect="an array of tables"),
    Key("ramps", "list", [], "[{ t0, t1, value }], linear from the value held at t0", expect="an array of tables"),
)
SPEED = Table("speed", _PROFILE, doc_keys=False)
LOAD = Table("load", (*_PROFILE, Key("k_w", "float", 0.0, "speed-proportional load", unit="N m s/rad", ge=0)),
             doc_keys=False)
STEP = Table("step", (Key("t", "float", REQUIRED, unit="s", ge=0), Key("value", "float", REQUIRED)), doc_keys=False)
RAMP = Table("ramp", (Key("t0", "float", REQUIRED, unit="s", ge=0), Key("t1", "float", REQUIRED, unit="s", ge=0),
                      Key("value", "float", REQUIRED)), doc_keys=False)
PARAMETER_STEP = Table("parameter step", (
    Key("param", "str", REQUIRED, "the plant parameter"),
    Key("t", "float", REQUIRED, "when", unit="s", ge=0),
    Key("factor", "float", REQUIRED, "x its initial value", gt=0),
), doc_keys=False)
PARAMETER_RAMP = Table("parameter ramp", (
    Key("param", "str", REQUIRED, "the plant parameter"),
    Key("t0", "float", REQUIRED, "start", unit="s", ge=0),
    Key("t1", "float", REQUIRED, "end", unit="s", ge=0),
    Key("factor", "float", REQUIRED, "x its initial value at t1", gt=0),
), doc_keys=False)
SATURATION = Table("saturation", (
    Key("a_pu", "float", SAT_A_PU_DEFAULT, "a x the rated stator flux", gt=0),
    Key("b", "float", SAT_B_DEFAULT, "exponent", gt=0),
), doc_keys=False)
SENSORS = Table("sensors", (
    Key("noise", "float", 0.0, "gaussian sigma, per unit of i_n", ge=0),
    Key("offset", "list", [0.0, 0.0], "offsets of phases a, b, per unit of i_n", expect="[phase a, phase b] numbers"),
    Key("gain", "list", [0.0, 0.0], "gain errors of phases a, b, per unit", expect="[phase a, phase b] numbers"),
    Key("bits", "int", 0, "ADC resolution (0: no quantisation)", ge=0, le=24),
    Key("full_scale", "float", 2.0, "ADC range +- full_scale x i_n", gt=0),
), doc_keys=False)
NOISE = Table("noise", (
    Key("i_sigma", "float", 0.0, "gaussian current-sensor noise", unit="A", ge=0),
    Key("i_lsb", "float", 0.0, "current quantisation step (0: none)", unit="A", ge=0),
    Key("dead_time_voltage", "float", 0.0, "dead-time voltage error per phase", unit="V", ge=0),
    Key("dead_time_band", "float", 0.0, "linear zone of the dead-time sign", unit="A", ge=0),
    Key("tau_L_sigma", "float", 0.0, "white load-torque noise per sample", unit="N m", ge=0),
    Key("dead_time_compensation", "float", 0.0, "dead-time voltage the inverter adds back", unit="V", ge=0),
), doc_keys=False)
CONTROLLER = Table("controller", tuple(
    Key(name, "bool", None) if name == "anti_windup" else Key(name, "float", None, ge=0) for name in OVERRIDABLE
), doc="FOC overrides (fluxtrack.sim_ecu.foc.FocGains)", doc_keys=False)


def _profile(table: dict, where: str, schema: Table = SPEED) -> tuple[Profile, dict]:
    v = schema.check(table, where)
    steps, ramps = [], []
    for i, st in enumerate(v["steps"]):
        w = f"{where}.steps[{i}]"
        if not isinstance(st, dict):
            raise ConfigError(f"{w}: expected a table {{ t = ..., value = ... }}")
        st = STEP.check(st, w)
        steps.append((st["t"], st["value"]))
    for i, r in enumerate(v["ramps"]):
        w = f"{where}.ramps[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{w}: expected a table {{ t0 = ..., t1 = ..., value = ... }}")
        r = RAMP.check(r, w)
        if not r["t1"] > r["t0"]:
            raise ConfigError(f"{w}: t1 ({r['t1']}) must be after t0 ({r['t0']})")
        ramps.append((r["t0"], r["t1"], r["value"]))
    events = sorted([(t, t) for t, _ in steps] + [(a, b) for a, b, _ in ramps])
    for (a0, a1), (b0, _) in zip(events, events[1:]):
        if b0 < a1 or (a0 == a1 == b0):
            raise ConfigError(f"{where}: steps/ramps overlap at t = {b0}")
    return Profile(v["initial"], tuple(sorted(steps)), tuple(sorted(ramps))), v


def _param_name(p: str, params: MachineParams, where: str) -> str:
    if p not in STEPPABLE[params.type]:
        raise ConfigError(f"{where}.param must be one of {', '.join(STEPPABLE[params.type])} for a "
                          f"{params.type} machine, got {p!r}")
    return p


def scenario_from_dict(data: dict[str, Any], name: str = "scenario", base_dir: Path | None = None,
                       source: str = "<dict>") -> Scenario:
    """Validate and build a Scenario from parsed TOML."""
    doc = SCENARIO_FILE.check(data, "scenario file")
    sc = SCENARIO.check(doc["scenario"], "scenario")
    name = sc["name"] if sc["name"] is not None else name

    # machine: by name/path, or inline
    if sc["machine"] is not None and doc["machine"] is not None:
        raise ConfigError("give either scenario.machine or an inline [machine] table, not both")
    T_s_machine = None
    if doc["machine"] is not None:
        m = dict(doc["machine"])
        if doc["rating"] is not None:
            m["rating"] = doc["rating"]
        params = machine_from_dict(m)
        machine_name = "inline"
    elif sc["machine"] is not None:
        ref = sc["machine"]
        if doc["rating"] is not None:
            raise ConfigError("[rating] only goes with an inline [machine] table")
        spec = load_machine(ref, base_dir)  # a shipped machine by name, or a path
        params, T_s_machine, machine_name = spec.params, spec.T_s, ref
    else:
        raise ConfigError("no machine: set scenario.machine or give an inline [machine] table")

    if sc["T_s"] is not None:
        T_s = sc["T_s"]
    elif T_s_machine is not None:
        T_s = T_s_machine
    else:
        raise ConfigError("scenario: missing key 'T_s' (needed with an inline machine)")
    duration, U_DC, seed = sc["duration"], sc["U_DC"], sc["seed"]
    feedback, mechanics, n_sub, description = sc["feedback"], sc["mechanics"], sc["n_sub"], sc["description"]

    it = INITIAL.check(doc["initial"], "initial")
    if it["premagnetise"] and params.type != "induction":
        raise ConfigError("initial.premagnetise only applies to an induction machine")
    if it["magnetise"] > 0.0 and params.type != "induction":
        raise ConfigError("initial.magnetise only applies to an induction machine")
    initial = InitialState(it["w_M"], it["theta_M"], it["premagnetise"], it["magnetise"], it["magnetise_boost"])

    if doc["speed"] is None:
        raise ConfigError("missing [speed] table")
    speed, _ = _profile(doc["speed"], "speed")
    load, lt = _profile(doc["load"], "load", LOAD)
    k_w = lt["k_w"]

    steps = []
    for i, st in enumerate(doc["parameter_steps"]):
        w = f"parameter_steps[{i}]"
        if not isinstance(st, dict):
            raise ConfigError(f"{w}: expected a table")
        st = PARAMETER_STEP.check(st, w)
        steps.append(ParameterStep(_param_name(st["param"], params, w), st["t"], st["factor"]))
    steps.sort(key=lambda s: s.t)
    # every intermediate parameter set must be a valid machine
    current = params
    for st in steps:
        try:
            current = replace(current, **{st.param: getattr(params, st.param) * st.factor})
        except ConfigError as exc:
            raise ConfigError(f"parameter step {st.param} x{st.factor} at t = {st.t}: {exc}") from None

    ramps = []
    for i, r in enumerate(doc["parameter_ramps"]):
        w = f"parameter_ramps[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{w}: expected a table")
        r = PARAMETER_RAMP.check(r, w)
        p = _param_name(r["param"], params, w)
        t0, t1, f = r["t0"], r["t1"], r["factor"]
        if not t1 > t0:
            raise ConfigError(f"{w}: t1 ({t1}) must be after t0 ({t0})")
        try:
            replace(params, **{p: getattr(params, p) * f})
        except ConfigError as exc:
            raise ConfigError(f"parameter ramp {p} to x{f}: {exc}") from None
        ramps.append(ParameterRamp(p, t0, t1, f))
    ramps.sort(key=lambda r: r.t0)
    for pname in {r.param for r in ramps}:  # steps and ramps of one parameter must not overlap
        _profile({"steps": [{"t": s.t, "value": s.factor} for s in steps if s.param == pname],
                  "ramps": [{"t0": r.t0, "t1": r.t1, "value": r.factor} for r in ramps if r.param == pname]},
                 f"parameter {pname}")

    file_table = Table("parameter_file", tuple(Key(k, "float", None, "factor x the plant's value", gt=0)
                                               for k in STEPPABLE[params.type]))
    file_factors = {k: v for k, v in file_table.check(doc["parameter_file"]).items() if v is not None}
    try:
        file_params(params, file_factors)
    except ConfigError as exc:
        raise ConfigError(f"parameter_file: {exc}") from None

    sat = Saturation()
    if doc["saturation"] is not None:
        if params.type != "induction":
            raise ConfigError("[saturation] (main-flux saturation) only applies to an induction machine")
        st_t = SATURATION.check(doc["saturation"])
        r = params.nominal()
        psi_n = r.u_n / (params.n_p * r.w_M_n)  # rated stator flux (Wb)
        sat = Saturation(st_t["a_pu"] / psi_n, st_t["b"])

    sensors = None
    if doc["sensors"] is not None:
        se = SENSORS.check(doc["sensors"])
        i_n = params.nominal().i_n
        pair = {}
        for key in ("offset", "gain"):
            v = se[key]
            if (len(v) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)):
                raise ConfigError(f"sensors.{key} must be [phase a, phase b] numbers, got {v!r}")
            pair[key] = (float(v[0]), float(v[1]))
        if any(abs(g) >= 0.5 for g in pair["gain"]):
            raise ConfigError(f"sensors.gain must be per-unit errors below 0.5, got {list(pair['gain'])}")
        bits, fs = se["bits"], se["full_scale"]
        sensors = SensorParams(sigma=se["noise"] * i_n,
                               offset=(pair["offset"][0] * i_n, pair["offset"][1] * i_n), gain=pair["gain"],
                               lsb=2.0 * fs * i_n / 2 ** bits if bits else 0.0)

    noise = NoiseParams(**NOISE.check(doc["noise"]))
    if sensors is not None and (noise.i_sigma > 0 or noise.i_lsb > 0):
        raise ConfigError("give the current-sensor model either as [sensors] or as noise.i_sigma/i_lsb, not both")

    ct = {k: v for k, v in CONTROLLER.check(doc["controller"]).items() if v is not None}
    derive_gains(file_params(params, file_factors), T_s, ct)  # validates the combination

    segs = []
    for sname, rng in doc["segments"].items():
        if (not isinstance(rng, list) or len(rng) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in rng)):
            raise ConfigError(f"segments.{sname!r} must be [t0, t1], got {rng!r}")
        t0, t1 = float(rng[0]), float(rng[1])
        if not 0 <= t0 < t1 <= duration + 1e-12:
            raise ConfigError(f"segments.{sname!r} = [{t0}, {t1}] must satisfy 0 <= t0 < t1 <= duration ({duration})")
        segs.append(Segment(sname, t0, t1))

    return Scenario(
        name=name, params=params, T_s=T_s, duration=duration, U_DC=U_DC, speed=speed, load=load,
        load_k_w=k_w, parameter_steps=tuple(steps), parameter_ramps=tuple(ramps),
        parameter_file=tuple(sorted(file_factors.items())), saturation=sat, sensors=sensors, noise=noise, initial=initial, feedback=feedback,
        mechanics=mechanics, n_sub=n_sub, seed=seed, controller=tuple(sorted(ct.items())),
        segments=tuple(segs), description=description, machine=machine_name, source=source,
    )


def file_params(params: MachineParams, factors: dict[str, float]) -> MachineParams:
    """`params` with each named parameter scaled by its factor; an induction machine's L_m
    factor keeps the leakage inductances (L_s and L_r move by the same dL_m), as a parameter
    file from a no-load test with the wrong magnetising inductance would."""
    if not factors:
        return params
    changes = {k: getattr(params, k) * f for k, f in factors.items()}
    if isinstance(params, ImParams) and "L_m" in factors:
        dL = changes["L_m"] - params.L_m
        changes["L_s"] = changes.get("L_s", params.L_s) + dL
        changes["L_r"] = changes.get("L_r", params.L_r) + dL
    return replace(params, **changes)


def is_im(scenario: Scenario) -> bool:
    return isinstance(scenario.params, ImParams)
