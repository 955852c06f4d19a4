"""FOC behaviour: each scenario's speed profile is followed (sensored), current-loop bandwidth,
anti-windup, torque feed-forward, flux regulation."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fluxtrack.sim_ecu.drive import DriveSimulation, run
from fluxtrack.sim_ecu.foc import FocController, Feedback, derive_gains
from fluxtrack.sim_ecu.plants import pmsm as pm
from fluxtrack.sim_ecu.scenario import NoiseParams, Profile, load_scenario, scenario_names

TRANSIENT_WORDS = ("transition", "load on", "load off", "load step", "start")


@pytest.fixture(scope="module")
def trajectories():
    return {name: run(name) for name in scenario_names()}


def _load_steps(scenario, seg) -> list[float]:
    """|delta tau_L| (N m) of each load step inside the segment, from the scenario's profile."""
    return [abs(v - scenario.load(t - 1e-9)) for t, v in scenario.load.steps if seg.t0 <= t < seg.t1]


def _is_transient(scenario, seg) -> bool:
    """A speed or load step inside the segment, read from the scenario (a segment's name need not
    say it: pmsm-real-thermal's "half load" starts with its load step)."""
    in_seg = [t for t, _ in scenario.speed.steps if seg.t0 <= t < seg.t1]
    return bool(in_seg or _load_steps(scenario, seg)) or any(w in seg.name for w in TRANSIENT_WORDS)


def _design_dip(scenario, tau_step: float) -> float:
    """Peak speed dip (rad/s) of the designed speed loop after a load step tau_step: the PI gains
    K_p_w = w_w J / K_t, K_i_w = K_p_w w_w / 4 put a double pole at -w_w / 2, so
    dw(t) = (tau_step / J) t exp(-w_w t / 2), peaking at 2 tau_step / (e J w_w) at t = 2 / w_w.
    w_w is the controller's design (from the drive's parameter file), J the plant's."""
    g = derive_gains(scenario.estimator_params, scenario.T_s, scenario.controller_overrides)
    return 2.0 * tau_step / (math.e * scenario.params.J * g.w_w)


def test_steady_segments_track_the_reference(trajectories):
    """Max speed error < 1 % of the reference, or < 0.5 rad/s at low speed, in every steady
    (or slowly ramping) segment."""
    checked = 0
    for name, tr in trajectories.items():
        for seg in tr.scenario.segments:
            if _is_transient(tr.scenario, seg):
                continue
            m = tr.segment_mask(seg.name)
            err = np.abs(tr.w_M[m] - tr.w_M_ref[m])
            bound = max(0.01 * np.abs(tr.w_M_ref[m]).max(), 0.5)
            assert err.max() < bound, f"{name} / {seg.name}: max error {err.max():.3f} rad/s >= {bound:.3f}"
            checked += 1
    assert checked >= 12


def test_transients_settle_within_their_segment(trajectories):
    """Speed steps and load steps: bounded overshoot / dip, back within bounds by the segment's
    last 20 %.

    A load step's dip is set by the step, the inertia and the speed loop's bandwidth, not by the
    reference speed (rated load at 4 % rated speed dips by more than 10 % of the reference with a
    correct loop), so it is checked against the loop's design dip: within 0.8..1.2 of it. The
    margin covers the current loop's lag (w_c = 30 w_w: a few %) and a parameter file's K_t error
    (the loop gain scales by K_t / K_t_file: psi_f -8 % in pmsm-real-*; measured 0.94..1.02)."""
    load_checked = 0
    for name, tr in trajectories.items():
        for seg in tr.scenario.segments:
            if not _is_transient(tr.scenario, seg):
                continue
            m = tr.segment_mask(seg.name)
            ref = tr.w_M_ref[m]
            err = tr.w_M[m] - ref
            tail = tr.t[m] >= seg.t0 + 0.8 * (seg.t1 - seg.t0)
            bound = max(0.01 * np.abs(ref).max(), 0.5)
            assert np.abs(err[tail]).max() < bound, f"{name} / {seg.name} not settled"
            steps = _load_steps(tr.scenario, seg)
            if steps:
                dip, design = np.abs(err).max(), _design_dip(tr.scenario, max(steps))
                assert 0.8 * design < dip < 1.2 * design, (
                    f"{name} / {seg.name}: dip {dip:.3f} rad/s, design {design:.3f}")
                load_checked += 1
            else:
                direction = np.sign(ref[-1] - tr.w_M[m][0])  # up- or down-step
                overshoot = np.max(direction * err)
                assert overshoot < 0.10 * np.abs(ref).max(), f"{name} / {seg.name}: overshoot {overshoot:.2f}"
    assert load_checked >= 15


