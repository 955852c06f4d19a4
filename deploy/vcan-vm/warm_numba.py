"""Fill the numba cache for the vcan VM guest: call every compiled kernel the vcan tier uses once.

    NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=<cache>/rw/numba-generic python deploy/vcan-vm/warm_numba.py

run.py runs this on the host before boot (its default `--warm-numba` command) with the guest's
NUMBA_CPU_NAME / NUMBA_CACHE_DIR, so the emulated guest loads machine code instead of compiling
it (a cold compile there costs ~1 min per kernel module). numba compiles on the first call for
the argument types, so the workloads below are the tier's own paths at a few samples each:

- sim ECU + service in this process over a python-can `virtual` bus (lockstep, sensorless and
  sensored, classic and FD), for the induction machine (stf) and the PMSM (pmsm-ekf): plant,
  FOC, inverter, codec, input conversion, estimator `step`;
- the offline closed loop with the CAN path modelled (`fluxtrack.tools.demo.can_path_run`), which the
  tests compare the HIL runs with;
- `run_batch` of both estimators (`fluxtrack replay`).

Every part is tried on its own: one that fails (e.g. an API being changed) is reported and the
rest still runs. Exit status: the number of failed parts (0 = all warmed).
"""
from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from dataclasses import replace
from pathlib import Path

# run.py runs this with cwd = the repo under test (--repo); else the repo holding this file
REPO = Path.cwd() if (Path.cwd() / "service" / "runtime" / "loop.py").is_file() else Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

# (scenario, algorithm): the machines and estimators of tests/vcan
WORKLOADS = (("im-load-step", "stf"), ("pmsm-load-step", "pmsm-ekf"))
T_S = 1e-3      # the tier's sample period (types, not values, select the compiled code)
N_SAMPLES = 12  # enough to leave the IM estimator's INIT (published estimates flow back)


def _scenario(name: str):
    from fluxtrack.sim_ecu.scenario import load_scenario

    return replace(load_scenario(name), T_s=T_S).shortened(N_SAMPLES * T_S)


def closed_loop_over_virtual_bus(name: str, algorithm: str, fd: bool, feedback: str) -> None:
    """Service (thread) + SimEcu on a private virtual bus, as `fluxtrack demo --transport virtual`."""
    import tomllib

    import can

    from fluxtrack.runtime.loop import Service
    from fluxtrack.runtime.config import config_from_dict
    from fluxtrack.sim_ecu.ecu import EcuConfig, SimEcu
    from fluxtrack.sim_ecu.scenario import MACHINE_DIR

    sc = _scenario(name)
    machine = MACHINE_DIR / f"{sc.machine}.toml"
    channel = f"fluxtrack-warm-{os.getpid()}-{name}-{fd}-{feedback}"
    text = "\n".join([
        "[bus]", 'interface = "virtual"', f'channel = "{channel}"', f"fd = {'true' if fd else 'false'}", "",
        "[[drive]]", "id = 0", f'machine = "{machine}"', f'algorithm = "{algorithm}"', "",
        "[input]", f"T_s = {T_S!r}", "", "[zenoh]", "enabled = false", "",
        "[log]", 'level = "error"', "report_interval_s = 0.0", ""])
    cfg = config_from_dict(tomllib.loads(text), source="warm", base_dir=REPO)
    bus_kw = {"interface": "virtual", "channel": channel, "fd": fd}
    svc = Service(cfg, bus=can.Bus(**bus_kw), publishers=[])
    stop = threading.Event()
    svc.open()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    bus = can.Bus(**bus_kw)
    try:
        clock = "lockstep" if feedback == "sensorless" else "fast"
        settings = EcuConfig(clock=clock, feedback=feedback, fd=fd, batch=7 if fd and clock != "lockstep" else 1,
                               record=True)
        SimEcu(sc, bus, settings).run()
    finally:
        stop.set()
        th.join(10)
        svc.close()
        svc.bus.shutdown()
        bus.shutdown()


def offline_can_path(name: str, algorithm: str, fd: bool) -> None:
    from fluxtrack.tools.demo import can_path_run

    can_path_run(_scenario(name), algorithm, fd)


def batch_paths(name: str, algorithm: str) -> None:
    """`Estimator.run_batch` (what `fluxtrack replay` runs)."""
    import numpy as np

    from fluxtrack.core.signals import SampleBatch
    from fluxtrack.estimators.base import create

    sc = _scenario(name)
    est = create(algorithm, sc.params, T_S)
    n = N_SAMPLES
    try:
        est.run_batch(SampleBatch(t=np.arange(n) * T_S, i_s_ab=np.zeros((n, 2)), u_s_ab=np.zeros((n, 2))))
    finally:
        est.close()


def import_modules() -> None:
    """The command and test modules (no kernels): their .pyc files get written here, on the
    host, since the guest sees the repo read-only and would compile them in every process."""
    import importlib

    for name in ("fluxtrack.cli", "fluxtrack.runtime.serve", "fluxtrack.tools.demo", "fluxtrack.tools.replay", "fluxtrack.tools.samples_io",
                 "fluxtrack.tools.metrics", "fluxtrack.sim_ecu.cli", "fluxtrack.sim_ecu.ecu", "fluxtrack.dbc.codec"):
        importlib.import_module(name)


def main() -> int:
    parts = [("imports", import_modules)]
    for name, algo in WORKLOADS:
        for fd in (False, True):
            parts.append((f"{name} {algo} fd={fd} sensorless lockstep",
                          lambda n=name, a=algo, f=fd: closed_loop_over_virtual_bus(n, a, f, "sensorless")))
            parts.append((f"{name} {algo} fd={fd} offline CAN path", lambda n=name, a=algo, f=fd: offline_can_path(n, a, f)))
        parts.append((f"{name} {algo} fd=True sensored fast batch 7",
                      lambda n=name, a=algo: closed_loop_over_virtual_bus(n, a, True, "sensored")))
        parts.append((f"{name} {algo} run_batch", lambda n=name, a=algo: batch_paths(n, a)))
    failed = 0
    t_all = time.perf_counter()
    for label, fn in parts:
        t0 = time.perf_counter()
        try:
            fn()
            print(f"warm-numba: {label}: {time.perf_counter() - t0:.1f} s", flush=True)
        except Exception:  # report, keep warming the rest
            failed += 1
            print(f"warm-numba: {label}: FAILED\n{traceback.format_exc(limit=4)}", file=sys.stderr, flush=True)
    print(f"warm-numba: {len(parts) - failed}/{len(parts)} parts in {time.perf_counter() - t_all:.1f} s "
          f"(NUMBA_CPU_NAME={os.environ.get('NUMBA_CPU_NAME', '')!r}, "
          f"NUMBA_CACHE_DIR={os.environ.get('NUMBA_CACHE_DIR', '')!r})", flush=True)
    return failed


if __name__ == "__main__":
    sys.exit(main())
