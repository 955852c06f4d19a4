"""The service config: strict validation (one ConfigError before anything opens), overrides."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from fluxtrack.runtime.config import DEFAULT_CONFIG, apply_overrides, config_from_dict, load_config
from fluxtrack.core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
IM = str(ROOT / "sim_ecu" / "machines" / "im-paper.toml")
PMSM = str(ROOT / "sim_ecu" / "machines" / "pmsm-paper.toml")


def _default() -> dict:
    return tomllib.loads(DEFAULT_CONFIG.read_text())


def _cfg(data: dict):
    return config_from_dict(data, source="t.toml", base_dir=DEFAULT_CONFIG.parent)


def test_shipped_default_loads_and_serves_drive_0_from_the_builtin_dbc():
    cfg = load_config()
    assert [d.id for d in cfg.drives] == [0]
    d = cfg.drives[0]
    assert d.input.builtin and d.T_s == pytest.approx(1e-4)
    assert d.spec.params.type == "induction"
    assert cfg.zenoh.multicast_scouting is False and cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize("path, key", [
    (("bus",), None), (("log",), "colour"), (("supervision",), "coast_limit"), (("publish",), "rate"),
    ((), "extra_table"),
])
def test_unknown_key_is_one_config_error_naming_it(path, key):
    data = _default()
    t = data
    for p in path:
        t = t[p]
    if key is None:  # [bus] is python-can kwargs: any key passes through to can.Bus
        t["receive_own_messages"] = True
        assert _cfg(data).bus["receive_own_messages"] is True
        return
    t[key] = 1
    with pytest.raises(ConfigError, match=rf"t\.toml: .*unknown (key|table) '{key}'"):
        _cfg(data)


def test_unknown_key_in_drive_and_in_a_signal_ref():
    data = _default()
    data["drive"][0]["speed"] = 3
    with pytest.raises(ConfigError, match=r"drive\[0\]: unknown key 'speed'"):
        _cfg(data)
    data = _default()
    data["input"]["current"]["a"]["gain"] = 2.0
    with pytest.raises(ConfigError, match=r"input\.current\.a: unknown key 'gain'"):
        _cfg(data)


def test_missing_dbc_is_named(tmp_path):
    data = _default()
    data["drive"][0]["machine"] = IM
    data["input"]["dbc"] = ["nowhere.dbc"]
    data["input"]["counter"] = {"DRIVE_SAMPLE": "COUNTER"}
    with pytest.raises(ConfigError, match=r"DBC file not found: .*nowhere\.dbc"):
        config_from_dict(data, source="t.toml", base_dir=tmp_path)


def test_mapping_with_unknown_message_or_signal_is_rejected():
    data = _default()
    data["input"]["current"]["b"] = {"message": "DRIVE_SAMPEL", "signal": "I_B"}
    with pytest.raises(ConfigError, match=r"message 'DRIVE_SAMPEL' is not in the DBC"):
        _cfg(data)
    data = _default()
    data["input"]["voltage"]["beta"] = {"message": "DRIVE_SAMPLE", "signal": "U_GAMMA"}
    with pytest.raises(ConfigError, match=r"signal 'U_GAMMA' is not in message 'DRIVE_SAMPLE'"):
        _cfg(data)


def test_missing_machine_file_and_bad_algorithm():
    data = _default()
    data["drive"][0]["machine"] = "no-such-motor.toml"
    with pytest.raises(ConfigError, match="machine file not found"):
        _cfg(data)
    data = _default()
    data["drive"][0]["algorithm"] = "kalman"
    with pytest.raises(ConfigError, match=r"drive\[0\]\.algorithm must be one of"):
        _cfg(data)


def test_duty_voltage_needs_u_dc_and_counter_alignment_needs_counters():
    data = _default()
    data["input"]["voltage"] = {"kind": "duty", "a": {"message": "DRIVE_SAMPLE", "signal": "U_ALPHA"},
                                "b": {"message": "DRIVE_SAMPLE", "signal": "U_ALPHA"},
                                "c": {"message": "DRIVE_SAMPLE", "signal": "U_BETA"}}
    with pytest.raises(ConfigError, match="kind 'duty' needs u_dc"):
        _cfg(data)
    data = _default()
    data["input"]["counter"] = {}
    with pytest.raises(ConfigError, match="needs a counter signal for message 'DRIVE_SAMPLE'"):
        _cfg(data)


def test_two_drives_and_duplicate_ids():
    data = _default()
    data["drive"].append({"id": 3, "machine": PMSM, "decimation": 2})
    cfg = _cfg(data)
    assert [(d.id, d.spec.params.type, d.decimation) for d in cfg.drives] == [(0, "induction", 1), (3, "pmsm", 2)]
    data["drive"][1]["id"] = 0
    with pytest.raises(ConfigError, match="id 0 is served twice"):
        _cfg(data)


def test_cli_overrides_bus_params_drive_and_record(tmp_path):
    cfg = load_config(params=PMSM)
    assert cfg.drives[0].spec.params.type == "pmsm"
    cfg2 = apply_overrides(cfg, bus={"interface": "virtual", "channel": "x"}, drives=[2, 5],
                           record=str(tmp_path / "rx.asc"))
    assert cfg2.bus["interface"] == "virtual" and cfg2.bus["channel"] == "x"
    assert cfg2.bus["fd"] is False  # the file's other keys stay
    assert [d.id for d in cfg2.drives] == [2, 5]
    assert cfg2.log.record.endswith("rx.asc")
    with pytest.raises(ConfigError, match="unknown format"):
        apply_overrides(cfg, record="rx.mp3")


def test_supervision_limits_are_consistent():
    data = _default()
    data["supervision"]["fault_cycles"] = 5
    with pytest.raises(ConfigError, match="fault_cycles .* must be larger than coast_cycles"):
        _cfg(data)


def test_zenoh_table_is_validated_by_the_zenoh_module():
    data = _default()
    data["zenoh"]["listen"] = ["127.0.0.1:7447"]
    with pytest.raises(ConfigError, match="not of the form proto/address"):
        _cfg(data)


def test_an_algorithm_for_another_machine_in_the_file_itself_is_an_error():
    """Inside one file the drive's algorithm and machine contradict each other: an error (only
    a machine from --params replaces the file's algorithm, see test_service_loop)."""
    data = _default()
    data["drive"][0]["machine"] = PMSM
    with pytest.raises(ConfigError, match=r"t\.toml: drive\[0\]\.algorithm 'stf-pso' is not for pmsm machines "
                                          r"\(choose from pmsm-ekf, pmsm-ekf-mech\)"):
        _cfg(data)
    del data["drive"][0]["algorithm"]
    assert _cfg(data).drives[0].algorithm is None and _cfg(data).warnings == ()  # the machine's default
    # --params of the same type keeps the file's algorithm, without a warning
    cfg = load_config(params=IM)
    assert cfg.drives[0].algorithm == "stf-pso" and cfg.warnings == ()
