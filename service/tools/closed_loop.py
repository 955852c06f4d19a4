"""The closed loop offline: the sim ECU's plant and FOC with an estimator in the loop.

`run_closed_loop` (the sim ECU's `fluxtrack.sim_ecu.drive.DriveSimulation` run as fast as
possible, once per (algorithm, variant)) is THE closed-loop implementation: measure -> Sample ->
estimator.step -> Feedback -> actuate. The scenario runner (`fluxtrack scenario run`), the HIL
demo, the fault report and the figures all use it.

Variants:
  sensored         FOC on the true plant state; the estimator only observes.
  sensorless       FOC fed by the estimator: IM w_M + rotor-flux angle + flux magnitude;
                   PMSM w_M + rotor angle, no torque feed-forward.
  sensorless-comp  PMSM only: as sensorless, plus tau_L_ff = the estimator's disturbance
                   estimate (the inertia/disturbance compensation of the PMSM paper).
Default: sensored,sensorless (induction); sensored,sensorless,sensorless-comp (PMSM).

The Sample carries the encoder speed (w_M_meas) whenever the plant has one, in every variant,
as the drive sends DRIVE_ENCODER on CAN regardless of the control mode; the sensorless
*controller* never sees it. Unknown scenario, unknown algorithm, an algorithm for the other
machine type or a variant that does not apply raise ConfigError before anything runs.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from fluxtrack.estimators import base as est_base
from fluxtrack.core.signals import EstimateBatch, Sample
from fluxtrack.estimators.base import Estimator
from fluxtrack.core.errors import ConfigError

VARIANTS = ("sensored", "sensorless", "sensorless-comp")


@dataclass
class RunResult:
    """One closed-loop run: arrays of truth, measurements and estimates, one row per sample.

    truth (SI): w_M (rad/s mech), w_m (rad/s el), theta_e (rad: the angle the estimator
    reports: IM rotor-flux angle, PMSM rotor angle), psi_r_ab [N, 2] (Wb), tau_L (N m),
    w_M_ref (rad/s), R_s, L_s, J (the plant's parameters at each sample).
    meas: i_s_ab [N, 2] (A), u_s_ab [N, 2] (V), w_M_enc [N] (rad/s).
    """

    scenario: str
    machine_type: str
    algorithm: str
    variant: str
    seed: int
    T_s: float
    t: np.ndarray
    truth: dict[str, np.ndarray]
    meas: dict[str, np.ndarray]
    est: EstimateBatch
    segments: dict[str, tuple[float, float]] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def label(self) -> str:
        return f"{self.algorithm}/{self.variant}"


def _scenario_module():
    try:
        from fluxtrack.sim_ecu import scenario as sim_scenario
    except ImportError as exc:  # the sim ECU is part of the project; say so plainly if it is broken
        raise ConfigError(f"the sim ECU scenarios are not available: {exc}") from None
    return sim_scenario


def scenario_names() -> list[str]:
    return list(_scenario_module().scenario_names())


def load(name: str):
    """Load a scenario by name or path (ConfigError for an unknown one)."""
    return _scenario_module().load_scenario(name)


def segments_of(scenario) -> dict[str, tuple[float, float]]:
    """The scenario's named time windows as {name: (t0, t1)} (s)."""
    segs = getattr(scenario, "segments", None) or {}
    if isinstance(segs, dict):
        return {str(k): (float(v[0]), float(v[1])) for k, v in segs.items()}
    out = {}
    for s in segs:  # a sequence of objects with name/t0/t1
        out[str(s.name)] = (float(s.t0), float(s.t1))
    return out


def check_run(scenario, algorithms: Sequence[str], variants: Sequence[str]) -> None:
    """ConfigError for anything that does not fit, before a single sample runs."""
    mtype = scenario.params.type
    known = est_base.names()
    for a in algorithms:
        if a not in known:
            raise ConfigError(f"unknown algorithm {a!r}; choose from {', '.join(est_base.names(mtype))}")
        if a not in est_base.names(mtype):
            raise ConfigError(f"algorithm {a!r} is not for {mtype} machines; choose from {', '.join(est_base.names(mtype))}")
    for v in variants:
        if v not in VARIANTS:
            raise ConfigError(f"unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
        if v == "sensorless-comp" and mtype != "pmsm":
            raise ConfigError("variant 'sensorless-comp' (disturbance feed-forward) is for PMSM scenarios only")


def default_variants(machine_type: str) -> list[str]:
    return ["sensored", "sensorless", "sensorless-comp"] if machine_type == "pmsm" else ["sensored", "sensorless"]


def feedback_of(e, machine_type: str, variant: str):
    """The controller feedback a variant takes from an estimate (None: sensored, the true plant)."""
    from fluxtrack.sim_ecu.foc import Feedback

    if variant == "sensored":
        return None
    if machine_type == "induction":
        return Feedback(w_M=e.w_M, theta_e=e.theta_e, psi_r=e.psi_r)
    return Feedback(w_M=e.w_M, theta_e=e.theta_e, tau_L_ff=e.tau_L if variant == "sensorless-comp" else 0.0)


def _empty_batch(n: int) -> EstimateBatch:
    z = lambda: np.full(n, np.nan)  # noqa: E731
    return EstimateBatch(t=z(), w_M=z(), w_m=z(), theta_e=z(), psi_r_ab=np.full((n, 2), np.nan), tau_L=z(),
                         R_s=z(), L_s=z(), J=z(), lam=z(), nis=z(), state=np.zeros(n, dtype=np.int8))


def _truth_angle(m, machine_type: str) -> float:
    if machine_type == "induction":
        return math.atan2(m.psi_r_ab[1], m.psi_r_ab[0])
    return float(m.theta_e)


def run_closed_loop(scenario, algorithm: str, variant: str = "sensored", seed: int | None = None,
                    progress: bool = False, duration: float | None = None,
                    estimator: Estimator | None = None, encoder: bool = True) -> RunResult:
    """Run the plant with `algorithm` in the loop; the one per-sample loop of the project.

    scenario: a `fluxtrack.sim_ecu.scenario.Scenario` (or its name); seed: default the scenario's;
    duration (s): default the scenario's (shorter: `Scenario.shortened`, segments clipped).
    estimator: an already created estimator to use instead of `create(algorithm, ...)`.
    encoder: pass the encoder speed to the estimator as Sample.w_M_meas (the IM PSO tracker's
    speed reference); never to the sensorless controller.
    """
    from fluxtrack.sim_ecu.drive import DriveSimulation

    if isinstance(scenario, str):
        scenario = load(scenario)
    check_run(scenario, [algorithm], [variant])
    if duration is not None:
        scenario = scenario.shortened(duration)
    seed = scenario.seed if seed is None else int(seed)
    mtype = scenario.params.type
    T_s = float(scenario.T_s)
    n = scenario.n_samples
    sim = DriveSimulation(scenario, seed=seed)
    # realtime=False: offline, deterministic (stf-pso rounds inline, as replay does)
    # the estimator gets the drive's parameter file (the scenario's [parameter_file] errors against
    # the plant; unsaturated values), as a real drive's does
    est_params = getattr(scenario, "estimator_params", scenario.params)
    est = estimator if estimator is not None else est_base.create(algorithm, est_params, T_s, realtime=False)
    t = np.empty(n)
    truth = {k: np.empty(n) for k in ("w_M", "w_m", "theta_e", "tau_L", "w_M_ref", "R_s", "L_s", "J")}
    truth["psi_r_ab"] = np.empty((n, 2))
    meas = {"i_s_ab": np.empty((n, 2)), "u_s_ab": np.empty((n, 2)), "w_M_enc": np.full(n, np.nan)}
    out = _empty_batch(n)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="sample", desc=f"{scenario.name} {algorithm}/{variant}", file=sys.stderr,
                   mininterval=0.5)
    # the true parameters change only at the scenario's parameter steps: refresh there
    step_times = sorted({float(ps.t) for ps in scenario.parameter_steps})
    ramping = bool(getattr(scenario, "parameter_ramps", ()))  # thermal drift: refresh every sample
    pn = sim.params_now
    wall0 = time.perf_counter()
    try:
        for k in range(n):
            m = sim.measure()
            w_enc = m.w_M_enc if encoder else None
            s = Sample(t=float(m.t), seq=k, i_s_ab=(float(m.i_s_ab[0]), float(m.i_s_ab[1])),
                       u_s_ab=(float(m.u_s_ab[0]), float(m.u_s_ab[1])),
                       w_M_meas=None if w_enc is None else float(w_enc))
            e = est.step(s)
            sim.actuate(feedback_of(e, mtype, variant))
            if ramping:
                pn = sim.params_now
            elif step_times and s.t >= step_times[0] - 1e-12:
                # steps at t <= t_k act from this period on (DriveSimulation.actuate)
                while step_times and s.t >= step_times[0] - 1e-12:
                    step_times.pop(0)
                pn = sim.params_now
            # bookkeeping (after actuate: nothing here feeds back)
            t[k] = s.t
            meas["i_s_ab"][k] = s.i_s_ab
            meas["u_s_ab"][k] = s.u_s_ab
            meas["w_M_enc"][k] = m.w_M_enc
            truth["w_M"][k] = m.w_M
            truth["w_m"][k] = m.w_m
            truth["theta_e"][k] = _truth_angle(m, mtype)
            truth["psi_r_ab"][k] = m.psi_r_ab
            truth["tau_L"][k] = m.tau_L
            truth["w_M_ref"][k] = m.w_M_ref
            truth["R_s"][k] = pn.R_s
            truth["L_s"][k] = pn.L_s
            truth["J"][k] = pn.J
            out.t[k] = e.t
            out.w_M[k] = e.w_M
            out.w_m[k] = e.w_m
            out.theta_e[k] = e.theta_e
            out.psi_r_ab[k] = e.psi_r_ab
            out.tau_L[k] = e.tau_L
            out.R_s[k] = e.R_s
            out.L_s[k] = e.L_s
            out.J[k] = e.J
            out.lam[k] = e.lam
            out.nis[k] = e.nis
            out.state[k] = int(e.state)
            if bar is not None and (k & 1023) == 1023:
                bar.update(1024)
    finally:
        if bar is not None:
            bar.update(n - bar.n)
            bar.close()
        if estimator is None:
            est.close()
    return RunResult(scenario=scenario.name, machine_type=mtype, algorithm=algorithm, variant=variant, seed=seed,
                     T_s=T_s, t=t, truth=truth, meas=meas, est=out, segments=segments_of(scenario),
                     wall_s=time.perf_counter() - wall0)
