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
