"""fluxtrack on a simulator it has never seen (motulator 0.5, `fluxtrack.tools.independent_check`):
its drive, its closed loop, its observer; fluxtrack only reads the record through `replay`."""

from __future__ import annotations

import numpy as np
import pytest

from fluxtrack.tools import independent_check as IC
from fluxtrack.tools.replay import replay


@pytest.fixture(scope="module")
def right(tmp_path_factory):
    """motulator's own parameter estimates for both observers, 1.5 s (start, 0.5 pu, rated load)."""
    out = tmp_path_factory.mktemp("right")
    run = IC.simulate(seed=1, right_file=True, t_stop=1.5)
    IC.write_samples(run, out / "samples.csv")
    (out / "machine.toml").write_text(IC.machine_toml(run))
    return run, out


def _ekf_rms(out, samples="samples.csv"):
    est, rec, _ = replay(str(out / samples), str(out / "machine.toml"), "ekf", str(out / "est.csv"))
    return IC.speed_rms(est.t, est.w_M, rec.truth["w_M"])


def test_fluxtrack_follows_a_foreign_drive_through_the_replay_path(right):
    """The record's conventions (current at t_k, the mean voltage over the period before it from
    the duty ratios two samples back, amplitude-invariant Clarke, the inverse-Gamma file as a
    T-model) are the ones fluxtrack assumes: at speed, unloaded and loaded, its error is below
    0.5 % of the speed, and the voltage one sample late or early makes it at least 2.5x worse
    (measured 2.9-3.7x)."""
    run, out = right
    rms = _ekf_rms(out)
    w = float(np.mean(np.abs(run.w_M[(run.t >= 0.4) & (run.t < 0.75)])))  # ~78 rad/s
    steady = ("0.5 pu unloaded", "0.5 pu rated load")
    assert all(rms[s] < 0.005 * w for s in steady), rms
    shifted = {
        "late": IC.OtherRun(run.t[1:], run.i_s_ab[1:], run.u_s_ab[:-1], run.w_M[1:], run.w_M_obs[1:], run.file, run.rating),
        "early": IC.OtherRun(run.t[:-1], run.i_s_ab[:-1], run.u_s_ab[1:], run.w_M[:-1], run.w_M_obs[:-1], run.file, run.rating),
    }
    for name, r in shifted.items():
        IC.write_samples(r, out / f"{name}.csv")
        other = _ekf_rms(out, f"{name}.csv")
        assert all(other[s] > 2.5 * rms[s] for s in steady), (name, other, rms)


def test_with_a_wrong_parameter_file_fluxtrack_beats_the_simulators_own_observer(tmp_path):
    """Issue 11's independent check: both observers given R_s x1.25, R_R x0.8, L_M x0.9 and 0.3 %
    current noise: fluxtrack's overall speed RMS at most 0.8x motulator's own observer's."""
    table = IC.check(tmp_path, algorithms=("ekf",), seed=2)
    ours, theirs = table["ekf"], table["motulator observer"]
    assert ours["all"] <= 0.8 * theirs["all"], IC.markdown(table)
    assert all(np.isfinite(v) for v in ours.values())
    # what a person reads: the table as written, and the plot of the speeds and their errors
    assert (tmp_path / "report.md").read_text().strip() == IC.markdown(table)
    assert (tmp_path / "speed.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
