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


_TOP = {"scenario", "machine", "rating", "initial", "speed", "load", "parameter_steps", "noise",
        "controller", "segments", "parameter_ramps", "parameter_file", "saturation", "sensors"}
_SCENARIO_KEYS = {"name", "description", "machine", "T_s", "duration", "U_DC", "seed", "feedback",
                  "mechanics", "n_sub"}


def _table(data: dict, key: str, where: str = "") -> dict:
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{where}{key}: expected a table")
    return v


def _check_keys(table: dict, allowed: set[str] | tuple[str, ...], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]!r} in [{where}] (allowed: {', '.join(sorted(allowed))})")


def _num(table: dict, key: str, where: str, default: float | None = None, *, lo: float | None = None,
         positive: bool = False) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(f"[{where}] missing key {key!r}")
        return float(default)
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}.{key} must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"{where}.{key} must be > 0, got {v!r}")
    if lo is not None and v < lo:
        raise ConfigError(f"{where}.{key} must be >= {lo}, got {v!r}")
    return float(v)


def _profile(table: dict, where: str, extra: set[str] = frozenset()) -> Profile:
    _check_keys(table, {"initial", "steps", "ramps"} | set(extra), where)
    initial = _num(table, "initial", where, 0.0)
    steps, ramps = [], []
    for key in ("steps", "ramps"):
        if not isinstance(table.get(key, []), list):
            raise ConfigError(f"{where}.{key} must be an array of tables, got {table[key]!r}")
    for i, st in enumerate(table.get("steps", [])):
        w = f"{where}.steps[{i}]"
        if not isinstance(st, dict):
            raise ConfigError(f"{w}: expected a table {{ t = ..., value = ... }}")
        _check_keys(st, {"t", "value"}, w)
        steps.append((_num(st, "t", w, lo=0.0), _num(st, "value", w)))
    for i, r in enumerate(table.get("ramps", [])):
        w = f"{where}.ramps[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{w}: expected a table {{ t0 = ..., t1 = ..., value = ... }}")
        _check_keys(r, {"t0", "t1", "value"}, w)
        t0, t1 = _num(r, "t0", w, lo=0.0), _num(r, "t1", w, lo=0.0)
        if not t1 > t0:
            raise ConfigError(f"{w}: t1 ({t1}) must be after t0 ({t0})")
        ramps.append((t0, t1, _num(r, "value", w)))
    events = sorted([(t, t) for t, _ in steps] + [(a, b) for a, b, _ in ramps])
    for (a0, a1), (b0, _) in zip(events, events[1:]):
        if b0 < a1 or (a0 == a1 == b0):
            raise ConfigError(f"{where}: steps/ramps overlap at t = {b0}")
    return Profile(initial, tuple(sorted(steps)), tuple(sorted(ramps)))


