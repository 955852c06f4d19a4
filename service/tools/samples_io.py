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
  alpha/beta with the amplitude-invariant Clarke transform (`fluxtrack.core.transforms`). With i_c given, the
  zero-sequence part (i_a + i_b + i_c) / 3 is removed first (i_alpha = (2 i_a - i_b - i_c)/3,
  i_beta = (i_b - i_c)/sqrt(3), which equals the two-phase formula when the sum is zero);
  a sum larger than 5 % of the peak phase current is reported as a note naming the first
  such line, not an error (it is a sensor offset or a wiring question, not a parse failure).
  Errors (ConfigError, one line, naming the 1-based line number of the file): a missing
  required column, a non-numeric or non-finite cell, time not strictly increasing, a sample
  period off T_s by more than the jitter tolerance (default 1 % of T_s).

CAN logs (python-can's .asc, .blf, candump .log, .csv, .mf4 via `can.LogReader`, and the `/can`
topic of a `serve --record x.mcap` file) are decoded with
the project DBC through `fluxtrack.dbc.codec` (`read_can_log`), or through a service config's
foreign-DBC `[input]` mapping (`read_foreign_log`, `fluxtrack replay --config`).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence, TextIO

import numpy as np

from fluxtrack.core.signals import EstimateBatch, EstimatorState, SampleBatch
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.transforms import clarke, clarke3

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
        i_s_ab = np.column_stack(clarke(c("i_a"), c("i_b")) if i_c is None else clarke3(c("i_a"), c("i_b"), i_c))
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


# ---------------------------------------------------------------------------------------
# CAN logs
# ---------------------------------------------------------------------------------------

_PER_SAMPLE = ("DRIVE_SAMPLE", "DRIVE_ENCODER", "SIM_TRUTH")


class _Stream:
    """Sample index of one per-sample classic message stream, from its E2E counter."""

    __slots__ = ("idx", "t_last", "values")

    def __init__(self) -> None:
        self.idx: int | None = None
        self.t_last = 0.0
        self.values: dict[int, tuple] = {}

    def advance(self, status, lost: int, ts: float, anchor: int, T_s: float) -> int:
        from fluxtrack.dbc.e2e import E2EStatus

        if self.idx is None:
            self.idx = anchor
        elif status is E2EStatus.INITIAL:
            # the receiver resynchronised after a counter jump: the gap is unknown from the
            # counter (it wraps at the counter modulo), take it from the timestamps
            self.idx += max(1, int(round((ts - self.t_last) / T_s)))
        else:
            self.idx += 1 + int(lost)
        self.t_last = ts
        return self.idx


def _log_frames(src: str, stats: dict[str, int], progress: Callable[[int], None] | None = None):
    """(1-based frame number, message) of every data frame of a python-can log; error and remote
    frames are counted in `stats`, data frames in stats["frames"]. A file python-can cannot
    open or parse is one ConfigError naming the frame."""
    import can

    try:
        if Path(src).suffix.lower() == ".mcap":  # `serve --record x.mcap`: its /can topic
            from fluxtrack.tools.mcap_io import can_messages

            reader = iter(can_messages(src))
        else:
            reader = iter(can.LogReader(src))
    except (ValueError, OSError, NotImplementedError) as exc:
        raise ConfigError(f"{src}: cannot read as a CAN log: {exc}") from None
    n_frame = 0
    while True:
        try:
            msg = next(reader)
        except StopIteration:
            return
        except Exception as exc:  # python-can readers raise assorted errors on malformed files
            raise ConfigError(f"{src}: frame {n_frame + 1}: cannot parse the CAN log: {exc}") from None
        n_frame += 1
        if progress is not None and not n_frame & 4095:
            progress(4096)  # frames read since the last call (a progress bar)
        if msg.is_error_frame or msg.is_remote_frame:
            stats["error/remote frames"] = stats.get("error/remote frames", 0) + 1
            continue
        stats["frames"] += 1
        yield n_frame, msg


