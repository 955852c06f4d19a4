"""Machine parameter types and the machine TOML format."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import (ImParams, PmsmParams, load_machine, machine_from_dict,
                                     machine_to_dict, spec_from_dict)

IM = {"type": "induction", "n_p": 2, "R_s": 1.54, "L_s": 0.1004, "R_r": 1.294, "L_r": 0.0969,
      "L_m": 0.0915, "J": 0.15}
PM = {"type": "pmsm", "n_p": 2, "R_s": 2.875, "L_s": 0.0085, "psi_f": 0.175, "J": 0.003}


def test_induction_derived_quantities():
    p = machine_from_dict(IM)
    assert isinstance(p, ImParams)
    assert p.sigma == pytest.approx(1 - 0.0915**2 / (0.1004 * 0.0969))
    assert p.T_r == pytest.approx(0.0969 / 1.294)
    assert p.B == 0.0


def test_pmsm_torque_constant():
    p = machine_from_dict(PM)
    assert isinstance(p, PmsmParams)
    assert p.K_t == pytest.approx(1.5 * 2 * 0.175)


def test_round_trip_through_dict():
    for d in (IM, PM):
        p = machine_from_dict(d)
        assert machine_from_dict(machine_to_dict(p)) == p


def test_params_are_frozen():
    p = machine_from_dict(IM)
    with pytest.raises(AttributeError):
        p.R_s = 2.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "change, fragment",
    [
        ({"type": "dc"}, "type"),
        ({"R_x": 1.0}, "unknown key 'R_x'"),
        ({"R_s": -1.0}, "R_s"),
        ({"R_s": float("nan")}, "R_s"),
        ({"n_p": 2.5}, "n_p"),
        ({"n_p": 0}, "n_p"),
        ({"J": "heavy"}, "J"),
        ({"L_m": 0.2}, "L_m"),
        ({"psi_f": 0.1}, "unknown key 'psi_f'"),
    ],
)
def test_bad_machine_is_one_line_error(change, fragment):
    d = dict(IM)
    d.update(change)
    with pytest.raises(ConfigError) as exc:
        machine_from_dict(d)
    msg = str(exc.value)
    assert fragment in msg and "\n" not in msg


def test_missing_key_named():
    d = dict(PM)
    del d["psi_f"]
    with pytest.raises(ConfigError, match="missing key 'psi_f'"):
        machine_from_dict(d)


def test_load_machine_file(tmp_path: Path):
    f = tmp_path / "m.toml"
    f.write_text(
        '[machine]\ntype = "pmsm"\nn_p = 4\nR_s = 0.5\nL_s = 0.001\npsi_f = 0.05\nJ = 1e-4\n'
        "[rating]\ni_n = 10\nu_n = 48\nw_M_n = 300\ntau_n = 1.2\n[sample]\nT_s = 5e-5\n"
    )
    spec = load_machine(f)
    assert spec.T_s == 5e-5
    assert spec.params.n_p == 4
    assert spec.params.nominal().i_n == 10.0


def test_load_machine_errors(tmp_path: Path):
    with pytest.raises(ConfigError, match="not found"):
        load_machine(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[machine\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_machine(bad)
    with pytest.raises(ConfigError, match="sample"):
        spec_from_dict({"machine": IM})
    with pytest.raises(ConfigError, match="T_s"):
        spec_from_dict({"machine": IM, "sample": {"T_s": 0}})
    with pytest.raises(ConfigError, match="unknown table 'motor'"):
        spec_from_dict({"machine": IM, "sample": {"T_s": 1e-4}, "motor": {}})


def test_derived_rating_is_plausible():
    # Without [rating] a nominal point is derived; it must be positive and self-consistent.
    for d in (IM, PM):
        r = machine_from_dict(d).nominal()
        assert all(math.isfinite(v) and v > 0 for v in (r.i_n, r.u_n, r.w_M_n, r.tau_n))


def test_t_model_with_one_leakage_zero_is_accepted_both_zero_is_not():
    g = machine_from_dict({**IM, "L_s": IM["L_m"]})          # zero stator leakage
    ig = machine_from_dict({**IM, "L_r": IM["L_m"]})         # zero rotor leakage
    assert g.L_s == g.L_m and ig.L_r == ig.L_m and g.sigma > 0 and ig.sigma > 0
    with pytest.raises(ConfigError, match=r"L_m \(0.1\) must not exceed L_s \(0.1\) or L_r \(0.0969\)"):
        machine_from_dict({**IM, "L_m": 0.1, "L_s": 0.1, "L_r": 0.0969})
    with pytest.raises(ConfigError, match="leaves no leakage"):
        machine_from_dict({**IM, "L_m": 0.1, "L_s": 0.1, "L_r": 0.1})


def test_gamma_and_inverse_gamma_convert_to_the_t_model_with_unit_rotor_scaling():
    base = {"type": "induction", "n_p": 2, "J": 0.15}
    g = machine_from_dict({**base, "model": "gamma", "R_s": 1.5, "R_R": 1.6, "L_M": 0.1, "L_l": 0.015})
    assert (g.R_s, g.L_s, g.R_r, g.L_r, g.L_m) == (1.5, 0.1, 1.6, 0.1 + 0.015, 0.1)
    ig = machine_from_dict({**base, "model": "inverse-gamma", "R_s": 1.5, "R_R": 1.2, "L_sgm": 0.014, "L_M": 0.086})
    assert (ig.R_s, ig.L_s, ig.R_r, ig.L_r, ig.L_m) == (1.5, 0.014 + 0.086, 1.2, 0.086, 0.086)
    assert ig.sigma * ig.L_s == pytest.approx(0.014)  # L_sgm is the total leakage sigma L_s
    # a T-model and its two forms: the same circuit invariants, the same derived rating
    t = machine_from_dict(IM)
    for model in ("gamma", "inverse-gamma"):
        from fluxtrack.core.machines import im_circuit

        q = machine_from_dict({**base, "model": model, **im_circuit(t, model)})
        assert q.sigma == pytest.approx(t.sigma, rel=1e-12) and q.T_r == pytest.approx(t.T_r, rel=1e-12)
        for x, y in zip(dataclasses.astuple(q.nominal()), dataclasses.astuple(t.nominal())):
            assert x == pytest.approx(y, rel=1e-12)
    assert machine_from_dict({**IM, "model": "T"}) == t


@pytest.mark.parametrize("change, fragment", [
    ({"model": "pi"}, "machine.model must be one of T, gamma, inverse-gamma, got 'pi'"),
    ({"model": "gamma"}, "unknown key 'L_m' for an induction machine, model 'gamma'"),
    ({"model": "inverse-gamma", "L_sgm": 0.01, "L_M": 0.09, "R_R": 1.0, "L_s": None, "L_r": None, "L_m": None,
      "R_r": None}, "machine.L_sgm must be a positive number, got -0.01"),
])
def test_bad_circuit_is_one_line_error(change, fragment):
    d = {**IM, **change}
    d = {k: v for k, v in d.items() if v is not None}
    if change.get("L_sgm") is not None:
        d["L_sgm"] = -0.01
    with pytest.raises(ConfigError) as exc:
        machine_from_dict(d)
    assert fragment in str(exc.value) and "\n" not in str(exc.value)


def test_pmsm_has_no_model_key():
    with pytest.raises(ConfigError, match="unknown key 'model' for a pmsm machine"):
        machine_from_dict({**PM, "model": "T"})
