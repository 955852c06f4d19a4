"""The scenario report: report.md (Markdown tables), metrics.json, PNG plots (matplotlib, Agg).

All numbers come from `fluxtrack.tools.metrics` on the runs' arrays; the table in report.md and
metrics.json are produced from the same `SegmentMetrics` rows.

Plots (one PNG per variant; every algorithm of the run on each):
  speed_<variant>.png          w_M estimated vs true (and reference), speed error below
  zoom_<segment>_<variant>.png speed (and IM flux magnitude) over each named segment
  flux_<variant>.png           IM: |psi_r| estimated vs true and its error (%)
  params_<variant>.png         R_s, L_s, J estimated vs true (algorithms that track them)
  errors_<variant>.png         PMSM: speed error (r/min) and rotor position error (rad)
For `pmsm-inertia-paper`, the paper's six figures are reproduced from our runs with and
without compensation (`fluxtrack.tools.pmsm_figures.paper_figures`) and tabled beside
the paper's numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fluxtrack.tools import metrics as M  # noqa: E402

RPM = 60.0 / (2.0 * math.pi)


def estimate_signals(r) -> dict[str, np.ndarray]:
    e = r.est
    return {"w_M": e.w_M, "w_m": e.w_m, "theta_e": e.theta_e, "psi_r_ab": e.psi_r_ab, "tau_L": e.tau_L,
            "R_s": e.R_s, "L_s": e.L_s, "J": e.J}


def truth_signals(r) -> dict[str, np.ndarray]:
    """Truth for the metrics; the parameters only where the estimator tracks them (else the
    'error' would be the plant's jump, not the estimator's)."""
    truth = {k: v for k, v in r.truth.items() if k not in M.PARAM_NAMES}
    for p in M.PARAM_NAMES:
        if p in r.truth and tracks(r, p):
            truth[p] = r.truth[p]
    if r.machine_type == "pmsm":
        truth.pop("psi_r_ab", None)  # psi_f is not estimated: no flux metric
    return truth


def tracks(r, p: str) -> bool:
    """True when the estimate of parameter p moves during the run (a tracker is on)."""
    x = getattr(r.est, p)
    x = x[np.isfinite(x)]
    return x.size > 1 and float(np.ptp(x)) > 1e-9 * max(abs(float(x[0])), 1e-30)


def run_metrics(r, settings: M.MetricConfig = M.MetricConfig()) -> tuple[list[M.SegmentMetrics], M.RunEvents]:
    est, truth = estimate_signals(r), truth_signals(r)
    rows = M.segment_metrics(r.t, est, truth, r.segments, settings)
    events = M.run_events(r.t, est, truth, r.truth.get("w_M_ref"), settings)
    return rows, events


def write_report(results: Sequence, out: str | Path, scenario=None) -> dict[str, Any]:
    """Write report.md, metrics.json and the PNGs for the runs into `out`; returns a summary
    {table: the Markdown segment table, files: [paths], metrics: the JSON document}."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not results:
        raise ValueError("no runs to report")
    r0 = results[0]
    doc: dict[str, Any] = {"scenario": r0.scenario, "machine_type": r0.machine_type, "T_s": r0.T_s,
                           "seed": r0.seed, "duration": float(r0.t[-1] + r0.T_s) if r0.t.size else 0.0,
                           "segments": {k: list(v) for k, v in r0.segments.items()}, "runs": []}
    table_rows = []
    event_lines = []
    for r in results:
        rows, ev = run_metrics(r)
        table_rows += [((r.algorithm, r.variant), m) for m in rows]
        doc["runs"].append({"algorithm": r.algorithm, "variant": r.variant, "samples": int(r.t.size),
                            "wall_s": r.wall_s, "segments": [m.as_dict() for m in rows], "events": ev.as_dict()})
        event_lines.append(_event_row(r, ev))
    table = M.segment_table(table_rows, key_headers=("algorithm", "variant"))
    files = _plots(results, out)
    md = [f"# Scenario `{r0.scenario}` ({r0.machine_type})", "",
          f"seed {r0.seed}, T_s = {r0.T_s:g} s, {doc['duration']:g} s, "
          f"{len(results)} runs. Speeds mechanical rad/s; errors are estimate minus truth.", ""]
    if r0.segments:
        md += ["Segments: " + ", ".join(f"{k} {a:g}-{b:g} s" for k, (a, b) in r0.segments.items()), ""]
    md += ["## Errors per segment", "", table, "",
           "## Convergence, speed steps, parameter settling", "",
           "| algorithm | variant | conv. w_M (s) | conv. theta_e (s) | conv. psi_r (s) | step delays t50 / lag (ms) | settling after jumps (s) |",
           "|---|---|---|---|---|---|---|", *event_lines, "",
           f"Convergence: first time after which |error| stays below {M.MetricConfig().speed_tol:g} rad/s, "
           f"{M.MetricConfig().angle_tol:g} rad, {M.MetricConfig().flux_tol_pct:g} %. "
           "Step delay: estimate's time to 50 % of the step minus the truth's; lag: least-squares alignment. "
           "Settling: time from the jump of the true parameter until the estimate stays within 5 %.", ""]
    if r0.scenario == "pmsm-inertia-paper":
        md += _paper_section(results, out, files, scenario)
    md += ["## Plots", ""] + [f"![{f.stem}]({f.name})" for f in files if f.suffix == ".png"] + [""]
    (out / "report.md").write_text("\n".join(md), encoding="utf-8")
    (out / "metrics.json").write_text(json.dumps(doc, indent=1, allow_nan=False, default=_json_default), encoding="utf-8")
    return {"table": table, "files": [out / "report.md", out / "metrics.json", *files], "metrics": doc}


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        v = x.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(type(x))


