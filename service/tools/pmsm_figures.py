"""The PMSM paper's six figures, measured on a trajectory.

`paper_figures` needs only arrays, so the offline scenario runner can call it on any run of
a start from standstill to w_ref followed by a load step at t_load; `figures_of_run` and
`load_estimate_figures` take a `fluxtrack.tools.closed_loop.run_closed_loop` result (the project's one
closed loop: variant "sensorless" = no feed-forward, "sensorless-comp" = TAU_L feed-forward). Definitions (speeds in
r/min in the result, mechanical):

- speed peak / overshoot: max of the TRUE speed before the load step; overshoot (peak - ref)/ref.
- settling after start: first time after which the true speed stays within +-band of the
  reference until the load step (band = 2 % by default).
- back at rated speed: first time after the load step from which the true speed stays
  within +-band until the end of the recovery window (t_load + window).
- settled after the load step: as "back at rated", but within +-band of the speed's own final
  value (mean of the last 50 ms): differs from it when the estimate is biased under load.
- speed dip: largest drop of the true speed below the reference after the load step.
- largest estimated-minus-true speed error (signed, and when), over the whole run.
- speed error after the load step: largest |w_hat - w| within the recovery window; it has
  recovered when the error stays within max(20 % of that peak, 3x the error RMS of the 50 ms
  before the step) of its final value (mean of the last 50 ms; nonzero when the estimate is
  biased under load) — recovery time counted from t_load.
- largest rotor position error: max |wrap(theta_hat - theta)| over the whole run (rad).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

RPM = 60.0 / (2.0 * math.pi)

# The paper's values (its own Simulink model): EKF alone / EKF + inertia compensation
PAPER = {
    "ekf": {"speed_peak_rpm": 341.0, "overshoot_pct": 14.0, "settling_s": 0.1, "back_at_rated_s": 0.4765,
            "max_speed_err_rpm": 40.0, "max_speed_err_t_s": 0.008, "load_step_speed_err_rpm": 7.33,
            "load_step_recovery_s": 0.085, "max_theta_err_rad": 0.096},
    "ekf+comp": {"speed_peak_rpm": 325.0, "overshoot_pct": 8.3, "settling_s": 0.165, "back_at_rated_s": 0.435,
                 "max_speed_err_rpm": 20.0, "max_speed_err_t_s": 0.0074, "load_step_speed_err_rpm": 6.2,
                 "load_step_recovery_s": 0.056, "max_theta_err_rad": 0.094},
}


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _stays_within(t: np.ndarray, ok: np.ndarray) -> float:
    """First time from which `ok` holds to the end of the arrays (nan if it never does)."""
    if ok.size == 0 or not ok[-1]:
        return math.nan
    bad = np.flatnonzero(~ok)
    return float(t[0] if bad.size == 0 else t[bad[-1] + 1])


def paper_figures(t: np.ndarray, w_M: np.ndarray, w_M_hat: np.ndarray, theta_e: np.ndarray,
                  theta_e_hat: np.ndarray, w_ref: float, t_load: float, band: float = 0.02,
                  window: float = 0.2) -> dict[str, float]:
    """The six figures (plus the dip) of a start + load-step run; see the module docstring.

    t (s), w_M / w_M_hat true / estimated mechanical speed (rad/s), theta_e / theta_e_hat
    (rad), w_ref (rad/s mechanical), t_load (s). Returns r/min, %, s, rad.
    """
    t = np.asarray(t, dtype=float)
    w, wh = np.asarray(w_M, dtype=float), np.asarray(w_M_hat, dtype=float)
    e_w = wh - w
    e_th = _wrap(np.asarray(theta_e_hat, dtype=float) - np.asarray(theta_e, dtype=float))
    pre = t < t_load
    post = (t >= t_load) & (t < t_load + window)
    tol = band * abs(w_ref)
    peak = float(w[pre].max())
    k_max = int(np.argmax(np.abs(e_w)))
    settle = _stays_within(t[pre], np.abs(w[pre] - w_ref) <= tol)
    back = _stays_within(t[post], np.abs(w[post] - w_ref) <= tol)
    w_final = float(w[t >= t[-1] - 0.05].mean())
    settled = _stays_within(t[post], np.abs(w[post] - w_final) <= tol)
    e_post = np.abs(e_w[post])
    e_final = float(e_w[t >= t[-1] - 0.05].mean())
    quiet = (t >= t_load - 0.05) & pre
    floor = 3.0 * float(np.sqrt(np.mean(e_w[quiet] ** 2))) if np.any(quiet) else 0.0
    thr = max(0.2 * float(e_post.max()), floor)
    rec = _stays_within(t[post], np.abs(e_w[post] - e_final) <= thr)
    return {
        "speed_peak_rpm": peak * RPM,
        "overshoot_pct": 100.0 * (peak - w_ref) / w_ref,
        "settling_s": settle,
        "back_at_rated_s": back,
        "settled_after_load_s": settled,
        "final_speed_rpm": w_final * RPM,
        "speed_dip_rpm": float(w_ref - w[post].min()) * RPM,
        "max_speed_err_rpm": float(e_w[k_max]) * RPM,
        "max_speed_err_t_s": float(t[k_max]),
        "load_step_speed_err_rpm": float(e_post.max()) * RPM,
        "load_step_recovery_s": rec - t_load,
        "max_theta_err_rad": float(np.abs(e_th).max()),
    }


def figures_of_run(run: Any, t_load: float = 0.4) -> dict[str, float]:
    """`paper_figures` of a closed-loop run (`fluxtrack.tools.closed_loop.run_closed_loop`'s `RunResult`;
    w_ref: the reference at t_load)."""
    t = run.t
    k = int(np.searchsorted(t, t_load))
    w_ref = float(run.truth["w_M_ref"][max(0, k - 1)])
    return paper_figures(t, run.truth["w_M"], run.est.w_M, run.truth["theta_e"], run.est.theta_e,
                         w_ref, t_load)


def load_estimate_figures(run: Any, t_load: float = 0.4, settle: float = 0.1) -> dict[str, float]:
    """Published TAU_L against the true load from t_load + settle to the end of a `RunResult`:
    mean error (% of the step) and standard deviation (N m, noise)."""
    m = run.t >= t_load + settle
    tau = run.truth["tau_L"][m]
    tau_hat = run.est.tau_L[m]
    step = float(tau.mean())
    err = tau_hat - tau
    return {"tau_L_err_pct": 100.0 * float(err.mean()) / step if step else math.nan,
            "tau_L_noise_Nm": float(tau_hat.std())}


def markdown_table(ours: dict[str, dict[str, float]]) -> str:
    """Side-by-side table: the paper's two columns and ours (keys: names of our runs)."""
    keys = list(PAPER["ekf"].keys()) + ["settled_after_load_s", "final_speed_rpm", "speed_dip_rpm",
                                        "tau_L_err_pct", "tau_L_noise_Nm"]
    head = "| figure | paper EKF | paper EKF+comp | " + " | ".join(ours) + " |"
    lines = [head, "|" + " --- |" * (3 + len(ours))]
    for key in keys:
        vals = [PAPER["ekf"].get(key, math.nan), PAPER["ekf+comp"].get(key, math.nan)]
        vals += [ours[name].get(key, math.nan) for name in ours]
        lines.append(f"| {key} | " + " | ".join(f"{v:.4g}" for v in vals) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    from fluxtrack.tools.closed_loop import run_closed_loop  # the one closed loop (no import cycle: lazy)

    runs = {
        "EKF": run_closed_loop("pmsm-inertia-paper", "pmsm-ekf", "sensorless"),
        "EKF+DOB ff": run_closed_loop("pmsm-inertia-paper", "pmsm-ekf", "sensorless-comp"),
        "EKF+mech ff": run_closed_loop("pmsm-inertia-paper", "pmsm-ekf-mech", "sensorless-comp"),
    }
    print(markdown_table({k: {**figures_of_run(v), **load_estimate_figures(v)} for k, v in runs.items()}))
