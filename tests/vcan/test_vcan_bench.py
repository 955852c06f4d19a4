"""The service bench on SocketCAN (`fluxtrack.tools.bench.service.bench_service(transport=
"socketcan")`): `fluxtrack serve` minimal and shipped, the fast-path echo and python-can's bare
echo, one after another on vcan0 with the same feeder in the same run; the figures go to the
JSON file `fluxtrack bench` merges (`vcan_json_path()`). The test checks what makes the figures
count -- every run clean (every sample acknowledged, none lost or rejected), estimates out --
never a speed target
(those live in `fluxtrack bench`). In the emulated VM absolute rates are ~20x below a real
host's; the ratios are from the same run."""
from __future__ import annotations

import json
import math
import os
import time

import pytest

can = pytest.importorskip("can")

pytestmark = pytest.mark.vcan


def test_service_bench_on_vcan_writes_the_figures(vcan_channel, time_scale):
    from fluxtrack.tools.bench.service import bench_service
    from fluxtrack.tools.bench.suite import vcan_json_path

    n = int(os.environ.get("FLUXTRACK_VCAN_BENCH_N") or (3000 if time_scale > 1 else 20000))
    repeats = int(os.environ.get("FLUXTRACK_VCAN_BENCH_REPEATS") or (1 if time_scale > 1 else 3))
    r = bench_service(n=n, repeats=repeats, transport="socketcan", channel=vcan_channel,
                      parts=("minimal", "shipped", "echo"), open_loop_s=0.0)
    assert r["service_runs_failed"] == {} and r["samples_lost"] == 0, r
    # an estimate for every sample: the feeder announces lockstep (DRIVE_STATUS), so no pause of
    # the emulated VM is judged a silence of the drive (before, without it, such pauses reset the
    # filter and a loaded run sent 0.0 EST_STATE per sample; on the host 0.99-1.0)
    assert r["service_est_state_per_sample"] > 0.95
    for k in ("service_samples_per_s", "service_shipped_samples_per_s", "echo_samples_per_s",
              "fast_echo_samples_per_s", "throughput_vs_echo", "service_vs_fast_echo", "shipped_vs_fast_echo"):
        assert math.isfinite(r[k]) and r[k] > 0, (k, r[k])
    fig = {
        "vcan_service_samples_per_s": r["service_samples_per_s"],
        "vcan_service_vs_python_can_echo": r["throughput_vs_echo"],
        "vcan_service_vs_fast_echo": r["service_vs_fast_echo"],
        "vcan_service_shipped_samples_per_s": r["service_shipped_samples_per_s"],
        "vcan_shipped_vs_fast_echo": r["shipped_vs_fast_echo"],
        "vcan_python_can_echo_samples_per_s": r["echo_samples_per_s"],
        "vcan_fast_echo_samples_per_s": r["fast_echo_samples_per_s"],
        "vcan_shipped_pso_rounds": r["service_shipped_pso_rounds"],
        "vcan_est_state_per_sample": r["service_est_state_per_sample"],
        "vcan_cpu_us_per_sample": {"service": r["service_cpu_us_per_sample"],
                                   "shipped": r["service_shipped_cpu_us_per_sample"],
                                   "python_can_echo": r["echo_cpu_us_per_sample"],
                                   "fast_echo": r["fast_echo_cpu_us_per_sample"]},
        "vcan_loadavg": r["loadavg"],
        "vcan_where": ("QEMU VM (TCG emulation, ~20x slower than the host)"
                       if os.environ.get("FLUXTRACK_IN_VCAN_VM") == "1" else f"host vcan ({vcan_channel})"),
        "vcan_n": n, "vcan_repeats": repeats,
        "vcan_measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out = vcan_json_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(fig, indent=1))
    tmp.replace(out)
    assert json.loads(out.read_text())["vcan_service_samples_per_s"] == r["service_samples_per_s"]
