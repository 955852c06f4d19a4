"""Soak (short): 2e5 samples of one continuous trajectory through the service's frame handler:
no alarm, reset or fallback; flat memory, finite and accurate, P PD and bounded, counters consistent."""

from __future__ import annotations

import numpy as np

from fluxtrack.sim_ecu.drive import MEAS_FIELDS, measurement_blocks, run
from fluxtrack.tools.faults.soak import LOAD_PERIOD_S, soak, soak_scenario


def test_soak_short_is_one_continuous_trajectory_tracked_throughout():
    n = 200_000  # 20 s of sample time: 5 load steps on and off, never a wrap
    r = soak(n, check_every=10_000, warmup=60_000)
    assert r.nonfinite == 0
    assert r.not_pd == 0 and r.min_eig > 0.0
    assert r.max_eig < 1e3, r.max_eig  # bounded: no direction of P grows without limit
    assert all(r.consistent.values()), r.consistent
    h = r.health
    assert h["alarms"] == h["resets"] == h["fallbacks"] == h["faults"] == 0, h
    assert r.counters["resets"] == 0 and r.counters["samples_lost"] == 0
    # everything after convergence goes out valid; the speed error stays small at 50 rad/s
    assert r.counters["published"] > 0.95 * r.samples
    assert r.est_state_frames == r.counters["published"]
    assert r.max_w_err < 1.0, r.max_w_err
    assert r.growth_mb < 3.0, r.rss_mb


def test_soak_trajectory_is_continuous_and_equals_the_plant_run():
    # the block generator gives the same samples as the whole-array run, across block boundaries,
    # and the load step repeats every LOAD_PERIOD_S without restarting the plant
    sc = soak_scenario(int(round(2 * LOAD_PERIOD_S / 1e-4)))
    tr = run(sc)
    rows = np.concatenate([b.copy() for b in measurement_blocks(sc, block=5000)])
    col = {name: i for i, name in enumerate(MEAS_FIELDS)}
    assert rows.shape[0] == len(tr)
    for name, ref in (("i_alpha", tr.i_s_ab[:, 0]), ("u_beta", tr.u_s_ab[:, 1]), ("w_M", tr.w_M), ("tau_L", tr.tau_L)):
        assert np.array_equal(rows[:, col[name]], ref), name
    t = rows[:, col["t"]]
    assert np.allclose(np.diff(t), sc.T_s)
    on = (t % LOAD_PERIOD_S >= 1.6) & (t % LOAD_PERIOD_S < 2.9)
    assert np.all(tr.tau_L[on] > 15.0) and np.all(np.abs(tr.tau_L[(t % LOAD_PERIOD_S > 3.1) & (t > 1.0)]) < 5.0)
