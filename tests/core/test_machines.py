"""Machine parameter types and the machine TOML format."""

from __future__ import annotations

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