def _event_row(r, ev: M.RunEvents) -> str:
    steps = "; ".join(f"{s.w_from:g}->{s.w_to:g}: {M.fmt(1e3 * s.delay_50, '{:.1f}')} / {M.fmt(1e3 * s.lag, '{:.1f}')}"
                      for s in ev.steps)
    settle = "; ".join(f"{p.name} @{p.t_jump:g}: {M.fmt(p.settling, '{:.3f}') or 'not settled'}" for p in ev.settling)
    return (f"| {r.algorithm} | {r.variant} | {M.fmt(ev.conv_w_M, '{:.3f}')} | {M.fmt(ev.conv_theta_e, '{:.3f}')} | "
            f"{M.fmt(ev.conv_psi_r, '{:.3f}')} | {steps} | {settle} |")


# ---------------------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------------------

def _save(fig, path: Path, files: list[Path]) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)


def _save_pair(fig, ax, ylabels: tuple[str, str], title: str, path: Path, files: list[Path]) -> None:
    """Label a two-panel time plot (legend and title on the top panel) and save it."""
    ax[0].set_ylabel(ylabels[0])
    ax[1].set_ylabel(ylabels[1])
    ax[1].set_xlabel("t (s)")
    ax[0].legend(fontsize=8)
    ax[0].set_title(title)
    _save(fig, path, files)


def _truth(ax: Any, rs: Sequence, value: Callable[[Any], np.ndarray], m: Any = slice(None)) -> list[str | None]:
    """Draw the truth: one black line when every run drove the same plant trajectory (sensored:
    the estimators only observe), else each run's own truth, dashed in its estimate's colour
    (sensorless: the estimate closes the loop, so every algorithm has its own plant). Returns the
    colours for the runs' estimate lines (None: matplotlib's next one)."""
    v0 = value(rs[0])
    if all(np.array_equal(value(r), v0) for r in rs[1:]):
        ax.plot(rs[0].t[m], v0[m], "k", lw=1.5, label="true")
        return [None] * len(rs)
    colours = []
    for i, r in enumerate(rs):
        c = f"C{i}"
        ax.plot(r.t[m], value(r)[m], "--", color=c, lw=1.2, label=f"true ({r.algorithm} loop)")
        colours.append(c)
    return colours


