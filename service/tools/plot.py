"""`fluxtrack plot FILE [--out DIR]`: the demo's PNG plots for a recorded session.

    fluxtrack plot est.csv                  # an estimates CSV (fluxtrack replay --out)
    fluxtrack plot est.mcap                 # MCAP: estimates per drive (replay --out, foxglove/monitor --mcap, serve --record)
    fluxtrack plot session.mf4 --params im-paper [--algorithm stf] [--drive-id 0]
                                            # a CAN log (.asc .blf .log .csv .trc .mf4, or an MCAP with only /can):
                                            # replayed through the estimator first (as `fluxtrack replay`)

One figure per drive, `<DIR>/<stem>[-drive<d>]-speed.png` (default DIR: the file's folder): the
speed estimate (and the true speed where the file has it), the speed error, the angle error and
(induction, flux truth) the flux error -- the figure of `fluxtrack demo` (`speed_figure`, shared).
Panels without data (no truth) say so. Long files show a progress bar (tqdm, on stderr).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fluxtrack.core.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="estimates CSV, MCAP, MF4 or another python-can CAN log")
    parser.add_argument("--out", metavar="DIR", help="folder for the PNG files (default: the file's folder)")
    parser.add_argument("--params", default="im-paper", metavar="TOML",
                        help="CAN logs: the machine to replay with (a shipped name or a TOML; default im-paper)")
    parser.add_argument("--algorithm", default=None, metavar="NAME", help="CAN logs: the estimator (default: the machine's)")
    parser.add_argument("--drive-id", type=int, default=0, help="CAN logs: the drive id of the frames (default 0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


@dataclass
class Series:
    """What one speed figure shows (arrays over t; errors only where the source has truth)."""

    title: str
    t: np.ndarray
    w_M: np.ndarray
    w_M_true: np.ndarray | None = None
    w_M_ref: np.ndarray | None = None
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # w_M_err, theta_e_err, psi_r_err_pct


def speed_figure(s: Series, path: Path, estimate_label: str = "w_M estimate") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The demo's figure: speed (+ truth, reference), speed error, angle error (+ flux error).
    Writes the PNG; returns the plotted series by label, (x, y)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plotted: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def line(ax, x, y, label, *fmt, **kw):
        ax.plot(x, y, *fmt, label=label, **kw)
        plotted[label] = (x, y)

    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    if s.w_M_ref is not None:
        line(ax[0], s.t, s.w_M_ref, "w_M_ref", "k:", lw=1)
    if s.w_M_true is not None:
        line(ax[0], s.t, s.w_M_true, "w_M (plant)", lw=1.2)
    line(ax[0], s.t, s.w_M, estimate_label, lw=0.8)
    ax[0].set_ylabel("rad/s")
    ax[0].legend(loc="best", fontsize=8)
    ax[0].set_title(s.title)
    e = s.errors
    if "w_M_err" in e:
        line(ax[1], s.t, e["w_M_err"], "speed error (rad/s)", lw=0.8)
    else:
        ax[1].text(0.5, 0.5, "no speed truth in this file", ha="center", va="center", transform=ax[1].transAxes)
    ax[1].set_ylabel("speed error (rad/s)")
    if "theta_e_err" in e:
        line(ax[2], s.t, e["theta_e_err"], "angle error (rad)", lw=0.8)
    else:
        ax[2].text(0.5, 0.5, "no angle truth in this file", ha="center", va="center", transform=ax[2].transAxes)
    if "psi_r_err_pct" in e and np.isfinite(e["psi_r_err_pct"]).any():
        ax2 = ax[2].twinx()
        line(ax2, s.t, e["psi_r_err_pct"], "flux error (%)", "C1", lw=0.8)
        ax2.set_ylabel("flux error (%)", color="C1")
    ax[2].set_ylabel("angle error (rad)")
    ax[2].set_xlabel("t (s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return plotted


_ERR = ("w_M_err", "theta_e_err", "psi_r_err_pct")


def _from_columns(title: str, t: np.ndarray, w: np.ndarray, cols: dict[str, np.ndarray]) -> Series:
    errors = {k: cols[k] for k in _ERR if k in cols and np.isfinite(cols[k]).any()}
    w_true = w - errors["w_M_err"] if "w_M_err" in errors else None
    return Series(title, t, w, w_true, None, errors)


def _bar(total: int | None, unit: str, desc: str, off: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, unit_scale=True, desc=desc, disable=off or None, file=sys.stderr, leave=False)


def load(path: str | Path, params: str = "im-paper", algorithm: str | None = None, drive_id: int = 0,
         progress: bool = True) -> list[tuple[int | None, Series]]:
    """The series of a file, per drive (None: the file has one unnamed drive)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: file not found")
    suffix = p.suffix.lower()
    if suffix == ".mcap":
        from fluxtrack.tools import mcap_io

        with _bar(p.stat().st_size, "B", f"reading {p.name}", not progress) as bar:
            def advance(pos: int) -> None:
                bar.update(pos - bar.n)

            drives = mcap_io.estimates_of(p, progress=advance)
        if drives:
            return [(d, _from_columns(f"{p.name}: drive {d}", c["t"], c["w_M"], c)) for d, c in sorted(drives.items())]
        topics = mcap_io.topics_of(p)
        if "/can" not in topics:
            raise ConfigError(f"{p}: no fluxtrack estimates and no /can frames in this MCAP")
        return [(drive_id, _replayed(p, params, algorithm, drive_id, progress))]
    from fluxtrack.tools.replay import is_can_log

    if is_can_log(p):
        return [(drive_id, _replayed(p, params, algorithm, drive_id, progress))]
    from fluxtrack.tools.samples_io import read_estimates_csv

    try:
        cols = read_estimates_csv(p)
    except (ValueError, StopIteration, IndexError) as exc:
        raise ConfigError(f"{p}: not an estimates CSV ({' '.join(str(exc).split())})") from None
    if "w_M_hat" not in cols or "t" not in cols:
        raise ConfigError(f"{p}: not an estimates CSV (needs columns t and w_M_hat; a sample CSV: replay it first)")
    return [(None, _from_columns(p.name, cols["t"], cols["w_M_hat"], cols))]


