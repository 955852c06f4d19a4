"""`fluxtrack replay FILE --params machine.toml [--algorithm NAME] --out est.csv`
   `fluxtrack replay session.log --config my.toml [--params machine.toml] --out est.csv`

With `--config` (a `fluxtrack serve` config) a CAN log is decoded through that config's
`[input]` mapping, foreign DBC included, with its drive's machine, T_s and algorithm.

Runs one estimator over recorded samples (a sample CSV or a python-can CAN log, see
`fluxtrack.tools.samples_io`) as fast as it can (`run_batch`, which equals per-sample `step`),
writes the estimates as CSV and prints a metrics table (`fluxtrack.tools.metrics`) where the file
carries truth: the whole run, plus the scenario's segments with `--scenario NAME`.

Estimates CSV columns: t, w_M_hat (rad/s mech), w_m_hat (rad/s el), theta_e_hat (rad;
induction: rotor-flux angle, PMSM: rotor angle), psi_r_alpha_hat, psi_r_beta_hat (Wb;
induction: rotor flux; PMSM: psi_f on the estimated rotor axis, as `Estimate.psi_r_ab`),
tau_L_hat (N m), R_s_hat, L_s_hat, J_hat, state (init/converging/valid/degraded/fault), then
error columns where truth exists: w_M_err (rad/s), theta_e_err (rad, wrapped),
psi_r_err_pct (%), tau_L_err (N m), R_s_err_pct, L_s_err_pct, J_err_pct (%).

`--out x.mcap` writes the same estimates as MCAP instead (`fluxtrack.tools.mcap_io.write_estimates`:
every estimate on /fluxtrack/<drive>/estimate at log time t, the schema's error fields where truth
exists, params every 100 ms). CAN logs may be .mf4 (ASAM MDF 4 through python-can and asammdf).

Angle truth: for the induction machine the estimate is the rotor-*flux* angle, so the truth
is atan2(psi_r_beta, psi_r_alpha) when the file has the true flux; otherwise the file's
theta_e column is used as given.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fluxtrack.tools import metrics as M
from fluxtrack.tools import samples_io
from fluxtrack.estimators import base as est_base
from fluxtrack.core.signals import EstimateBatch, EstimatorState
from fluxtrack.estimators.base import Estimator
from fluxtrack.core.errors import ConfigError
from fluxtrack.dbc.e2e import COUNTER_MODULO
from fluxtrack.core.machines import MachineParams, MachineSpec, load_machine

CAN_LOG_SUFFIXES = {".asc", ".blf", ".log", ".trc", ".mf4", ".db", ".mcap"}
PRINT_ONLY_SUFFIXES = {".txt"}  # python-can's can.Printer text: for reading by eye, no reader exists


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="sample CSV, or a CAN log (.asc, .blf, candump .log, python-can .csv, .mf4, serve's .mcap)")
    parser.add_argument("--params", metavar="TOML", help="machine TOML ([machine], [sample] T_s); "
                        "with --config it replaces the config's machine, as in serve")
    parser.add_argument("--config", metavar="TOML", help="a serve config: CAN logs are decoded through its [input] "
                        "mapping (foreign DBC), with its drive's machine, T_s and algorithm")
    parser.add_argument("--algorithm", default=None, metavar="NAME",
                        help="estimator name (ekf, stf, stf-pso, pmsm-ekf, pmsm-ekf-mech); default: the best for the machine type")
    parser.add_argument("--out", required=True, metavar="CSV|MCAP",
                        help="estimates to write: CSV, or MCAP by the suffix .mcap (the Foxglove topics and schemas)")
    parser.add_argument("--jitter-tol", type=float, default=samples_io.DEFAULT_JITTER_TOL, metavar="FRACTION",
                        help="largest sample-period deviation from T_s, as a fraction of T_s (default 0.01 = 1 %%)")
    parser.add_argument("--scenario", default=None, metavar="NAME",
                        help="take the metrics segments (time windows) from this sim scenario")
    parser.add_argument("--drive-id", type=int, default=None,
                        help="CAN logs: the drive id of the DBC frames (default 0; with --config: its only drive)")


def is_can_log(path: Path) -> bool:
    """CAN log by suffix, or a CSV whose header is python-can's (timestamp,arbitration_id,...)."""
    if path.suffix.lower() in CAN_LOG_SUFFIXES:
        return True
    if path.suffix.lower() == ".csv":
        try:
            with open(path, encoding="utf-8", errors="replace") as fh:
                first = fh.readline()
        except OSError:
            return False
        return first.strip().lower().startswith("timestamp,arbitration_id")
    return False


