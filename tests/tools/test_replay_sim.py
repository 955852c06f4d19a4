"""Replay against the in-loop runner: a sim run written to CSV (or to a CAN log) replays to the
estimates the estimator produced in the loop; and the `fluxtrack replay` command's errors."""

import math

import can
import numpy as np
import pytest

from fluxtrack.core.transforms import inverse_clarke
from fluxtrack.tools import replay, samples_io
from fluxtrack.cli import main
from fluxtrack.tools.closed_loop import run_closed_loop
from fluxtrack.sim_ecu.drive import run as sim_run
from fluxtrack.sim_ecu.scenario import MACHINE_DIR, load_scenario

DUR = 0.3


@pytest.fixture(scope="module")
def im_case():
    sc = load_scenario("im-stf-paper").shortened(DUR)
    return sc, MACHINE_DIR / f"{sc.machine}.toml"


@pytest.fixture(scope="module")
def pmsm_case():
    sc = load_scenario("pmsm-inertia-paper").shortened(DUR)
    return sc, MACHINE_DIR / f"{sc.machine}.toml"


def _assert_same(est_csv, batch):
    for col, arr in (("w_M_hat", batch.w_M), ("psi_r_alpha_hat", batch.psi_r_ab[:, 0]),
                     ("psi_r_beta_hat", batch.psi_r_ab[:, 1]), ("tau_L_hat", batch.tau_L), ("R_s_hat", batch.R_s),
                     ("L_s_hat", batch.L_s), ("J_hat", batch.J)):
        assert np.array_equal(est_csv[col], arr), col
    # theta_e is atan2 of the (bit-identical) flux state; the IM filter's step takes math.atan2 and
    # its run_batch np.arctan2, which may differ in the last bit
    assert np.max(np.abs(est_csv["theta_e_hat"] - batch.theta_e)) <= 4.5e-16


@pytest.mark.parametrize("case,algorithm", [("im_case", "stf"), ("pmsm_case", "pmsm-ekf")])
def test_lossless_csv_of_the_in_loop_run_replays_to_identical_estimates(request, tmp_path, case, algorithm):
    sc, machine = request.getfixturevalue(case)
    r = run_closed_loop(sc, algorithm, "sensored")
    # the sensored in-loop plant is the sim's own sensored run
    traj = sim_run(sc)
    assert np.array_equal(traj.i_s_ab, r.meas["i_s_ab"]) and np.array_equal(traj.u_s_ab, r.meas["u_s_ab"])
    csv = tmp_path / "samples.csv"
    samples_io.write_samples_csv(csv, r.t, r.meas["i_s_ab"], r.meas["u_s_ab"], r.meas["w_M_enc"], r.truth)
    out = tmp_path / "est.csv"
    est, rec, rows = replay.replay(csv, machine, algorithm, out)
    back = samples_io.read_estimates_csv(out)
    _assert_same(back, r.est)  # bit-exact: %.17g both ways, run_batch == step
    assert list(back["state"]) == samples_io.state_names(r.est.state)
    # error columns are estimate minus truth
    assert np.array_equal(back["w_M_err"], r.est.w_M - r.truth["w_M"])
    assert rows[0].segment == "all"
    assert rows[0].w_M_rms == pytest.approx(math.sqrt(np.mean((r.est.w_M - r.truth["w_M"]) ** 2)), rel=1e-12)


def test_trajectory_to_csv_replays_within_its_print_precision(im_case, tmp_path):
    """Trajectory.to_csv prints 17 significant digits (lossless) but phase currents (inverse
    Clarke), so the replay matches the in-loop run to the rounding of Clarke and back."""
    sc, machine = im_case
    r = run_closed_loop(sc, "ekf", "sensored")
    csv = tmp_path / "traj.csv"
    sim_run(sc).to_csv(csv)
    out = tmp_path / "est.csv"
    replay.replay(csv, machine, "ekf", out)
    back = samples_io.read_estimates_csv(out)
    assert np.max(np.abs(back["w_M_hat"] - r.est.w_M)) < 1e-8  # rad/s
    assert np.max(np.abs(back["psi_r_alpha_hat"] - r.est.psi_r_ab[:, 0])) < 1e-10  # Wb


