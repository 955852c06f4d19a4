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
from fluxtrack.core.machines import MachineSpec, load_machine, read_toml, spec_from_dict

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "fluxtrack.toml"  # the package root (service/)
MAX_DRIVES = 16
LOG_LEVELS = ("debug", "info", "warning", "error")
LOG_FORMATS = ("json", "kv")
RECORD_SUFFIXES = (".asc", ".blf", ".log", ".csv", ".trc", ".txt")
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
    recording of every received frame ('' = off; format by suffix: .asc .blf .log .csv .trc .txt),
    report_interval_s: period of the status log line (0 = only at exit)."""

    level: str = "info"
    format: str = "kv"
    file: str = ""
    record: str = ""
    report_interval_s: float = 5.0


@dataclass(frozen=True)
class SupervisionConfig:
    """All in sample periods T_s. coast_cycles: a gap up to this long is bridged by predicting only;
    fault_cycles: no good sample for this long -> fault (between the two: degraded, estimates not
    valid); recover_samples: good samples after a degraded gap before the estimate is valid again;
    late_cycles: a frame processed later than this after its reception is counted late;
    latency_window: size of the latency ring (samples); converge_cycles: an estimator still
    CONVERGING after this many samples is published DEGRADED (its estimates withheld), and after
    twice as many it is reset (a filter that settled on a wrong solution gets a fresh start);
    health: the estimator health monitor's settings (`[supervision.health]`, times in s), None
    when `enabled = false`."""

    coast_cycles: int = 10
    fault_cycles: int = 1000
    recover_samples: int = 20
    late_cycles: int = 10
    latency_window: int = 4096
    converge_cycles: int = 5000
    health: HealthConfig | None = field(default_factory=HealthConfig)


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


_TOP_KEYS = {"bus", "drive", "input", "publish", "zenoh", "log", "supervision"}
_DRIVE_KEYS = {"id", "machine", "algorithm", "tuning", "decimation", "input"}


def _unknown(where: str, table: Mapping[str, Any], allowed: set[str]) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ConfigError(f"{where}: unknown key {extra[0]!r} (expected one of {', '.join(sorted(allowed))})")


def _int(where: str, v: Any, lo: int, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ConfigError(f"{where} must be an integer {rng}, got {v!r}")
    return v


def _pos(where: str, v: Any, allow_zero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{where} must be a {'non-negative' if allow_zero else 'positive'} number, got {v!r}")
    return float(v)


def _choice(where: str, v: Any, choices: tuple[str, ...]) -> str:
    if v not in choices:
        raise ConfigError(f"{where} must be one of {', '.join(choices)}, got {v!r}")
    return v


def _table(where: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ConfigError(f"[{where}] must be a table")
    return v


def _machine(where: str, v: Any, base_dir: Path) -> MachineSpec:
    if isinstance(v, str):
        return load_machine(v, base_dir)  # a path (relative to the config's folder) or a shipped name
    if isinstance(v, dict):
        return spec_from_dict(v, source=where)
    raise ConfigError(f"{where} must be a machine TOML path or an inline machine document, got {v!r}")


_HEALTH_INTS = {"check_every": 1, "window": 1, "cov_every": 1}
_HEALTH_FLOATS = ("nis_alpha", "sym_tol", "cond_max", "speed_tol_frac", "speed_tol_abs", "t_detect", "t_clear",
                  "t_retry", "t_fault_retry")


def _health(v: Any, drives: list[DriveConfig]) -> HealthConfig | None:
    """`[supervision.health]` -> HealthConfig (None: enabled = false). The fallback table maps an
    algorithm to the one to switch to; every drive's chain must stay within its machine type."""
    from fluxtrack.core.signals import ALGORITHM_IDS
    from fluxtrack.estimators.base import names

    where = "supervision.health"
    h = _table(where, v)
    _unknown(where, h, {"enabled", "fallback", *_HEALTH_INTS, *_HEALTH_FLOATS})
    enabled = h.get("enabled", True)
    if not isinstance(enabled, bool):
        raise ConfigError(f"{where}.enabled must be true or false, got {enabled!r}")
    d0 = HealthConfig()
    kw: dict[str, Any] = {k: _int(f"{where}.{k}", h.get(k, getattr(d0, k)), lo) for k, lo in _HEALTH_INTS.items()}
    kw.update({k: _pos(f"{where}.{k}", h.get(k, getattr(d0, k))) for k in _HEALTH_FLOATS})
    fb = h.get("fallback", dict(d0.fallback))
    if not isinstance(fb, dict):
        raise ConfigError(f"{where}.fallback must be a table of algorithm = algorithm, got {fb!r}")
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
    from fluxtrack.core.signals import ALGORITHM_IDS
    from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict

    base_dir = base_dir or Path.cwd()
    try:
        _unknown("config", data, _TOP_KEYS)
        bus = _table("bus", data.get("bus", {}))
        global_input = data.get("input")
        drives_raw = data.get("drive", [{"id": 0}])
        if not isinstance(drives_raw, list) or not drives_raw:
            raise ConfigError("[[drive]] must be one or more tables")
        dbcs: dict[tuple[Path, ...], Any] = {}
        drives: list[DriveConfig] = []
        warnings: list[str] = []
        for n, d in enumerate(drives_raw):
            where = f"drive[{n}]"
            d = _table(where, d)
            _unknown(where, d, _DRIVE_KEYS)
            did = _int(f"{where}.id", d.get("id", n), 0, MAX_DRIVES - 1)
            if any(x.id == did for x in drives):
                raise ConfigError(f"{where}.id {did} is served twice")
            if params_override is not None:
                spec = params_override
            elif "machine" in d:
                spec = _machine(f"{where}.machine", d["machine"], base_dir)
            else:
                raise ConfigError(f"{where}: missing 'machine' (a machine TOML path or an inline table)")
            algo = d.get("algorithm")
            if algo is not None and (not isinstance(algo, str) or algo not in ALGORITHM_IDS):
                raise ConfigError(f"{where}.algorithm must be one of {', '.join(ALGORITHM_IDS)}, got {algo!r}")
            algo, warning = fit_algorithm(algo, spec, f"{where}.algorithm", params_override is not None)
            if warning:
                warnings.append(f"{source}: {warning}")
            tuning = d.get("tuning", {})
            if not isinstance(tuning, dict):
                raise ConfigError(f"{where}.tuning must be a table")
            dec = _int(f"{where}.decimation", d.get("decimation", 1), 1)
            mapping = mapping_from_dict(d.get("input", global_input), base_dir,
                                        where=f"{where}.input" if "input" in d else "input")
            if mapping.dbc not in dbcs:
                dbcs[mapping.dbc] = load_dbc(mapping.dbc, where="input.dbc")
            check_against_dbc(mapping, dbcs[mapping.dbc], where=f"{where}.input" if "input" in d else "input")
            drives.append(DriveConfig(did, spec, algo, MappingProxyType(dict(tuning)), dec, mapping))
        foreign = [x for x in drives if not x.input.builtin]
        used: set[tuple[tuple[Path, ...], tuple[str, ...]]] = set()
        for x in foreign:
            key = (x.input.dbc, x.input.sample_messages())
            if key in used:
                raise ConfigError("two drives share one foreign-DBC input mapping; give each [[drive]] its own input table")
            used.add(key)

        pub = _table("publish", data.get("publish", {}))
        _unknown("publish", pub, {"can", "fd", "commands", "load", "status_period_s", "params_period_s"})
        for k in ("can", "commands", "load"):
            if k in pub and not isinstance(pub[k], bool):
                raise ConfigError(f"publish.{k} must be true or false, got {pub[k]!r}")
        publish = PublishConfig(
            can=pub.get("can", True), fd=_choice("publish.fd", pub.get("fd", "auto"), FD_MODES),
            commands=pub.get("commands", True), load=pub.get("load", True),
            status_period_s=_pos("publish.status_period_s", pub["status_period_s"]) if "status_period_s" in pub else None,
            params_period_s=_pos("publish.params_period_s", pub["params_period_s"]) if "params_period_s" in pub else None)

        lg = _table("log", data.get("log", {}))
        _unknown("log", lg, {"level", "format", "file", "record", "report_interval_s"})
        record = lg.get("record", "")
        if not isinstance(record, str):
            raise ConfigError(f"log.record must be a path string, got {record!r}")
        if record and Path(record).suffix.lower() not in RECORD_SUFFIXES:
            raise ConfigError(f"log.record {record!r}: unknown format; use one of {', '.join(RECORD_SUFFIXES)}")
        if record and not Path(record).is_absolute():
            record = str(base_dir / record)
        logfile = lg.get("file", "")
        if not isinstance(logfile, str):
            raise ConfigError(f"log.file must be a path string, got {logfile!r}")
        log = LogConfig(level=_choice("log.level", lg.get("level", "info"), LOG_LEVELS),
                          format=_choice("log.format", lg.get("format", "kv"), LOG_FORMATS),
                          file=logfile, record=record,
                          report_interval_s=_pos("log.report_interval_s", lg.get("report_interval_s", 5.0), True))

        sv = _table("supervision", data.get("supervision", {}))
        _unknown("supervision", sv, {"coast_cycles", "fault_cycles", "recover_samples", "late_cycles", "latency_window",
                                     "converge_cycles", "health"})
        d0 = SupervisionConfig()
        sup = SupervisionConfig(
            coast_cycles=_int("supervision.coast_cycles", sv.get("coast_cycles", d0.coast_cycles), 0),
            fault_cycles=_int("supervision.fault_cycles", sv.get("fault_cycles", d0.fault_cycles), 1),
            recover_samples=_int("supervision.recover_samples", sv.get("recover_samples", d0.recover_samples), 0),
            late_cycles=_int("supervision.late_cycles", sv.get("late_cycles", d0.late_cycles), 1),
            latency_window=_int("supervision.latency_window", sv.get("latency_window", d0.latency_window), 16, 1 << 20),
            converge_cycles=_int("supervision.converge_cycles", sv.get("converge_cycles", d0.converge_cycles), 1),
            health=_health(sv.get("health", {}), drives))
        if sup.fault_cycles <= sup.coast_cycles:
            raise ConfigError(f"supervision.fault_cycles ({sup.fault_cycles}) must be larger than coast_cycles ({sup.coast_cycles})")
        zenoh = zenoh_config_from_dict(data.get("zenoh"))
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return ServiceConfig(source=source, bus=MappingProxyType(dict(bus)), drives=tuple(drives),
                         publish=publish, zenoh=zenoh, log=log, supervision=sup, warnings=tuple(warnings))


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
    from fluxtrack.core.signals import ALGORITHM_IDS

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
            out = replace(out, drives=tuple(replace(tmpl, id=_int("--drive", i, 0, MAX_DRIVES - 1)) for i in drives))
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
