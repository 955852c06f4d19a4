"""What the service records (`serve --record FILE.log`, candump format, every received frame)
replays offline (`fluxtrack replay`) to the estimates it published.

The service's own estimates are those its ECU received: EST_STATE per sample in the ECU's
record (`two_drive_run`, classic CAN, both machines), and EST_STATE_FD rows captured by the
test (`fd_run`, CAN FD batches of 7). Replay and service must agree within the quantisation of
the frame the estimate travelled in (half an LSB, read from the DBC: EST_STATE W_M 0.002 rad/s,
THETA_E 1e-4 rad, PSI_R 0.8 mWb since SAMPLE_COUNTER took its top nibble; EST_STATE_FD W_M
1e-6 rad/s, PSI_R 0.05 mWb), on exactly the samples the service published."""
from __future__ import annotations

import math

import cantools
import numpy as np
import pytest

from fluxtrack.dbc import DBC_DIR

pytestmark = pytest.mark.vcan


def _lsb(dbc: str, message: str) -> tuple[float, float, float]:
    """(W_M, THETA_E, PSI_R) scale of a message in the shipped DBC (FD rows: the first row's)."""
    msg = cantools.database.load_file(DBC_DIR / dbc).get_message_by_name(message)
    scale = {s.name.rstrip("0123456789_"): s.scale for s in msg.signals}
    return scale["W_M"], scale["THETA_E"], scale["PSI_R"]


LSB = {False: _lsb("fluxtrack.dbc", "EST_STATE"), True: _lsb("fluxtrack_fd.dbc", "EST_STATE_FD")}  # per fd


def _replay(log, machine_file, algorithm, out, drive_id):
    from fluxtrack.cli import main
    from fluxtrack.tools.samples_io import read_estimates_csv

    rc = main(["replay", str(log), "--params", str(machine_file), "--algorithm", algorithm, "--out", str(out),
               "--drive-id", str(drive_id)])
    assert rc == 0
    return read_estimates_csv(out)


def _check(rep, published: np.ndarray, n: int, fd: bool):
    """published: [n, 3] (w_M, theta_e, psi_r) the service sent, NaN where it sent nothing."""
    assert len(rep["t"]) == n
    sent = np.isfinite(published[:, 0])
    assert sent.sum() > 0.9 * n
    # the service publishes exactly while converging/valid: the replayed states say the same
    assert np.array_equal(np.isin(rep["state"], ["converging", "valid"]), sent)
    w_lsb, th_lsb, psi_lsb = LSB[fd]
    dw = np.abs(rep["w_M_hat"][sent] - published[sent, 0])
    dth = np.abs(np.angle(np.exp(1j * (rep["theta_e_hat"][sent] - published[sent, 1]))))
    psi = np.hypot(rep["psi_r_alpha_hat"], rep["psi_r_beta_hat"])[sent]
    dpsi = np.abs(psi - published[sent, 2])
    tol = 1e-9
    assert dw.max() <= w_lsb / 2 + tol, dw.max()
    assert dth.max() <= th_lsb / 2 + tol, dth.max()
    assert dpsi.max() <= psi_lsb / 2 + tol, dpsi.max()


@pytest.mark.parametrize("d", [0, 1], ids=["induction-stf", "pmsm-ekf"])
def test_classic_log_replays_to_the_published_estimates(two_drive_run, d, tmp_path):
    r = two_drive_run.drives[d]
    n = r.plan.scenario.n_samples
    rep = _replay(r.can_log, r.machine_file, r.plan.algorithm, tmp_path / "est.csv", d)
    _check(rep, r.record.est, n, fd=False)


def test_fd_log_replays_to_the_published_estimates(fd_run, tmp_path):
    r = fd_run.drive
    n = r.plan.scenario.n_samples
    rep = _replay(r.can_log, r.machine_file, r.plan.algorithm, tmp_path / "est.csv", 0)
    published = np.full((n, 3), math.nan)
    for k, row in fd_run.est_rows.items():
        published[k] = row
    _check(rep, published, n, fd=True)
