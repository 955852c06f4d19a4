"""The offline scenario runner: errors before anything runs, report files, metrics consistent
with the arrays, sensorless feedback really closing the loop."""

import json
import math

import numpy as np
import pytest

from fluxtrack.tools import metrics as M
from fluxtrack.cli import main
from fluxtrack.tools.closed_loop import run_closed_loop
from fluxtrack.sim_ecu.scenario import load_scenario


@pytest.mark.parametrize("argv,message", [
    (["nope", "--compare", "ekf"], "unknown scenario 'nope'"),
    (["im-stf-paper", "--compare", "ekf,bogus"], "unknown algorithm 'bogus'"),
    (["im-stf-paper", "--compare", "pmsm-ekf"], "algorithm 'pmsm-ekf' is not for induction machines"),
    (["im-stf-paper", "--compare", "ekf", "--variant", "sensorless-comp"], "is for PMSM scenarios only"),
    (["pmsm-inertia-paper", "--compare", "pmsm-ekf", "--variant", "open"], "unknown variant 'open'"),
])
def test_bad_requests_fail_before_anything_runs(tmp_path, capsys, argv, message):
    out = tmp_path / "rep"
    assert main(["scenario", "run", *argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fluxtrack scenario: error:") and message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_list_names_the_scenarios(capsys):
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    assert "im-stf-paper" in out and "pmsm-inertia-paper" in out and "pmsm" in out


def test_report_files_and_metrics_agree_with_the_arrays(tmp_path, capsys):
    out = tmp_path / "rep"
    dur = 0.25
    assert main(["scenario", "run", "im-stf-paper", "--compare", "ekf,stf", "--variant", "sensored,sensorless",
                 "--duration", str(dur), "--out", str(out), "--no-progress"]) == 0
    for f in ("report.md", "metrics.json", "speed_sensored.png", "speed_sensorless.png", "flux_sensored.png"):
        assert (out / f).stat().st_size > 0, f
    assert (out / "speed_sensored.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / "metrics.json").read_text())
    assert [(r["algorithm"], r["variant"]) for r in doc["runs"]] == [
        ("ekf", "sensored"), ("stf", "sensored"), ("ekf", "sensorless"), ("stf", "sensorless")]
    # recompute one run directly (the runner is deterministic for a seed) and compare
    sc = load_scenario("im-stf-paper")
    r = run_closed_loop(sc, "stf", "sensorless", duration=dur)
    e_w = r.est.w_M - r.truth["w_M"]
    run = doc["runs"][3]
    all_row = run["segments"][0]
    assert all_row["segment"] == "all" and all_row["n"] == r.t.size == round(dur / sc.T_s)
    assert all_row["w_M_rms"] == pytest.approx(math.sqrt(np.mean(e_w**2)), rel=1e-12)
    assert all_row["w_M_max"] == pytest.approx(np.max(np.abs(e_w)), rel=1e-12)
    th = np.arctan2(r.truth["psi_r_ab"][:, 1], r.truth["psi_r_ab"][:, 0])  # IM: rotor-flux angle
    assert all_row["theta_e_rms"] == pytest.approx(M.rms(M.wrap_angle(r.est.theta_e - th)), rel=1e-12)
    mag, mag_hat = np.hypot(*r.truth["psi_r_ab"].T), np.hypot(*r.est.psi_r_ab.T)
    ok = mag >= M.MetricConfig().psi_floor
    assert all_row["psi_r_rms_pct"] == pytest.approx(
        math.sqrt(np.mean((100 * (mag_hat[ok] - mag[ok]) / mag[ok]) ** 2)), rel=1e-12)
    # segment "2 rad/s" = [0.5, 2.0] is beyond 0.25 s: dropped by Scenario.shortened
    assert [s["segment"] for s in run["segments"]] == ["all"]
    # the Markdown table carries the same number
    md = (out / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| stf | sensorless | all |"))
    assert row.split("|")[5].strip() == f"{all_row['w_M_rms']:.3f}"
    assert "| stf | sensorless | all |" in capsys.readouterr().out


def test_sensorless_feedback_changes_the_plant_and_compensation_feeds_tau_L(tmp_path):
    sc = load_scenario("pmsm-inertia-paper")
    a = run_closed_loop(sc, "pmsm-ekf", "sensored", duration=0.05)
    b = run_closed_loop(sc, "pmsm-ekf", "sensorless", duration=0.05)
    c = run_closed_loop(sc, "pmsm-ekf", "sensorless-comp", duration=0.05)
    # same noise seed, same first sample; the feedback path makes the trajectories differ
    assert np.array_equal(a.meas["i_s_ab"][0], b.meas["i_s_ab"][0])
    assert not np.array_equal(a.truth["w_M"], b.truth["w_M"])
    assert not np.array_equal(b.truth["w_M"], c.truth["w_M"])
    # the plant follows the reference either way (the loop is closed on the estimate)
    assert abs(b.truth["w_M"][-1] - a.truth["w_M"][-1]) < 0.2 * a.truth["w_M_ref"][-1]


def test_pmsm_paper_report_has_the_six_figures(tmp_path):
    out = tmp_path / "pm"
    assert main(["scenario", "run", "pmsm-inertia-paper", "--compare", "pmsm-ekf", "--variant",
                 "sensorless,sensorless-comp", "--duration", "0.45", "--out", str(out), "--no-progress"]) == 0
    md = (out / "report.md").read_text()
    assert "## The PMSM paper's figures" in md
    for key in ("speed_peak_rpm", "overshoot_pct", "settling_s", "max_speed_err_rpm", "load_step_speed_err_rpm",
                "max_theta_err_rad"):
        assert f"| {key} |" in md
    assert (out / "paper_figures.png").stat().st_size > 0
    assert (out / "errors_sensorless-comp.png").stat().st_size > 0
    doc = json.loads((out / "metrics.json").read_text())
    # the largest position error of the table is the metrics module's theta_e max of the run
    row = next(line for line in md.splitlines() if line.startswith("| max_theta_err_rad |"))
    ours_plain = float(row.split("|")[4])
    assert ours_plain == pytest.approx(doc["runs"][0]["segments"][0]["theta_e_max"], rel=1e-3)


def test_sensorless_plots_draw_each_algorithms_own_truth():
    """Sensorless, every algorithm closes the loop on its own estimate and drives its own plant
    trajectory: the plots must show each run's truth (one shared black line would show an
    estimate against another algorithm's plant); sensored runs share one truth line."""
    import matplotlib.pyplot as plt

    from fluxtrack.tools.scenario_report import _truth

    sc = load_scenario("pmsm-inertia-paper")
    # with compensation the two load observers feed the speed loop differently: two plants
    sensorless = [run_closed_loop(sc, a, "sensorless-comp", duration=0.05) for a in ("pmsm-ekf", "pmsm-ekf-mech")]
    sensored = [run_closed_loop(sc, a, "sensored", duration=0.05) for a in ("pmsm-ekf", "pmsm-ekf-mech")]
    assert not np.array_equal(sensorless[0].truth["w_M"], sensorless[1].truth["w_M"])
    fig, ax = plt.subplots(2, 1)
    try:
        colours = _truth(ax[0], sensorless, lambda r: r.truth["w_M"])
        assert [ln.get_label() for ln in ax[0].lines] == ["true (pmsm-ekf loop)", "true (pmsm-ekf-mech loop)"]
        for ln, r in zip(ax[0].lines, sensorless):
            assert np.array_equal(ln.get_ydata(), r.truth["w_M"])
        assert colours == ["C0", "C1"]
        assert _truth(ax[1], sensored, lambda r: r.truth["w_M"]) == [None, None]
        assert [ln.get_label() for ln in ax[1].lines] == ["true"]
    finally:
        plt.close(fig)
