"""`fluxtrack replay` of what `fluxtrack serve` recorded: a print-only .txt recording is refused
with one clear line; a recorded foreign-DBC session decodes through the config's `[input]`."""

from __future__ import annotations

from pathlib import Path

import pytest

from fluxtrack.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"


def test_a_txt_recording_is_print_only_and_refused_by_replay(kit, serve_virtual, im_trajectory, tmp_path, capsys):
    rec = tmp_path / "session.txt"
    s = serve_virtual(record=str(rec))
    s.send(kit.sample_frames(im_trajectory, stop=50))
    s.close()
    text = rec.read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("Timestamp:")]
    assert len(lines) == 50 and all(" 100 " in ln for ln in lines)  # python-can's Printer text, one line a frame
    capsys.readouterr()
    assert main(["replay", str(rec), "--params", "im-paper", "--out", str(tmp_path / "est.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "print-only" in err and "cannot be replayed" in err
    assert not (tmp_path / "est.csv").exists()


def test_a_recorded_foreign_session_replays_through_the_config_mapping(kit, serve_virtual, im_trajectory,
                                                                       tmp_path, capsys):
    """serve with tests/data/foreign.toml records a foreign inverter's frames; `replay --config`
    decodes them through the same [input] mapping and gives serve's estimates."""
    import numpy as np

    from fluxtrack.runtime.config import load_config
    from fluxtrack.runtime.inputs import load_dbc
    from fluxtrack.tools import samples_io

    from dataclasses import replace

    cfg = load_config(DATA / "foreign.toml")
    # a pause of this (loaded) test process is no silence on the bus: no wall-clock reset here
    cfg = replace(cfg, supervision=replace(cfg.supervision, fault_cycles=10**9))
    n = 1500
    session = tmp_path / "session.log"
    s = serve_virtual(cfg, record=str(session))
    pub = kit.EstimateCollector()
    s.svc.publishers.append(pub)
    frames = kit.foreign_frames(im_trajectory, load_dbc(cfg.drives[0].input.dbc), n)
    s.send(frames)
    assert kit.wait_for(lambda: s.drive(0).sup.samples == n)
    s.close()
    served = pub.estimates
    c = s.drive(0).sup.counters()
    assert len(served) == n and c["samples_lost"] == 0 and c["resets"] == 0, c

    # without the mapping the log has no fluxtrack sample in it: one clear error
    out = tmp_path / "est.csv"
    assert main(["replay", str(session), "--params", "im-paper", "--out", str(out)]) == 2
    assert "no DRIVE_SAMPLE or DRIVE_SAMPLE_FD frames" in capsys.readouterr().err
    # with it: every sample, serve's estimates
    assert main(["replay", str(session), "--config", str(DATA / "foreign.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{n} samples, stf (default)" in printed
    est = samples_io.read_estimates_csv(out)
    assert len(est["t"]) == n
    w_served = np.array([e.w_M for e in served])
    assert np.max(np.abs(est["w_M_hat"] - w_served)) < 1e-6  # the CSV's print precision
    assert np.mean(np.abs(w_served[-300:] - im_trajectory.w_M[n - 300:n])) < 2.0  # and they track the drive
