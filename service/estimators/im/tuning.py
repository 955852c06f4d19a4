"""Tuning of the induction-machine filters: a frozen dataclass, derived from the machine.

``default_im_tuning(params, T_s)`` derives every number from the machine parameters, its
rating (``params.nominal()``) and the sample period; nothing is set by hand for one of our
scenarios, so the same code serves any motor given only a machine TOML and T_s.
``paper_im_tuning()`` returns the seed paper's values (shared/notes/models.md) to reproduce it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from fluxtrack.estimators.im.model import DISCRETISATIONS, rated_flux
from fluxtrack.estimators.im.pso import PsoTuning, default_pso_tuning
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.schema import Table
from fluxtrack.core.machines import ImParams

# Assumptions of the derivation (documented constants, not scenario fits).
SENSOR_FULL_SCALE = 2.5  # current-sensor range +-2.5 i_n (rated peak current: overload headroom)
ADC_BITS = 12  # converter resolution over that range
NOISE_LSB = 4.0  # analog noise std (Hall sensor, layout) in converter LSBs: it dominates quantisation
DEAD_TIME_VOLT_FRAC = 0.01  # inverter voltage error (dead time, drops) / rated peak voltage u_n
R_S_UNCERTAINTY = 0.2  # relative stator-resistance uncertainty (temperature)
R_R_UNCERTAINTY = 0.3  # relative rotor-resistance uncertainty (temperature)
L_M_UNCERTAINTY = 0.1  # relative magnetising-inductance uncertainty (saturation)
FADING_FALSE_ALARM = 1e-6  # STF: per-sample probability that a nominal residual triggers fading
LOAD_SURPRISE_FRAC = 0.5  # 5-state: unmodelled load per sample, as a fraction of tau_n
LOAD_CHANGE_TIME = 0.1  # 6-state: a change of tau_n is expected within this time (s)
TORQUE_MODEL_FRAC = 0.05  # 6-state: torque-model error on the speed row (fraction of tau_n)


@dataclass(frozen=True)
class ImTuning:
    """Settings of the IM EKF/STF (SI units; state order i_a, i_b, psi_a, psi_b, w_m[, tau_L]).

    P0, Q: diagonals (length 5, or 6 with tau_L_state); R: current-noise variances (A^2).
    rho: STF forgetting factor; beta: weakening factor; alphas: a-priori multiple fading
    proportions (all 1: a single fading factor); sym: "sqrt" (Lambda^1/2 A Lambda^1/2) or
    "paper" (Lambda A then (P + P^T)/2) for multiple factors; lam_max caps every factor.
    x0: initial state. Health: the NIS (chi-square, 2 dof) averaged with time constant
    nis_tau (s) must stay in [nis_lo, nis_hi]; t_init, t_valid, t_degraded (s) are the INIT
    duration, the in-band time before VALID and the out-of-band time before DEGRADED.
    pso: the parameter tracker (used by ``stf-pso`` only).
    Coasting (``Estimator.coast``, prediction only over missing samples): the coasted estimate
    stays VALID only while sigma(w_m) <= coast_w_frac * w_m_n (the rated electrical speed) and
    sigma(theta_e) <= coast_theta_sigma (rad, rotor-flux angle); beyond either it is DEGRADED.
    Flying start (after every reset that names no state; not at construction, where the filter
    may start with the machine itself, magnetising and accelerating): once fly_window
    seconds of consecutive samples (at least 8) have come in, the filter starts afresh from the
    steady state they show (``model.steady_state``: the current vector's turn gives the stator
    frequency, the voltage equation the flux) when that frequency is at least fly_w_frac x the
    rated electrical speed (windows are tried while the filter is in INIT, four at most);
    otherwise, or with fly_window = 0, it keeps converging from x0. A
    reset at speed is valid again after t_init + t_valid instead of ~0.2 s from a standstill
    state (README "Overload").
    Plausibility: past INIT, a speed state |w_m| above plaus_frac x the rated electrical speed
    (at most pi / (2 T_s), where the discretised rotation aliases) is no machine's (4x: beyond
    any field-weakening range; the load-torque state is not bounded: it swings far while the
    filter pulls a speed error back, measured > 4x rated torque within 5 samples): the filter
    has diverged with its currents still tracked (measured: the flux collapsed after a
    parameter step at zero speed, the speed ran to -2 pi / T_s electrical, the NIS in band,
    VALID). Such a state is DEGRADED, never VALID, and VALID
    again only after t_valid in band once back in range; a PSO round whose re-filter leaves the
    range is not taken up.
    Torque balance (6 states; conflict_frac 0: off): the speed the update leaves must move by
    1/2..2x what the model's own torque tau_M - tau_L says (both averaged over nis_tau; the PSO's
    J range) whenever that torque exceeds conflict_frac x tau_n (0.5: ~3 sigma of the averaged
    sensor-driven corrections, measured 2.4 tau_n rms per sample, / sqrt(nis_tau / T_s)). Out of
    it for t_degraded, the sample is DEGRADED (never VALID; VALID again after t_valid in band):
    the filter holds its speed against its mechanics (measured: a sensorless start with R_s 25 %
    off caught the speed at 22 rad/s over a machine at standstill, tau_L -3.8 tau_n, VALID).
    Standstill resistance (dc_block 0: off): at zero stator frequency in steady state the
    stator equation is u_s = R_s i_s + V_dt s(i) (d psi_s / dt = 0, whatever the rotor does), so
    R_s shows there alone. A run of samples whose current vector stays within 2 % (plus 3 sensor
    sigmas) of the run's mean, above 10 % of i_n, is a DC run: a drive's DC magnetisation before
    it starts, or the current held at zero frequency. Per block of dc_block rotor time constants
    (the file's) the ratio <u i> / <i i>; the flux build-up adds a transient that decays with
    T_r, so from the fourth block (the first holds the current's rise) the last three are
    extrapolated to their limit (Aitken's delta-squared) and taken up as R_s at once
    (``dc_resistance``), if within 0.5x..2x the file's: 2 T_r into a magnetisation. One level
    holds the inverter's residual device drop in that R_s (the resistance the model needs at that
    current); two adjacent levels along one direction (a flux boost, 1.5x then 1x) give R_s and
    the residual voltage apart, the latter taken up as the model's V_dt (within pso.vdt_max).
    A filter whose first DC run comes at its start (a start sequence: the rotor at rest, a DC
    field gives no starting torque) holds its speed and load at zero while the runs last, as a
    zero-speed update: there the currents cannot tell the speed, and a wrong R_s moves it
    (measured: with R_s 25 % off the speed state drifted to 8 rad/s over a 0.4 s magnetisation
    at standstill, and the start that followed was trapped).
    """

    P0: tuple[float, ...]
    Q: tuple[float, ...]
    R: tuple[float, float]
    rho: float = 0.95
    beta: float = 1.2
    alphas: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    sym: str = "sqrt"
    lam_max: float = 100.0
    fading: str = "paper"
    discretisation: str = "exact"
    tau_L_state: bool = True
    x0: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    nis_lo: float = 0.0
    nis_hi: float = 6.0
    nis_tau: float = 0.02
    t_init: float = 0.01
    t_valid: float = 0.05
    t_degraded: float = 0.05
    coast_w_frac: float = 0.02
    coast_theta_sigma: float = 0.2
    fly_window: float = 0.005
    fly_w_frac: float = 0.05
    plaus_frac: float = 4.0
    conflict_frac: float = 0.5
    dc_block: float = 0.5
    pso: PsoTuning = field(default_factory=PsoTuning)

    @property
    def nx(self) -> int:
        return 6 if self.tau_L_state else 5

    def validate(self) -> None:
        """Raise ConfigError (one line) on inconsistent settings."""
        nx = self.nx
        for name in ("P0", "Q"):
            v = getattr(self, name)
            if len(v) != nx:
                raise ConfigError(f"tuning.{name} needs {nx} values for a {nx}-state filter, got {len(v)}")
        for name in ("P0", "Q", "R"):
            for v in getattr(self, name):
                if not (math.isfinite(v) and v >= 0.0):
                    raise ConfigError(f"tuning.{name} must hold finite non-negative variances, got {v!r}")
        if min(self.R) <= 0.0 or min(self.P0) <= 0.0:
            raise ConfigError("tuning.R and tuning.P0 must be positive")
        if not 0.0 < self.rho < 1.0:
            raise ConfigError(f"tuning.rho must lie in (0, 1), got {self.rho}")
        if self.beta <= 0.0:
            raise ConfigError(f"tuning.beta must be positive, got {self.beta}")
        if len(self.alphas) < nx or min(self.alphas[:nx]) < 1.0:
            raise ConfigError("tuning.alphas needs one value >= 1 per state")
        if self.sym not in ("sqrt", "paper"):
            raise ConfigError(f"tuning.sym must be 'sqrt' or 'paper', got {self.sym!r}")
        if self.discretisation not in DISCRETISATIONS:
            raise ConfigError(f"tuning.discretisation must be 'euler', 'heun' or 'exact', got {self.discretisation!r}")
        if self.fading not in ("paper", "prediction"):
            raise ConfigError(f"tuning.fading must be 'paper' or 'prediction', got {self.fading!r}")
        if not self.lam_max >= 1.0:
            raise ConfigError(f"tuning.lam_max must be >= 1, got {self.lam_max}")
        if len(self.x0) < nx:
            raise ConfigError(f"tuning.x0 needs {nx} values")
        for name in ("fly_window", "fly_w_frac", "conflict_frac", "dc_block"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"tuning.{name} must be a non-negative number, got {v!r}")
        for name in ("coast_w_frac", "coast_theta_sigma", "plaus_frac"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ConfigError(f"tuning.{name} must be a positive number, got {v!r}")
        if not isinstance(self.pso, PsoTuning):
            raise ConfigError(f"tuning.pso must be PsoTuning (or a table of its fields), got {type(self.pso).__name__}")


def default_im_tuning(params: ImParams, T_s: float, tau_L_state: bool = True,
                      discretisation: str = "exact") -> ImTuning:
    """Derive the filter tuning from the machine, its rating and T_s (s).

    With i_n, u_n, w_M_n, tau_n the rating, w_m_n = n_p w_M_n, psi_n the rated rotor flux
    (u_n / w_m_n * L_m / L_s) and sigma L_s the transient inductance:

    - R (A^2): current-sensor noise per axis from the measurement chain's resolution: a range of
      +-2.5 i_n on a 12-bit converter, LSB = 5 i_n / 4096, analog noise 4 LSB std plus the
      quantisation LSB^2/12: sigma_i = 4.0 LSB = 0.49 % i_n (paper machine: 0.098 A).
    - Q current rows: the voltage the model does not know, per sample, through the transient
      inductance: du^2 = (1 % u_n)^2 (dead time, device drops) + (20 % R_s i_n)^2 (stator
      resistance); Q_i = (du T_s / (sigma L_s))^2.
    - Q flux rows: rotor-circuit uncertainty: d(dpsi/dt) = (30 % L_m i_n + 10 % psi_n) / T_r
      (R_r with temperature, L_m with saturation); Q_psi = (d(dpsi/dt) T_s)^2.
    - Q speed row: 6-state: torque-model error 5 % tau_n, Q_w = (0.05 tau_n T_s n_p / J)^2, and
      the load a random walk that may change by tau_n within 0.1 s, Q_tau = tau_n^2 T_s / 0.1 s.
      5-state (the paper's form, load as process noise): Q_w = (0.5 tau_n T_s n_p / J)^2.
    - P0: currents as R, flux (0.5 psi_n)^2, speed (0.1 w_m_n)^2, load tau_n^2 (the filter
      starts at zero current, flux and speed).
    - STF: rho = 0.95 (the paper's); beta from a false-alarm rate: the newest residual enters V
      with weight a = 1/(1 + rho), and alone exceeds beta tr R with probability
      exp(-beta R / (a S)), S = R + Q_i; beta = a ln(1/1e-6) (R + Q_i)/R (paper machine: 8.9;
      the paper's 1.2 with a correct R fades on ~20 % of nominal samples and diverges at 2 rad/s).
      A single fading factor capped at 10.
    - Health: NIS averaged over 20 ms, in band below 6 (3x its chi-square mean of 2).
    - PSO: ``pso.default_pso_tuning`` (bounds 0.5x..2x the nominal R_s, L_s, J).
    """
    if not (isinstance(T_s, (int, float)) and 0.0 < T_s < 1.0):
        raise ConfigError(f"T_s must be a sample period in seconds (0 < T_s < 1), got {T_s!r}")
    r = params.nominal()
    n_p = params.n_p
    sigma_Ls = params.sigma * params.L_s
    psi_n = rated_flux(params)
    w_m_n = r.w_M_n * n_p
    lsb = 2.0 * SENSOR_FULL_SCALE * r.i_n / 2**ADC_BITS
    sig_i = math.sqrt((NOISE_LSB * lsb) ** 2 + lsb**2 / 12.0)
    R = sig_i**2
    du2 = (DEAD_TIME_VOLT_FRAC * r.u_n) ** 2 + (R_S_UNCERTAINTY * params.R_s * r.i_n) ** 2
    q_i = du2 * (T_s / sigma_Ls) ** 2
    dpsi = (R_R_UNCERTAINTY * params.L_m * r.i_n + L_M_UNCERTAINTY * psi_n) / params.T_r
    q_psi = (dpsi * T_s) ** 2
    acc_n = r.tau_n * T_s * n_p / params.J  # speed change per sample by tau_n (electrical rad/s)
    if tau_L_state:
        q_w = (TORQUE_MODEL_FRAC * acc_n) ** 2
        q_tau = r.tau_n**2 * T_s / LOAD_CHANGE_TIME
        Q = (q_i, q_i, q_psi, q_psi, q_w, q_tau)
        P0 = (R, R, (0.5 * psi_n) ** 2, (0.5 * psi_n) ** 2, (0.1 * w_m_n) ** 2, r.tau_n**2)
    else:
        q_w = (LOAD_SURPRISE_FRAC * acc_n) ** 2
        Q = (q_i, q_i, q_psi, q_psi, q_w)
        P0 = (R, R, (0.5 * psi_n) ** 2, (0.5 * psi_n) ** 2, (0.1 * w_m_n) ** 2)
    # V(k) weighs the newest residual by a = 1/(1 + rho); alone it exceeds beta tr R with
    # probability exp(-beta R / (a S)) (chi-square, 2 dof, S ~ R + Q_i the nominal residual variance)
    rho = 0.95
    beta = (1.0 / (1.0 + rho)) * math.log(1.0 / FADING_FALSE_ALARM) * (R + q_i) / R
    tun = ImTuning(
        P0=P0, Q=Q, R=(R, R), rho=rho, beta=beta, lam_max=10.0, discretisation=discretisation,
        tau_L_state=tau_L_state,
        pso=default_pso_tuning(params, T_s, sig_i),
    )
    tun.validate()
    return tun


def paper_im_tuning(params: ImParams | None = None, T_s: float = 1e-4) -> ImTuning:
    """The seed paper's settings: P0 = diag(1e-6 I4, 1e-4), Q = diag(2e-6 I4, 5e-5),
    R = 3e-2 I2, rho 0.95, beta 1.2, 5 states, forward Euler, uncapped single fading factor.
    The PSO settings are the paper's (50 x 200, gamma 0.2) with bounds from ``params`` when given.
    """
    pso = default_pso_tuning(params, T_s, math.sqrt(3e-2)) if params is not None else PsoTuning()
    return ImTuning(
        P0=(1e-6, 1e-6, 1e-6, 1e-6, 1e-4), Q=(2e-6, 2e-6, 2e-6, 2e-6, 5e-5), R=(3e-2, 3e-2),
        rho=0.95, beta=1.2, lam_max=1e12, discretisation="euler", tau_L_state=False, pso=pso,
    )


def with_changes(tuning: ImTuning, **changes) -> ImTuning:
    """A copy with some fields replaced, validated. ``pso`` may be a dict of PsoTuning fields
    (a ``[drive.tuning.pso]`` table): they replace those of the current ``tuning.pso``."""
    pso = changes.get("pso")
    if isinstance(pso, dict):
        PSO_TUNING.check(pso, "tuning.pso", what="the PSO tracker", only=())  # the key set; values: validate()
        conv = {k: tuple(v) if isinstance(v, list) else v for k, v in pso.items()}
        changes["pso"] = replace(tuning.pso, **conv)
        changes["pso"].validate()
    t = replace(tuning, **changes)
    t.validate()
    return t


IM_TUNING = Table.from_dataclass("tuning", ImTuning, doc="[drive.tuning] of ekf / stf / stf-pso")
PSO_TUNING = Table.from_dataclass("tuning.pso", PsoTuning, doc="[drive.tuning.pso] of stf-pso")
"""The tuning override tables: their keys are the dataclass fields, their values checked by the
dataclasses' own `validate` (ranges and relations between fields)."""
