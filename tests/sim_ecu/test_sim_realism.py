"""The realistic scenarios' plant side (issue 11): main-flux saturation, phase-current sensors,
compensated dead time, thermal parameter ramps, the drive's wrong parameter file."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.sim_ecu.drive import DriveSimulation, phase_sensors
from fluxtrack.sim_ecu.inverter import Inverter
from fluxtrack.sim_ecu.plants import im
from fluxtrack.sim_ecu.scenario import SAT_A_PU_DEFAULT, SensorParams, load_scenario, scenario_names

REAL = ("im-real-low-speed", "im-real-reversal", "im-real-thermal",
        "pmsm-real-low-speed", "pmsm-real-reversal", "pmsm-real-thermal")


def test_realistic_scenarios_load_with_every_error_source():
    assert set(REAL) <= set(scenario_names())
    for name in REAL:
        s = load_scenario(name)
        e, p = s.estimator_params, s.params
        assert s.sensors is not None and s.sensors.lsb > 0 and s.sensors.sigma > 0
        assert s.noise.dead_time_voltage > s.noise.dead_time_compensation > 0
        if name.startswith("im-"):
            assert e.R_s == pytest.approx(1.25 * p.R_s) and e.R_r == pytest.approx(0.8 * p.R_r)
            assert e.L_m == pytest.approx(0.9 * p.L_m)
            # the leakage inductances stay: L_s and L_r move with L_m
            assert e.L_s - e.L_m == pytest.approx(p.L_s - p.L_m)
            assert e.L_r - e.L_m == pytest.approx(p.L_r - p.L_m)
            assert s.saturation.a > 0 and s.saturation.b == 7.0
        else:
            assert e.psi_f == pytest.approx(0.92 * p.psi_f) and e.R_s == pytest.approx(1.15 * p.R_s)
            assert s.saturation.a == 0
        # 0.3 % noise, 0.5 % offset, 1 % gain mismatch, 12 bits over +-2 i_n
        i_n = p.nominal().i_n
        assert s.sensors.sigma == pytest.approx(0.003 * i_n)
        assert [abs(o) for o in s.sensors.offset] == pytest.approx([0.005 * i_n] * 2)
        assert s.sensors.gain[0] - s.sensors.gain[1] == pytest.approx(0.01)
        assert s.sensors.lsb == pytest.approx(4 * i_n / 4096)


def test_thermal_ramp_and_step_reach_the_plant_at_their_times():
    s = load_scenario("im-real-thermal")
    sim = DriveSimulation(s.shortened(12.1))
    R_s0, R_r0 = s.params.R_s, s.params.R_r
    seen = {}
    for k in range(sim.n_samples):
        sim.measure()
        sim.actuate(None)
        t = k * s.T_s
        for tt in (0.5, 6.0, 11.5, 12.0):
            if abs(t - tt) < 0.5 * s.T_s:
                seen[tt] = (sim.params_now.R_s / R_s0, sim.params_now.R_r / R_r0)
        if k * s.T_s > 12.05:
            break
    assert seen[0.5] == pytest.approx((1.0, 1.0))
    assert seen[6.0] == pytest.approx((1.15, 1.15), rel=1e-4)  # half-way up the 1..11 s ramp
    assert seen[11.5] == pytest.approx((1.3, 1.3))
    assert seen[12.0] == pytest.approx((1.4, 1.4))


def test_saturation_curve_in_the_plant():
    s = load_scenario("im-real-low-speed")
    P = s.params
    a, b = s.saturation.a, s.saturation.b
    r = P.nominal()
    assert a == pytest.approx(SAT_A_PU_DEFAULT * P.n_p * r.w_M_n / r.u_n)
    p = im.param_vector(P, a, b)
    p_lin = im.param_vector(P)
    L_ls, L_lr = P.L_s - P.L_m, P.L_r - P.L_m
    rng = np.random.default_rng(0)
    lm_at = []
    for i_d in (2.0, 5.0, 9.0, 14.0, 20.0, 30.0):
        # a state from stator and rotor currents: solve psi_m on the curve by bisection
        i_s = np.array([i_d, rng.uniform(-5, 5)])
        i_r = np.array([rng.uniform(-3, 0), rng.uniform(-5, 5)])
        i_m = np.linalg.norm(i_s + i_r)
        lo, hi = 0.0, P.L_m * i_m
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mid < P.L_m / (1 + (a * mid) ** b) * i_m else (lo, mid)
        psi_m = (i_s + i_r) * (lo / i_m)
        psi_s, psi_r = L_ls * i_s + psi_m, L_lr * i_r + psi_m
        x = np.array([psi_s[0], psi_s[1], psi_r[0], psi_r[1], 0.0, 0.0])
        assert im.magnetising_flux(x, p) == pytest.approx(lo, rel=1e-9)
        out = np.zeros(8)
        im.observe(x, p, out)
        np.testing.assert_allclose(out[:2], i_s, rtol=1e-8, atol=1e-9)
        Lm = im.magnetising_inductance(lo, p)
        assert Lm == pytest.approx(P.L_m / (1 + (a * lo) ** b))
        lm_at.append((lo, Lm))
        # the linear plant's magnetising flux for the same stator and rotor fluxes is larger
        assert im.magnetising_flux(x, p_lin) >= lo
    fluxes, lms = zip(*lm_at)
    assert list(fluxes) == sorted(fluxes) and all(np.diff(lms) < 0)  # L_m falls with |psi_m|
    # at the drive's flux reference (0.84 Wb) the curve gives about 6 % less than L_m0
    assert im.magnetising_inductance(0.84, p) / P.L_m == pytest.approx(1 / (1 + (a * 0.84) ** b))
    assert 0.90 < im.magnetising_inductance(0.84, p) / P.L_m < 0.97


def test_saturated_plant_steady_state_flux_follows_the_curve():
    """Run the premagnetised, saturated drive at no load: the steady magnetising current i_d
    (rotor current ~ 0) gives psi_r = L_m(|psi_r|) i_d."""
    s = load_scenario("im-real-low-speed")
    s = replace(s, sensors=None, speed=replace(s.speed, ramps=()), parameter_file=()).shortened(1.0)
    sim = DriveSimulation(s)
    for _ in range(sim.n_samples):
        sim.measure()
        sim.actuate(None)
    m = sim.measure()
    psi = math.hypot(*m.psi_r_ab)
    th = math.atan2(m.psi_r_ab[1], m.psi_r_ab[0])
    i_d = math.cos(th) * m.i_s_ab_true[0] + math.sin(th) * m.i_s_ab_true[1]
    p = im.param_vector(s.params, s.saturation.a, s.saturation.b)
    assert psi == pytest.approx(im.magnetising_inductance(psi, p) * i_d, rel=2e-3)
    assert psi / i_d < 0.97 * s.params.L_m  # really saturated


def test_phase_sensor_statistics():
    sen = SensorParams(sigma=0.06, offset=(0.1, -0.1), gain=(0.005, -0.005), lsb=80 / 4096)
    rng = np.random.default_rng(1)
    n = 40000
    na, nb = rng.standard_normal(n), rng.standard_normal(n)
    # zero current: offsets and noise per phase, through Clarke
    z = np.array([phase_sensors(0.0, 0.0, sen, na[k], nb[k]) for k in range(n)])
    ia, ib = z[:, 0], 0.5 * (-z[:, 0] + math.sqrt(3) * z[:, 1])
    assert ia.mean() == pytest.approx(0.1, abs=3 * 0.06 / math.sqrt(n) + sen.lsb / 2)
    assert ib.mean() == pytest.approx(-0.1, abs=3 * 0.06 / math.sqrt(n) + sen.lsb / 2)
    assert ia.std() == pytest.approx(math.hypot(0.06, sen.lsb / math.sqrt(12)), rel=0.03)
    # quantised to the LSB per phase
    assert np.allclose(np.round(ia / sen.lsb) * sen.lsb, ia) and np.allclose(np.round(ib / sen.lsb) * sen.lsb, ib)
    # gain: 10 A on phase a only (i_alpha = 10, i_beta = 10/sqrt(3) gives i_b = 0), noiseless
    quiet = replace(sen, sigma=0.0, offset=(0.0, 0.0), lsb=0.0)
    a, b = phase_sensors(10.0, 0.0, quiet, 0.0, 0.0)
    assert a == pytest.approx(10.05)
    # phase b alone: i_alpha = 0, i_beta = 2/sqrt(3) x 10 gives i_b = 10
    a, b = phase_sensors(0.0, 20 / math.sqrt(3), quiet, 0.0, 0.0)
    assert a == pytest.approx(0.0, abs=1e-12) and 0.5 * math.sqrt(3) * b == pytest.approx(9.95)


@pytest.mark.parametrize("angle", [0.3, 1.4, 2.4, -2.0])
def test_compensated_dead_time_residual_volts_and_sign(angle):
    inv = Inverter(560.0, u_dt=12.7, i_band=0.5, u_comp=11.2)
    i = (15.0 * math.cos(angle), 15.0 * math.sin(angle))
    _, (ua, ub) = inv.apply((0.0, 0.0), i, i)
    # per phase error -(12.7 - 11.2) sign(i_x): back to phases by inverse Clarke
    ea = ua
    eb = -0.5 * ua + 0.5 * math.sqrt(3) * ub
    ec = -0.5 * ua - 0.5 * math.sqrt(3) * ub
    ph = [15 * math.cos(angle - k * 2 * math.pi / 3) for k in range(3)]
    e = np.array([ea, eb, ec])
    want = -1.5 * np.sign(ph)
    np.testing.assert_allclose(e, want - want.mean(), atol=1e-9)  # common mode drops out
    # a measured current of the wrong sign (offset, noise at a zero crossing): the compensation
    # pushes the same way as the dead time, 12.7 + 11.2 V
    _, (ua2, ub2) = inv.apply((0.0, 0.0), i, (-i[0], -i[1]))
    e2 = np.array([ua2, -0.5 * ua2 + 0.5 * math.sqrt(3) * ub2, -0.5 * ua2 - 0.5 * math.sqrt(3) * ub2])
    want2 = -23.9 * np.sign(ph)
    np.testing.assert_allclose(e2, want2 - want2.mean(), atol=1e-9)


BASE = """
[scenario]
machine = "{m}"
duration = 0.1
U_DC = 310.0
[speed]
initial = 10.0
"""


@pytest.mark.parametrize("machine, extra, match", [
    ("pmsm-paper", "[saturation]\nb = 7.0\n", "only applies to an induction machine"),
    ("pmsm-paper", "[parameter_file]\nR_r = 1.1\n", r"parameter_file: unknown key 'R_r'"),
    ("pmsm-paper", "[parameter_file]\nR_s = -1.0\n", "parameter_file.R_s must be a positive number, got -1.0"),
    ("im-paper", "[parameter_file]\nL_m = 0\n", "parameter_file.L_m must be a positive number, got 0"),
    ("pmsm-paper", "[sensors]\noffset = [0.1]\n", r"sensors.offset must be \[phase a, phase b\]"),
    ("pmsm-paper", "[sensors]\nbits = 30\n", "sensors.bits"),
    ("pmsm-paper", "[sensors]\nnoise = 0.01\n[noise]\ni_sigma = 0.1\n", "either as"),
    ("pmsm-paper", '[[parameter_ramps]]\nparam = "R_s"\nt0 = 0.05\nt1 = 0.01\nfactor = 1.3\n', "t1"),
    ("pmsm-paper", '[[parameter_ramps]]\nparam = "R_s"\nt0 = 0.01\nt1 = 0.05\nfactor = 1.3\n'
                   '[[parameter_steps]]\nparam = "R_s"\nt = 0.03\nfactor = 1.4\n', "overlap"),
])
def test_realism_tables_reject_bad_input_in_one_line(kit, tmp_path, machine, extra, match):
    with pytest.raises(ConfigError, match=match) as e:
        load_scenario(kit.write_file(tmp_path, BASE.format(m=machine) + extra))
    assert "\n" not in str(e.value)
