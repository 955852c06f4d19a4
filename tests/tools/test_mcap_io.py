"""MCAP from the tools, read back with the `mcap` reader message by message: `replay --out x.mcap`
equals the CSV output row by row; `monitor --mcap` holds what the zenoh publisher sent; a damaged
file is one clear error."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.publish import schemas
from fluxtrack.tools import mcap_io, replay, samples_io

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sample_csv(tmp_path_factory):
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import MACHINE_DIR, load_scenario

    sc = load_scenario("im-stf-paper").shortened(0.2)
    tr = run(sc)
    path = tmp_path_factory.mktemp("mcap") / "samples.csv"
    truth = {"w_M": tr.w_M, "psi_r_ab": tr.psi_r_ab, "tau_L": tr.tau_L}
    samples_io.write_samples_csv(path, tr.t, tr.i_s_ab, tr.u_s_ab, tr.w_M, truth)
    return path, MACHINE_DIR / f"{sc.machine}.toml"


def test_replay_out_mcap_equals_the_csv_output(sample_csv, tmp_path):
    path, machine = sample_csv
    replay.replay(path, machine, "stf", tmp_path / "est.csv")
    replay.replay(path, machine, "stf", tmp_path / "est.mcap", drive_id=5)
    csv = samples_io.read_estimates_csv(tmp_path / "est.csv")
    msgs = [m for m in mcap_io.read_messages(tmp_path / "est.mcap")]
    est = [(lt, m) for tp, sn, lt, _, m in msgs if tp == "/fluxtrack/5/estimate"]
    assert all(sn == schemas.name("estimate") for tp, sn, *_ in msgs if tp.endswith("/estimate"))
    assert len(est) == len(csv["t"]) > 1000
    for k, (lt, m) in enumerate(est):
        assert m["seq"] == k and m["drive"] == 5 and lt == round(csv["t"][k] * 1e9)
        assert m["t"] == csv["t"][k] and m["w_M"] == csv["w_M_hat"][k] and m["tau_L"] == csv["tau_L_hat"][k]
        assert m["psi_r_alpha"] == csv["psi_r_alpha_hat"][k] and m["theta_e"] == csv["theta_e_hat"][k]
        assert m["state"] == csv["state"][k]
        for f in ("w_M_err", "theta_e_err", "psi_r_err_pct", "tau_L_err"):
            v = csv[f][k]
            assert (m[f] is None and not math.isfinite(v)) or m[f] == v, (k, f)
    params = [m for tp, _, _, _, m in msgs if tp == "/fluxtrack/5/params"]
    assert len(params) == math.ceil(csv["t"][-1] / 0.1 + 1e-9) and params[0]["R_s"] == csv["R_s_hat"][0]
    # the column reader gives the same arrays
    cols = mcap_io.estimates_of(tmp_path / "est.mcap")[5]
    assert np.array_equal(cols["w_M"], csv["w_M_hat"]) and list(cols["state"]) == list(csv["state"])


def test_monitor_mcap_records_what_zenoh_carried(tmp_path):
    from fluxtrack.core.signals import Estimate, EstimatorState, SpeedReference
    from fluxtrack.runtime.publish.base import StatusSnapshot
    from fluxtrack.runtime.publish.zenoh_pub import ZenohPublisher
    from fluxtrack.runtime.zenoh_config import zenoh_config_from_dict
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    pub = ZenohPublisher(zenoh_config_from_dict({"listen": [f"tcp/127.0.0.1:{port}"], "batch_interval_s": 0.01,
                                                 "max_rate_hz": 0}), drives=(2,))
    base = Estimate(t=0.0, seq=0, w_M=0.0, w_m=0.0, theta_e=0.5, psi_r_ab=(0.3, 0.4), tau_L=1.0, R_s=1.5, L_s=0.1,
                    J=0.15, lam=1.0, nis=1.0, state=EstimatorState.VALID, speed_ref=SpeedReference.NONE)
    out = tmp_path / "mon.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "fluxtrack.cli", "monitor", "--connect", f"tcp/127.0.0.1:{port}",
                             "--json", "--interval", "0.05", "--mcap", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        # the monitor is subscribed once it reports drive 2 alive (liveliness with history)
        for line in proc.stdout:
            if '"alive": [2]' in line:
                break
        sent = []
        for k in range(300):
            e = replace(base, t=k * 1e-3, seq=k, w_M=10.0 + k, w_m=20.0 + 2 * k)
            pub.publish_estimate(2, e)
            sent.append(e)
            if k % 50 == 49:
                pub.flush()
        pub.publish_status(StatusSnapshot(2, 1.0, "valid", "stf", "none", {"frames_in": 300}))
        pub.flush()
        for line in proc.stdout:  # until the monitor has counted every sample
            if '"estimate_samples": 300' in line:
                break
        pub.close()
        for line in proc.stdout:
            if '"alive": []' in line:
                break
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        pub.close()
    msgs = list(mcap_io.read_messages(out))
    est = [(lt, m) for tp, _, lt, _, m in msgs if tp == "/fluxtrack/2/estimate"]
    assert [m["seq"] for _, m in est] == list(range(300))
    for (lt, m), e in zip(est, sent):
        assert m["w_M"] == e.w_M and m["t"] == e.t and lt == round(e.t * 1e9) and m["drive"] == 2
    status = [m for tp, _, _, _, m in msgs if tp == "/fluxtrack/2/status"]
    assert status[0]["counters"] == {"frames_in": 300} and status[0]["alive"] is True
    assert status[-1] == {"v": 1, "drive": 2, "state": "down", "alive": False}


def test_damaged_mcap_is_one_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00garbage" * 10)
    with pytest.raises(ConfigError, match=r"bad\.mcap: cannot read as MCAP"):
        list(mcap_io.read_messages(bad))