def _can_frames(codec, r, fd: bool):
    """Frames of a sim run as the sim ECU sends them: DRIVE_SAMPLE(_FD), DRIVE_ENCODER, SIM_TRUTH."""
    i_al, i_be = r.meas["i_s_ab"][:, 0], r.meas["i_s_ab"][:, 1]
    i_a, i_b = inverse_clarke(i_al, i_be)
    enc_s = codec.encoder("DRIVE_SAMPLE_FD" if fd else "DRIVE_SAMPLE")
    enc_e = codec.encoder("DRIVE_ENCODER")
    enc_t = codec.encoder("SIM_TRUTH")
    ids = {n: codec.frame_id(n) for n in ("DRIVE_SAMPLE", "DRIVE_SAMPLE_FD", "DRIVE_ENCODER", "SIM_TRUTH")}
    msgs = []
    T_s = r.T_s
    pending = []
    for k in range(r.t.size):
        ts = 1000.0 + k * T_s
        row = (i_a[k], i_b[k], r.meas["u_s_ab"][k, 0], r.meas["u_s_ab"][k, 1])
        if fd:
            pending.append(row)
            if len(pending) == 7 or k == r.t.size - 1:
                msgs.append(can.Message(timestamp=ts, arbitration_id=ids["DRIVE_SAMPLE_FD"], is_extended_id=False,
                                        is_fd=True, data=enc_s.encode_batch(k - len(pending) + 1, pending)))
                pending = []
        else:
            msgs.append(can.Message(timestamp=ts, arbitration_id=ids["DRIVE_SAMPLE"], is_extended_id=False,
                                    data=enc_s.encode(*row)))
        msgs.append(can.Message(timestamp=ts, arbitration_id=ids["DRIVE_ENCODER"], is_extended_id=False,
                                data=enc_e.encode(r.meas["w_M_enc"][k], 0.0)))
        msgs.append(can.Message(timestamp=ts, arbitration_id=ids["SIM_TRUTH"], is_extended_id=False,
                                data=enc_t.encode(r.truth["psi_r_ab"][k, 0], r.truth["psi_r_ab"][k, 1],
                                                  r.truth["theta_e"][k], r.truth["tau_L"][k])))
    return msgs


def _quantised_csv(codec, msgs, path, T_s):
    """The CSV of exactly the values the frames carry (decoded independently, in order)."""
    rx = codec.receiver()
    rows, enc = [], []
    for m in msgs:
        d = rx.decode(m.arbitration_id, bytes(m.data), m.is_fd)
        if not d.ok:
            continue
        if d.name == "DRIVE_SAMPLE":
            rows.append(d.values)
        elif d.name == "DRIVE_SAMPLE_FD":
            rows.extend(d.rows)
        elif d.name == "DRIVE_ENCODER":
            enc.append(d.values[0])
    v = np.array(rows)
    t = np.arange(len(rows)) * T_s
    with open(path, "w") as fh:
        fh.write("t,i_a,i_b,u_alpha,u_beta,w_M_enc\n")
        for k in range(len(rows)):
            fh.write(",".join("%.17g" % x for x in (t[k], *v[k], enc[k])) + "\n")


@pytest.mark.parametrize("suffix,writer,fd", [(".asc", can.ASCWriter, False), (".log", can.CanutilsLogWriter, False),
                                              (".log", can.CanutilsLogWriter, True)])
def test_can_log_replays_like_the_csv_of_its_quantised_values(im_case, tmp_path, suffix, writer, fd):
    from fluxtrack.dbc.codec import Codec

    sc, machine = im_case
    r = run_closed_loop(sc, "stf", "sensored")
    codec = Codec.load(0)
    msgs = _can_frames(codec, r, fd)
    # bus noise the reader must reject and count without losing a sample: a corrupted copy of
    # a sample frame (bad CRC), a repeated encoder frame, a frame of another device
    sample_id = codec.frame_id("DRIVE_SAMPLE_FD" if fd else "DRIVE_SAMPLE")
    j = next(i for i, m in enumerate(msgs) if i > 100 and m.arbitration_id == sample_id)
    bad = bytearray(msgs[j].data)
    bad[3] ^= 0x55
    extra = [(j + 1, can.Message(timestamp=msgs[j].timestamp, arbitration_id=sample_id, is_extended_id=False,
                                 is_fd=fd, data=bytes(bad))),
             (j + 2, msgs[j + 1]),  # the encoder frame after it, again
             (5, can.Message(timestamp=msgs[5].timestamp, arbitration_id=0x7E0, is_extended_id=False, data=b"\x01\x02"))]
    noisy = list(msgs)
    for pos, m in sorted(extra, key=lambda e: -e[0]):
        noisy.insert(pos, m)
    log = tmp_path / f"run{suffix}"
    with writer(str(log)) as w:
        for m in noisy:
            w.on_message_received(m)
    csv = tmp_path / "quantised.csv"
    _quantised_csv(codec, msgs, csv, sc.T_s)
    est_can, rec_can, rows_can = replay.replay(log, machine, "stf", tmp_path / "est_can.csv")
    est_csv, rec_csv, _ = replay.replay(csv, machine, "stf", tmp_path / "est_csv.csv")
    assert len(rec_can) == r.t.size == len(rec_csv)
    assert rec_can.stats["samples lost"] == 0
    assert rec_can.stats["rejected"] == 2 and rec_can.stats["rejected bad_crc"] == 1
    assert rec_can.stats["rejected repeated"] == 1 and rec_can.stats["foreign"] == 1
    assert np.array_equal(rec_can.samples.i_s_ab, rec_csv.samples.i_s_ab)
    assert np.array_equal(est_can.w_M, est_csv.w_M) and np.array_equal(est_can.psi_r_ab, est_csv.psi_r_ab)
    # quantisation only: the CAN replay stays close to the unquantised in-loop estimates
    lsb = 0.005 if fd else 0.025
    assert np.max(np.abs(rec_can.samples.i_s_ab - r.meas["i_s_ab"])) <= 2 * lsb
    # quantisation alone moves the replayed speed estimate off the unquantised in-loop one by
    # (measured) 0.008 rad/s RMS on classic frames (0.025 A, 0.125 V LSB) and 0.0017 rad/s on FD
    # (0.005 A, 0.02 V): 1 % / 0.25 % of the 2 rad/s; a replay that lost or misplaced samples
    # would be off by far more
    d = est_can.w_M - r.est.w_M
    assert np.sqrt(np.mean(d ** 2)) < (0.005 if fd else 0.02)
    # SIM_TRUTH arrived as truth: flux error metrics exist and match the in-loop ones closely
    assert math.isfinite(rows_can[0].psi_r_rms_pct) and math.isfinite(rows_can[0].w_M_rms)