def read_recording(path: str | Path, params: MachineParams, T_s: float,
                   jitter_tol: float = samples_io.DEFAULT_JITTER_TOL, drive_id: int = 0,
                   counter_modulo: int = COUNTER_MODULO) -> samples_io.Recording:
    """Read a sample CSV or CAN log (chosen by `is_can_log`); CAN logs' E2E counters by
    `counter_modulo` (15: P01, the default; 16: nibble16)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: file not found")
    if p.suffix.lower() in PRINT_ONLY_SUFFIXES:
        raise ConfigError(f"{p}: a .txt recording is python-can's print-only text format and cannot be replayed; "
                          "record as .log (candump), .asc, .blf, .csv or .trc for fluxtrack replay")
    if is_can_log(p):
        return samples_io.read_can_log(p, T_s, params.n_p, drive_id=drive_id, jitter_tol=jitter_tol,
                                       counter_modulo=counter_modulo)
    return samples_io.read_csv(p, T_s, params.n_p, jitter_tol=jitter_tol)


def truth_signals(rec_truth: dict[str, np.ndarray], machine_type: str) -> dict[str, np.ndarray]:
    """The truth in the metrics' naming, with the angle the estimator reports (see module doc)."""
    truth = dict(rec_truth)
    if machine_type == "induction" and "psi_r_ab" in truth:
        truth["theta_e"] = np.arctan2(truth["psi_r_ab"][:, 1], truth["psi_r_ab"][:, 0])
    return truth


def estimate_signals(est: EstimateBatch) -> dict[str, np.ndarray]:
    """An EstimateBatch in the metrics' naming."""
    return {"w_M": est.w_M, "w_m": est.w_m, "theta_e": est.theta_e, "psi_r_ab": est.psi_r_ab,
            "tau_L": est.tau_L, "R_s": est.R_s, "L_s": est.L_s, "J": est.J}


def error_columns(est: EstimateBatch, truth: dict[str, np.ndarray],
                  settings: M.MetricConfig = M.MetricConfig()) -> dict[str, np.ndarray]:
    """w_M_err, theta_e_err, psi_r_err_pct, tau_L_err, R_s_err_pct, ... for the truth present."""
    e = M.errors(estimate_signals(est), truth, settings)
    out: dict[str, np.ndarray] = {}
    if "w_M" in e:
        out["w_M_err"] = e["w_M"]
    if "theta_e" in e:
        out["theta_e_err"] = e["theta_e"]
    if "psi_r" in e:
        out["psi_r_err_pct"] = e["psi_r"]
    if "tau_L" in truth:
        out["tau_L_err"] = est.tau_L - truth["tau_L"]
    for p in M.PARAM_NAMES:
        if p in e:
            out[f"{p}_err_pct"] = e[p]
    return out


def run_estimator(estimator: Estimator, rec: samples_io.Recording) -> EstimateBatch:
    """All samples through the estimator, in one batch."""
    return estimator.run_batch(rec.samples)


def _drive_of(config: str | Path, params_path: str | Path | None, drive_id: int | None):
    """The `[[drive]]` of a serve config that a replay stands in for (by id; the only one when
    the config has one drive), with `--params` applied as serve applies it."""
    from fluxtrack.runtime.config import load_config

    cfg = load_config(config, params=params_path)
    if drive_id is None:
        if len(cfg.drives) > 1:
            raise ConfigError(f"{config}: {len(cfg.drives)} drives configured; choose one with --drive-id")
        return cfg.drives[0], cfg.warnings, cfg.e2e.counter_modulo
    for d in cfg.drives:
        if d.id == drive_id:
            return d, cfg.warnings, cfg.e2e.counter_modulo
    raise ConfigError(f"--drive-id {drive_id}: not configured in {config} (drives {sorted(d.id for d in cfg.drives)})")


