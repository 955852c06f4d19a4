"""The simulated drive: plant + inverter + FOC, one sample at a time or as fast as possible.

Used by the offline scenario runner (estimator in the loop) and by the CAN ECU loop.

Timing convention (the project's): `measure()` for sample k gives the current at t_k and the
mean voltage reported for [t_k - T_s, t_k); `actuate(feedback)` then computes the voltage for
[t_k, t_k + T_s) from that measurement and the feedback (an estimate of sample k, or the true
plant when None), limits it, adds the dead-time error, integrates the plant and advances k.

    sim = DriveSimulation(load_scenario("pmsm-inertia-paper"))
    for _ in range(sim.n_samples):
        m = sim.measure()
        sim.actuate(None)            # or Feedback(w_M=..., theta_e=..., tau_L_ff=..., psi_r=...)

    traj = run("im-stf-paper")       # sensored, returns a Trajectory; traj.to_csv("im.csv")
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numba import njit

from fluxtrack.core.machines import ImParams, MachineParams
from fluxtrack.core.transforms import clarke, inverse_clarke, wrap_angle
from fluxtrack.sim_ecu import foc as _foc
from fluxtrack.sim_ecu.foc import Feedback, derive_gains, gain_vector
from fluxtrack.sim_ecu.inverter import Inverter, apply_into
from fluxtrack.sim_ecu.plants import im as _im
from fluxtrack.sim_ecu.plants import pmsm as _pm
from fluxtrack.sim_ecu.scenario import Scenario, load_scenario

# flat measurement layout (measure_into, Trajectory columns)
MEAS_FIELDS = (
    "t", "i_alpha", "i_beta", "u_alpha", "u_beta", "w_M_enc", "theta_M_enc",
    "i_alpha_true", "i_beta_true", "psi_r_alpha", "psi_r_beta", "w_M", "w_m", "theta_e",
    "theta_M", "tau_L", "tau_M", "w_M_ref",
)
N_MEAS = len(MEAS_FIELDS)
_NOISE_BLOCK = 8192


@dataclass(frozen=True, slots=True)
class Measurement:
    """Sample k. Measured: i_s_ab (A, noise + quantisation), u_s_ab (V, mean reported voltage over
    the previous period), w_M_enc (rad/s) and theta_M_enc (rad) from the encoder. Truth:
    i_s_ab_true, psi_r_ab (Wb; PMSM: psi_f on the rotor axis), w_M (mechanical rad/s), w_m
    (electrical rad/s), theta_e (PMSM rotor angle / IM rotor-flux angle), theta_M, tau_L (load,
    N m), tau_M (machine torque, N m), w_M_ref (speed reference, rad/s)."""

    t: float
    k: int
    i_s_ab: tuple[float, float]
    u_s_ab: tuple[float, float]
    w_M_enc: float
    theta_M_enc: float
    i_s_ab_true: tuple[float, float]
    psi_r_ab: tuple[float, float]
    w_M: float
    w_m: float
    theta_e: float
    theta_M: float
    tau_L: float
    tau_M: float
    w_M_ref: float


@njit(cache=True)
def _actuate_im(x, p, work, u_in, s, g, i_a, i_b, w_fb, th_fb, psi_fb, w_ref, tau_ff, u_max,
                torque_mode, tau_ref, u_dt, i_band, i_true_a, i_true_b, T_s, n_sub, imposed, out, u_comp):
    _foc.im_foc_step(s, g, i_a, i_b, w_fb, th_fb, psi_fb, w_ref, tau_ff, u_max, torque_mode, tau_ref, out)
    apply_into(out, u_in, u_max, i_true_a, i_true_b, u_dt, i_band, u_comp, i_a, i_b)
    _im.step(x, u_in, p, T_s, n_sub, imposed, work)


@njit(cache=True)
def _actuate_pmsm(x, p, work, u_in, s, g, i_a, i_b, w_fb, th_fb, w_ref, tau_ff, u_max,
                  torque_mode, tau_ref, u_dt, i_band, i_true_a, i_true_b, T_s, n_sub, imposed, out, u_comp):
    _foc.pmsm_foc_step(s, g, i_a, i_b, w_fb, th_fb, w_ref, tau_ff, u_max, torque_mode, tau_ref, out)
    apply_into(out, u_in, u_max, i_true_a, i_true_b, u_dt, i_band, u_comp, i_a, i_b)
    _pm.step(x, u_in, p, T_s, n_sub, imposed, work)


def phase_sensors(i_alpha: float, i_beta: float, sen, n_a: float, n_b: float) -> tuple[float, float]:
    """Measured (i_alpha, i_beta) (A) of the true current through the two phase sensors (a, b):
    gain error, offset, gaussian noise (standard normals n_a, n_b), quantisation; phase c is
    -a - b (amplitude-invariant Clarke)."""
    i_pa, i_pb = inverse_clarke(i_alpha, i_beta)
    m_a = (1.0 + sen.gain[0]) * i_pa + sen.offset[0] + sen.sigma * n_a
    m_b = (1.0 + sen.gain[1]) * i_pb + sen.offset[1] + sen.sigma * n_b
    if sen.lsb > 0.0:
        m_a = round(m_a / sen.lsb) * sen.lsb
        m_b = round(m_b / sen.lsb) * sen.lsb
    return clarke(m_a, m_b)


class DriveSimulation:
    """One simulated drive (see the module docstring for the call order)."""

    def __init__(self, scenario: Scenario, *, seed: int | None = None):
        self.scenario = scenario
        self.params: MachineParams = scenario.params
        self.T_s = scenario.T_s
        self.n_samples = scenario.n_samples
        self.machine_type = scenario.params.type
        self._is_im = isinstance(scenario.params, ImParams)
        self._mod = _im if self._is_im else _pm
        self._imposed = scenario.mechanics == "imposed"
        self.seed = scenario.seed if seed is None else int(seed)
        self._rng = np.random.default_rng(self.seed)

        if self._is_im:
            self._p_nom = _im.param_vector(self.params, scenario.saturation.a, scenario.saturation.b)
        else:
            self._p_nom = _pm.param_vector(self.params)
        self._p = self._p_nom.copy()

        # the controller has the drive's parameter file, not the plant (they differ by the
        # scenario's [parameter_file] factors)
        self.file_params: MachineParams = scenario.estimator_params
        self.gains = derive_gains(self.file_params, self.T_s, scenario.controller_overrides)
        self._g = gain_vector(self.file_params, self.T_s, self.gains)
        self._s = np.zeros(_foc.N_CTL_STATES)
        self.inverter = Inverter(scenario.U_DC, scenario.noise.dead_time_voltage, scenario.noise.dead_time_band,
                                 scenario.noise.dead_time_compensation)
        self._u_max = self.inverter.u_max

        init = scenario.initial
        if self._is_im:
            if init.premagnetise:
                psi = self.gains.psi_ref
                self._x = _im.state_from_currents(self.params, (psi / self.params.L_m, 0.0), (psi, 0.0),
                                                  init.w_M, init.theta_M)
                self._s[_foc.S_PSI_HAT] = psi
                self._s[_foc.S_ID_REF] = psi / self.file_params.L_m
            else:
                self._x = np.array([0.0, 0.0, 0.0, 0.0, init.w_M, init.theta_M])
        else:
            self._x = np.array([0.0, 0.0, init.w_M, init.theta_M])
        self._x[-1] = wrap_angle(self._x[-1])
        self._work = np.zeros((5, self._x.shape[0]))
        self._u_in = np.zeros(4)
        self._out = np.zeros(2)
        self._obs = np.zeros(8)

        # references (held after the end), computed per block of _NOISE_BLOCK samples so memory
        # stays bounded however long the run
        self._profiles = [(idx, scenario.parameter_profile(name)) for name, idx in self._mod.PARAM_INDEX.items()]
        self._profiles = [(idx, prof) for idx, prof in self._profiles if prof is not None]
        self._ref_k0 = -_NOISE_BLOCK
        self._w_ref: list = []
        self._tau_prof: list = []
        self._p_prof: list = []
        self._k_w = scenario.load_k_w
        self._u_dt = scenario.noise.dead_time_voltage
        self._i_band = scenario.noise.dead_time_band
        self._u_comp = scenario.noise.dead_time_compensation
        self._i_sigma = scenario.noise.i_sigma
        self._i_lsb = scenario.noise.i_lsb
        self._sensors = scenario.sensors
        self._tau_sigma = scenario.noise.tau_L_sigma
        self._noise: list = []
        self._noise_k0 = -_NOISE_BLOCK

        self.k = 0
        self._u_report = (0.0, 0.0)
        self._meas_k = -1
        self._meas_vals: tuple = ()
        self._tau_in = 0.0
        self._last_fb = (0.0, 0.0, 0.0, -1.0)
        self.rejected_feedback = 0
        """Count of actuate() calls whose feedback was non-finite (the last good one was used)."""
        # DC magnetisation (IM start sequence): the flux current on the alpha axis, no speed loop,
        # whatever the feedback says, for the first n_magnetise periods; the first half at
        # magnetise_boost times it (a flux boost)
        self.n_magnetise = int(round(init.magnetise / self.T_s)) if self._is_im else 0
        self._n_boost = self.n_magnetise // 2 if init.magnetise_boost != 1.0 else 0
        self._boost = init.magnetise_boost

    # ------------------------------------------------------------------ properties
    @property
    def t(self) -> float:
        return self.k * self.T_s

    @property
    def params_now(self) -> MachineParams:
        """The true plant parameters now (after the parameter steps so far)."""
        changes = {name: float(self._p[idx]) for name, idx in self._mod.PARAM_INDEX.items()
                   if self._p[idx] != self._p_nom[idx]}
        return replace(self.params, **changes) if changes else self.params

    @property
    def controller_state(self) -> np.ndarray:
        """Copy of the FOC state vector (layout: fluxtrack.sim_ecu.foc S_* indices)."""
        return self._s.copy()

    # ------------------------------------------------------------------ sampling
    def _noise_at(self, k: int) -> tuple[float, float, float]:
        if not self._noise_k0 <= k < self._noise_k0 + _NOISE_BLOCK:
            self._noise_k0 = (k // _NOISE_BLOCK) * _NOISE_BLOCK
            self._noise = self._rng.standard_normal((_NOISE_BLOCK, 3)).tolist()
        return self._noise[k - self._noise_k0]

    def _ref_index(self) -> int:
        """Index of sample k's references in the current block (computed when k leaves it)."""
        kr = self.k if self.k <= self.n_samples else self.n_samples
        if not self._ref_k0 <= kr < self._ref_k0 + _NOISE_BLOCK:
            k0 = (kr // _NOISE_BLOCK) * _NOISE_BLOCK
            t = np.arange(k0, min(k0 + _NOISE_BLOCK, self.n_samples + 1)) * self.T_s
            # true-parameter factors (steps at or before t_k act from this period on)
            self._p_prof = [(idx, (self._p_nom[idx] * prof.sample(t + 1e-12)).tolist()) for idx, prof in self._profiles]
            self._w_ref = self.scenario.speed.sample(t).tolist()
            self._tau_prof = self.scenario.load.sample(t).tolist()
            self._ref_k0 = k0
        return kr - self._ref_k0

    def _measure_values(self) -> tuple:
        if self._meas_k == self.k:
            return self._meas_vals
        k = self.k
        self._mod.observe(self._x, self._p, self._obs)
        i_a, i_b, psi_a, psi_b, w_M, th_M, th_e, tau_M = self._obs.tolist()
        n_a, n_b, n_tau = self._noise_at(k)
        if self._sensors is not None:
            im_a, im_b = phase_sensors(i_a, i_b, self._sensors, n_a, n_b)
        else:
            sig, lsb = self._i_sigma, self._i_lsb
            im_a, im_b = i_a + sig * n_a, i_b + sig * n_b
            if lsb > 0.0:
                im_a, im_b = round(im_a / lsb) * lsb, round(im_b / lsb) * lsb
        kr = self._ref_index()
        w_ref = self._w_ref[kr]
        tau_in = self._tau_prof[kr] + self._tau_sigma * n_tau
        self._tau_in = tau_in
        tau_L = tau_M if self._imposed else tau_in + self._k_w * w_M
        n_p = self.params.n_p
        vals = (k * self.T_s, im_a, im_b, self._u_report[0], self._u_report[1], w_M, th_M,
                i_a, i_b, psi_a, psi_b, w_M, n_p * w_M, th_e, th_M, tau_L, tau_M, w_ref)
        self._meas_k = k
        self._meas_vals = vals
        return vals

    def measure(self) -> Measurement:
        """The measurement (and truth) of sample k; calling it twice for one k gives the same."""
        v = self._measure_values()
        return Measurement(v[0], self.k, (v[1], v[2]), (v[3], v[4]), v[5], v[6], (v[7], v[8]),
                           (v[9], v[10]), v[11], v[12], v[13], v[14], v[15], v[16], v[17])

    def measure_into(self, out: np.ndarray) -> None:
        """Array variant of measure(): writes the MEAS_FIELDS values into out[:N_MEAS]."""
        out[:N_MEAS] = self._measure_values()

    def actuate(self, feedback: Feedback | None = None) -> tuple[float, float]:
        """Control, inverter and plant over [t_k, t_k + T_s); advances k. Returns the reported
        (limited reference) voltage u_s_ab (V) of this period, i.e. sample k+1's u_s_ab."""
        v = self._measure_values()
        kr = self._ref_index()
        # parameter steps and ramps: the value at t_k holds over this period
        for idx, vals in self._p_prof:
            self._p[idx] = vals[kr]
        w_ref = self._w_ref[kr]
        if self._imposed:
            self._x[-2] = w_ref
        if feedback is None:
            w_fb, th_fb, tau_ff = v[11], v[13], 0.0
            psi_fb = math.hypot(v[9], v[10])
        else:
            w_fb, th_fb, tau_ff = feedback.w_M, feedback.theta_e, feedback.tau_L_ff
            psi_fb = -1.0 if feedback.psi_r is None else feedback.psi_r
            if not (math.isfinite(w_fb) and math.isfinite(th_fb) and math.isfinite(tau_ff)
                    and math.isfinite(psi_fb)):
                # a diverged estimate must not poison the plant: hold the last good feedback
                self.rejected_feedback += 1
                w_fb, th_fb, tau_ff, psi_fb = self._last_fb
            self._last_fb = (w_fb, th_fb, tau_ff, psi_fb)
        self._u_in[2] = self._tau_in
        self._u_in[3] = self._k_w
        tau_ref = self._tau_prof[kr]
        torque_mode = self._imposed
        if self.k < self.n_magnetise:
            # the FOC in torque mode at zero torque, its frame held at angle 0 and speed 0: the
            # current loops put i_d = psi_ref / L_m on the alpha axis (its own current-model flux)
            w_fb, th_fb, tau_ff, psi_fb = 0.0, 0.0, 0.0, -1.0
            torque_mode, tau_ref = True, 0.0
            # flux boost: the controller's flux reference (so its i_d = psi_ref / L_m) scaled
            self._g[_foc.G_PSI_REF] = self.gains.psi_ref * (self._boost if self.k < self._n_boost else 1.0)
        if self._is_im:
            _actuate_im(self._x, self._p, self._work, self._u_in, self._s, self._g, v[1], v[2], w_fb,
                        th_fb, psi_fb, w_ref, tau_ff, self._u_max, torque_mode, tau_ref, self._u_dt,
                        self._i_band, v[7], v[8], self.T_s, self.scenario.n_sub, self._imposed, self._out,
                        self._u_comp)
        else:
            _actuate_pmsm(self._x, self._p, self._work, self._u_in, self._s, self._g, v[1], v[2], w_fb,
                          th_fb, w_ref, tau_ff, self._u_max, self._imposed, tau_ref, self._u_dt,
                          self._i_band, v[7], v[8], self.T_s, self.scenario.n_sub, self._imposed, self._out,
                        self._u_comp)
        self._u_report = (float(self._out[0]), float(self._out[1]))
        self.k += 1
        return self._u_report


@dataclass
class Trajectory:
    """Every Measurement field over a run, as arrays (N samples; 2-vectors as (N, 2))."""

    scenario: Scenario
    T_s: float
    t: np.ndarray
    i_s_ab: np.ndarray
    u_s_ab: np.ndarray
    w_M_enc: np.ndarray
    theta_M_enc: np.ndarray
    i_s_ab_true: np.ndarray
    psi_r_ab: np.ndarray
    w_M: np.ndarray
    w_m: np.ndarray
    theta_e: np.ndarray
    theta_M: np.ndarray
    tau_L: np.ndarray
    tau_M: np.ndarray
    w_M_ref: np.ndarray
    R_s: np.ndarray | None = None
    """True plant R_s (ohm), L_s (H), J (kg m^2) in effect from t_k (after parameter steps)."""
    L_s: np.ndarray | None = None
    J: np.ndarray | None = None

    @classmethod
    def from_rows(cls, scenario: Scenario, rows: np.ndarray, params: np.ndarray | None = None) -> "Trajectory":
        c = {name: rows[:, i].copy() for i, name in enumerate(MEAS_FIELDS)}
        pair = lambda a, b: np.column_stack([c[a], c[b]])  # noqa: E731
        return cls(
            scenario=scenario, T_s=scenario.T_s, t=c["t"],
            i_s_ab=pair("i_alpha", "i_beta"), u_s_ab=pair("u_alpha", "u_beta"),
            w_M_enc=c["w_M_enc"], theta_M_enc=c["theta_M_enc"],
            i_s_ab_true=pair("i_alpha_true", "i_beta_true"), psi_r_ab=pair("psi_r_alpha", "psi_r_beta"),
            w_M=c["w_M"], w_m=c["w_m"], theta_e=c["theta_e"], theta_M=c["theta_M"],
            tau_L=c["tau_L"], tau_M=c["tau_M"], w_M_ref=c["w_M_ref"],
            R_s=None if params is None else params[:, 0].copy(),
            L_s=None if params is None else params[:, 1].copy(),
            J=None if params is None else params[:, 2].copy(),
        )

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def segment_mask(self, name: str) -> np.ndarray:
        """Boolean mask of the samples in the scenario's named segment [t0, t1)."""
        seg = self.scenario.segment(name)
        return (self.t >= seg.t0 - 1e-12) & (self.t < seg.t1 - 1e-12)

    def phase_currents(self) -> tuple[np.ndarray, np.ndarray]:
        """(i_a, i_b) of the measured current, by inverse amplitude-invariant Clarke."""
        i_al, i_be = self.i_s_ab[:, 0], self.i_s_ab[:, 1]
        return inverse_clarke(i_al, i_be)

    def to_csv(self, path: str | Path) -> None:
        """The replay CSV: t, i_a, i_b, u_alpha, u_beta, then w_M_enc, w_M_ref and truth w_m, w_M,
        theta_e, psi_r_alpha, psi_r_beta, tau_L (and R_s, L_s, J when recorded); SI units,
        one header line."""
        i_a, i_b = self.phase_currents()
        cols = [self.t, i_a, i_b, self.u_s_ab[:, 0], self.u_s_ab[:, 1], self.w_M_enc, self.w_M_ref,
                self.w_m, self.w_M, self.theta_e, self.psi_r_ab[:, 0], self.psi_r_ab[:, 1], self.tau_L]
        header = "t,i_a,i_b,u_alpha,u_beta,w_M_enc,w_M_ref,w_m,w_M,theta_e,psi_r_alpha,psi_r_beta,tau_L"
        if self.R_s is not None and self.L_s is not None and self.J is not None:
            cols += [self.R_s, self.L_s, self.J]
            header += ",R_s,L_s,J"
        np.savetxt(path, np.column_stack(cols), delimiter=",", header=header, comments="", fmt="%.17g")

    def to_sample_batch(self):
        """The measured part as a service SampleBatch (encoder speed as w_M_meas)."""
        from fluxtrack.core.signals import SampleBatch

        return SampleBatch(t=self.t.copy(), i_s_ab=self.i_s_ab.copy(), u_s_ab=self.u_s_ab.copy(),
                           w_M_meas=self.w_M_enc.copy())


def measurement_blocks(scenario: Scenario | str, block: int = _NOISE_BLOCK, seed: int | None = None):
    """The sensored run of a scenario as a generator of (rows, MEAS_FIELDS) blocks of up to
    `block` samples: one continuous trajectory of any length in bounded memory (the same
    samples as run(), block by block; a yielded array is reused for the next block)."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    sim = DriveSimulation(scenario, seed=seed)
    buf = np.empty((block, N_MEAS))
    n = sim.n_samples
    for k0 in range(0, n, block):
        m = min(block, n - k0)
        for j in range(m):
            buf[j] = sim._measure_values()
            sim.actuate(None)
        yield buf[:m]


def run(scenario: Scenario | str, seed: int | None = None, progress: bool = False) -> Trajectory:
    """The sensored, as-fast-as-possible run of a scenario (name, path or Scenario)."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    sim = DriveSimulation(scenario, seed=seed)
    n = sim.n_samples
    rows = np.empty((n, N_MEAS))
    prm = np.empty((n, 3))
    idx = [sim._mod.PARAM_INDEX[k] for k in ("R_s", "L_s", "J")]
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=scenario.name, unit="sample", miniters=1000, mininterval=0.2)
    for k in it:
        rows[k] = sim._measure_values()
        sim.actuate(None)
        prm[k] = sim._p[idx]
    return Trajectory.from_rows(scenario, rows, prm)