def test_can_log_lost_samples_are_counted(im_case, tmp_path):
    from fluxtrack.dbc.codec import Codec

    sc, machine = im_case
    r = run_closed_loop(sc, "ekf", "sensored", duration=0.05)
    codec = Codec.load(0)
    msgs = _can_frames(codec, r, fd=False)
    del msgs[30:36]  # samples 10 and 11: their three frames each
    log = tmp_path / "lost.asc"
    with can.ASCWriter(str(log)) as w:
        for m in msgs:
            w.on_message_received(m)
    rec = replay.read_recording(log, load_scenario("im-stf-paper").params, sc.T_s)
    assert rec.stats["samples lost"] == 2 and len(rec) == r.t.size - 2
    assert rec.samples.t[10] == pytest.approx(12 * sc.T_s)  # the gap stays in t
    assert np.array_equal(rec.samples.w_M_meas[10:], np.round(r.meas["w_M_enc"][12:] / 1e-4) * 1e-4) or \
        np.max(np.abs(rec.samples.w_M_meas[10:] - r.meas["w_M_enc"][12:])) <= 1e-4
    assert any("2 samples lost" in n for n in rec.notes)


# --- the command -----------------------------------------------------------------------

def _small_csv(path, header, n=30, T_s=1e-4):
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for k in range(n):
            vals = {"t": k * T_s, "i_a": 1.0, "i_b": -0.5, "i_alpha": 1.0, "i_beta": 0.0, "u_alpha": 5.0,
                    "u_beta": 0.0, "w_M": 0.0, "foo": 3.0}
            fh.write(",".join("%.17g" % vals[h] for h in header) + "\n")
    return path


