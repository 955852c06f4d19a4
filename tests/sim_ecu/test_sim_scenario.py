"""Scenario TOML loading: the built-ins, profiles, and one-line errors for bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import ImParams, PmsmParams
from fluxtrack.sim_ecu.scenario import Profile, load_scenario, scenario_names

REQUIRED = {"im-stf-paper", "pmsm-inertia-paper", "im-low-speed-reversal", "pmsm-low-speed-reversal",
            "im-load-step", "pmsm-load-step"}


def test_builtin_scenarios_load():
    assert REQUIRED <= set(scenario_names())
    for name in scenario_names():
        s = load_scenario(name)
        assert s.name == name and s.n_samples > 0 and s.segments


def test_im_paper_scenario_settings():
    s = load_scenario("im-stf-paper")
    p = s.params
    assert isinstance(p, ImParams)
    assert (p.R_s, p.L_s, p.R_r, p.L_r, p.L_m, p.J, p.n_p) == (1.54, 0.1004, 1.294, 0.0969, 0.0915, 0.15, 2)
    assert s.T_s == 1e-4
    assert s.speed(1.0) == 2.0 and s.speed(2.0) == 80.0 and s.speed(5.9) == 80.0 and s.speed(6.0) == 50.0
    factors = {(st.param, st.factor) for st in s.parameter_steps}
    assert factors == {("R_s", 1.2), ("J", 1.2)}
    assert s.noise.i_sigma > 0 and s.noise.tau_L_sigma > 0
    assert {"2 rad/s", "80 rad/s", "50 rad/s"} <= {seg.name for seg in s.segments}


def test_pmsm_paper_scenario_settings():
    s = load_scenario("pmsm-inertia-paper")
    p = s.params
    assert isinstance(p, PmsmParams)
    assert (p.R_s, p.L_s, p.psi_f, p.J, p.n_p) == (2.875, 0.0085, 0.175, 0.003, 2)
    assert s.U_DC == 310.0
    assert s.speed(0.0) * 60 / (2 * math.pi) == pytest.approx(300.0)
    assert s.load(0.399) == 0.0 and s.load(0.4) == 1.2


def test_profile_steps_and_ramps():
    prof = Profile(initial=1.0, steps=((1.0, 5.0),), ramps=((2.0, 4.0, -3.0),))
    t = np.array([0.0, 0.999, 1.0, 1.5, 2.0, 3.0, 4.0, 10.0])
    np.testing.assert_allclose(prof.sample(t), [1, 1, 5, 5, 5, 1, -3, -3])


BASE = """
[scenario]
machine = "pmsm-paper"
duration = 0.1
U_DC = 310.0
[speed]
initial = 10.0
"""


def test_unknown_scenario_names_it_and_lists_the_known():
    with pytest.raises(ConfigError) as e:
        load_scenario("no-such-drive")
    msg = str(e.value)
    assert "no-such-drive" in msg and "im-stf-paper" in msg and "\n" not in msg


def test_malformed_toml(kit, tmp_path):
    with pytest.raises(ConfigError, match="malformed TOML") as e:
        load_scenario(kit.write_file(tmp_path, "[scenario\nduration = 1"))
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("extra, key, table", [
    ("[noise]\ni_sigmaa = 0.1\n", "i_sigmaa", "noise"),
    ("[speed2]\nx = 1\n", "speed2", "top level"),
    ("[controller]\nKp = 1.0\n", "Kp", "controller"),
])
def test_unknown_key_is_named_with_its_table(kit, tmp_path, extra, key, table):
    with pytest.raises(ConfigError) as e:
        load_scenario(kit.write_file(tmp_path, BASE + extra))
    msg = str(e.value)
    where = f"unknown table {key!r}" if table == "top level" else f"{table}: unknown key {key!r}"
    assert where in msg and "\n" not in msg


def test_unknown_key_in_scenario_table(kit, tmp_path):
    with pytest.raises(ConfigError, match=r"scenario: unknown key 'durtion' \(expected one of"):
        load_scenario(kit.write_file(tmp_path, BASE.replace("duration", "durtion")))


@pytest.mark.parametrize("edit, match", [
    (('machine = "pmsm-paper"', 'machine = "nope"'), "unknown machine 'nope'"),
    (("initial = 10.0", "initial = 10.0\nsteps = [{ t = 0.05, value = 1 }, { t = 0.05, value = 2 }]"), "overlap"),
    (("U_DC = 310.0", "U_DC = -1"), "scenario.U_DC must be a positive number, got -1"),
    (("U_DC = 310.0", 'U_DC = 310.0\nfeedback = "magic"'), "feedback"),
])
def test_invalid_values(kit, tmp_path, edit, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(kit.write_file(tmp_path, BASE.replace(*edit)))


def test_parameter_step_and_segment_validation(kit, tmp_path):
    with pytest.raises(ConfigError, match="param must be one of"):
        load_scenario(kit.write_file(tmp_path, BASE + '[[parameter_steps]]\nparam = "R_r"\nt = 0.01\nfactor = 1.2\n'))
    with pytest.raises(ConfigError, match="duration"):
        load_scenario(kit.write_file(tmp_path, BASE + '[segments]\n"late" = [0.05, 0.2]\n'))


def test_inline_machine(kit, tmp_path):
    text = """
[scenario]
T_s = 5e-5
duration = 0.1
U_DC = 310.0
[machine]
type = "pmsm"
n_p = 3
R_s = 1.0
L_s = 0.005
psi_f = 0.1
J = 0.001
[speed]
initial = 5.0
"""
    s = load_scenario(kit.write_file(tmp_path, text))
    assert s.params.n_p == 3 and s.T_s == 5e-5 and s.n_samples == 2000
    with pytest.raises(ConfigError, match="T_s"):
        load_scenario(kit.write_file(tmp_path, text.replace("T_s = 5e-5\n", "")))
