"""`[e2e] counter`: strict AUTOSAR P01 (0..14) by default in both directions, the 16-value nibble
counter as an explicit option; foreign-DBC `[input.e2e]` messages follow the same rule. A sender
of each kind against each rule."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from fluxtrack.dbc.codec import Codec
from fluxtrack.runtime.config import DEFAULT_CONFIG, config_from_dict

DATA = Path(__file__).resolve().parents[1] / "data"
N = 64  # four wraps of a 16-value counter


def _cfg(path: Path, rule: str | None, **input_changes):
    data = tomllib.loads(path.read_text())
    if rule is not None:
        data["e2e"] = {"counter": rule}
    data.setdefault("input", {}).update(input_changes)
    return config_from_dict(data, source=path.name, base_dir=path.parent)


def _samples(kit, tr, modulo):
    enc = Codec.load(0, counter_modulo=modulo).encoder("DRIVE_SAMPLE")
    i_al, i_be, u = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1], tr.u_s_ab
    return [(enc.frame_id, enc.encode(i_al[k], 0.5 * (-i_al[k] + math.sqrt(3) * i_be[k]), u[k, 0], u[k, 1]))
            for k in range(N)]


def _output_counters(s, name):
    fid = s.drive(0).codec.frame_id(name)
    return [m.data[1] & 15 for m in s.received if m.arbitration_id == fid]


@pytest.mark.parametrize("rule, sender, rejected", [
    (None, 15, 0),            # the default: P01 against a P01 sender
    (None, 16, N // 16),      # a 0..15 sender: its counter-15 frames are invalid P01 (WRONG_SEQUENCE)
    ("nibble16", 16, 0),      # the option, against a 0..15 sender
    ("nibble16", 15, 0),      # a P01 sender is in sequence for a nibble16 receiver too (14 -> 0: one lost)
], ids=["p01-p01", "p01-nibble", "nibble-nibble", "nibble-p01"])
def test_the_service_follows_the_configured_counter_rule_both_ways(kit, serve_virtual, im_trajectory,
                                                                    rule, sender, rejected):
    cfg = _cfg(DEFAULT_CONFIG, rule)
    assert cfg.e2e.counter == (rule or "p01")
    s = serve_virtual(cfg)
    s.send(_samples(kit, im_trajectory, sender))
    d = s.drive(0)
    s.drain()
    assert d.sup.rejected == ({"WRONG_SEQUENCE": rejected} if rejected else {})
    assert d.sup.samples == N - rejected
    # what the service sends counts by the configured rule: EST_LOAD, one per sample
    got = _output_counters(s, "EST_LOAD")
    m = 16 if rule == "nibble16" else 15
    assert len(got) == N - rejected and got == [k % m for k in range(len(got))]
    assert (15 in got) == (rule == "nibble16")


@pytest.mark.parametrize("rule, sender, rejected", [
    (None, 15, 0),
    (None, 16, 2 * (N // 16)),   # both messages' counter-15 frames: WRONG_SEQUENCE, never BAD_CRC
    ("nibble16", 16, 0),         # before: every 16th frame lost as BAD_CRC
], ids=["p01-p01", "p01-nibble", "nibble-nibble"])
def test_foreign_e2e_inputs_follow_the_configured_rule(kit, serve_virtual, im_trajectory, rule, sender, rejected):
    from fluxtrack.runtime.inputs import load_dbc

    cfg = _cfg(DATA / "foreign.toml", rule, counter_modulo=sender)  # alignment by the same counters
    s = serve_virtual(cfg)
    s.send(kit.foreign_frames(im_trajectory, load_dbc(cfg.drives[0].input.dbc), N, sender))
    d = s.drive(0)
    assert d.sup.rejected == ({"WRONG_SEQUENCE": rejected} if rejected else {})
    assert d.sup.samples == N - rejected // 2 and "BAD_CRC" not in d.sup.rejected