def _plots(results: Sequence, out: Path) -> list[Path]:
    files: list[Path] = []
    variants = list(dict.fromkeys(r.variant for r in results))
    for v in variants:
        rs = [r for r in results if r.variant == v]
        r0 = rs[0]
        t = r0.t
        # speed
        fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        ax[0].plot(t, r0.truth["w_M_ref"], "k:", lw=1, label="reference")
        cs = _truth(ax[0], rs, lambda r: r.truth["w_M"])
        for r, c in zip(rs, cs):
            ax[0].plot(r.t, r.est.w_M, lw=1, color=c, label=r.algorithm)
            ax[1].plot(r.t, r.est.w_M - r.truth["w_M"], lw=1, color=c, label=r.algorithm)
        _save_pair(fig, ax, ("w_M (rad/s)", "w_M error (rad/s)"), f"{r0.scenario}: speed, {v}",
                   out / f"speed_{v}.png", files)
        # zooms
        for name, (a, b) in r0.segments.items():
            m = (t >= a) & (t < b)
            if m.sum() < 2:
                continue
            n_ax = 2 if r0.machine_type == "induction" else 1
            fig, ax = plt.subplots(n_ax, 1, figsize=(8, 3 * n_ax), sharex=True, squeeze=False)
            ax = ax[:, 0]
            cs = _truth(ax[0], rs, lambda r: r.truth["w_M"], m)
            for r, c in zip(rs, cs):
                ax[0].plot(r.t[m], r.est.w_M[m], lw=1, color=c, label=r.algorithm)
            ax[0].set_ylabel("w_M (rad/s)")
            ax[0].set_title(f"{name} ({a:g}-{b:g} s), {v}")
            ax[0].legend(fontsize=8)
            if n_ax == 2:
                cs = _truth(ax[1], rs, lambda r: np.hypot(*r.truth["psi_r_ab"].T), m)
                for r, c in zip(rs, cs):
                    ax[1].plot(r.t[m], np.hypot(*r.est.psi_r_ab[m].T), lw=1, color=c, label=r.algorithm)
                ax[1].set_ylabel("|psi_r| (Wb)")
            ax[-1].set_xlabel("t (s)")
            _save(fig, out / f"zoom_{_slug(name)}_{v}.png", files)
        if r0.machine_type == "induction":
            fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
            cs = _truth(ax[0], rs, lambda r: np.hypot(*r.truth["psi_r_ab"].T))
            for r, c in zip(rs, cs):
                ax[0].plot(r.t, np.hypot(*r.est.psi_r_ab.T), lw=1, color=c, label=r.algorithm)
                ax[1].plot(r.t, M.flux_error_pct(r.est.psi_r_ab, r.truth["psi_r_ab"]), lw=1, color=c, label=r.algorithm)
            _save_pair(fig, ax, ("|psi_r| (Wb)", "|psi_r| error (%)"), f"{r0.scenario}: rotor flux, {v}",
                       out / f"flux_{v}.png", files)
        tracked = [p for p in M.PARAM_NAMES if any(tracks(r, p) for r in rs)]
        if tracked:
            fig, ax = plt.subplots(len(tracked), 1, figsize=(9, 2.6 * len(tracked)), sharex=True, squeeze=False)
            for a_, p in zip(ax[:, 0], tracked):
                a_.plot(t, r0.truth[p], "k", lw=1.5, label="true")
                for r in rs:
                    if tracks(r, p):
                        a_.plot(r.t, getattr(r.est, p), lw=1, label=r.algorithm)
                a_.set_ylabel(p)
                a_.legend(fontsize=8)
            ax[-1, 0].set_xlabel("t (s)")
            ax[0, 0].set_title(f"{r0.scenario}: parameter tracking, {v}")
            _save(fig, out / f"params_{v}.png", files)
        if r0.machine_type == "pmsm":
            fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
            for r in rs:
                ax[0].plot(r.t, RPM * (r.est.w_M - r.truth["w_M"]), lw=1, label=r.algorithm)
                ax[1].plot(r.t, M.angle_error(r.est.theta_e, r.truth["theta_e"]), lw=1, label=r.algorithm)
            _save_pair(fig, ax, ("speed error (r/min)", "position error (rad)"),
                       f"{r0.scenario}: estimation errors, {v}", out / f"errors_{v}.png", files)
    return files


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in s)