def _log_counts(src: str, ks: np.ndarray, rejected: dict[str, int], stats: dict[str, int], notes: list[str]) -> None:
    """Samples, lost samples (gaps in the sorted sample numbers ks) and rejections per kind of
    a decoded log, into `stats` and one note each."""
    lost = int(ks[-1] - ks[0] + 1 - ks.size)
    stats["samples"] = int(ks.size)
    stats["samples lost"] = lost
    for kind, n in sorted(rejected.items()):
        stats[f"rejected {kind}"] = n
    stats["rejected"] = sum(rejected.values())
    if rejected:
        notes.append(f"{src}: {stats['rejected']} frames rejected by the E2E/framing checks ("
                     + ", ".join(f"{k} {n}" for k, n in sorted(rejected.items())) + "); not used")
    if lost:
        notes.append(f"{src}: {lost} samples lost (sample-number gaps); the estimator gets the rest in order")


def read_can_log(path: str | Path, T_s: float, n_p: int, drive_id: int = 0,
                 jitter_tol: float = DEFAULT_JITTER_TOL, progress: Callable[[int], None] | None = None,
                 counter_modulo: int | None = None) -> Recording:
    """Decode a python-can log (.asc, .blf, candump .log, python-can .csv, ...) into samples.

    Frames are decoded with the project DBC through `fluxtrack.dbc.codec` (E2E P01 checked, counters
    supervised); rejected frames are counted per kind in `stats` and never used. Frames of
    other ids or drives are counted as `foreign` and ignored.

    Samples: DRIVE_SAMPLE_FD rows (sample number = SEQ + row) or, when the log has none,
    DRIVE_SAMPLE frames (sample number from the 4-bit E2E counter: +1 + lost per frame; after
    a counter resync the gap comes from the frame timestamps). I_A, I_B become i_s_ab by the
    amplitude-invariant Clarke transform. Time: t_k = (k - k_0) T_s, from the sample numbers and
    the TOML's T_s, not from the log's timestamps (those carry bus and logger jitter, and
    offline/lockstep logs have arbitrary ones); so the jitter check does not apply to CAN logs,
    but a DRIVE_STATUS.T_S that differs from T_s by more than jitter_tol is an error.
    Samples lost on the bus leave gaps in t (counted and noted); the estimator is fed the
    samples that arrived, in order.
    DRIVE_ENCODER -> w_M_meas (rad/s); SIM_TRUTH -> truth psi_r_ab, theta_e, tau_L; with
    SIM_TRUTH present (a sim ECU log) the encoder speed is also the speed truth (the sim's
    encoder is ideal; SIM_TRUTH has no speed signal). Per-sample streams other than the
    samples are aligned by their own counters, their first frame to the latest sample seen
    (the sim ECU sends DRIVE_SAMPLE k first), or to sample 0 when none has been seen yet.
    """
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.dbc.e2e import RejectKind

    src = str(path)
    # the E2E counter rule of the recording (None: the default, P01; 16: nibble16)
    codec = Codec.load(drive_id=drive_id) if counter_modulo is None else Codec.load(drive_id=drive_id,
                                                                                    counter_modulo=counter_modulo)
    rx = codec.receiver()
    streams = {name: _Stream() for name in _PER_SAMPLE}
    fd_rows: dict[int, tuple] = {}
    fd_seq0: int | None = None
    fd_last = -1
    latest = -1  # newest sample index seen (either kind)
    stats: dict[str, int] = {"frames": 0, "foreign": 0}
    rejected: dict[str, int] = {}
    t_s_seen: list[float] = []
    for n_frame, msg in _log_frames(src, stats, progress):
        r = rx.decode(msg.arbitration_id, bytes(msg.data), bool(msg.is_fd))
        if not r.ok:
            if r.kind in (RejectKind.UNKNOWN_ID, RejectKind.FOREIGN_DRIVE):
                stats["foreign"] += 1
            else:
                rejected[r.kind.value] = rejected.get(r.kind.value, 0) + 1
            continue
        name = r.name
        ts = float(msg.timestamp)
        if name == "DRIVE_SAMPLE_FD":
            n_rows, seq = r.values
            if fd_seq0 is None:
                fd_seq0 = int(seq)
            base = (int(seq) - fd_seq0) & 0xFFFFFFFF
            if base >= 0x80000000:  # before the first frame (reordered log): negative
                base -= 0x100000000
            for j, row in enumerate(r.rows):
                fd_rows[base + j] = row
            fd_last = max(fd_last, base + len(r.rows) - 1)
            latest = max(latest, fd_last)
        elif name in streams:
            st = streams[name]
            anchor = 0 if name == "DRIVE_SAMPLE" else max(latest, 0)
            k = st.advance(r.status, r.lost, ts, anchor, T_s)
            st.values[k] = r.values
            if name == "DRIVE_SAMPLE":
                latest = max(latest, k)
        elif name == "DRIVE_STATUS":
            T_S_frame = float(r.values[1])
            if T_S_frame > 0 and abs(T_S_frame - T_s) > max(jitter_tol * T_s, 1e-7):
                raise ConfigError(f"{src}: frame {n_frame}: DRIVE_STATUS.T_S = {T_S_frame:g} s, the machine "
                                  f"file says T_s = {T_s:g} s")
            t_s_seen.append(T_S_frame)

    notes: list[str] = []
    if fd_rows:
        samples = fd_rows
        if streams["DRIVE_SAMPLE"].values:
            notes.append(f"{src}: both DRIVE_SAMPLE_FD and DRIVE_SAMPLE frames; using DRIVE_SAMPLE_FD")
    else:
        samples = streams["DRIVE_SAMPLE"].values
    if not samples:
        raise ConfigError(f"{src}: no DRIVE_SAMPLE or DRIVE_SAMPLE_FD frames of drive {drive_id} "
                          f"({stats['frames']} frames, {sum(rejected.values())} rejected)")
    ks = np.array(sorted(samples), dtype=np.int64)
    k0 = int(ks[0])
    vals = np.array([samples[int(k)] for k in ks], dtype=float)
    t = (ks - k0) * T_s
    i_s_ab = np.column_stack(clarke(vals[:, 0], vals[:, 1]))
    u_s_ab = np.ascontiguousarray(vals[:, 2:4])
    pos = {int(k): j for j, k in enumerate(ks)}

    def aligned(values: dict[int, tuple], col: int) -> np.ndarray:
        out = np.full(ks.size, np.nan)
        for k, v in values.items():
            j = pos.get(k)
            if j is not None:
                out[j] = v[col]
        return out

    w_M_meas = None
    truth: dict[str, np.ndarray] = {}
    enc = streams["DRIVE_ENCODER"].values
    if enc:
        w_M_meas = aligned(enc, 0)
    tr = streams["SIM_TRUTH"].values
    if tr:
        truth["psi_r_ab"] = np.column_stack((aligned(tr, 0), aligned(tr, 1)))
        truth["theta_e"] = aligned(tr, 2)
        truth["tau_L"] = aligned(tr, 3)
        if w_M_meas is not None:
            truth["w_M"] = w_M_meas.copy()
            truth["w_m"] = n_p * w_M_meas
            notes.append(f"{src}: speed truth is the sim's encoder (DRIVE_ENCODER.W_M); SIM_TRUTH carries no speed")
    _log_counts(src, ks, rejected, stats, notes)
    if stats["foreign"]:
        notes.append(f"{src}: {stats['foreign']} frames of other ids or drives ignored")
    return Recording(SampleBatch(t=t, i_s_ab=i_s_ab, u_s_ab=u_s_ab, w_M_meas=w_M_meas), truth, notes, stats,
                     seq=ks - k0)


