"""Benchmarks of the simulated drive (called by `fluxtrack bench`; never a timed unit test).

Target: measure() + actuate() (FOC + inverter + RK4 plant) <= 20 us per sample, so the sim ECU
holds 10 kHz real time on one core.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from fluxtrack.sim_ecu.drive import N_MEAS, DriveSimulation
from fluxtrack.sim_ecu.plants import im as _im
from fluxtrack.sim_ecu.plants import pmsm as _pm
from fluxtrack.sim_ecu.scenario import load_scenario

SCENARIOS = {"induction": "im-stf-paper", "pmsm": "pmsm-inertia-paper"}


def _median_us(fn, n: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def bench_plant(n: int = 5000, repeats: int = 7) -> dict[str, float]:
    """Median microseconds per sample, per machine:

    `<type>_sample_us`: measure() (Measurement object) + actuate() (sensored);
    `<type>_sample_array_us`: measure_into(array) + actuate();
    `<type>_plant_step_us`: the RK4 plant kernel alone (one period, 4 sub-steps).
    """
    out: dict[str, float] = {}
    for mtype, name in SCENARIOS.items():
        sc = load_scenario(name)
        sim = DriveSimulation(sc)
        row = np.empty(N_MEAS)

        def objects(k, sim=sim):
            for _ in range(k):
                sim.measure()
                sim.actuate()

        def arrays(k, sim=sim, row=row):
            for _ in range(k):
                sim.measure_into(row)
                sim.actuate()

        objects(200)  # warm-up (numba dispatch, caches)
        out[f"{mtype}_sample_us"] = _median_us(objects, n, repeats)
        out[f"{mtype}_sample_array_us"] = _median_us(arrays, n, repeats)

        mod = _im if mtype == "induction" else _pm
        x = np.zeros(_im.N_STATES if mtype == "induction" else _pm.N_STATES)
        p = mod.param_vector(sc.params)
        u = np.array([10.0, 5.0, 0.0, 0.0])
        work = np.zeros((5, x.shape[0]))

        def plant(k, x=x, u=u, p=p, work=work, T_s=sc.T_s, mod=mod):
            for _ in range(k):
                mod.step(x, u, p, T_s, 4, False, work)

        plant(100)
        out[f"{mtype}_plant_step_us"] = _median_us(plant, n, repeats)
    return out


if __name__ == "__main__":
    for key, value in bench_plant().items():
        print(f"{key:28s} {value:7.2f} us")