def resolve(params_path: str | Path | None, algorithm: str | None, drive_id: int | None = None,
            config: str | Path | None = None, warn: bool = True) -> tuple[MachineSpec, float, str, Any, int, int]:
    """(machine spec, T_s, algorithm, foreign [input] mapping or None, drive id, E2E counter
    modulo: the config's `[e2e] counter`, else P01) of a replay; warn: print the config's
    warnings (once per run)."""
    if config is not None:
        d, warnings, modulo = _drive_of(config, params_path, drive_id)
        if warn and algorithm is None:  # as serve: a config algorithm replaced for --params' machine says so
            for w in warnings:
                print(f"fluxtrack replay: warning: {w}", file=sys.stderr)
        name = algorithm or d.algorithm or est_base.default_name(d.spec.params.type)
        return d.spec, d.T_s, name, None if d.input.builtin else d.input, d.id, modulo
    if params_path is None:
        raise ConfigError("replay needs --params (a machine TOML or a shipped name) or --config (a serve config)")
    spec = load_machine(params_path)
    return spec, spec.T_s, algorithm or est_base.default_name(spec.params.type), None, drive_id or 0, COUNTER_MODULO


def replay(path: str | Path, params_path: str | Path | None, algorithm: str | None, out: str | Path,
           jitter_tol: float = samples_io.DEFAULT_JITTER_TOL, segments: dict[str, tuple[float, float]] | None = None,
           drive_id: int | None = None, config: str | Path | None = None,
           ) -> tuple[EstimateBatch, samples_io.Recording, list[M.SegmentMetrics]]:
    """The whole command as a function: read, estimate, write; returns (estimates, recording, metrics rows).

    With `config` (a serve config) the machine, T_s, algorithm and the CAN-log decoding come from
    its drive, exactly as serve would run it: a foreign-DBC `[input]` decodes the log through
    the same mapping (`samples_io.read_foreign_log`)."""
    spec, T_s, name, mapping, drive_id, modulo = resolve(params_path, algorithm, drive_id, config)
    # ConfigError on unknown / wrong machine type; realtime=False: deterministic (stf-pso rounds inline)
    estimator = est_base.create(name, spec.params, T_s, realtime=False)
    try:
        p = Path(path)
        if mapping is not None and p.exists() and p.suffix.lower() not in PRINT_ONLY_SUFFIXES and is_can_log(p):
            rec = samples_io.read_foreign_log(p, mapping, T_s, e2e_modulo=modulo)
        else:
            rec = read_recording(path, spec.params, T_s, jitter_tol, drive_id, counter_modulo=modulo)
        est = run_estimator(estimator, rec)
    finally:
        estimator.close()
    truth = truth_signals(rec.truth, spec.params.type)
    errors = error_columns(est, truth)
    if Path(out).suffix.lower() == ".mcap":
        from fluxtrack.tools.mcap_io import write_estimates

        write_estimates(out, est, errors, drive=drive_id)
    else:
        samples_io.write_estimates_csv(out, est, errors)
    rows: list[M.SegmentMetrics] = []
    if truth:
        rows = M.segment_metrics(est.t, estimate_signals(est), truth, segments)
    return est, rec, rows


def _segments_of(scenario: str | None) -> dict[str, tuple[float, float]] | None:
    if scenario is None:
        return None
    from fluxtrack.tools.closed_loop import load, segments_of

    return segments_of(load(scenario))


def run(args: argparse.Namespace) -> int:
    if not args.jitter_tol > 0:
        raise ConfigError(f"--jitter-tol must be > 0, got {args.jitter_tol}")
    segments = _segments_of(args.scenario)
    est, rec, rows = replay(args.file, args.params, args.algorithm, args.out, args.jitter_tol, segments, args.drive_id,
                            args.config)
    for n in rec.notes:
        print(f"note: {n}", file=sys.stderr)
    name = args.algorithm or f"{resolve(args.params, None, args.drive_id, args.config, warn=False)[2]} (default)"
    n_valid = int(np.sum(est.state == int(EstimatorState.VALID)))
    print(f"{args.file}: {len(rec)} samples, {name} -> {args.out} ({n_valid} valid)")
    if rec.stats:
        print("  " + ", ".join(f"{k} {v}" for k, v in rec.stats.items()))
    if rows:
        print(M.segment_table(rows))
    else:
        print("(no truth columns in the input: no metrics)")
    return 0