def read_foreign_log(path: str | Path, mapping, T_s: float, e2e_modulo: int | None = None) -> Recording:
    """Decode a python-can log recorded from a foreign inverter through a service `[input]`
    mapping (`fluxtrack.runtime.config.DriveConfig.input`): the same `ForeignSource` as
    `fluxtrack serve` (cantools decoding, scale and sign, phase/duty conversions, alignment,
    E2E where the mapping says so), so the replay sees the samples serve saw. Time:
    t_k = (k - k_0) T_s from the source's sample numbers; gaps (lost samples) are counted and
    noted, rejected frames counted per kind and never used; frames of other ids are `foreign`."""
    from fluxtrack.runtime.inputs import ForeignSource, load_dbc

    src = str(path)
    rejected: dict[str, int] = {}

    def on_reject(kind: str, detail: str) -> None:
        rejected[kind.lower()] = rejected.get(kind.lower(), 0) + 1

    kw = {} if e2e_modulo is None else {"e2e_modulo": e2e_modulo}  # the config's [e2e] counter rule
    source = ForeignSource(mapping, load_dbc(mapping.dbc), T_s, on_reject, **kw)
    stats: dict[str, int] = {"frames": 0, "foreign": 0}
    seqs: list[int] = []
    rows: list[tuple[float, float, float, float, float]] = []
    for _, msg in _log_frames(src, stats):
        if msg.arbitration_id not in source.frame_ids:
            stats["foreign"] += 1
            continue
        smp = source.feed(msg.arbitration_id, bytes(msg.data), float(msg.timestamp))
        if smp is not None:
            seqs.append(smp.seq)
            w = smp.w_M_meas
            rows.append((*smp.i_s_ab, *smp.u_s_ab, math.nan if w is None else w))
    if not rows:
        raise ConfigError(f"{src}: no complete sample of the [input] mapping "
                          f"({', '.join(mapping.sample_messages())}) in {stats['frames']} frames, "
                          f"{sum(rejected.values())} rejected")
    ks = np.asarray(seqs, dtype=np.int64)
    vals = np.asarray(rows, dtype=float)
    w_M_meas = vals[:, 4].copy() if mapping.w_M is not None else None
    notes: list[str] = []
    _log_counts(src, ks, rejected, stats, notes)
    if stats["foreign"]:
        notes.append(f"{src}: {stats['foreign']} frames of ids outside the [input] mapping ignored")
    return Recording(SampleBatch(t=(ks - ks[0]) * T_s, i_s_ab=np.ascontiguousarray(vals[:, 0:2]),
                                 u_s_ab=np.ascontiguousarray(vals[:, 2:4]), w_M_meas=w_M_meas),
                     {}, notes, stats, seq=ks - ks[0])


def write_samples_csv(path: str | Path, t: np.ndarray, i_s_ab: np.ndarray, u_s_ab: np.ndarray,
                      w_M_enc: np.ndarray | None = None, truth: Mapping[str, np.ndarray] | None = None) -> None:
    """Write a sample CSV that `read_csv` reads back bit-exactly (%.17g; i_alpha/i_beta columns).

    truth: any of w_M, w_m, theta_e, tau_L, w_M_ref, R_s, L_s, J [N] and psi_r_ab [N, 2].
    """
    cols: dict[str, np.ndarray] = {"t": t, "i_alpha": i_s_ab[:, 0], "i_beta": i_s_ab[:, 1],
                                   "u_alpha": u_s_ab[:, 0], "u_beta": u_s_ab[:, 1]}
    if w_M_enc is not None:
        cols["w_M_enc"] = w_M_enc
    for name, v in (truth or {}).items():
        if name == "psi_r_ab":
            cols["psi_r_alpha"], cols["psi_r_beta"] = v[:, 0], v[:, 1]
        elif name in KNOWN_COLUMNS:
            cols[name] = v
    data = np.column_stack([np.asarray(v, dtype=float) for v in cols.values()])
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
