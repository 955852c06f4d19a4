"""Machine TOML, scenario TOML and the service config on generated input: either a valid result
or ConfigError with a one-line message, never another exception."""

from __future__ import annotations

import tempfile
import tomllib
from pathlib import Path

from fuzz_common import EXAMPLES, KEYS, VALUES, assert_one_line, mutated, to_toml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluxtrack.core.errors import ConfigError
from fluxtrack.core.machines import MachineSpec, load_machine, spec_from_dict

ROOT = Path(__file__).resolve().parents[2]
IM = tomllib.loads((ROOT / "sim_ecu/machines/im-paper.toml").read_text())
PM = tomllib.loads((ROOT / "sim_ecu/machines/pmsm-paper.toml").read_text())
SCEN = {n: tomllib.loads((ROOT / f"sim_ecu/scenarios/{n}.toml").read_text()) for n in ("im-load-step", "pmsm-load-step", "im-stf-paper")}
SVC_TEXT = (ROOT / "service/fluxtrack.toml").read_text()
SVC = tomllib.loads(SVC_TEXT)
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _expect(fn, *args, ok_type=None, **kw):
    try:
        out = fn(*args, **kw)
    except ConfigError as exc:
        assert_one_line(exc)
        return None
    if ok_type is not None:
        assert isinstance(out, ok_type)
    return out


@FUZZ
@given(d=st.one_of(mutated(IM), mutated(PM), st.dictionaries(KEYS, VALUES, max_size=5)))
def test_machine_dict(d):
    spec = _expect(spec_from_dict, d, "<fuzz>", ok_type=MachineSpec)
    if spec is not None:  # accepted: every parameter is a usable positive finite number
        p = spec.params
        assert p.n_p >= 1 and p.R_s > 0 and p.J > 0 and spec.T_s > 0


@FUZZ
@given(d=st.one_of(mutated(IM), mutated(PM)), garbage=st.one_of(st.just(""), st.text(max_size=20)))
def test_machine_file(d, garbage):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "m.toml"
        p.write_text(to_toml(d) + garbage, encoding="utf-8")
        _expect(load_machine, p, ok_type=MachineSpec)


@FUZZ
@given(name=st.sampled_from(sorted(SCEN)), data=st.data())
def test_scenario_file(name, data):
    from fluxtrack.sim_ecu.scenario import Scenario, load_scenario

    d = data.draw(mutated(SCEN[name]))
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "s.toml"
        p.write_text(to_toml(d), encoding="utf-8")
        sc = _expect(load_scenario, p, ok_type=Scenario)
        if sc is not None:
            assert sc.duration > 0 and sc.T_s > 0 and sc.n_samples >= 1


@FUZZ
@given(d=st.one_of(mutated(SVC), st.dictionaries(KEYS, VALUES, max_size=5)))
def test_service_config_dict(d):
    from fluxtrack.runtime.config import ServiceConfig, config_from_dict

    _expect(config_from_dict, d, "<fuzz>", base_dir=ROOT / "service", ok_type=ServiceConfig)


@FUZZ
@given(cut=st.integers(0, len(SVC_TEXT)), junk=st.text(max_size=30))
def test_service_config_text(cut, junk):
    from fluxtrack.runtime.config import ServiceConfig, load_config

    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "fluxtrack.toml"
        # the shipped config with a splice of junk (its relative machine path fails -> ConfigError too)
        p.write_text(SVC_TEXT[:cut] + junk + SVC_TEXT[cut:], encoding="utf-8")
        _expect(load_config, p, ok_type=ServiceConfig)
