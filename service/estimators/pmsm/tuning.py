"""Tuning of the PMSM EKF and its load observers, derived from the machine, its rating and T_s.

Nothing here is fitted to a scenario: the estimators must work on trajectories of other
simulators and motors given only a machine TOML and T_s. The derivation (rating =
`params.nominal()`: peak current i_n, peak voltage u_n, speed w_M_n, torque tau_n):

- Measurement noise R = sigma_i^2 I_2, sigma_i = 1 % of i_n (a current channel with a
  12-bit converter spanning about +-2.5 i_n, plus analogue noise, lands near 0.5-1 %).
- Current process noise: the voltage the estimator is told is not the voltage applied
  (dead time, drops, PWM averaging): sigma_u = 2 % of u_n, i.e. a current-prediction error
  of sigma_u T_s / L_s per step; q_i = (sigma_u T_s / L_s)^2.
- Speed random walk: the rotor accelerates by at most a_e = n_p * 2 tau_n / J (electrical
  rad/s^2, 2x overload torque). Modelled as white acceleration whose per-step speed change
  has the standard deviation a_e T_s: Q_ww = (a_e T_s)^2, and the consistent angle terms of
  integrated white acceleration Q_wth = Q_ww T_s / 2, Q_thth = Q_ww T_s^2 / 3.
- Resistance state dR_s (our extension, OFF by default: q_R = P0_R = 0 is exactly the
  paper's 4-state EKF). The inverter's dead time leaves a voltage error against the current
  whose fundamental acts like an extra resistance; unmodelled, it biases the speed at low
  speed under load (measured on pmsm-inertia-paper, 1 V dead time: +25 r/min at 300 r/min,
  1.2 N m). Enabling dR_s (e.g. q_R = (0.3 R_s)^2 T_s / 0.1 s, P0_R = (0.3 R_s)^2) removes
  that bias (to about 1 r/min) but lets R and w trade off during the start and the load step:
  the start-up overshoot and the dip got worse, so it stays an opt-in. The model resistance
  is kept in [0.5 R_s, 3 R_s] when it is on.
- Magnet-flux state dpsi_f (our extension, ON by default): the parameter file's psi_f is off
  by the magnet tolerance and temperature (NdFeB about -0.1 %/K: -10 % over 100 K). Without
  it the back-EMF magnitude error goes into w_e (psi_f 8 % low: speed 4-5 % high while the
  angle stays locked, measured on pmsm-real-thermal). P0_psi = (2 % psi_f)^2, random walk
  q_psi = (5 % psi_f)^2 T_s / 1 s (thermal drift is slower still): the small start variance keeps
  the flux out of the speed transient of a sensorless start-up ramp (w_e and psi_f trade off
  while w_e is still uncertain; pmsm-load-step at T_s = 1 ms: max |w_M error| 3.95 rad/s with
  (10 % psi_f)^2, 1.72 with (2 %)^2, 1.25 without the state), and the random walk opens it to
  the magnet tolerance within a second, psi_f + dpsi_f kept in
  [0.5, 1.5] psi_f. Observable only where the back-EMF outweighs the resistive voltage
  uncertainty: |w_e| >= w_psi = R_s i_n / psi_f (paper machine: 99 rad/s electrical, 16 % of
  rated speed); below it dpsi_f is held (no process noise, no gain). With i_d = 0 the
  resistance and the magnet flux both act on the q axis, so dR_s stays off by default (with
  both on, dR_s wandered to 2x R_s unloaded at start-up and the sensorless start failed).
- P(0): currents known (zero at start) to sigma_i; speed to 1 % of w_e_n; angle to 0.1 rad.
  Start-up assumption: the drive starts from standstill with the rotor aligned at
  theta_e(0) = theta_e0 (default 0, as after the usual DC alignment and as in the paper's
  scenario). With an unknown angle at standstill the model (which does not contain the
  mechanics) cannot tell (w_e, theta_e) from (-w_e, theta_e + pi): both give the same
  back-EMF, so an unconstrained start can lock 180 deg off. At speed, offsets below 90 deg
  converge to the right solution (tested).
- Health: NIS averaged over 10 ms; DEGRADED when the average exceeds 9.21 (the 99 % point of
  chi-square with 2 dof: an average this high means the model, not the noise, explains the
  residual); CONVERGING for the first 5 ms after reset and while sigma(theta) > 0.2 rad.
- Disturbance observer filter T_i = 20 T_s (the paper's "10-20 switching periods"; 2 ms at
  T_s = 100 us, the paper's value), tau_M filtered by the same 1/(T_i s + 1) so that the two
  terms of Delta_hat stay time-aligned (the paper's literal form, raw tau_M, is `paper`).
- Mechanical observer: double pole at w_o = 1 / T_i (the same bandwidth as the disturbance
  observer, so that the two compare fairly); gains by pole placement on the discrete model
  with J and T_s (see `disturbance.mech_observer_gains`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import Table
from fluxtrack.core.machines import PmsmParams

CHI2_2DOF_99 = 9.21


@dataclass(frozen=True)
class PmsmTuning:
    """EKF + load-observer tuning. Units: A^2, (electrical rad/s)^2, rad^2, s, rad/s.

    method: "exact" (exact discretisation, default) or "euler" (the paper's)
    r_i: measurement noise variance per current component (A^2)
    q_i: current process noise per step (A^2)
    q_w: speed random-walk variance per step ((rad/s)^2, electrical)
    q_th: extra angle process noise per step (rad^2)
    P0: initial covariance diagonal [A^2, A^2, (rad/s)^2, rad^2]
    x0: initial state [i_alpha, i_beta, w_e, theta_e]
    nis_window: NIS averaging time (s); nis_hi: averaged NIS above which the state is DEGRADED
    conv_time: time after reset before VALID (s); theta_sigma_max: angle std still CONVERGING (rad)
    T_i: disturbance-observer filter time constant (s); dob_filter_tau: also low-pass tau_M
    w_o_mech: mechanical-observer double pole (rad/s)
    q_R: dR_s random-walk variance per step (ohm^2); P0_R: its initial variance (ohm^2);
    R_min, R_max: limits of R_s + dR_s (ohm). q_R = P0_R = 0: the paper's 4-state EKF.
    q_psi: dpsi_f random-walk variance per step (Wb^2); P0_psi: its initial variance (Wb^2);
    psi_min, psi_max: limits of psi_f + dpsi_f (Wb); w_psi: |w_e| (electrical rad/s) below which
    dpsi_f is held. q_psi = P0_psi = 0: no magnet-flux state.
    coast_w_frac: a coasted estimate (prediction only over missing samples) stays VALID only
    while sigma(w_e) <= coast_w_frac * w_e_n (rated electrical speed) and sigma(theta_e) <=
    theta_sigma_max; beyond either it is DEGRADED.
    """

    method: str
    r_i: float
    q_i: float
    q_w: float
    q_th: float
    P0: tuple[float, float, float, float]
    x0: tuple[float, float, float, float]
    nis_window: float
    nis_hi: float
    conv_time: float
    theta_sigma_max: float
    T_i: float
    w_o_mech: float
    q_R: float = 0.0
    P0_R: float = 0.0
    R_min: float = 0.0
    R_max: float = math.inf
    q_psi: float = 0.0
    P0_psi: float = 0.0
    psi_min: float = 0.0
    psi_max: float = math.inf
    w_psi: float = 0.0
    dob_filter_tau: bool = True
    p_floor: float = 1e-14
    coast_w_frac: float = 0.02

    def __post_init__(self) -> None:
        if self.method not in ("exact", "euler"):
            raise ConfigError(f"tuning.method must be 'exact' or 'euler', got {self.method!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("method", "dob_filter_tau"):
                continue
            vals = v if isinstance(v, tuple) else (v,)
            if f.name in ("P0", "x0") and len(vals) != 4:
                raise ConfigError(f"tuning.{f.name} must have 4 entries, got {len(vals)}")
            for e in vals:
                if isinstance(e, bool) or not isinstance(e, (int, float)) or math.isnan(e) or (
                        math.isinf(e) and f.name not in ("R_max", "psi_max")):
                    raise ConfigError(f"tuning.{f.name} must be finite numbers, got {v!r}")
                if f.name != "x0" and e < 0:
                    raise ConfigError(f"tuning.{f.name} must be >= 0, got {v!r}")
        for name in ("r_i", "T_i", "w_o_mech", "nis_window", "coast_w_frac"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"tuning.{name} must be > 0, got {getattr(self, name)!r}")

    def with_(self, **overrides: Any) -> "PmsmTuning":
        """A copy with some fields replaced (unknown names: ConfigError)."""
        PMSM_TUNING.check(overrides, "tuning", what="the PMSM EKF", only=())  # values: __post_init__
        conv = {k: tuple(float(e) for e in v) if k in ("P0", "x0") else v for k, v in overrides.items()}
        return replace(self, **conv)


PMSM_TUNING = Table.from_dataclass("tuning", PmsmTuning, doc="[drive.tuning] of pmsm-ekf / pmsm-ekf-mech")
"""The override table: keys are the PmsmTuning fields, values checked by its __post_init__."""


def derive_tuning(params: PmsmParams, T_s: float) -> PmsmTuning:
    """The default tuning from the machine parameters, rating and T_s (module docstring)."""
    if not (isinstance(T_s, (int, float)) and 0 < T_s < 1):
        raise ConfigError(f"T_s must be a period in seconds (0 < T_s < 1), got {T_s!r}")
    rating = params.nominal()
    sigma_i = 0.01 * rating.i_n
    sigma_u = 0.02 * rating.u_n
    q_i = (sigma_u * T_s / params.L_s) ** 2
    a_e = params.n_p * 2.0 * rating.tau_n / params.J
    q_w = (a_e * T_s) ** 2
    w_e_n = params.n_p * rating.w_M_n
    T_i = 20.0 * T_s
    return PmsmTuning(
        method="exact",
        r_i=sigma_i**2,
        q_i=q_i,
        q_w=q_w,
        q_th=0.0,
        P0=(sigma_i**2, sigma_i**2, (0.01 * w_e_n) ** 2, 0.1**2),
        x0=(0.0, 0.0, 0.0, 0.0),
        nis_window=0.01,
        nis_hi=CHI2_2DOF_99,
        conv_time=0.005,
        theta_sigma_max=0.2,
        T_i=T_i,
        w_o_mech=1.0 / T_i,
        q_R=0.0,
        P0_R=0.0,
        R_min=0.5 * params.R_s,
        R_max=3.0 * params.R_s,
        q_psi=(0.05 * params.psi_f) ** 2 * T_s / 1.0,
        P0_psi=(0.02 * params.psi_f) ** 2,
        psi_min=0.5 * params.psi_f,
        psi_max=1.5 * params.psi_f,
        w_psi=params.R_s * rating.i_n / params.psi_f,
    )


def paper_tuning(params: PmsmParams, T_s: float) -> PmsmTuning:
    """The paper's choices where it gives them: Euler discretisation (its eq. (14)), T_i = 2 ms,
    Delta_hat = tau_M - J (filtered dw/dt) with raw tau_M, and the 4-state EKF (no dR_s, no
    dpsi_f). It gives no Q, R: those are derived."""
    return replace(derive_tuning(params, T_s), method="euler", T_i=2e-3, w_o_mech=500.0,
                   dob_filter_tau=False, q_R=0.0, P0_R=0.0, q_psi=0.0, P0_psi=0.0)


def resolve_tuning(params: PmsmParams, T_s: float, tuning: Any) -> PmsmTuning:
    """None -> derived; "paper" / "derived" by name; a PmsmTuning as is; a dict overrides derived."""
    if tuning is None or tuning == "derived":
        return derive_tuning(params, T_s)
    if tuning == "paper":
        return paper_tuning(params, T_s)
    if isinstance(tuning, PmsmTuning):
        return tuning
    if isinstance(tuning, dict):
        return derive_tuning(params, T_s).with_(**tuning)
    raise ConfigError(f"PMSM EKF tuning must be None, 'derived', 'paper', a PmsmTuning or a table, got {tuning!r}")