def scenario_from_dict(data: dict[str, Any], name: str = "scenario", base_dir: Path | None = None,
                       source: str = "<dict>") -> Scenario:
    """Validate and build a Scenario from parsed TOML."""
    _check_keys(data, _TOP, "top level")
    sc = _table(data, "scenario")
    _check_keys(sc, _SCENARIO_KEYS, "scenario")
    name = str(sc.get("name", name))

    # machine: by name/path, or inline
    if "machine" in sc and "machine" in data:
        raise ConfigError("give either scenario.machine or an inline [machine] table, not both")
    T_s_machine = None
    if "machine" in data:
        m = dict(_table(data, "machine"))
        if "rating" in data:
            m["rating"] = _table(data, "rating")
        params = machine_from_dict(m)
        machine_name = "inline"
    elif "machine" in sc:
        ref = sc["machine"]
        if not isinstance(ref, str):
            raise ConfigError(f"scenario.machine must be a name or path, got {ref!r}")
        if "rating" in data:
            raise ConfigError("[rating] only goes with an inline [machine] table")
        spec = load_machine(ref, base_dir)  # a shipped machine by name, or a path
        params, T_s_machine, machine_name = spec.params, spec.T_s, ref
    else:
        raise ConfigError("no machine: set scenario.machine or give an inline [machine] table")

    if "T_s" in sc:
        T_s = _num(sc, "T_s", "scenario", positive=True)
        if not T_s < 1:
            raise ConfigError(f"scenario.T_s must be a period in seconds (0 < T_s < 1), got {T_s}")
    elif T_s_machine is not None:
        T_s = T_s_machine
    else:
        raise ConfigError("[scenario] missing key 'T_s' (needed with an inline machine)")
    duration = _num(sc, "duration", "scenario", positive=True)
    U_DC = _num(sc, "U_DC", "scenario", positive=True)
    seed = sc.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"scenario.seed must be a non-negative integer, got {seed!r}")
    feedback = sc.get("feedback", "sensored")
    if feedback not in ("sensored", "estimator"):
        raise ConfigError(f"scenario.feedback must be 'sensored' or 'estimator', got {feedback!r}")
    mechanics = sc.get("mechanics", "dynamic")
    if mechanics not in ("dynamic", "imposed"):
        raise ConfigError(f"scenario.mechanics must be 'dynamic' or 'imposed', got {mechanics!r}")
    n_sub = sc.get("n_sub", 4)
    if not isinstance(n_sub, int) or isinstance(n_sub, bool) or not 1 <= n_sub <= 100:
        raise ConfigError(f"scenario.n_sub must be an integer in 1..100, got {n_sub!r}")
    description = sc.get("description", "")
    if not isinstance(description, str):
        raise ConfigError("scenario.description must be a string")

    it = _table(data, "initial")
    _check_keys(it, {"w_M", "theta_M", "premagnetise"}, "initial")
    pre = it.get("premagnetise", False)
    if not isinstance(pre, bool):
        raise ConfigError(f"initial.premagnetise must be true or false, got {pre!r}")
    if pre and params.type != "induction":
        raise ConfigError("initial.premagnetise only applies to an induction machine")
    initial = InitialState(_num(it, "w_M", "initial", 0.0), _num(it, "theta_M", "initial", 0.0), pre)

    if "speed" not in data:
        raise ConfigError("missing [speed] table")
    speed = _profile(_table(data, "speed"), "speed")
    lt = _table(data, "load")
    load = _profile(lt, "load", {"k_w"})
    k_w = _num(lt, "k_w", "load", 0.0, lo=0.0)

    psteps = data.get("parameter_steps", [])
    if not isinstance(psteps, list):
        raise ConfigError("parameter_steps: expected an array of tables [[parameter_steps]]")
    steps = []
    for i, st in enumerate(psteps):
        w = f"parameter_steps[{i}]"
        if not isinstance(st, dict):
            raise ConfigError(f"{w}: expected a table")
        _check_keys(st, {"param", "t", "factor"}, w)
        p = st.get("param")
        if p not in STEPPABLE[params.type]:
            raise ConfigError(f"{w}.param must be one of {', '.join(STEPPABLE[params.type])} for a "
                              f"{params.type} machine, got {p!r}")
        steps.append(ParameterStep(p, _num(st, "t", w, lo=0.0), _num(st, "factor", w, positive=True)))
    steps.sort(key=lambda s: s.t)
    # every intermediate parameter set must be a valid machine
    current = params
    for st in steps:
        try:
            current = replace(current, **{st.param: getattr(params, st.param) * st.factor})
        except ConfigError as exc:
            raise ConfigError(f"parameter step {st.param} x{st.factor} at t = {st.t}: {exc}") from None

    pramps = data.get("parameter_ramps", [])
    if not isinstance(pramps, list):
        raise ConfigError("parameter_ramps: expected an array of tables [[parameter_ramps]]")
    ramps = []
    for i, r in enumerate(pramps):
        w = f"parameter_ramps[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{w}: expected a table")
        _check_keys(r, {"param", "t0", "t1", "factor"}, w)
        p = r.get("param")
        if p not in STEPPABLE[params.type]:
            raise ConfigError(f"{w}.param must be one of {', '.join(STEPPABLE[params.type])} for a "
                              f"{params.type} machine, got {p!r}")
        t0, t1 = _num(r, "t0", w, lo=0.0), _num(r, "t1", w, lo=0.0)
        if not t1 > t0:
            raise ConfigError(f"{w}: t1 ({t1}) must be after t0 ({t0})")
        f = _num(r, "factor", w, positive=True)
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

    pf = _table(data, "parameter_file")
    _check_keys(pf, STEPPABLE[params.type], "parameter_file")
    file_factors = {k: _num(pf, k, "parameter_file", positive=True) for k in pf}
    try:
        file_params(params, file_factors)
    except ConfigError as exc:
        raise ConfigError(f"parameter_file: {exc}") from None

    sat = Saturation()
    if "saturation" in data:
        if params.type != "induction":
            raise ConfigError("[saturation] (main-flux saturation) only applies to an induction machine")
        st_t = _table(data, "saturation")
        _check_keys(st_t, {"a_pu", "b"}, "saturation")
        a_pu = _num(st_t, "a_pu", "saturation", SAT_A_PU_DEFAULT, positive=True)
        b = _num(st_t, "b", "saturation", SAT_B_DEFAULT, positive=True)
        r = params.nominal()
        psi_n = r.u_n / (params.n_p * r.w_M_n)  # rated stator flux (Wb)
        sat = Saturation(a_pu / psi_n, b)

    sensors = None
    if "sensors" in data:
        se = _table(data, "sensors")
        _check_keys(se, {"noise", "offset", "gain", "bits", "full_scale"}, "sensors")
        i_n = params.nominal().i_n
        pair = {}
        for key in ("offset", "gain"):
            v = se.get(key, [0.0, 0.0])
            if (not isinstance(v, list) or len(v) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)):
                raise ConfigError(f"sensors.{key} must be [phase a, phase b] numbers, got {v!r}")
            pair[key] = (float(v[0]), float(v[1]))
        if any(abs(g) >= 0.5 for g in pair["gain"]):
            raise ConfigError(f"sensors.gain must be per-unit errors below 0.5, got {list(pair['gain'])}")
        bits = se.get("bits", 0)
        if not isinstance(bits, int) or isinstance(bits, bool) or not 0 <= bits <= 24:
            raise ConfigError(f"sensors.bits must be an integer in 0..24 (0: no quantisation), got {bits!r}")
        fs = _num(se, "full_scale", "sensors", 2.0, positive=True)
        sensors = SensorParams(sigma=_num(se, "noise", "sensors", 0.0, lo=0.0) * i_n,
                               offset=(pair["offset"][0] * i_n, pair["offset"][1] * i_n), gain=pair["gain"],
                               lsb=2.0 * fs * i_n / 2 ** bits if bits else 0.0)

    nt = _table(data, "noise")
    nkeys = ("i_sigma", "i_lsb", "dead_time_voltage", "dead_time_band", "tau_L_sigma", "dead_time_compensation")
    _check_keys(nt, set(nkeys), "noise")
    noise = NoiseParams(*(_num(nt, k, "noise", 0.0, lo=0.0) for k in nkeys))
    if sensors is not None and (noise.i_sigma > 0 or noise.i_lsb > 0):
        raise ConfigError("give the current-sensor model either as [sensors] or as noise.i_sigma/i_lsb, not both")

    ct = _table(data, "controller")
    _check_keys(ct, set(OVERRIDABLE), "controller")
    for k, v in ct.items():
        if k == "anti_windup":
            if not isinstance(v, bool):
                raise ConfigError(f"controller.anti_windup must be true or false, got {v!r}")
        else:
            _num(ct, k, "controller", lo=0.0)
    derive_gains(file_params(params, file_factors), T_s, ct)  # validates the combination

    segs = []
    for sname, rng in _table(data, "segments").items():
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