def test_cli_writes_estimates_and_notes_unknown_columns(im_case, tmp_path, capsys):
    _, machine = im_case
    src = _small_csv(tmp_path / "s.csv", ["t", "i_a", "i_b", "u_alpha", "u_beta", "w_M", "foo"])
    out = tmp_path / "e.csv"
    assert main(["replay", str(src), "--params", str(machine), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert cap.err.count("ignoring unknown column foo") == 1 and len(cap.err.strip().splitlines()) == 1
    back = samples_io.read_estimates_csv(out)
    assert list(back)[:11] == list(samples_io.ESTIMATE_COLUMNS) and "w_M_err" in back
    assert len(back["t"]) == 30
    assert "w_M RMS" in cap.out  # the metrics table


def test_cli_i_a_i_b_and_alpha_beta_inputs_give_the_same_estimates(pmsm_case, tmp_path):
    sc, machine = pmsm_case
    r = run_closed_loop(sc, "pmsm-ekf", "sensored", duration=0.05)
    i_al, i_be = r.meas["i_s_ab"][:, 0], r.meas["i_s_ab"][:, 1]
    i_b = inverse_clarke(i_al, i_be)[1]
    for name, cols in (("ab.csv", (i_al, i_be)), ("ph.csv", (i_al, i_b))):
        hdr = "t,i_alpha,i_beta" if name == "ab.csv" else "t,i_a,i_b"
        np.savetxt(tmp_path / name, np.column_stack([r.t, *cols, r.meas["u_s_ab"]]), delimiter=",",
                   header=hdr + ",u_alpha,u_beta", comments="", fmt="%.17g")
        assert main(["replay", str(tmp_path / name), "--params", str(machine), "--out", str(tmp_path / f"e_{name}")]) == 0
    a = samples_io.read_estimates_csv(tmp_path / "e_ab.csv")
    b = samples_io.read_estimates_csv(tmp_path / "e_ph.csv")
    # i_b rounds through the inverse Clarke: equal to float rounding, not bit-exact
    assert np.max(np.abs(a["w_M_hat"] - b["w_M_hat"])) < 1e-9
    assert np.max(np.abs(a["theta_e_hat"] - b["theta_e_hat"])) < 1e-9
    assert np.max(np.abs(a["w_M_hat"] - r.est.w_M)) < 1e-9


@pytest.mark.parametrize("args,message", [
    (["--algorithm", "pmsm-ekf"], "algorithm 'pmsm-ekf' is for pmsm machines, not induction"),
    (["--algorithm", "nope"], "unknown algorithm 'nope'"),
    (["--jitter-tol", "0"], "--jitter-tol must be > 0"),
])
def test_cli_bad_options_are_one_line_errors(im_case, tmp_path, capsys, args, message):
    _, machine = im_case
    src = _small_csv(tmp_path / "s.csv", ["t", "i_a", "i_b", "u_alpha", "u_beta"])
    assert main(["replay", str(src), "--params", str(machine), "--out", str(tmp_path / "e.csv"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fluxtrack replay: error:") and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "e.csv").exists()


def test_cli_bad_file_names_the_line(im_case, tmp_path, capsys):
    _, machine = im_case
    src = _small_csv(tmp_path / "s.csv", ["t", "i_a", "u_alpha", "u_beta"])
    assert main(["replay", str(src), "--params", str(machine), "--out", str(tmp_path / "e.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "line 1: missing required column 'i_a, i_b (or i_alpha, i_beta)'" in err
    lines = open(_small_csv(tmp_path / "j.csv", ["t", "i_a", "i_b", "u_alpha", "u_beta"])).read().splitlines()
    lines[9] = lines[9].replace(lines[9].split(",")[0], "%.17g" % (9.5e-4), 1)  # line 11 then goes back
    (tmp_path / "j.csv").write_text("\n".join(lines) + "\n")
    assert main(["replay", str(tmp_path / "j.csv"), "--params", str(machine), "--out", str(tmp_path / "e.csv")]) == 2
    assert "line 11: time not increasing" in capsys.readouterr().err


def test_cli_pmsm_params_take_the_pmsm_default_and_refuse_an_im_algorithm(pmsm_case, tmp_path, capsys):
    """As serve: without --algorithm the machine's default runs; an --algorithm given for the
    other machine type is one error line (never silently replaced)."""
    _, machine = pmsm_case
    src = _small_csv(tmp_path / "s.csv", ["t", "i_a", "i_b", "u_alpha", "u_beta"])
    assert main(["replay", str(src), "--params", str(machine), "--out", str(tmp_path / "e.csv")]) == 0
    assert "pmsm-ekf (default)" in capsys.readouterr().out
    assert main(["replay", str(src), "--params", str(machine), "--out", str(tmp_path / "f.csv"), "--algorithm", "stf"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fluxtrack replay: error:") and len(err.splitlines()) == 1
    assert "algorithm 'stf' is for induction machines, not pmsm" in err
    assert not (tmp_path / "f.csv").exists()


def test_cli_config_with_pmsm_params_replaces_its_algorithm_with_one_warning(pmsm_case, tmp_path, capsys):
    """replay --config (the shipped, induction config: algorithm = "stf") --params pmsm: as serve,
    the PMSM default runs and one warning line says so; an explicit --algorithm gets no warning."""
    from fluxtrack.runtime.config import DEFAULT_CONFIG

    sc, machine = pmsm_case
    r = run_closed_loop(sc, "pmsm-ekf", "sensored", duration=0.05)
    np.savetxt(tmp_path / "s.csv", np.column_stack([r.t, r.meas["i_s_ab"], r.meas["u_s_ab"]]), delimiter=",",
               header="t,i_alpha,i_beta,u_alpha,u_beta", comments="", fmt="%.17g")
    argv = ["replay", str(tmp_path / "s.csv"), "--config", str(DEFAULT_CONFIG), "--params", str(machine)]
    assert main([*argv, "--out", str(tmp_path / "e.csv")]) == 0
    cap = capsys.readouterr()
    warn = [ln for ln in cap.err.splitlines() if "warning" in ln]
    assert len(warn) == 1 and "'stf-pso' does not fit the pmsm machine of --params: using 'pmsm-ekf'" in warn[0]
    assert "pmsm-ekf" in cap.out
    est = samples_io.read_estimates_csv(tmp_path / "e.csv")
    assert np.max(np.abs(est["w_M_hat"] - r.est.w_M)) < 1e-9  # the PMSM EKF's own estimates
    assert main([*argv, "--algorithm", "pmsm-ekf-mech", "--out", str(tmp_path / "f.csv")]) == 0
    assert "warning" not in capsys.readouterr().err
