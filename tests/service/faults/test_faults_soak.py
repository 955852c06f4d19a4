"""Soak (short): 2e5 samples through the service's frame handler; flat memory, finite, PD, counters consistent."""

from __future__ import annotations

from service.faults.soak import soak


def test_soak_short_is_flat_finite_and_consistent():
    r = soak(200_000, check_every=10_000, warmup=60_000)
    assert r.nonfinite == 0
    assert r.not_pd == 0 and r.min_eig > 0.0
    assert all(r.consistent.values()), r.consistent
    assert r.counters["published"] > 0.99 * r.samples
    assert r.est_state_frames == r.counters["published"]
    assert r.growth_mb < 3.0, r.rss_mb
