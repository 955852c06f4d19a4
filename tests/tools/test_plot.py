"""`fluxtrack plot`: the PNG exists, is the demo's figure, and the series it plots are the file's
(estimates CSV, MCAP, an MF4 CAN log replayed) -- checked value by value."""

from __future__ import annotations

import can
import numpy as np
import pytest

from fluxtrack.cli import main
from fluxtrack.tools import plot, replay, samples_io


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from fluxtrack.sim_ecu.drive import run
    from fluxtrack.sim_ecu.scenario import MACHINE_DIR, load_scenario

    sc = load_scenario("im-stf-paper").shortened(0.2)
    tr = run(sc)
    d = tmp_path_factory.mktemp("plot")
    csv = d / "samples.csv"
    samples_io.write_samples_csv(csv, tr.t, tr.i_s_ab, tr.u_s_ab, tr.w_M, {"w_M": tr.w_M, "psi_r_ab": tr.psi_r_ab})
    return d, csv, MACHINE_DIR / f"{sc.machine}.toml", tr


def _png_shape(path):
    import matplotlib.image

    return matplotlib.image.imread(str(path)).shape


def test_plot_of_an_estimates_csv_draws_its_columns(sim, tmp_path):
    d, csv, machine, _ = sim
    est_csv = tmp_path / "est.csv"
    replay.replay(csv, machine, "stf", est_csv)
    cols = samples_io.read_estimates_csv(est_csv)
    [(drive, s)] = plot.load(est_csv, progress=False)
    out = tmp_path / "est-speed.png"
    drawn = plot.speed_figure(s, out)
    assert _png_shape(out)[:2] == (880, 990)  # 9 x 8 in at 110 dpi, like the demo's
    assert np.array_equal(drawn["w_M estimate"][0], cols["t"]) and np.array_equal(drawn["w_M estimate"][1], cols["w_M_hat"])
    assert np.array_equal(drawn["speed error (rad/s)"][1], cols["w_M_err"])
    assert np.array_equal(drawn["angle error (rad)"][1], cols["theta_e_err"])
    assert np.array_equal(drawn["flux error (%)"][1], cols["psi_r_err_pct"], equal_nan=True)
    assert np.allclose(drawn["w_M (plant)"][1], cols["w_M_hat"] - cols["w_M_err"], atol=1e-12)
    # the command: same file name rule, one line per figure
    assert main(["plot", str(est_csv), "--out", str(tmp_path / "cmd"), "--no-progress"]) == 0
    assert _png_shape(tmp_path / "cmd" / "est-speed.png") == _png_shape(out)


def test_plot_of_an_mcap_draws_the_same_series_as_its_csv(sim, tmp_path):
    d, csv, machine, _ = sim
    replay.replay(csv, machine, "stf", tmp_path / "est.csv")
    replay.replay(csv, machine, "stf", tmp_path / "est.mcap", drive_id=4)
    [(_, a)] = plot.load(tmp_path / "est.csv", progress=False)
    [(drive, b)] = plot.load(tmp_path / "est.mcap", progress=False)
    assert drive == 4
    da, db = plot.speed_figure(a, tmp_path / "a.png"), plot.speed_figure(b, tmp_path / "b.png")
    assert set(da) == set(db)
    for k in da:
        assert np.array_equal(da[k][0], db[k][0]) and np.array_equal(da[k][1], db[k][1], equal_nan=True), k


def test_plot_of_an_mf4_can_log_replays_it(sim, tmp_path):
    from fluxtrack.dbc.codec import Codec
    from fluxtrack.core.transforms import inverse_clarke

    d, _, machine, tr = sim
    codec = Codec.load(0)
    enc_s, enc_e, enc_t = (codec.encoder(n) for n in ("DRIVE_SAMPLE", "DRIVE_ENCODER", "SIM_TRUTH"))
    i_al, i_be = tr.i_s_ab[:, 0], tr.i_s_ab[:, 1]
    log = tmp_path / "session.mf4"
    with can.Logger(str(log)) as w:
        for k in range(len(tr.t)):
            ts = 1000.0 + k * 1e-4
            i_a, i_b = inverse_clarke(i_al[k], i_be[k])
            for fid, data in ((enc_s.frame_id, enc_s.encode(i_a, i_b, tr.u_s_ab[k, 0], tr.u_s_ab[k, 1])),
                              (enc_e.frame_id, enc_e.encode(tr.w_M[k], 0.0)),
                              (enc_t.frame_id, enc_t.encode(tr.psi_r_ab[k, 0], tr.psi_r_ab[k, 1], 0.0, 0.0))):
                w.on_message_received(can.Message(timestamp=ts, arbitration_id=fid, data=data, is_extended_id=False))
    [(drive, s)] = plot.load(log, params=str(machine), algorithm="stf", progress=False)
    est, rec, _ = replay.replay(log, machine, "stf", tmp_path / "est.csv")
    cols = samples_io.read_estimates_csv(tmp_path / "est.csv")
    drawn = plot.speed_figure(s, tmp_path / "mf4.png")
    assert np.array_equal(drawn["w_M estimate"][1], est.w_M) and len(est.w_M) == len(tr.t)
    assert np.array_equal(drawn["speed error (rad/s)"][1], cols["w_M_err"])   # truth: the log's encoder
    assert np.array_equal(drawn["flux error (%)"][1], cols["psi_r_err_pct"], equal_nan=True)  # SIM_TRUTH flux
    assert np.sqrt(np.mean(cols["w_M_err"][-500:] ** 2)) < 1.0  # and it is the estimate of this drive


def test_plot_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "samples.csv"
    bad.write_text("t,i_a,i_b,u_alpha,u_beta\n0,1,2,3,4\n")
    assert main(["plot", str(bad), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an estimates CSV" in err[0]
    assert main(["plot", str(tmp_path / "nope.mcap")]) == 2
    assert "file not found" in capsys.readouterr().err
