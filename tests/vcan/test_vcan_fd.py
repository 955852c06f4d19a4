"""CAN FD on vcan0 (mtu 72) between processes (`fd_run`, conftest.py): `fluxtrack sim-ecu --fd
--batch 7` sends DRIVE_SAMPLE_FD frames of 7 samples (clock realtime at T_s = 1 ms, sensored
feedback), `fluxtrack serve --fd` answers each with EST_STATE_FD rows; induction machine, stf."""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.vcan

W_ERR_MAX = 3.0  # rad/s after 0.1 s (as tests/vcan/test_vcan_loop.py)


def test_fd_frames_both_ways(fd_run):
    r = fd_run.drive
    n = r.plan.scenario.n_samples
    e, c = r.ecu, r.counters
    assert e["fd"] is True and e["batch"] == 7 and e["samples"] == n and e["send_errors"] == 0
    n_fd = -(-n // 7)  # 300 samples: 42 frames of 7 and one of 6
    assert fd_run.sample_frames == n_fd
    # the service decoded every FD batch (frames_in: + DRIVE_ENCODER per batch + DRIVE_STATUS)
    assert c["samples"] == n and c["samples_lost"] == 0 and c["e2e_errors"] == 0 and c["rejected"] == 0
    assert c["frames_in"] == e["frames"] - n_fd  # SIM_TRUTH once per batch: kept out by the kernel
    # EST_STATE_FD: 64-byte FD frames with bit rate switch, consecutive rows, every published estimate
    assert all(m.is_fd and m.bitrate_switch and len(m.data) == 64 for m in fd_run.est_frames)
    seqs = sorted(fd_run.est_rows)
    assert seqs == list(range(seqs[0], n)) and len(seqs) == c["published"]
    assert len(fd_run.est_frames) <= -(-len(seqs) // 7) + 1  # batched, not one frame per row
    assert max(len(_rows(m)) for m in fd_run.est_frames) == 7
    assert seqs[0] < n // 10  # the STF's INIT samples only


def _rows(m):
    from fluxtrack.dbc.codec import Codec

    return Codec.load(0).receiver().decode(m.arbitration_id, bytes(m.data), True).rows


def test_fd_estimates_converge(fd_run):
    from fluxtrack.tools.demo import hil_signals

    r = fd_run.drive
    t, _, truth, _ = hil_signals(r.record, "induction")
    k = np.array(sorted(fd_run.est_rows))
    w = np.array([fd_run.est_rows[i][0] for i in k])
    late = t[k] >= 0.1
    err = w[late] - truth["w_M"][k][late]
    assert late.sum() >= 190 and np.max(np.abs(err)) <= W_ERR_MAX, np.max(np.abs(err))
