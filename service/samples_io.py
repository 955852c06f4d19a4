"""Recorded drive samples in, estimates out: the CSV reader, the CAN-log reader, the estimates CSV.

A `Recording` is what replay runs an estimator over: the sample arrays (a `SampleBatch`)
plus whatever truth the file carries, in SI units and the project's timing convention
(sample k: current measured at t_k, mean voltage over [t_k - T_s, t_k)).

Sample CSV (header row required; columns in any order):
  required  t (s); currents either i_a, i_b[, i_c] (phase, A) or i_alpha, i_beta (A);
            u_alpha, u_beta (V)
  optional  w_M_enc (encoder speed, rad/s mechanical -> Sample.w_M_meas);
            truth: w_M (rad/s mechanical), w_m (rad/s electrical), theta_e (rad),
            psi_r_alpha, psi_r_beta (Wb), tau_L (N m), R_s (ohm), L_s (H), J (kg m^2)
  Unknown columns are ignored (one note on stderr). Phase currents are turned into
  alpha/beta with the amplitude-invariant Clarke transform. With i_c given, the
  zero-sequence part (i_a + i_b + i_c) / 3 is removed first (i_alpha = (2 i_a - i_b - i_c)/3,
  i_beta = (i_b - i_c)/sqrt(3), which equals the two-phase formula when the sum is zero);
  a sum larger than 5 % of the peak phase current is reported as a note naming the first
  such line, not an error (it is a sensor offset or a wiring question, not a parse failure).
  Errors (ConfigError, one line, naming the 1-based line number of the file): a missing
  required column, a non-numeric or non-finite cell, time not strictly increasing, a sample
  period off T_s by more than the jitter tolerance (default 1 % of T_s).

CAN logs (python-can's .asc, .blf, candump .log, .csv via `can.LogReader`) are decoded with
the project DBC through `dbc.codec`; see `read_can_log`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence, TextIO

import numpy as np

from service.estimators.base import EstimateBatch, EstimatorState, SampleBatch
from service.machines import ConfigError

SQRT3 = math.sqrt(3.0)
DEFAULT_JITTER_TOL = 0.01  # fraction of T_s
I_SUM_NOTE = 0.05  # fraction of the peak phase current

TRUTH_COLUMNS = ("w_M", "w_m", "theta_e", "psi_r_alpha", "psi_r_beta", "tau_L", "R_s", "L_s", "J")
KNOWN_COLUMNS = frozenset(
    ("t", "i_a", "i_b", "i_c", "i_alpha", "i_beta", "u_alpha", "u_beta", "w_M_enc", "seq", "w_M_ref", *TRUTH_COLUMNS))


@dataclass
class Recording:
    """Samples and optional truth read from a file.

    truth keys (arrays [N], SI): w_M, w_m, theta_e, psi_r_ab [N, 2], tau_L, R_s, L_s, J,
    w_M_ref. notes: one-line remarks for the user (ignored columns, E2E rejections, lost
    samples). stats: counters (CAN logs: frames, rejected, lost, ...).
    """

    samples: SampleBatch
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)
    seq: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.samples)


def clarke(i_a: np.ndarray, i_b: np.ndarray, i_c: np.ndarray | None = None) -> np.ndarray:
    """Amplitude-invariant Clarke transform -> i_s_ab [N, 2] (A).

    Two phases: i_alpha = i_a, i_beta = (i_a + 2 i_b)/sqrt(3). Three phases: the zero-sequence
    part is removed first, i_alpha = (2 i_a - i_b - i_c)/3, i_beta = (i_b - i_c)/sqrt(3).
    """
    i_a = np.asarray(i_a, dtype=float)
    i_b = np.asarray(i_b, dtype=float)
    if i_c is None:
        return np.column_stack((i_a, (i_a + 2.0 * i_b) / SQRT3))
    i_c = np.asarray(i_c, dtype=float)
    return np.column_stack(((2.0 * i_a - i_b - i_c) / 3.0, (i_b - i_c) / SQRT3))


def check_timing(t: np.ndarray, T_s: float, jitter_tol: float = DEFAULT_JITTER_TOL,
                 line_of: Callable[[int], int] = lambda k: k + 2, what: str = "") -> None:
    """Strictly increasing time and |dt - T_s| <= jitter_tol T_s, else ConfigError naming the line.

    line_of(k) is the file line of sample k (CSV default: header on line 1).
    """
    dt = np.diff(t)
    bad = np.flatnonzero(~(dt > 0))
    if bad.size:
        k = int(bad[0]) + 1
        raise ConfigError(f"{what}line {line_of(k)}: time not increasing (t = {t[k]!r} s after {t[k - 1]!r} s)")
    off = np.flatnonzero(np.abs(dt - T_s) > jitter_tol * T_s)
    if off.size:
        k = int(off[0]) + 1
        raise ConfigError(
            f"{what}line {line_of(k)}: sample period {dt[k - 1]:.6g} s is off T_s = {T_s:g} s by more than "
            f"{100 * jitter_tol:g} % (--jitter-tol)")


def _float_rows(rows: Sequence[Sequence[str]], lines: Sequence[int], header: Sequence[str], src: str) -> np.ndarray:
    ncol = len(header)
    for r, ln in zip(rows, lines):
        if len(r) != ncol:
            raise ConfigError(f"{src}: line {ln}: {len(r)} cells, the header has {ncol}")
    try:
        data = np.array(rows, dtype=float)
    except ValueError:
        data = None
    if data is None or not np.isfinite(data).all():
        # slow path only to name the offending cell
        for r, ln in zip(rows, lines):
            for name, cell in zip(header, r):
                try:
                    v = float(cell)
                except ValueError:
                    raise ConfigError(f"{src}: line {ln}: column {name!r}: not a number: {cell.strip()!r}") from None
                if not math.isfinite(v):
                    raise ConfigError(f"{src}: line {ln}: column {name!r}: not a finite number: {cell.strip()!r}")
    return data.reshape(len(rows), ncol)


def read_csv(path: str | Path, T_s: float, n_p: int, jitter_tol: float = DEFAULT_JITTER_TOL) -> Recording:
    """Read a sample CSV (format in the module docstring); ConfigError names the line on bad input.

    n_p: pole pairs, to derive w_M from w_m (or back) when the file has only one of them.
    One-line remarks (ignored columns, ...) are returned in `Recording.notes`.
    """
    notes: list[str] = []
    note = notes.append
    src = str(path)
    try:
        fh = open(path, newline="", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read: {exc.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ConfigError(f"{src}: empty file (expected a header row)") from None
        header = [h.strip() for h in header]
        rows: list[list[str]] = []
        lines: list[int] = []
        for r in reader:
            if not r or (len(r) == 1 and not r[0].strip()):
                continue  # blank line
            rows.append(r)
            lines.append(reader.line_num)
    col = {name: i for i, name in enumerate(header)}
    if len(col) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise ConfigError(f"{src}: line 1: column {dup!r} appears twice")
    missing = [c for c in ("t", "u_alpha", "u_beta") if c not in col]
    if not ({"i_a", "i_b"} <= col.keys() or {"i_alpha", "i_beta"} <= col.keys()):
        missing.append("i_a, i_b (or i_alpha, i_beta)")
    if missing:
        raise ConfigError(f"{src}: line 1: missing required column {missing[0]!r}")
    if not rows:
        raise ConfigError(f"{src}: no data rows after the header")
    unknown = [h for h in header if h not in KNOWN_COLUMNS]
    if unknown:
        note(f"{src}: ignoring unknown column{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}")
    data = _float_rows(rows, lines, header, src)

    def c(name: str) -> np.ndarray:
        return np.ascontiguousarray(data[:, col[name]])

    t = c("t")
    check_timing(t, T_s, jitter_tol, line_of=lambda k: lines[k], what=f"{src}: ")
    if {"i_alpha", "i_beta"} <= col.keys():
        i_s_ab = np.column_stack((c("i_alpha"), c("i_beta")))
        if "i_a" in col:
            note(f"{src}: both i_a/i_b and i_alpha/i_beta given; using i_alpha/i_beta")
    else:
        i_c = c("i_c") if "i_c" in col else None
        i_s_ab = clarke(c("i_a"), c("i_b"), i_c)
        if i_c is not None:
            s = np.abs(c("i_a") + c("i_b") + i_c)
            peak = max(float(np.max(np.abs(np.c_[c("i_a"), c("i_b"), i_c]))), 1e-9)
            big = np.flatnonzero(s > I_SUM_NOTE * peak)
            if big.size:
                note(f"{src}: line {lines[int(big[0])]}: i_a + i_b + i_c = {s[big[0]]:.3g} A "
                     f"(> {100 * I_SUM_NOTE:g} % of the peak current, {big.size} rows); zero sequence removed")
    u_s_ab = np.column_stack((c("u_alpha"), c("u_beta")))
    w_M_meas = c("w_M_enc") if "w_M_enc" in col else None
    truth: dict[str, np.ndarray] = {}
    for name in ("w_M", "w_m", "theta_e", "tau_L", "R_s", "L_s", "J", "w_M_ref"):
        if name in col:
            truth[name] = c(name)
    if "w_m" in truth and "w_M" not in truth:
        truth["w_M"] = truth["w_m"] / n_p
    if "w_M" in truth and "w_m" not in truth:
        truth["w_m"] = truth["w_M"] * n_p
    if {"psi_r_alpha", "psi_r_beta"} <= col.keys():
        truth["psi_r_ab"] = np.column_stack((c("psi_r_alpha"), c("psi_r_beta")))
    seq = c("seq").astype(np.int64) if "seq" in col else None
    return Recording(SampleBatch(t=t, i_s_ab=i_s_ab, u_s_ab=u_s_ab, w_M_meas=w_M_meas), truth, notes, seq=seq)


# ---------------------------------------------------------------------------------------
# Estimates CSV
# ---------------------------------------------------------------------------------------

ESTIMATE_COLUMNS = ("t", "w_M_hat", "w_m_hat", "theta_e_hat", "psi_r_alpha_hat", "psi_r_beta_hat",
                    "tau_L_hat", "R_s_hat", "L_s_hat", "J_hat", "state")


def state_names(state: np.ndarray) -> list[str]:
    """EstimatorState values -> lower-case names (init/converging/valid/degraded/fault)."""
    lookup = {int(s): s.name.lower() for s in EstimatorState}
    return [lookup.get(int(v), "fault") for v in np.asarray(state)]


def estimate_columns(est: EstimateBatch) -> dict[str, np.ndarray]:
    return {
        "t": est.t, "w_M_hat": est.w_M, "w_m_hat": est.w_m, "theta_e_hat": est.theta_e,
        "psi_r_alpha_hat": est.psi_r_ab[:, 0], "psi_r_beta_hat": est.psi_r_ab[:, 1],
        "tau_L_hat": est.tau_L, "R_s_hat": est.R_s, "L_s_hat": est.L_s, "J_hat": est.J,
    }


def write_estimates_csv(path: str | Path | TextIO, est: EstimateBatch,
                        errors: Mapping[str, np.ndarray] | None = None) -> None:
    """Write estimates (and error columns) as CSV; floats in %.17g, i.e. lossless.

    errors: extra columns appended after `state`, e.g. w_M_err, theta_e_err, psi_r_err_pct.
    """
    cols = estimate_columns(est)
    errors = dict(errors or {})
    names = [*ESTIMATE_COLUMNS, *errors]
    states = state_names(est.state)
    num_before = np.column_stack([np.asarray(cols[c], dtype=float) for c in ESTIMATE_COLUMNS[:-1]])
    num_after = (np.column_stack([np.asarray(v, dtype=float) for v in errors.values()])
                 if errors else np.empty((len(states), 0)))

    def emit(fh: TextIO) -> None:
        fh.write(",".join(names) + "\n")
        for k in range(len(states)):
            a = ",".join("%.17g" % v for v in num_before[k])
            b = "".join(",%.17g" % v for v in num_after[k])
            fh.write(f"{a},{states[k]}{b}\n")

    if hasattr(path, "write"):
        emit(path)  # type: ignore[arg-type]
    else:
        with open(path, "w", encoding="utf-8", newline="") as fh:
            emit(fh)


def read_estimates_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read an estimates CSV back: numeric columns as float arrays, `state` as an array of str."""
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = list(reader)
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        vals = [r[j] for r in rows]
        out[name] = np.array(vals) if name == "state" else np.array(vals, dtype=float)
    return out
