"""Machine TOML, scenario TOML and the service config on generated input: either a valid result
or ConfigError with a one-line message, never another exception; and for one mutation of a
shipped file, the error names what was mutated (so every validator is reached, and the right
one answers)."""

from __future__ import annotations

import copy
import tempfile
import tomllib
from pathlib import Path

from fuzz_common import EXAMPLES, KEYS, VALUES, assert_one_line, mutated, mutated_once, to_toml
import pytest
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


def _names_it(fn, names, *args, **kw):
    """fn(*args) is valid, or its one-line ConfigError names one of `names` (the mutated keys)."""
    try:
        fn(*args, **kw)
    except ConfigError as exc:
        msg = str(exc)
        assert_one_line(exc)
        assert any(n in msg for n in names), (names, msg)


@FUZZ
@given(m=st.one_of(mutated_once(IM), mutated_once(PM)))
def test_one_machine_mutation_is_named(m):
    d, names = m
    _names_it(spec_from_dict, names, d, "<fuzz>")


@FUZZ
@given(name=st.sampled_from(sorted(SCEN)), data=st.data())
def test_one_scenario_mutation_is_named(name, data):
    from fluxtrack.sim_ecu.scenario import scenario_from_dict

    d, names = data.draw(mutated_once(SCEN[name]))
    _names_it(scenario_from_dict, names | {"machine"} if "machine" in names else names, d, name,
              base_dir=ROOT / "sim_ecu/scenarios")


@FUZZ
@given(m=mutated_once(SVC))
def test_one_service_config_mutation_is_named(m):
    from fluxtrack.runtime.config import config_from_dict

    d, names = m
    _names_it(config_from_dict, names, d, "<fuzz>", base_dir=ROOT / "service")


SVC_RELATIVE = SVC_TEXT.replace('machine     = "im-paper"', 'machine     = "motor.toml"')
assert SVC_RELATIVE != SVC_TEXT


@FUZZ
@given(cut=st.integers(0, len(SVC_RELATIVE)), junk=st.text(max_size=30))
def test_service_config_text(cut, junk):
    """The shipped config in a temp dir with its machine file beside it under a relative path
    (so loading goes past the machine to every later validator), with junk spliced in."""
    from fluxtrack.runtime.config import ServiceConfig, load_config

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "motor.toml").write_text((ROOT / "sim_ecu/machines/im-paper.toml").read_text())
        p = Path(tmp) / "fluxtrack.toml"
        p.write_text(SVC_RELATIVE, encoding="utf-8")
        cfg = load_config(p)  # unspliced: valid, the machine found beside it
        assert cfg.drives[0].spec == load_machine("im-paper")
        p.write_text(SVC_RELATIVE[:cut] + junk + SVC_RELATIVE[cut:], encoding="utf-8")
        try:
            out = load_config(p)
        except ConfigError as exc:
            assert_one_line(exc)
            assert str(exc).startswith(f"{p}: ")  # every error names the file
        else:
            assert isinstance(out, ServiceConfig)


@pytest.mark.parametrize("table", ["drive", "publish", "log", "supervision", "supervision.health", "zenoh", "input"])
def test_every_declared_key_of_the_service_config_is_validated(table, tmp_path):
    """Each key of every schema table, given a value of a wrong type, fails with the error that
    names that table and key: no validator is shadowed by an earlier one."""
    from fluxtrack.runtime import config, inputs, zenoh_config

    schema = {t.name: t for t in (*config.TABLES, inputs.INPUT, zenoh_config.ZENOH)}[table]
    for key in schema.keys:
        bad = 1.5 if "int" in key.kinds or "bool" in key.kinds or "str" in key.kinds or "list" in key.kinds \
            or "table" in key.kinds else "x"
        d = copy.deepcopy(SVC)
        if table == "drive":
            d["drive"][0][key.name] = bad
            where = "drive[0]"
        else:
            sub = d
            for part in table.split("."):
                sub = sub.setdefault(part, {})
            sub[key.name] = bad
            where = table
        with pytest.raises(ConfigError) as exc:
            config.config_from_dict(d, "t.toml", base_dir=ROOT / "service")
        assert_one_line(exc.value)
        assert str(exc.value).startswith(f"t.toml: {where}.{key.name} must be "), str(exc.value)