def _replayed(p: Path, params: str, algorithm: str | None, drive_id: int, progress: bool) -> Series:
    """A CAN log through the estimator (as `fluxtrack replay`), with the log's truth."""
    from fluxtrack.core.machines import load_machine
    from fluxtrack.estimators import base as est_base
    from fluxtrack.tools import replay, samples_io

    spec = load_machine(params)
    name = algorithm or est_base.default_name(spec.params.type)
    with _bar(None, "frame", f"reading {p.name}", not progress) as bar:
        rec = samples_io.read_can_log(p, spec.T_s, spec.params.n_p, drive_id=drive_id, progress=bar.update)
    estimator = est_base.create(name, spec.params, spec.T_s, realtime=False)
    try:
        est = replay.run_estimator(estimator, rec)
    finally:
        estimator.close()
    truth = replay.truth_signals(rec.truth, spec.params.type)
    cols = replay.error_columns(est, truth)
    s = _from_columns(f"{p.name}: drive {drive_id}, {name} (replayed)", est.t, est.w_M, cols)
    if "w_M_ref" in rec.truth:
        s.w_M_ref = rec.truth["w_M_ref"]
    return s


def run(args: argparse.Namespace) -> int:
    p = Path(args.file)
    out = Path(args.out) if args.out else p.parent
    series = load(p, args.params, args.algorithm, args.drive_id, progress=not args.no_progress)
    for d, s in series:
        f = out / (f"{p.stem}-speed.png" if d is None or len(series) == 1 else f"{p.stem}-drive{d}-speed.png")
        speed_figure(s, f)
        print(f"{f} ({len(s.t)} estimates{', with truth' if s.errors else ''})")
    return 0
