"""Soak (short): 2e5 samples through the service's frame handler; flat memory, finite, PD, counters consistent."""

from __future__ import annotations

from fluxtrack.tools.faults.soak import soak


def test_soak_short_is_flat_finite_and_consistent():
    n = 200_000
    r = soak(n, check_every=10_000, warmup=60_000)
    assert r.nonfinite == 0
    assert r.not_pd == 0 and r.min_eig > 0.0
    assert all(r.consistent.values()), r.consistent
    # each wrap of the 0.8 s trajectory is a jump the health monitor flags once (reset, estimates
    # withheld) and recovers from; never a fallback. Outside those stretches everything goes out.
    wraps = (n - 1) // 8000
    h = r.health
    assert h["alarms"] == h["resets"] == wraps and h["fallbacks"] == h["faults"] == 0, h
    assert h["recoveries"] >= wraps - 1 and h["nis_high"] >= wraps
    assert r.counters["published"] > 0.4 * r.samples
    assert r.est_state_frames == r.counters["published"]
    assert r.growth_mb < 3.0, r.rss_mb
