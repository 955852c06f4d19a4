"""Where the fading factors earn their place: the STF against the EKF on state jumps and on a
process noise tuned 10x too small (issue 11, item 4).

    python -m fluxtrack.tools.fading_table [--variant sensored|sensorless] [--states 6|5] [--json FILE]

Cases (the shipped scenarios, nothing tuned for this table):

- load step at speed: ``im-load-step`` (20 N m on at 1.5 s, off at 3.0 s, 50 rad/s);
- speed-reference step: ``im-stf-paper`` without its parameter jump (2 -> 80 rad/s at 2 s,
  80 -> 50 at 6 s);
- 20 % parameter jump: ``im-stf-paper``'s R_s and J to 1.2x at 1.5 s (2 rad/s), and R_r to 1.2x
  at 2.5 s in ``im-load-step`` (loaded, where the slip shows R_r);
- each of them again with the process noise Q of the derived tuning divided by 10 (a filter
  nobody tuned).

Per case: speed RMS (mechanical rad/s) in the 200 ms after each jump and in the steady segments
(the scenario's own steady segments, at least 0.3 s after any jump), for ``ekf`` and ``stf``
with the same tuning; ``sensored`` (default): both filters observe the same trajectory, so the
comparison is of the filters alone.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace

import numpy as np

from fluxtrack.estimators import base as est_base
from fluxtrack.estimators.im.tuning import default_im_tuning
from fluxtrack.tools.closed_loop import load, run_closed_loop

JUMP_WINDOW = 0.2  # s after each jump (the 200 ms)


def _cases():
    """(name, scenario, jump times, steady windows)."""
    from fluxtrack.sim_ecu.scenario import ParameterStep

    ls = load("im-load-step")
    paper = load("im-stf-paper")
    speed = replace(paper, name="im-stf-paper (no parameter jump)", parameter_steps=())
    rr = replace(ls, name="im-load-step + R_r x1.2 at 2.5 s",
                 parameter_steps=(ParameterStep("R_r", 2.5, 1.2),))
    return [
        ("load step at speed", ls, (1.5, 3.0), ((0.9, 1.5), (2.0, 3.0))),
        ("speed-reference step", speed, (2.0, 6.0), ((0.5, 2.0), (2.6, 6.0), (6.6, 9.0))),
        ("20 % jump R_s, J (2 rad/s)", paper, (1.5,), ((0.5, 1.5),)),
        ("20 % jump R_r (loaded)", rr, (2.5,), ((2.0, 2.5),)),
    ]


def _rms(t: np.ndarray, e: np.ndarray, t0: float, t1: float) -> float:
    m = (t >= t0) & (t < t1)
    return float(np.sqrt(np.mean(e[m] ** 2))) if m.any() else math.nan


def _tuning(sc, q_scale: float, tau_L_state: bool = True):
    tun = default_im_tuning(sc.params, sc.T_s, tau_L_state=tau_L_state)
    return replace(tun, Q=tuple(q * q_scale for q in tun.Q))


def measure(variant: str = "sensored", progress: bool = False, tau_L_state: bool = True) -> list[dict]:
    rows = []
    for q_scale, q_name in ((1.0, "derived Q"), (0.1, "Q / 10")):
        for name, sc, jumps, steady in _cases():
            res = {}
            for alg in ("ekf", "stf"):
                est = est_base.create(alg, sc.params, sc.T_s, _tuning(sc, q_scale, tau_L_state), realtime=False)
                r = run_closed_loop(sc, alg, variant, estimator=est)
                est.close()
                e = r.est.w_M - r.truth["w_M"]
                res[alg] = {
                    "jump": [_rms(r.t, e, tj, tj + JUMP_WINDOW) for tj in jumps],
                    "steady": [_rms(r.t, e, a, b) for a, b in steady],
                    "lam_max": float(np.nanmax(r.est.lam)),
                    "faded_pct": float(100.0 * np.mean(r.est.lam > 1.0)),
                }
            rows.append({"case": name, "noise": q_name, "scenario": sc.name, "jumps": list(jumps),
                         "steady_windows": [list(w) for w in steady], **res})
            if progress:
                print(_row_text(rows[-1]), file=sys.stderr, flush=True)
    return rows


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0.0 else math.nan


def _row_text(r: dict) -> str:
    e, s = r["ekf"], r["stf"]
    jump = " ".join(f"{a:.3f}/{b:.3f} ({_ratio(a, b):.2f}x)" for a, b in zip(e["jump"], s["jump"]))
    steady = " ".join(f"{a:.3f}/{b:.3f} ({_ratio(b, a):.3f}x)" for a, b in zip(e["steady"], s["steady"]))
    return f"{r['case']} [{r['noise']}]: jump ekf/stf {jump}; steady ekf/stf {steady}"


def markdown(rows: list[dict]) -> str:
    """The README table: per case and noise, EKF and STF speed RMS after each jump (EKF / STF
    ratio: > 1 means the STF is better) and in the steady segments (STF / EKF ratio)."""
    out = ["| case | Q | after the jump(s), 200 ms: `ekf` / `stf` (ekf/stf) | steady: `ekf` / `stf` (stf/ekf) | STF faded |",
           "| --- | --- | --- | --- | ---: |"]
    for r in rows:
        e, s = r["ekf"], r["stf"]
        jump = "; ".join(f"{a:.3f} / {b:.3f} ({_ratio(a, b):.2f}x)" for a, b in zip(e["jump"], s["jump"]))
        steady = "; ".join(f"{a:.3f} / {b:.3f} ({_ratio(b, a):.3f}x)" for a, b in zip(e["steady"], s["steady"]))
        out.append(f"| {r['case']} | {r['noise']} | {jump} | {steady} | {s['faded_pct']:.2g} % of samples, "
                   f"lambda <= {s['lam_max']:.2f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fluxtrack.tools.fading_table", description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", default="sensored", choices=("sensored", "sensorless"))
    ap.add_argument("--states", type=int, default=6, choices=(5, 6),
                    help="6: the default filter (load-torque state); 5: the paper's form (load as process noise)")
    ap.add_argument("--json", default="", help="write the rows as JSON to this file")
    ap.add_argument("--render", default="", help="print the table of a JSON file written by --json (no run)")
    a = ap.parse_args(argv)
    if a.render:
        with open(a.render) as f:
            print(markdown(json.load(f)))
        return 0
    rows = measure(a.variant, progress=True, tau_L_state=a.states == 6)
    print(markdown(rows))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