# ---------------------------------------------------------------------------------------
# PMSM paper comparison
# ---------------------------------------------------------------------------------------

def _paper_section(results: Sequence, out: Path, files: list[Path], scenario=None) -> list[str]:
    """The PMSM paper's six figures, ours with and without compensation, beside the paper's
    (`fluxtrack.tools.pmsm_figures`), and a PNG of the runs in the paper's layout."""
    plain = next((r for r in results if r.algorithm.startswith("pmsm-ekf") and r.variant == "sensorless"), None)
    comp = next((r for r in results if r.algorithm.startswith("pmsm-ekf") and r.variant == "sensorless-comp"), None)
    lines = ["## The PMSM paper's figures, ours beside theirs", ""]
    if plain is None or comp is None:
        return lines + ["(needs the `sensorless` and `sensorless-comp` variants of a pmsm-ekf algorithm)", ""]
    from fluxtrack.tools import pmsm_figures

    t_load = 0.4
    if scenario is not None and scenario.load.steps:
        t_load = float(scenario.load.steps[0][0])
    ours = {}
    for label, r in ((f"ours {plain.algorithm}", plain), (f"ours {comp.algorithm}+comp", comp)):
        if r.t[-1] <= t_load:
            return lines + [f"(the run ends before the load step at {t_load:g} s: no figures)", ""]
        k = int(np.searchsorted(r.t, t_load))
        w_ref = float(r.truth["w_M_ref"][max(0, k - 1)])
        ours[label] = pmsm_figures.paper_figures(r.t, r.truth["w_M"], r.est.w_M, r.truth["theta_e"], r.est.theta_e,
                                                 w_ref, t_load)
    # the paper's figures: speed response, speed estimation error, rotor position error;
    # left without, right with compensation
    fig, ax = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for j, (r, title) in enumerate(((plain, "EKF alone"), (comp, "EKF + inertia compensation"))):
        ax[0, j].plot(r.t, RPM * r.truth["w_M_ref"], "k:", lw=1, label="reference")
        ax[0, j].plot(r.t, RPM * r.truth["w_M"], "k", lw=1.5, label="true")
        ax[0, j].plot(r.t, RPM * r.est.w_M, lw=1, label="estimated")
        ax[1, j].plot(r.t, RPM * (r.est.w_M - r.truth["w_M"]), lw=1)
        ax[2, j].plot(r.t, M.angle_error(r.est.theta_e, r.truth["theta_e"]), lw=1)
        ax[0, j].set_title(title)
        ax[2, j].set_xlabel("t (s)")
    ax[0, 0].set_ylabel("speed (r/min)")
    ax[1, 0].set_ylabel("speed error (r/min)")
    ax[2, 0].set_ylabel("position error (rad)")
    ax[0, 0].legend(fontsize=8)
    _save(fig, out / "paper_figures.png", files)
    return lines + [pmsm_figures.markdown_table(ours), "",
                    "Paper: its own simulation (plant and tuning differ from ours). Speeds r/min, times s, "
                    "angles rad. Ours: the `sensorless` and `sensorless-comp` runs above; definitions in "
                    "`service/tools/pmsm_figures.py`.", "", "![paper figures](paper_figures.png)", ""]
