"""Sensorless surface-PMSM estimators: EKF (currents, speed, angle) + load observer.

- ``pmsm-ekf`` (default): the seed paper's scheme, EKF + disturbance observer
  Delta_hat = tau_M - J dw/dt (see `disturbance.py`); TAU_L = Delta_hat.
- ``pmsm-ekf-mech``: the same EKF + a mechanical (Luenberger) observer of [w_M, tau_L].

Model, discretisation and Jacobians: `pmsm_model.py`; the compiled step: `pmsm_kernels.py`;
the tuning and how it is derived from the machine: `pmsm_tuning.py`.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Sequence

import numpy as np

from fluxtrack.estimators.pmsm import kernels as kn
from fluxtrack.core.signals import Estimate, EstimateBatch, EstimatorState, Sample, SampleBatch
from fluxtrack.estimators.base import Estimator, register, set_default
from fluxtrack.estimators.pmsm.disturbance import mech_observer_gains
from fluxtrack.estimators.pmsm.model import METHODS
from fluxtrack.estimators.pmsm.tuning import PmsmTuning, resolve_tuning
from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import MachineType, PmsmParams


def _fill_config(mem: np.ndarray, params: PmsmParams, T_s: float, tuning: PmsmTuning) -> None:
    mem[kn.C_R_S] = params.R_s
    mem[kn.C_L_S] = params.L_s
    mem[kn.C_PSI_F] = params.psi_f
    mem[kn.C_N_P] = params.n_p
    mem[kn.C_J] = params.J
    mem[kn.C_B] = params.B
    mem[kn.C_T_S] = T_s
    mem[kn.C_METHOD] = METHODS[tuning.method]
    mem[kn.C_R_I] = tuning.r_i
    mem[kn.C_NIS_ALPHA] = min(1.0, T_s / tuning.nis_window)
    mem[kn.C_NIS_HI] = tuning.nis_hi
    mem[kn.C_CONV_N] = max(1.0, round(tuning.conv_time / T_s))
    mem[kn.C_TH_VAR_MAX] = tuning.theta_sigma_max**2
    mem[kn.C_T_I] = tuning.T_i
    l_1, l_2 = mech_observer_gains(params.J, params.B, T_s, tuning.w_o_mech)
    mem[kn.C_MECH_L1] = l_1
    mem[kn.C_MECH_L2] = l_2
    mem[kn.C_P_FLOOR] = tuning.p_floor
    mem[kn.C_DOB_FILTER_TAU] = 1.0 if tuning.dob_filter_tau else 0.0
    mem[kn.C_R_MIN] = tuning.R_min
    mem[kn.C_R_MAX] = tuning.R_max
    mem[kn.C_PSI_MIN] = tuning.psi_min
    mem[kn.C_PSI_MAX] = tuning.psi_max if math.isfinite(tuning.psi_max) else 1e300
    mem[kn.C_W_PSI] = tuning.w_psi
    mem[kn.C_COAST_W2] = (tuning.coast_w_frac * params.n_p * params.nominal().w_M_n) ** 2
    # Q: currents diagonal; [w_e, theta_e] as integrated white acceleration (per-step q_w)
    Q = np.zeros((kn.NX, kn.NX))
    Q[0, 0] = Q[1, 1] = tuning.q_i
    Q[2, 2] = tuning.q_w
    Q[2, 3] = Q[3, 2] = tuning.q_w * T_s / 2.0
    Q[3, 3] = tuning.q_w * T_s**2 / 3.0 + tuning.q_th
    Q[4, 4] = tuning.q_R
    Q[5, 5] = tuning.q_psi
    mem[kn.Q0:kn.Q0 + kn.NXX] = Q.ravel()
    mem[kn.P00:kn.P00 + kn.NXX] = np.diag([*tuning.P0, tuning.P0_R, tuning.P0_psi]).ravel()
    mem[kn.X00:kn.X00 + 4] = tuning.x0
    mem[kn.X00 + 4] = 0.0
    mem[kn.X00 + 5] = 0.0


class _PmsmEkfBase(Estimator):
    machine_type: ClassVar[MachineType] = "pmsm"
    _tau_column: ClassVar[int]
    _tau_index: ClassVar[int]

    def __init__(self, params: PmsmParams, T_s: float, tuning: Any | None = None, *,
                 realtime: bool = False) -> None:
        super().__init__(params, T_s, tuning, realtime=realtime)
        if not (math.isfinite(self.T_s) and 0.0 < self.T_s < 1.0):
            raise ConfigError(f"T_s must be a period in seconds (0 < T_s < 1), got {T_s!r}")
        self.tuning: PmsmTuning = resolve_tuning(params, self.T_s, tuning)
        self.mem = np.zeros(kn.MEM_SIZE)
        _fill_config(self.mem, params, self.T_s, self.tuning)
        kn.pmsm_reset(self.mem)
        self._t_last, self._seq_last = 0.0, -1

    # --- Estimator API ---------------------------------------------------------------------
    def reset(self, x0: Sequence[float] | None = None) -> None:
        """Back to x(0), P(0); x0 = [i_alpha, i_beta, w_e, theta_e] overrides the tuning's x0."""
        if x0 is not None:
            x = np.asarray(x0, dtype=np.float64)
            if x.shape != (4,) or not np.all(np.isfinite(x)):
                raise ConfigError("x0 must be 4 finite numbers [i_alpha, i_beta, w_e, theta_e]")
            self.mem[kn.X00:kn.X00 + 4] = x
            self.mem[kn.X00 + 4] = 0.0
            self.mem[kn.X00 + 5] = 0.0
        else:
            self.mem[kn.X00:kn.X00 + 4] = self.tuning.x0
        kn.pmsm_reset(self.mem)
        self._t_last, self._seq_last = 0.0, -1

    def set_params(self, params: PmsmParams) -> None:
        if not isinstance(params, PmsmParams):
            raise ConfigError(f"algorithm {self.name!r} needs PMSM parameters, not {getattr(params, 'type', params)!r}")
        self.params = params
        state = self.mem[kn.X0:kn.C_COAST_W2].copy()
        tail = self.mem[kn.S_COAST_N:].copy()
        _fill_config(self.mem, params, self.T_s, self.tuning)
        self.mem[kn.X0:kn.C_COAST_W2] = state
        self.mem[kn.S_COAST_N:] = tail

    @property
    def rejected(self) -> int:
        return int(self.mem[kn.S_REJ])

    def step(self, sample: Sample) -> Estimate:
        i_a, i_b, u_a, u_b = self.step_args(sample)
        rc = kn.pmsm_step(self.mem, i_a, i_b, u_a, u_b)
        health = int(self.mem[kn.S_HEALTH])
        if rc != 0:
            state = EstimatorState.INIT if health == kn.ST_INIT else EstimatorState.DEGRADED
        else:
            state = EstimatorState(health)
        self._t_last, self._seq_last = sample.t, sample.seq
        return self._estimate(sample.t, sample.seq, state)

    def coast(self, n: int, u_s_ab: tuple[float, float]) -> Estimate:
        """Prediction only over n missing samples with u_s_ab held (see `Estimator.coast`).
        VALID bound: sigma(theta_e) <= tuning.theta_sigma_max and sigma(w_e) <=
        tuning.coast_w_frac * w_e_n."""
        n, u_a, u_b = self.coast_args(n, u_s_ab)
        rc = kn.pmsm_coast(self.mem, n, u_a, u_b)
        if rc < 0:
            health = int(self.mem[kn.S_HEALTH])
            rc = kn.ST_DEGRADED if health >= kn.ST_VALID else health
        self._t_last += n * self.T_s
        self._seq_last += n
        return self._estimate(self._t_last, self._seq_last, EstimatorState(rc))

    @property
    def coasted(self) -> int:
        """Samples bridged by `coast` since construction."""
        return int(self.mem[kn.S_COAST_N])

    def _estimate(self, t: float, seq: int, state: EstimatorState) -> Estimate:
        m = self.mem
        w_e = float(m[kn.X0 + 2])
        th = float(m[kn.X0 + 3])
        psi_f = self.params.psi_f + float(m[kn.X0 + 5])
        return Estimate(
            t=float(t),
            seq=int(seq),
            w_M=w_e / self.params.n_p,
            w_m=w_e,
            theta_e=th,
            psi_r_ab=(psi_f * math.cos(th), psi_f * math.sin(th)),
            tau_L=float(m[self._tau_index]),
            R_s=self.params.R_s + float(m[kn.X0 + 4]),
            L_s=self.params.L_s,
            J=self.params.J,
            lam=1.0,
            nis=float(m[kn.S_NIS]),
            state=state,
        )

    def run_batch(self, batch: SampleBatch) -> EstimateBatch:
        n = len(batch)
        i_ab = np.ascontiguousarray(batch.i_s_ab, dtype=np.float64).reshape(n, 2)
        u_ab = np.ascontiguousarray(batch.u_s_ab, dtype=np.float64).reshape(n, 2)
        out = np.empty((n, kn.N_OUT))
        health_before = int(self.mem[kn.S_HEALTH])
        kn.pmsm_run(self.mem, i_ab, u_ab, out)
        if n:
            self._t_last, self._seq_last = float(batch.t[-1]), self._seq_last + n
        state = out[:, kn.O_STATE].astype(np.int8)
        # rejected samples before the first good one are INIT, as in `step`
        if health_before == kn.ST_INIT:
            good = np.flatnonzero(np.isfinite(i_ab).all(axis=1) & np.isfinite(u_ab).all(axis=1))
            first = int(good[0]) if good.size else n
            state[:first] = kn.ST_INIT
        w_e = out[:, kn.O_W_E]
        th = out[:, kn.O_TH]
        p = self.params
        return EstimateBatch(
            t=np.asarray(batch.t, dtype=np.float64).copy(),
            w_M=w_e / p.n_p,
            w_m=w_e.copy(),
            theta_e=th.copy(),
            psi_r_ab=(p.psi_f + out[:, kn.O_DPSI])[:, None] * np.column_stack((np.cos(th), np.sin(th))),
            tau_L=out[:, self._tau_column].copy(),
            R_s=p.R_s + out[:, kn.O_DR],
            L_s=np.full(n, p.L_s),
            J=np.full(n, p.J),
            lam=np.ones(n),
            nis=out[:, kn.O_NIS].copy(),
            state=state,
            extra={
                "tau_M": out[:, kn.O_TAU_M].copy(),
                "tau_L_dob": out[:, kn.O_TAU_DOB].copy(),
                "tau_L_mech": out[:, kn.O_TAU_MECH].copy(),
                "w_M_mech": out[:, kn.O_W_MECH].copy(),
                "i_s_ab_hat": out[:, kn.O_I_A:kn.O_I_B + 1].copy(),
            },
        )

    # --- extras ---------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """Current state [i_alpha, i_beta, w_e, theta_e, dR_s, dpsi_f] (copy)."""
        return self.mem[kn.X0:kn.X0 + kn.NX].copy()

    @property
    def P(self) -> np.ndarray:
        """Current covariance (6x6 copy)."""
        return self.mem[kn.P0:kn.P0 + kn.NXX].reshape(kn.NX, kn.NX).copy()


@register
class PmsmEkf(_PmsmEkfBase):
    """EKF + disturbance observer Delta_hat = tau_M - J dw/dt (the paper's scheme)."""

    name: ClassVar[str] = "pmsm-ekf"
    _tau_column: ClassVar[int] = kn.O_TAU_DOB
    _tau_index: ClassVar[int] = kn.D_DELTA


@register
class PmsmEkfMech(_PmsmEkfBase):
    """EKF + mechanical Luenberger observer of [w_M, tau_L]."""

    name: ClassVar[str] = "pmsm-ekf-mech"
    _tau_column: ClassVar[int] = kn.O_TAU_MECH
    _tau_index: ClassVar[int] = kn.M_TAU


set_default("pmsm", "pmsm-ekf")
