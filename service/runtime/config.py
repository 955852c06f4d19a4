"""The service configuration (`fluxtrack serve --config fluxtrack.toml`) -> frozen runtime settings.

Tables (every key documented in service/CONFIG.md and in the shipped service/fluxtrack.toml):
`[bus]` python-can keyword arguments; `[[drive]]` one per served drive; `[input]` the signal
mapping (service/runtime/inputs.py); `[publish]` CAN outputs and commands; `[zenoh]` passed to
service/runtime/zenoh_config.py; `[log]` structured logs and CAN recording; `[supervision]` gap and
timeout limits in sample periods; `[supervision.health]` the estimator health monitor
(service/runtime/health.py: NIS band, covariance, encoder cross-check, reset / fallback policy).

Strict by design: an unknown key, a missing DBC or machine file, or a mapping naming a message or
signal the DBC does not have raises one `ConfigError` before anything is opened. Command-line
options override the file (`apply_overrides`), so a stock config can be pointed at another bus
or motor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from fluxtrack.runtime.health import HealthConfig
from fluxtrack.runtime.inputs import InputMapping, check_against_dbc, load_dbc, mapping_from_dict
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import Key, Table
from fluxtrack.core.signals import ALGORITHM_IDS
from fluxtrack.core.machines import MachineSpec, load_machine, read_toml, spec_from_dict
from fluxtrack.core.cpus import check_setting as check_loop_cpu
from fluxtrack.dbc.e2e import COUNTER_RULES

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "fluxtrack.toml"  # the package root (service/)
MAX_DRIVES = 16
LOG_LEVELS = ("debug", "info", "warning", "error")
LOG_FORMATS = ("json", "kv")
RECORD_SUFFIXES = (".asc", ".blf", ".log", ".csv", ".trc", ".txt", ".mf4", ".mcap")
FD_MODES = ("auto", "on", "off")


@dataclass(frozen=True)
class DriveConfig:
    """One served drive: id 0..15 (offsets every frame id), machine parameters and sample period
    T_s (s), algorithm (None: the default for the machine type), tuning overrides (passed to the
    estimator factory), decimation (EST_STATE every k-th sample), input mapping."""

    id: int
    spec: MachineSpec
    algorithm: str | None
    tuning: Mapping[str, Any]
    decimation: int
    input: InputMapping

    @property
    def T_s(self) -> float:
        return self.input.T_s or self.spec.T_s


@dataclass(frozen=True)
class PublishConfig:
    """can: publish EST_* on the bus; fd: 'auto' (EST_STATE_FD when the input is FD-batched),
    'on', 'off'; commands: accept EST_COMMAND from the bus; load: EST_LOAD for every processed
    sample (the lockstep ECU's acknowledgement, the load feed-forward); status_period_s /
    params_period_s: None = the DBC cycle time."""

    can: bool = True
    fd: str = "auto"
    commands: bool = True
    load: bool = True
    status_period_s: float | None = None
    params_period_s: float | None = None


@dataclass(frozen=True)
class LogConfig:
    """level, format ('json' lines or 'kv' key=value), file ('' = stderr), record: path of a CAN
    recording of every received frame ('' = off; format by suffix: .asc .blf .log .csv .trc .txt .mf4 .mcap),
    report_interval_s: period of the status log line (0 = only at exit)."""

    level: str = "info"
    format: str = "kv"
    file: str = ""
    record: str = ""
    report_interval_s: float = 5.0


@dataclass(frozen=True)
class SupervisionConfig:
    """All in sample periods T_s. coast_cycles: a gap up to this long is bridged by predicting only
    and stays valid; fault_cycles: no good sample for this long -> fault (between the two: also
    predicted over, then degraded, estimates not valid); recover_samples: good samples after a
    degraded gap before the estimate is valid again;
    late_cycles: a frame processed later than this after its reception is counted late;
    latency_window: size of the latency ring (samples); converge_cycles: an estimator still
    CONVERGING after this many samples is published DEGRADED (its estimates withheld), and after
    twice as many it is reset (a filter that settled on a wrong solution gets a fresh start);
    max_age_cycles: realtime mode only -- a sample older than this (kernel receive time -> now)
    when the loop gets to it is shed (a backlog: skipped, counted, bridged to the newest), and no
    estimate older than this is published as valid;
    health: the estimator health monitor's settings (`[supervision.health]`, times in s), None
    when `enabled = false`."""

    coast_cycles: int = 10
    fault_cycles: int = 1000
    recover_samples: int = 20
    late_cycles: int = 10
    latency_window: int = 4096
    converge_cycles: int = 5000
    max_age_cycles: int = 5
    health: HealthConfig | None = field(default_factory=HealthConfig)


@dataclass(frozen=True)
class E2EConfig:
    """counter: the E2E alive-counter rule of every protected frame, received and sent alike:
    "p01" (strict AUTOSAR Profile 1: 0..14, 15 invalid; the default) or "nibble16" (0..15)."""

    counter: str = "p01"

    @property
    def counter_modulo(self) -> int:
        return COUNTER_RULES[self.counter]


@dataclass(frozen=True)
class RealtimeConfig:
    """loop_cpu: the sample loop's CPU -- "auto" (under a real-time policy with >= 2 CPUs: the
    highest allowed one, the service's other threads and workers on the rest), "off", or a CPU
    number (fluxtrack.core.cpus)."""

    loop_cpu: str | int = "auto"


@dataclass(frozen=True)
class ServiceConfig:
    """Everything `serve` runs with. bus: python-can kwargs; zenoh: the validated ZenohConfig."""

    source: str
    bus: Mapping[str, Any]
    drives: tuple[DriveConfig, ...]
    publish: PublishConfig
    zenoh: Any
    log: LogConfig
    supervision: SupervisionConfig
    warnings: tuple[str, ...] = ()  # one line each, logged by the service once it has a logger
    e2e: E2EConfig = field(default_factory=E2EConfig)  # [e2e]: the counter rule, both directions
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)  # [realtime]: CPU placement


def fit_algorithm(algorithm: str | None, spec: MachineSpec, where: str, from_params: bool) -> tuple[str | None, str | None]:
    """(algorithm, warning): a configured algorithm checked against the drive's machine. One that
    is for another machine type is an error in the file itself, but when the machine came from
    `--params` (the file's algorithm was chosen for its own machine) it is replaced by the
    machine's default, with a one-line warning."""
    from fluxtrack.estimators.base import default_name, names

    mtype = spec.params.type
    if algorithm is None or algorithm in names(mtype):
        return algorithm, None
    if not from_params:
        raise ConfigError(f"{where} {algorithm!r} is not for {mtype} machines (choose from {', '.join(names(mtype))})")
    default = default_name(mtype)
    return default, (f"{where} {algorithm!r} does not fit the {mtype} machine of --params: using {default!r}, "
                     f"the {mtype} default (--algorithm chooses another)")


_H0 = HealthConfig()

CONFIG = Table("config", (
    Key("bus", "table", {}, "python-can keyword arguments"),
    Key("drive", "list", [{"id": 0}], "one table per served drive", expect="one or more tables"),
    Key("input", "table", None, "where the samples come from"),
    Key("publish", "table", {}, "CAN outputs and commands"),
    Key("zenoh", "table", None, "zenoh session and publishing"),
    Key("log", "table", {}, "logs and CAN recording"),
    Key("supervision", "table", {}, "gap and timeout limits"),
    Key("e2e", "table", {}, "the E2E counter rule"),
    Key("realtime", "table", {}, "CPU placement of the sample loop"),
), doc_keys=False, document=True)
DRIVE = Table("drive", (
    Key("id", "int", None, "drive id, added to every frame id", ge=0, le=MAX_DRIVES - 1, doc_default="position"),
    Key("machine", ("str", "table"), None, "machine TOML path, shipped name or inline machine document",
        doc_default="required", expect="a machine TOML path or an inline machine document"),
    Key("algorithm", "str", None, "estimator", choices=tuple(ALGORITHM_IDS), doc_default="by machine type"),
    Key("tuning", "table", {}, "estimator tuning overrides (ImTuning / PmsmTuning fields)"),
    Key("decimation", "int", 1, "EST_STATE every k-th sample", ge=1),
    Key("input", "table", None, "a per-drive input mapping", doc_default="`[input]`"),
))
PUBLISH = Table("publish", (
    Key("can", "bool", True, "publish EST_STATE, EST_PARAMS, EST_STATUS"),
    Key("fd", "str", "auto", "EST_STATE_FD per FD batch", choices=FD_MODES),
    Key("commands", "bool", True, "accept EST_COMMAND"),
    Key("load", "bool", True, "EST_LOAD for every processed sample"),
    Key("status_period_s", "float", None, "EST_STATUS period", unit="s", gt=0, doc_default="DBC (0.1)"),
    Key("params_period_s", "float", None, "EST_PARAMS period", unit="s", gt=0, doc_default="DBC (0.1)"),
))
LOG = Table("log", (
    Key("level", "str", "info", "log level", choices=LOG_LEVELS),
    Key("format", "str", "kv", "kv or json lines", choices=LOG_FORMATS),
    Key("file", "str", "", "log file; '' = stderr", expect="a path string"),
    Key("record", "str", "", "recording of every received frame, format by suffix", expect="a path string"),
    Key("report_interval_s", "float", 5.0, "status line period (0: only at exit)", unit="s", ge=0),
))
SUPERVISION = Table("supervision", (
    Key("coast_cycles", "int", 10, "gaps up to this long are bridged by prediction and stay valid", unit="T_s", ge=0),
    Key("fault_cycles", "int", 1000, "no good sample this long: fault", unit="T_s", ge=1),
    Key("recover_samples", "int", 20, "degraded for this many samples after a longer (coasted) gap", unit="T_s", ge=0),
    Key("late_cycles", "int", 10, "processed later than this after reception: late", unit="T_s", ge=1),
    Key("latency_window", "int", 4096, "latency percentiles over the last N samples", ge=16, le=1 << 20),
    Key("converge_cycles", "int", 5000, "CONVERGING longer than this: degraded; twice: reset", unit="T_s", ge=1),
    Key("max_age_cycles", "int", 5, "realtime mode: older samples are shed, no older estimate published valid",
        unit="T_s", ge=1),
    Key("health", "table", {}, "the estimator health monitor ([supervision.health])"),
))
HEALTH = Table("supervision.health", (
    Key("enabled", "bool", True, "false: no health monitor"),
    Key("check_every", "int", _H0.check_every, "samples between checks", ge=1),
    Key("window", "int", _H0.window, "samples in the NIS and encoder means", ge=1),
    Key("cov_every", "int", _H0.cov_every, "the covariance is checked every n-th check", ge=1),
    Key("nis_alpha", "float", _H0.nis_alpha, "two-sided tail probability of the NIS band", gt=0),
    Key("sym_tol", "float", _H0.sym_tol, "largest relative asymmetry of P", gt=0),
    Key("cond_max", "float", _H0.cond_max, "largest condition number of P", gt=0),
    Key("speed_tol_frac", "float", _H0.speed_tol_frac, "encoder check limit, fraction of w_M_n", gt=0),
    Key("speed_tol_abs", "float", _H0.speed_tol_abs, "encoder check limit, at least", unit="rad/s", gt=0),
    Key("t_detect", "float", _H0.t_detect, "a check failing this long is an alarm", unit="s", gt=0),
    Key("t_clear", "float", _H0.t_clear, "alarm-free this long after an action: ok", unit="s", gt=0),
    Key("t_retry", "float", _H0.t_retry, "not valid within this after an action: alarm", unit="s", gt=0),
    Key("t_fault_retry", "float", _H0.t_fault_retry, "in fault: a reset this often", unit="s", gt=0),
    Key("fallback", "table", dict(_H0.fallback), "algorithm -> the algorithm switched to on a second alarm",
        expect="a table of algorithm = algorithm"),
))
E2E = Table("e2e", (
    Key("counter", "str", "p01", "E2E alive counter of every protected frame, both directions: p01 (AUTOSAR "
        "Profile 1, 0..14, 15 invalid) or nibble16 (0..15, wrapping 15 -> 0)", choices=tuple(COUNTER_RULES)),
))
REALTIME = Table("realtime", (
    Key("loop_cpu", ("str", "int"), "auto", "the sample loop's CPU: auto, off or a CPU number",
        expect='"auto", "off" or a CPU number'),
))
TABLES = (CONFIG, DRIVE, PUBLISH, LOG, SUPERVISION, HEALTH, E2E, REALTIME)
"""The service config's own tables ([input] and [zenoh]: fluxtrack.runtime.inputs / zenoh_config)."""


def _machine(where: str, v: Any, base_dir: Path) -> MachineSpec:
    if isinstance(v, str):
        return load_machine(v, base_dir)  # a path (relative to the config's folder) or a shipped name
    if isinstance(v, dict):
        return spec_from_dict(v, source=where)
    raise ConfigError(f"{where} must be a machine TOML path or an inline machine document, got {v!r}")


def _health(v: Any, drives: list[DriveConfig]) -> HealthConfig | None:
    """`[supervision.health]` -> HealthConfig (None: enabled = false). The fallback table maps an
    algorithm to the one to switch to; every drive's chain must stay within its machine type."""
    from fluxtrack.estimators.base import names

    where = "supervision.health"
    h = HEALTH.check(v, where)
    enabled = h.pop("enabled")
    fb = h.pop("fallback")
    kw = h
    for a, b in fb.items():
        for x in (a, b):
            if not isinstance(x, str) or x not in ALGORITHM_IDS:
                raise ConfigError(f"{where}.fallback: {x!r} is not an algorithm (expected one of {', '.join(ALGORITHM_IDS)})")
        if a == b:
            raise ConfigError(f"{where}.fallback: {a!r} falls back to itself")
    out = HealthConfig(**kw, fallback=MappingProxyType(dict(fb)))
    out.validate(where)  # ranges and relations (window a multiple of check_every, nis_alpha < 1)
    if not enabled:
        return None
    for typ in sorted({d.spec.params.type for d in drives}):
        own = names(typ)  # what a drive of this type can run (configured or switched to)
        for a in own:
            if a in fb and fb[a] not in own:
                raise ConfigError(f"{where}.fallback: {a!r} -> {fb[a]!r} crosses machine types "
                                  f"({fb[a]!r} is not for {typ} machines)")
    return out


def config_from_dict(data: Mapping[str, Any], source: str = "<dict>", base_dir: Path | None = None,
                     params_override: MachineSpec | None = None) -> ServiceConfig:
    """Validate a parsed config document. Paths are relative to `base_dir` (the file's folder).
    `params_override` (the `--params` file) replaces every drive's machine."""
    from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

    base_dir = base_dir or Path.cwd()
    try:
        top = CONFIG.check(data, "config")
        bus = top["bus"]
        global_input = top["input"]
        drives_raw = top["drive"]
        if not drives_raw:
            raise ConfigError("[[drive]] must be one or more tables")
        dbcs: dict[tuple[Path, ...], Any] = {}
        drives: list[DriveConfig] = []
        warnings: list[str] = []
        for n, d in enumerate(drives_raw):
            where = f"drive[{n}]"
            d = DRIVE.check(d, where)
            did = d["id"] if d["id"] is not None else DRIVE["id"].value(n, where)
            if any(x.id == did for x in drives):
                raise ConfigError(f"{where}.id {did} is served twice")
            if params_override is not None:
                spec = params_override
            elif d["machine"] is not None:
                spec = _machine(f"{where}.machine", d["machine"], base_dir)
            else:
                raise ConfigError(f"{where}: missing 'machine' (a machine TOML path or an inline table)")
            algo, warning = fit_algorithm(d["algorithm"], spec, f"{where}.algorithm", params_override is not None)
            if warning:
                warnings.append(f"{source}: {warning}")
            own_input = d["input"] is not None
            mapping = mapping_from_dict(d["input"] if own_input else global_input, base_dir,
                                        where=f"{where}.input" if own_input else "input")
            if mapping.dbc not in dbcs:
                dbcs[mapping.dbc] = load_dbc(mapping.dbc, where="input.dbc")
            check_against_dbc(mapping, dbcs[mapping.dbc], where=f"{where}.input" if own_input else "input")
            drives.append(DriveConfig(did, spec, algo, MappingProxyType(dict(d["tuning"])), d["decimation"], mapping))
        foreign = [x for x in drives if not x.input.builtin]
        used: set[tuple[tuple[Path, ...], tuple[str, ...]]] = set()
        for x in foreign:
            key = (x.input.dbc, x.input.sample_messages())
            if key in used:
                raise ConfigError("two drives share one foreign-DBC input mapping; give each [[drive]] its own input table")
            used.add(key)

        publish = PublishConfig(**PUBLISH.check(top["publish"], "publish"))

        lg = LOG.check(top["log"], "log")
        record = lg["record"]
        if record and Path(record).suffix.lower() not in RECORD_SUFFIXES:
            raise ConfigError(f"log.record {record!r}: unknown format; use one of {', '.join(RECORD_SUFFIXES)}")
        if record and not Path(record).is_absolute():
            lg["record"] = str(base_dir / record)
        log = LogConfig(**lg)

        sv = SUPERVISION.check(top["supervision"], "supervision")
        sv["health"] = _health(sv["health"], drives)
        sup = SupervisionConfig(**sv)
        if sup.fault_cycles <= sup.coast_cycles:
            raise ConfigError(f"supervision.fault_cycles ({sup.fault_cycles}) must be larger than coast_cycles ({sup.coast_cycles})")
        zenoh = zenoh_config_from_dict(top["zenoh"])
        e2e = E2EConfig(**E2E.check(top["e2e"], "e2e"))
        rt = RealtimeConfig(**REALTIME.check(top["realtime"], "realtime"))
        check_loop_cpu(rt.loop_cpu)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return ServiceConfig(source=source, bus=MappingProxyType(dict(bus)), drives=tuple(drives),
                         publish=publish, zenoh=zenoh, log=log, supervision=sup, warnings=tuple(warnings), e2e=e2e,
                         realtime=rt)


def load_config(path: str | Path | None = None, params: str | Path | None = None) -> ServiceConfig:
    """Load and validate a config file (None: the shipped default). `params`: a machine TOML
    that replaces every drive's machine (`--params`)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    data = read_toml(p, "config")
    override = load_machine(params) if params is not None else None
    try:
        return config_from_dict(data, source=str(p), base_dir=p.resolve().parent, params_override=override)
    except ConfigError:
        raise
    except (TypeError, KeyError, AttributeError, IndexError) as exc:  # a value of the wrong shape
        raise ConfigError(f"{p}: invalid config ({type(exc).__name__}: {exc})") from None


def apply_overrides(cfg: ServiceConfig, bus: Mapping[str, Any] | None = None,
                    drives: list[int] | None = None, record: str | None = None,
                    algorithm: str | None = None) -> ServiceConfig:
    """Command-line overrides: bus kwargs (over the file's [bus]), a subset of drive ids (or, for a
    single configured drive, a new id), the CAN recording path, the algorithm of every drive."""
    out = cfg
    if bus:
        merged = dict(cfg.bus)
        merged.update({k: v for k, v in bus.items() if v is not None})
        out = replace(out, bus=MappingProxyType(merged))
    if drives:
        ids = {d.id for d in out.drives}
        if len(out.drives) == 1 and len(drives) >= 1 and not set(drives) <= ids:
            # one configured drive used as a template for the drives asked for
            tmpl = out.drives[0]
            for i in drives:
                if not 0 <= i < MAX_DRIVES:
                    raise ConfigError(f"--drive must be an integer 0..{MAX_DRIVES - 1}, got {i!r}")
            out = replace(out, drives=tuple(replace(tmpl, id=i) for i in drives))
        else:
            missing = sorted(set(drives) - ids)
            if missing:
                raise ConfigError(f"--drive {missing[0]}: not configured in {cfg.source} (drives {sorted(ids)})")
            out = replace(out, drives=tuple(d for d in out.drives if d.id in set(drives)))
    if algorithm is not None:
        if algorithm not in ALGORITHM_IDS:
            raise ConfigError(f"--algorithm must be one of {', '.join(ALGORITHM_IDS)}, got {algorithm!r}")
        for d in out.drives:  # given on the command line: never replaced, a mismatch is an error
            fit_algorithm(algorithm, d.spec, f"--algorithm (drive {d.id})", from_params=False)
        # the file's algorithm is overridden, so its warning no longer applies
        out = replace(out, warnings=tuple(w for w in out.warnings if "does not fit the" not in w))
        out = replace(out, drives=tuple(replace(d, algorithm=algorithm) for d in out.drives))
    if record is not None:
        if record and Path(record).suffix.lower() not in RECORD_SUFFIXES:
            raise ConfigError(f"--record {record!r}: unknown format; use one of {', '.join(RECORD_SUFFIXES)}")
        out = replace(out, log=replace(out.log, record=record))
    return out