def test_im_flux_is_held_at_its_reference(trajectories):
    tr = trajectories["im-stf-paper"]
    psi_ref = derive_gains(tr.scenario.params, tr.scenario.T_s).psi_ref
    for seg in ("2 rad/s", "80 rad/s", "50 rad/s"):
        psi = np.hypot(*tr.psi_r_ab[tr.segment_mask(seg)].T)
        assert np.abs(psi / psi_ref - 1).max() < 0.01


def test_pmsm_paper_reaches_300_rpm(trajectories):
    tr = trajectories["pmsm-inertia-paper"]
    rpm = tr.w_M * 60 / (2 * math.pi)
    before = tr.t < 0.4
    assert rpm[before].max() > 300.0
    assert rpm[before].max() < 300.0 * 1.15  # the paper's EKF alone: 14 %
    settled = before & (tr.t > 0.2)
    assert np.abs(rpm[settled] - 300).max() < 3.0
    after = tr.t >= 0.4
    assert rpm[after].min() < 297.0  # the 1.2 N m step is felt ...
    assert np.abs(rpm[tr.t > 0.55] - 300).max() < 3.0  # ... and recovered from


def _overshoot(anti_windup: bool) -> tuple[float, float]:
    base = load_scenario("pmsm-inertia-paper")
    s = replace(base, speed=Profile(initial=150.0), load=Profile(), noise=NoiseParams(),
                controller=(("anti_windup", anti_windup), ("i_max", 4.0)), segments=()).shortened(0.4)
    sim = DriveSimulation(s)
    w, integ = [], []
    for _ in range(s.n_samples):
        w.append(sim.measure().w_M)
        sim.actuate()
        integ.append(abs(sim.controller_state[0]))
    return (max(w) - 150.0) / 150.0, max(integ)


def test_anti_windup_prevents_overshoot_after_current_saturation():
    ov_aw, integ_aw = _overshoot(True)
    ov_no, integ_no = _overshoot(False)
    assert ov_aw < 0.05
    assert integ_aw <= 4.0 + 1e-9  # the speed integrator stays inside the current limit
    assert ov_no > 3 * max(ov_aw, 0.01) and integ_no > 4.0  # without it: wind-up and overshoot


def test_current_loop_is_first_order_at_the_design_bandwidth():
    """IMC current loop: i_q follows a torque step like 1 - exp(-w_c t), no overshoot."""
    T_s = 1e-4
    params = load_scenario("pmsm-inertia-paper").params
    ctl = FocController(params, T_s)
    w_c = ctl.gains.w_c
    plant = pm.PmsmPlant(params, T_s, imposed=True)
    plant.x[pm.X_W_M] = 50.0
    i_q_ref = 3.0
    iq = []
    for _ in range(60):
        th = params.n_p * plant.x[pm.X_THETA_M]
        fb = Feedback(w_M=50.0, theta_e=th)
        u = ctl.step((plant.x[0], plant.x[1]), fb, w_ref=0.0, u_max=310 / math.sqrt(3), tau_ref=i_q_ref * params.K_t)
        plant.step(u)
        th = params.n_p * plant.x[pm.X_THETA_M]
        iq.append(-plant.x[0] * math.sin(th) + plant.x[1] * math.cos(th))
    iq = np.array(iq)
    k63 = int(np.argmax(iq >= 0.632 * i_q_ref)) + 1  # samples to 63 %
    assert abs(k63 * T_s - 1 / w_c) <= 1.5 * T_s
    assert iq.max() < 1.05 * i_q_ref
    assert abs(iq[-1] - i_q_ref) < 0.01 * i_q_ref


def _load_step_dip(feed_forward: bool) -> float:
    s = load_scenario("pmsm-load-step")
    s = replace(s, noise=NoiseParams())
    sim = DriveSimulation(s)
    dip = 0.0
    for _ in range(s.n_samples):
        m = sim.measure()
        if 0.5 <= m.t < 0.6:
            dip = max(dip, abs(m.w_M - m.w_M_ref))
        tau_ff = m.tau_L if feed_forward else 0.0
        sim.actuate(Feedback(w_M=m.w_M, theta_e=m.theta_e, tau_L_ff=tau_ff))
    return dip


def test_torque_feed_forward_shrinks_the_load_step_dip():
    assert _load_step_dip(True) < 0.2 * _load_step_dip(False)


def test_im_without_flux_feedback_uses_its_own_flux_model():
    """Feedback with psi_r=None (only speed and angle, as an estimator without flux output):
    the controller's current-model flux keeps the drive on its speed."""
    s = load_scenario("im-load-step").shortened(1.5)
    sim = DriveSimulation(s)
    for _ in range(s.n_samples):
        m = sim.measure()
        sim.actuate(Feedback(w_M=m.w_M, theta_e=m.theta_e))
    m = sim.measure()
    assert abs(m.w_M - 50.0) < 0.5
    psi_ref = sim.gains.psi_ref
    assert abs(math.hypot(*m.psi_r_ab) / psi_ref - 1) < 0.02
