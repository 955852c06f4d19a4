"""Induction-machine estimators: ``ekf``, ``stf`` (strong tracking filter) and ``stf-pso``
(STF + online PSO tracking of R_s, L_s, J). The maths is in ``im_kernels`` (compiled);
this module holds the state arrays and speaks the ``Estimator`` API.

Outputs: theta_e is the rotor-flux angle atan2(psi_beta, psi_alpha); w_M = w_m / n_p;
tau_L is the load-torque state (6-state tuning) or, in the 5-state form, the quasi-static
load tau_M_hat - B w_M_hat. Health: INIT for t_init, CONVERGING until the averaged NIS has
stayed in band for t_valid, VALID, DEGRADED once it has stayed out of band for t_degraded
(and for any sample that was rejected or undone, and while the speed state is beyond the
machine's range: tuning.plaus_frac). The model carries the inverter's voltage error V_dt
(``v_dt``): fitted by stf-pso's rounds, or told apart from R_s by two standstill DC levels
(``dc_resistance``, a flux boost); 0 otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from fluxtrack.estimators.im import kernels as K
from fluxtrack.core.signals import (Estimate, EstimateBatch, EstimatorState, Sample, SampleBatch,
                                    SpeedReference)
from fluxtrack.estimators.base import Estimator, register, set_default
from fluxtrack.estimators.im import model as M
from fluxtrack.estimators.im.model import (DISCRETISATIONS, P_IBAND, P_J, P_LM, P_LR, P_LS, P_RR, P_RS, P_VDT,
                                           pack_params)
from fluxtrack.estimators.im.tuning import ImTuning, default_im_tuning
from fluxtrack.estimators.im.pso import ImParamTracker
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import ImParams

_HEALTH = tuple(EstimatorState)
FLY_TRIES = 4  # windows a flying start may look at after a reset (tuning.fly_window each)
# a DC run (standstill resistance): above 10 % of i_n (a magnetising current is 30-50 %), the
# current within 2 % of the run's mean (1.1 degrees: a vector turning at 0.1 rad/s leaves it in
# 0.2 s, sooner than a run gives a value)
DC_I_MIN_FRAC = 0.1
DC_TOL = 0.02
_torque = M.torque.py_func  # the model's torque equation, on floats and numpy arrays
_SPEED_REF = {0: SpeedReference.NONE, 1: SpeedReference.ENCODER, 2: SpeedReference.ESTIMATE}


class ImFilter(Estimator):
    """EKF/STF on the induction-machine model; subclasses choose the variant."""

    machine_type = "induction"
    _stf = False
    _tracking = False
    _tracking_on = False

    def __init__(self, params: ImParams, T_s: float, tuning: ImTuning | None = None, *,
                 realtime: bool = False) -> None:
        super().__init__(params, T_s, tuning, realtime=realtime)
        if not (math.isfinite(self.T_s) and 0.0 < self.T_s < 1.0):
            raise ConfigError(f"T_s must be a sample period in seconds (0 < T_s < 1), got {T_s!r}")
        if tuning is None:
            tuning = default_im_tuning(params, self.T_s)
        elif not isinstance(tuning, ImTuning):
            raise ConfigError(f"{self.name}: tuning must be an ImTuning, got {type(tuning).__name__}")
        tuning.validate()
        self.tuning = tuning
        self.nx = tuning.nx
        n_hist = tuning.pso.window if self._tracking else 1
        # one array for everything the kernels touch (im_kernels.M_*); the attributes are views
        self.mem = np.zeros(K.mem_size(n_hist))
        m = self.mem
        self.st = m[K.M_ST:K.M_P]
        self.P = m[K.M_P:K.M_SCR].reshape(6, 6)
        self.scr = m[K.M_SCR:K.M_CF].reshape(K.N_SCR, 6, 6)
        self.cfg = m[K.M_CF:K.M_PAR]
        self.p = m[K.M_PAR:K.M_HIST]
        self.hist = m[K.M_HIST:].reshape(n_hist, K.N_H)
        self.p[:] = pack_params(params, self.T_s)
        self.p[P_IBAND] = 3.0 * math.sqrt(tuning.R[0])  # a current sign is unsure within 3 sensor sigmas
        self.cfg[:] = self._build_cfg(tuning)
        self.tracker: ImParamTracker | None = None
        self.flying_starts = 0  # resets that took up a steady state (over the filter's life)
        self.reset()
        # no flying start from construction: a filter started with the machine (at standstill,
        # magnetising, then accelerating) may find a window that looks steady and is not
        self._fly_buf = None

    def _build_cfg(self, t: ImTuning) -> np.ndarray:
        c = np.zeros(K.N_CF)
        c[K.CF_NX] = t.nx
        c[K.CF_DISC] = DISCRETISATIONS[t.discretisation]
        c[K.CF_STF] = 1.0 if self._stf else 0.0
        c[K.CF_RHO] = t.rho
        c[K.CF_BETA] = t.beta
        c[K.CF_SYM] = 0.0 if t.sym == "sqrt" else 1.0
        c[K.CF_LAM_MAX] = t.lam_max
        alphas = t.alphas[: t.nx]
        c[K.CF_MULTI] = 0.0 if all(a == alphas[0] for a in alphas) and alphas[0] == 1.0 else 1.0
        for i, a in enumerate(alphas):
            c[K.CF_ALPHA + i] = a
        for i, q in enumerate(t.Q):
            c[K.CF_Q + i] = q
        c[K.CF_R0], c[K.CF_R1] = t.R
        c[K.CF_NIS_LO], c[K.CF_NIS_HI] = t.nis_lo, t.nis_hi
        c[K.CF_NIS_A] = min(1.0, self.T_s / t.nis_tau)
        c[K.CF_N_INIT] = max(1.0, round(t.t_init / self.T_s))
        c[K.CF_N_VALID] = max(1.0, round(t.t_valid / self.T_s))
        c[K.CF_N_DEGR] = max(1.0, round(t.t_degraded / self.T_s))
        c[K.CF_HIST] = 1.0 if self._tracking else 0.0
        c[K.CF_FADE] = 1.0 if t.fading == "prediction" else 0.0
        w_m_n = self.params.nominal().w_M_n * self.params.n_p
        c[K.CF_COAST_W2] = (t.coast_w_frac * w_m_n) ** 2
        c[K.CF_COAST_TH2] = t.coast_theta_sigma**2
        # the machine's physical range (tuning.plaus_frac); the speed also below the rotation
        # of a quarter turn per sample, where the discretised model starts to alias
        c[K.CF_W_LIM] = min(t.plaus_frac * w_m_n, 0.5 * math.pi / self.T_s)
        # the torque-balance check judges a model torque above conflict_frac x tau_n (as a speed
        # increment per sample at the nominal J); 5 states: the load is noise on the speed row
        r = self.params.nominal()
        c[K.CF_TQ_FLOOR] = t.conflict_frac * r.tau_n * self.T_s * self.params.n_p / self.params.J if t.nx == 6 else 0.0
        # standstill resistance (step 8): a DC run above 10 % of i_n, its current within 2 % plus
        # 3 sensor sigmas per axis of its mean, in blocks of dc_block T_r (the file's)
        if t.dc_block > 0.0:
            c[K.CF_DC_IMIN2] = (DC_I_MIN_FRAC * r.i_n) ** 2
            c[K.CF_DC_TOL2] = DC_TOL**2
            c[K.CF_DC_NOISE2] = 9.0 * (t.R[0] + t.R[1])
            c[K.CF_DC_BLOCK] = max(1, round(t.dc_block * self.params.T_r / self.T_s))
            c[K.CF_DC_RLO], c[K.CF_DC_RHI] = 0.5 * self.params.R_s, 2.0 * self.params.R_s
            c[K.CF_DC_VMAX] = t.pso.vdt_max  # the voltage error's range, as the PSO's fit has it
        return c

    # --- Estimator API ------------------------------------------------------------------
    def reset(self, x0: tuple[float, ...] | np.ndarray | None = None) -> None:
        """Back to the initial state (tuning.x0, or x0 given here) and P0. Without x0 a flying
        start is armed (tuning.fly_window: the steady state of the next consecutive samples)."""
        self._reset_state(x0)
        t = self.tuning
        m = max(8, int(round(t.fly_window / self.T_s))) if t.fly_window > 0.0 and x0 is None else 0
        self._fly_buf = np.zeros((m + 1, 4)) if m else None
        self._fly_n = 0
        self._fly_tries = 0
        self._fly_w_min = t.fly_w_frac * self.params.nominal().w_M_n * self.params.n_p
        self._psi_n = M.rated_flux(self.params)

    def _fly(self, i_a: float, i_b: float, u_a: float, u_b: float) -> None:
        """One consecutive sample towards the armed flying start (after it has been stepped)."""
        buf = self._fly_buf
        buf[self._fly_n] = (i_a, i_b, u_a, u_b)
        self._fly_n += 1
        if self._fly_n < buf.shape[0]:
            return
        x = M.steady_state(buf[:, 0:2], buf[:, 2:4], self.T_s, self.p, self._fly_w_min, self._psi_n)
        if x is not None and all(math.isfinite(v) for v in x):
            self._fly_buf = None  # once per reset
            t_seq = self._t_last, self._seq_last
            self._reset_state(x)
            self._t_last, self._seq_last = t_seq
            self.flying_starts += 1
            return
        # no steady state in this window (a step, a transient after a flood): the next one may
        # show it, while the filter is still in INIT (a start from standstill is past INIT before
        # it could look steady: magnetising, then accelerating) -- FLY_TRIES windows at most
        self._fly_tries += 1
        self._fly_n = 0
        if self._fly_tries >= FLY_TRIES or self.st[K.ST_HEALTH] != K.INIT:
            self._fly_buf = None

    def _reset_state(self, x0) -> None:
        self.st[:] = 0.0
        x = self.tuning.x0 if x0 is None else x0
        for i in range(self.nx):
            self.st[K.ST_X + i] = float(x[i])
        self.st[K.ST_LAM] = 1.0
        self.st[K.ST_SPEED_REF] = 0.0
        self.P[:] = 0.0
        for i, v in enumerate(self.tuning.P0):
            self.P[i, i] = v
        kf = self._flux_factor()  # the tuning's flux variances are in the file's referral
        self.P[2:4, 2:4] *= kf * kf
        self._rounds_at = 0
        self._t_last, self._seq_last = 0.0, -1

    def _flux_factor(self) -> float:
        """(L_m / L_r) of the file over that of the parameters in use: a file-referral rotor flux
        times this is in the referral in use (1 until a tracked L_s moves L_m / L_r)."""
        return float((self.params.L_m / self.params.L_r) / (self.p[P_LM] / self.p[P_LR]))

    def set_params(self, params: ImParams) -> None:
        if not isinstance(params, ImParams):
            raise ConfigError(f"{self.name}: expected induction-machine parameters")
        kf = self._flux_factor() if hasattr(self, "p") else 1.0
        self.params = params
        v_dt, i_band = self.p[P_VDT], self.p[P_IBAND]  # the inverter's, not the machine's: kept
        self.p[:] = pack_params(params, self.T_s)
        self.p[P_VDT], self.p[P_IBAND] = v_dt, i_band
        self.cfg[K.CF_Q + 2:K.CF_Q + 4] /= kf * kf  # back to the file's referral

    @property
    def torque_conflicts(self) -> int:
        """Samples published DEGRADED because the speed state contradicted the filter's own torque
        balance (``kernels`` step 6, ``tuning.conflict_frac``), since construction or reset."""
        return int(self.st[K.ST_CONFLICT])

    @property
    def dc_resistance(self) -> tuple[float, int]:
        """The last standstill resistance taken up (ohm; nan: none yet) and how many were, since
        construction or reset (``kernels`` step 8: a DC run of the current, ``tuning.dc_block``)."""
        n = int(self.st[K.ST_DC_IDS])
        return (float(self.st[K.ST_DC_RS]) if n else math.nan), n

    @property
    def v_dt(self) -> float:
        """The inverter voltage error the model subtracts along the current (V per phase; fitted
        by ``stf-pso``'s rounds, or from two standstill DC levels; else 0)."""
        return float(self.p[P_VDT])

    def set_tracked(self, R_s: float, L_s: float, J: float, R_R: float | None = None) -> float:
        """Take up tracked parameters (ohm, H, kg m^2; R_R = R_r (L_m / L_r)^2 ohm, the rotor
        resistance as the inverse-Gamma circuit has it, None: kept) for the next sample;
        L_m, L_r, R_r move with L_s as the tracker reads an L_s step (``pso.PsoTuning.l_s_moves``;
        no tracker: L_s alone). Where L_m / L_r moves, the rotor-flux state, its covariance and
        process noise go to the new referral, the flux behind the leakage (L_m / L_r) psi_r kept:
        the machine's state does not change with a parameter estimate. Returns that flux factor
        (1: none)."""
        tr = getattr(self, "tracker", None)
        if tr is not None and not tr.s.track_r_r:
            R_R = None  # not tracked: the filter's R_r as it is
        # the file's circuit's R_r at the current L_m, L_r (the L_s step below keeps R_R)
        R_r = (float(self.p[P_RR]) if R_R is None
               else float(M.rotor_resistance_of.py_func(R_R, self.p[P_LM], self.p[P_LR])))
        if not (R_s > 0 and L_s > 0 and J > 0 and R_r > 0 and math.isfinite(R_s + L_s + J + R_r)):
            return 1.0
        self.p[P_RS], self.p[P_J], self.p[P_RR] = R_s, J, R_r
        k_old = self.p[P_LM] / self.p[P_LR]
        M.take_up_inductance(self.p, L_s, tr is not None and tr.s.l_s_moves == "main")
        kr = float(k_old / (self.p[P_LM] / self.p[P_LR]))
        if kr != 1.0:
            self.st[K.ST_X + 2:K.ST_X + 4] *= kr
            self.P[2:4, :] *= kr
            self.P[:, 2:4] *= kr
            self.cfg[K.CF_Q + 2:K.CF_Q + 4] *= kr * kr
            self.hist[:, K.H_X + 2:K.H_X + 4] *= kr  # the tracker's window: one referral
        return kr

    @property
    def rejected(self) -> int:
        return int(self.st[K.ST_REJ] + self.st[K.ST_RESTORED])

    @property
    def state_vector(self) -> np.ndarray:
        """Current posterior state (copy), nx long."""
        return self.st[: self.nx].copy()

    @property
    def covariance(self) -> np.ndarray:
        return self.P[: self.nx, : self.nx].copy()

    def _w_enc(self, w_M_meas: float | None) -> float:
        if w_M_meas is None:
            return math.nan
        w = float(w_M_meas)
        return w * self.params.n_p if math.isfinite(w) else math.nan

    def step(self, sample: Sample) -> Estimate:
        i_a, i_b, u_a, u_b = self.step_args(sample)
        code = K.mem_step(self.mem, i_a, i_b, u_a, u_b, self._w_enc(sample.w_M_meas))
        if code == 0:
            self._after_accepted()
        self._t_last, self._seq_last = sample.t, sample.seq
        e = self._estimate(sample.t, sample.seq)
        if self._fly_buf is not None:  # the estimate of this sample is the filter's own (INIT)
            self._fly(i_a, i_b, u_a, u_b)
        return e

    def coast(self, n: int, u_s_ab: tuple[float, float]) -> Estimate:
        """Prediction only over n missing samples with u_s_ab held (see `Estimator.coast`).
        VALID bound: sigma(w_m) <= tuning.coast_w_frac * w_m_n, sigma(theta_e) <=
        tuning.coast_theta_sigma. The PSO window restarts after the gap (no round on a window
        that spans it)."""
        n, u_a, u_b = self.coast_args(n, u_s_ab)
        K.mem_coast(self.mem, n, u_a, u_b)
        self._fly_n = 0  # a flying start needs consecutive samples: collect afresh
        self._t_last += n * self.T_s
        self._seq_last += n
        return self._estimate(self._t_last, self._seq_last)

    @property
    def coasted(self) -> int:
        """Samples bridged by `coast` since the last reset."""
        return int(self.st[K.ST_COAST_N])

    def _after_accepted(self) -> None:
        """Hook for the tracker (between samples)."""

    def _estimate(self, t: float, seq: int) -> Estimate:
        st, n_p = self.st, self.params.n_p
        i_a, i_b, pa, pb, w_m = st[0], st[1], st[2], st[3], st[4]
        return Estimate(
            t=float(t), seq=int(seq), w_M=float(w_m / n_p), w_m=float(w_m),
            theta_e=math.atan2(pb, pa), psi_r_ab=(float(pa), float(pb)),
            tau_L=float(self._tau_L(i_a, i_b, pa, pb, w_m, st[5])),
            R_s=float(self.p[P_RS]), L_s=float(self.p[P_LS]), J=float(self.p[P_J]),
            lam=float(st[K.ST_LAM]), nis=float(st[K.ST_NIS]), state=_HEALTH[int(st[K.ST_OUT_STATE])],
            V_dt=float(self.p[P_VDT]), R_r=float(self.p[P_RR]),
            speed_ref=_SPEED_REF[int(st[K.ST_SPEED_REF])] if self._tracking_on else SpeedReference.NONE,
        )

    def _tau_L(self, i_a, i_b, pa, pb, w_m, x5):
        if self.nx == 6:
            return x5
        pr = self.params
        tau_M = _torque(i_a, i_b, pa, pb, pr.n_p, pr.L_m, pr.L_r)
        return tau_M - pr.B * w_m / pr.n_p

    def run_batch(self, batch: SampleBatch) -> EstimateBatch:
        n = len(batch)
        i_s = np.ascontiguousarray(batch.i_s_ab, dtype=np.float64).reshape(n, 2)
        u_s = np.ascontiguousarray(batch.u_s_ab, dtype=np.float64).reshape(n, 2)
        if batch.w_M_meas is None:
            w_enc = np.full(n, np.nan)
        else:
            w_enc = np.asarray(batch.w_M_meas, dtype=np.float64) * self.params.n_p
            w_enc = np.where(np.isfinite(w_enc), w_enc, np.nan)
        out = np.empty((n, K.N_O))
        R_s = np.empty(n)
        L_s = np.empty(n)
        J = np.empty(n)
        R_r = np.empty(n)
        k = 0
        while self._fly_buf is not None and k < n:  # as step(): the flying start after its samples
            j = min(n, k + self._fly_buf.shape[0] - self._fly_n)
            self._run_chunks(i_s[k:j], u_s[k:j], w_enc[k:j], out[k:j], R_s[k:j], L_s[k:j], J[k:j], R_r[k:j])
            for r in range(k, j):
                if self._fly_buf is not None:
                    self._fly(i_s[r, 0], i_s[r, 1], u_s[r, 0], u_s[r, 1])
            k = j
        if k < n:
            self._run_chunks(i_s[k:], u_s[k:], w_enc[k:], out[k:], R_s[k:], L_s[k:], J[k:], R_r[k:])
        if n:
            self._t_last, self._seq_last = float(batch.t[-1]), self._seq_last + n
        res = self._batch_result(np.asarray(batch.t, dtype=np.float64), out, R_s, L_s, J)
        res.extra["R_r"] = R_r  # ohm, the rotor resistance in use per sample
        return res

    def _run_chunks(self, i_s, u_s, w_enc, out, R_s, L_s, J, R_r) -> None:
        n = i_s.shape[0]
        K.filter_run(self.st, self.P, self.scr, self.cfg, self.p, self.hist, i_s, u_s, w_enc, 0, n, out)
        R_s[:] = out[:, K.O_RS]  # per sample: a DC run's identification moves it mid-batch
        L_s[:], J[:], R_r[:] = self.p[P_LS], self.p[P_J], self.p[P_RR]

    def _batch_result(self, t, out, R_s, L_s, J) -> EstimateBatch:
        pr = self.params
        x = out[:, :6]
        w_m = x[:, 4].copy()
        psi = x[:, 2:4].copy()
        if self.nx == 6:
            tau_L = x[:, 5].copy()
        else:
            tau_L = _torque(x[:, 0], x[:, 1], psi[:, 0], psi[:, 1], pr.n_p, pr.L_m, pr.L_r) - pr.B * w_m / pr.n_p
        ref = out[:, K.O_REF].astype(np.int8) if self._tracking_on else np.zeros(len(t), np.int8)
        return EstimateBatch(
            t=t, w_M=w_m / pr.n_p, w_m=w_m, theta_e=np.arctan2(psi[:, 1], psi[:, 0]), psi_r_ab=psi,
            tau_L=tau_L, R_s=R_s, L_s=L_s, J=J, lam=out[:, K.O_LAM].copy(), nis=out[:, K.O_NIS].copy(),
            state=out[:, K.O_STATE].astype(np.int8),
            extra={"i_s_ab_hat": x[:, 0:2].copy(), "code": out[:, K.O_CODE].astype(np.int8), "speed_ref": ref},
        )


@register
class ImEkf(ImFilter):
    """Extended Kalman filter (the baseline), Joseph-form update."""

    name = "ekf"


@register
class ImStf(ImFilter):
    """Strong tracking filter (EKF with suboptimal fading factors, Zhou/Xi/Zhang 1991)."""

    name = "stf"
    _stf = True


@register
class ImStfPso(ImStf):
    """STF whose R_s, L_s, J are tracked online by the dynamic PSO (``pso.ImParamTracker``).

    A round runs every ``tuning.pso.period`` accepted samples once ``window`` samples are
    recorded, on the last ``window`` samples (never on a window spanning a `coast` gap).
    ``mode="sync"``: inline, deterministic (step and run_batch give the same results);
    ``mode="process"``: a worker process (spawned once, the window handed over in shared memory,
    no GIL shared with the sample loop), the result applied at the first sample after it
    finishes; ``mode="thread"``: a worker thread (the numba round runs without the GIL), the result
    applied at the first sample after it finishes; a round due while the worker is still busy
    waits for it (``round_waiting``) and starts on the newest window at the first sample the
    worker is idle; a round still waiting when the next is due is dropped and counted
    (``dropped_rounds``): the rounds keep their schedule, so rounds done against rounds due says
    whether the worker keeps up. run_batch always runs rounds inline, like sync.
    ``tuning.pso.mode = "auto"`` (default): process when created for real time (``create``'s
    default), sync otherwise. ``set_tracking(False)`` stops the rounds (the parameters stay at
    their last tracked values); tracking is on after construction and kept over ``reset``.
    """

    name = "stf-pso"
    _tracking = True  # has a tracker (the service reads it); `tracking` says whether it is on

    def __init__(self, params: ImParams, T_s: float, tuning: ImTuning | None = None, *,
                 realtime: bool = False) -> None:
        super().__init__(params, T_s, tuning, realtime=realtime)
        self.tuning.pso.validate()
        m = self.tuning.pso.mode
        self._mode = ("process" if self.realtime else "sync") if m == "auto" else m
        self._tracking_on = True
        self.tracker = ImParamTracker(self.tuning.pso, self._mode)
        # process mode: the worker starts (and loads its kernels) with the estimator, not at a sample
        self.tracker.start(self.p, int(self.cfg[K.CF_DISC]), self.mem)
        self._win = np.zeros_like(self.hist)
        self.skipped_rounds = 0
        self.rounds_due = 0  # rounds started or dropped (not the skipped ones)
        # a due round that found the worker busy waits for it until the next round is due (then
        # it is dropped): a round overrunning its period by a little is late, not lost
        self._waiting = False
        self._due_at = 0  # a lower bound of the sample count of the next round (`_after_accepted`)

    def reset(self, x0=None) -> None:
        super().reset(x0)
        self._waiting = False
        self._due_at = 0
        if self.tracker is not None:
            self.tracker.reset()

    @property
    def tracking(self) -> bool:
        return self._tracking_on

    def set_tracking(self, on: bool) -> bool:
        self._tracking_on = bool(on)
        if not self._tracking_on and self.tracker is not None:
            self.tracker.poll()  # a round already in flight is not taken up
        return self._tracking_on

    @property
    def dropped_rounds(self) -> int:
        """Thread/process mode: due rounds the worker never started (still busy when the next was due)."""
        return self.tracker.dropped if self.tracker is not None else 0

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Process mode: until the worker has started and loaded its kernels (bounded)."""
        return self.tracker.wait_ready(timeout)

    @property
    def round_waiting(self) -> bool:
        """Thread/process mode: a due round is waiting for the worker to finish the last one."""
        return self._waiting

    @property
    def mode(self) -> str:
        return self.tracker.mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in ("sync", "thread", "process"):
            raise ConfigError(f"stf-pso mode must be 'sync', 'thread' or 'process', got {value!r}")
        if "process" in (value, self.tracker.mode) and value != self.tracker.mode:
            self.tracker.close()  # the rounds' state lives in the worker process: start afresh
            self.tracker = ImParamTracker(self.tuning.pso, value)
            self.tracker.start(self.p, int(self.cfg[K.CF_DISC]), self.mem)
        else:
            self.tracker.mode = value
        self._mode = value

    def _window(self) -> np.ndarray:
        r = int(self.st[K.ST_HIDX])
        n = self.hist.shape[0]
        self._win[: n - r] = self.hist[r:]
        self._win[n - r:] = self.hist[:r]
        return self._win

    def _next_round(self) -> int:
        s = self.tuning.pso
        # warm-up: the whole window after the flux has converged (5 T_r) and the filter is VALID
        warm = s.window + int(round(5.0 * self.params.T_r / self.T_s))
        return max(warm, self._rounds_at + s.period, self._contiguous_at())

    def _contiguous_at(self) -> int:
        """The sample count from which the ring holds one contiguous window again: after a coast
        gap its rows are not contiguous until a whole window has passed."""
        return int(self.st[K.ST_GAP_AT]) + self.tuning.pso.window

    def _round_due(self) -> bool:
        return self._tracking_on and int(self.st[K.ST_HCNT]) >= self._next_round()

    def _filter_ok(self) -> bool:
        # VALID or DEGRADED: a parameter change is what drives the NIS out of band, and
        # exactly then the tracker must keep running (gating on VALID would lock it out)
        return self.st[K.ST_HEALTH] in (K.VALID, K.DEGRADED)

    def _round_allowed(self) -> bool:
        return self._filter_ok() and not (self.st[K.ST_SPEED_REF] == 2.0 and self.tuning.pso.estimate_ref == "hold")

    def _start_round(self, sync: bool) -> None:
        self._rounds_at = int(self.st[K.ST_HCNT])
        if not self._round_allowed():
            self.skipped_rounds += 1
            return
        self.rounds_due += 1
        if sync:
            anchor, disc, hcnt = self._round_args()
            res = self.tracker.run_round(self._window(), self.p, anchor, disc, hcnt, self.mem)
            if res is not None:
                self.tracker.last_fitness = res.fitness
                self._adopt(res)
            return
        if self._waiting:
            self.tracker.dropped += 1  # the round still waiting for the worker: superseded by this one
        self._waiting = True
        self._submit_waiting()

    def _round_args(self) -> tuple[np.ndarray, int, int]:
        return (np.array([self.p[P_RS], self.p[P_LS], self.p[P_J],
                          M.inverse_gamma_R_R.py_func(self.p[P_RR], self.p[P_LM], self.p[P_LR])]), int(self.cfg[K.CF_DISC]),
                int(self.st[K.ST_HCNT]))

    def _submit_waiting(self) -> None:
        """Hand the waiting round to the worker once it is idle, on the newest window."""
        if self.tracker.busy:
            return
        self._waiting = False
        # the reason to skip it came up while it waited, or a coast gap: the ring no longer holds
        # one contiguous window
        if self._contiguous_at() > int(self.st[K.ST_HCNT]) or not self._round_allowed():
            self.tracker.dropped += 1
            return
        anchor, disc, hcnt = self._round_args()
        self.tracker.submit(self._window(), self.p, anchor, disc, hcnt, self.mem)

    def _adopt(self, res) -> None:
        """Take up a round's parameters, and with them the state the filter would have now had
        it run with them since the window start (`pso.RoundResult`): a parameter step leaves the
        state fitted to the old parameters, and its correction is a speed transient (measured:
        0.6 rad/s at 2 rad/s after an R_s step of 20 %) that a sensorless loop may not survive.
        Sync mode: the re-filtered state and covariance as they are. Thread mode (the filter has
        moved on since the snapshot): the correction carried over, the rotor flux by the complex
        ratio new/old (it turns with the field), the other states by their difference."""
        kr = self.set_tracked(*res.theta)
        if math.isfinite(res.v_dt):
            self.p[P_VDT] = res.v_dt
        if res.x_new is None or int(self.st[K.ST_GAP_AT]) > res.hcnt:
            return
        x = self.st[K.ST_X:K.ST_X + 6]
        if int(self.st[K.ST_HCNT]) == res.hcnt:
            x[:] = res.x_new
            self.P[:] = res.P_new
            return
        xo, xn = res.x_old, res.x_new
        zo = complex(xo[2], xo[3])
        if abs(zo) > 0.0:
            # x already in the new referral (set_tracked), xn / xo carries it too
            z = complex(xn[2], xn[3]) / (zo * kr) * complex(x[2], x[3])
            x[2], x[3] = z.real, z.imag
        for i in (0, 1, 4, 5):
            x[i] += xn[i] - xo[i]

    @property
    def tracker_status(self) -> dict[str, int | str]:
        """The tracker's counters: rounds due (started or dropped), done (finished in the worker:
        run or deferred), rounds run, rejected (R_s, L_s kept: no significant improvement
        on the newest samples), limited (trust region), deferred (too few samples since a change
        point), changes (parameter changes detected), dropped (the worker busy until the next round
        was due), skipped (filter not converged or no encoder reference), the speed reference in use, and the median
        CPU time of a round in the worker after the first (cold) one (ms; None in sync mode)."""
        st = self.tracker.status()
        st["rounds_skipped"] = self.skipped_rounds
        st["rounds_due"] = self.rounds_due
        # finished: swarm rounds run plus rounds that ended deferred (a change point too recent)
        st["rounds_done"] = st["rounds"] + st["rounds_deferred"]
        cpu = self.tracker.round_cpu_s
        st["round_cpu_ms_median"] = round(1e3 * float(np.median(cpu[1:] if len(cpu) > 1 else cpu)), 3) if cpu else None
        st["speed_ref"] = _SPEED_REF[int(self.st[K.ST_SPEED_REF])].value
        st["v_dt"] = round(self.v_dt, 4)
        return st

    def _after_accepted(self) -> None:
        tr = self.tracker
        if tr.mode != "sync":
            res = tr.poll()
            if res is not None and self._tracking_on:
                self._adopt(res)
            if self._waiting:
                self._submit_waiting()
        # per sample only a comparison with a lower bound of the next round's sample count (it
        # only moves on with rounds and coast gaps; a reset sets it back): the exact rule runs
        # when the bound is reached
        if self._tracking_on and self.st[K.ST_HCNT] >= self._due_at:
            self._due_at = self._next_round()
            if self.st[K.ST_HCNT] >= self._due_at:
                self._start_round(sync=tr.mode == "sync")
                self._due_at = self._next_round()

    def _run_chunks(self, i_s, u_s, w_enc, out, R_s, L_s, J, R_r) -> None:
        n = i_s.shape[0]
        k = 0
        while k < n:
            need = max(1, self._next_round() - int(self.st[K.ST_HCNT]))
            stop = min(n, k + need)
            K.filter_run(self.st, self.P, self.scr, self.cfg, self.p, self.hist, i_s, u_s, w_enc, k, stop, out)
            R_s[k:stop] = out[k:stop, K.O_RS]
            L_s[k:stop], J[k:stop], R_r[k:stop] = self.p[P_LS], self.p[P_J], self.p[P_RR]
            k = stop
            if self._round_due() and out[stop - 1, K.O_CODE] == 0:
                self._start_round(sync=True)
                # step() reports the parameters and the re-filtered state taken up after this
                # sample's round
                R_s[stop - 1], L_s[stop - 1], J[stop - 1] = self.p[P_RS], self.p[P_LS], self.p[P_J]
                R_r[stop - 1] = self.p[P_RR]
                out[stop - 1, K.O_X:K.O_X + 6] = self.st[K.ST_X:K.ST_X + 6]

    def close(self) -> None:
        if self.tracker is not None:
            self.tracker.close()


# Default rule: the algorithm best overall with no catastrophic segment (never more than ~2x the
# EKF's speed RMS in any segment) on im-stf-paper, im-load-step, im-low-speed-reversal, sensored
# and sensorless. With the guarded tracker (change-point window restart, trust region, candidates
# judged on unseen samples, re-filtered state) stf-pso is at most 1.04x the EKF in every segment
# (the +10 rad/s segment of the reversal, sensorless) and 0.04x..0.76x elsewhere; before the guard
# a round across the R_s/J jump diverged the sensorless loop (377 rad/s RMS at 2 rad/s). Without an
# encoder speed its rounds are held (estimate_ref "hold"): it is then the STF with nominal parameters.
set_default("induction", "stf-pso")
