"""E2E fault injection: bit errors, random corruption, masquerades, sequence faults (real frames)."""

from __future__ import annotations

import itertools

import pytest

from fluxtrack.dbc.e2e import check as e2e_check
from fluxtrack.runtime.config import SupervisionConfig
from fluxtrack.core.signals import EstimatorState
from fluxtrack.tools.faults import e2e_injection as E


@pytest.fixture(scope="module")
def frames():
    return E.sample_frames(4, seed=21)


def test_frames_are_real_p01(frames, kit):
    for fid, data in frames:
        assert data[0] == kit.p01_crc(fid, data)
        assert e2e_check(data, fid)


@pytest.mark.parametrize("k", [1, 2])
def test_every_1_and_2_bit_error_detected(frames, k):
    c = E.bit_errors(frames, k)
    assert c.exhaustive and c.trials == (len(frames) - 1) * len(list(itertools.combinations(range(64), k)))
    assert c.undetected_crc == 0 and c.undetected_rx == 0


def test_3_bit_errors_hamming_distance_3(frames, kit):
    """CRC-8 0x1D is primitive: HD 3 over the 80-bit codeword. The undetected 3-bit patterns
    found through the real receiver equal those of an independent CRC, and do not depend on the
    payload (linear code); the counter check can only reduce them."""
    fid = frames[1][0]
    undetected = []
    for j in (1, 2):
        data = frames[j][1]
        und = {p for p in itertools.combinations(range(64), 3) if e2e_check(E.flip(data, p), fid)}
        undetected.append(und)
        own = {p for p in itertools.combinations(range(64), 3)
               if (lambda b: b[0] == kit.p01_crc(fid, b))(E.flip(data, p))}
        assert und == own
    assert undetected[0] == undetected[1] and len(undetected[0]) > 0
    n_syn, total = E.syndrome_undetected(3, frames[1])
    assert (n_syn, total) == (len(undetected[0]), 41664)
    c = E.bit_errors(frames[:3], 3)
    assert c.undetected_crc == 2 * n_syn and c.undetected_rx <= c.undetected_crc


def test_3_bit_sampled_matches_exhaustive_rate(frames):
    n_syn, total = E.syndrome_undetected(3, frames[1])
    c = E.bit_errors(E.sample_frames(41, seed=3), 3, limit=500, seed=4)
    assert E.binomial_consistent(c.undetected_crc, c.trials, n_syn / total)


def test_random_payload_undetected_rate_matches_theory():
    c = E.random_corruption(E.sample_frames(60, seed=9), 150_000, "bytes", seed=10)
    assert E.binomial_consistent(c.undetected_crc, c.trials, 2.0 ** -8)
    assert E.binomial_consistent(c.undetected_rx, c.trials, 2.0 ** -8 * 3 / 16)
    lo, hi = E.clopper_pearson(c.undetected_crc, c.trials)
    assert lo < 2.0 ** -8 < hi


def test_random_burst_rate_matches_theory():
    c = E.random_corruption(E.sample_frames(60, seed=11), 100_000, "burst", seed=12)
    assert E.binomial_consistent(c.undetected_crc, c.trials, E.burst_expected())
    assert c.undetected_rx <= c.undetected_crc


def test_short_bursts_always_detected(frames):
    fid, data = frames[1]
    for L in range(1, 9):
        for start in range(0, 64 - L + 1):
            for inner in range(0, 2 ** max(0, L - 2), 7):
                bits = {start, start + L - 1} | {start + 1 + i for i in range(L - 2) if inner >> i & 1}
                assert not e2e_check(E.flip(data, bits), fid)


def test_masquerade_always_rejected():
    m = E.masquerades(drives=(0, 1, 15), payloads=2)
    assert m.trials > 100 and m.accepted == 0
    assert set(m.kinds) == {"BAD_CRC"}


def _result(name):
    case = next(c for c in E.sequence_fault_cases() if c.name == name)
    return E.run_sequence_fault(case, SupervisionConfig())


def test_single_corrupt_frame_is_coasted_not_degraded():
    r = _result("corrupt x1")
    assert r.rejected == 1 and r.lost == 1 and r.to_degraded is None and r.recover == 0 and r.stale == 0


def test_long_corruption_degrades_then_recovers():
    st = SupervisionConfig()
    r = _result("corrupt x5")
    assert r.rejected >= 5 and r.stale == 0
    assert r.to_degraded is not None and r.to_degraded <= 5 + 2  # + the resync frames
    assert r.recover is not None and st.recover_samples <= r.recover <= st.recover_samples + 3
    assert r.max_state == EstimatorState.DEGRADED.name


@pytest.mark.parametrize("name", ["repeat", "swap", "delay 2", "masquerade"])
def test_repeat_reorder_masquerade_never_use_stale_data(name):
    r = _result(name)
    assert r.rejected >= 1 and r.stale == 0 and r.offset == 0


def test_counter_alias_is_the_known_limit():
    """A frame late by modulo - 1 frames carries the counter that continues the sequence: E2E P01
    cannot tell it from a fresh one (documented in the report)."""
    m = E.counter_modulo()
    r = _result(f"delay {m - 1}")
    assert r.stale == 1
