"""`fluxtrack bench`'s run rules: two parts reporting the same key is an error; the vcan tier's
JSON file is merged when present, under the same rule."""
from __future__ import annotations

import json

import pytest


def test_duplicate_keys_from_two_parts_are_an_error(monkeypatch, tmp_path):
    from fluxtrack.tools.bench import suite

    monkeypatch.setenv("FLUXTRACK_VCAN_BENCH_JSON", str(tmp_path / "absent.json"))
    parts = [suite.Part("a", lambda q: {"x_us": 1.0, "y": 2}, "a"), suite.Part("b", lambda q: {"y": 3}, "b")]
    monkeypatch.setattr(suite, "PARTS", parts)
    with pytest.raises(suite.DuplicateFigure, match="b reports y"):
        suite.run_all(None, quick=True, progress=False)
    monkeypatch.setattr(suite, "PARTS", parts[:1])
    assert suite.run_all(None, quick=True, progress=False)["y"] == 2


def test_the_vcan_tier_figures_are_merged(monkeypatch, tmp_path):
    from fluxtrack.tools.bench import suite

    f = tmp_path / "vcan-bench.json"
    f.write_text(json.dumps({"vcan_service_samples_per_s": 1234, "vcan_service_vs_python_can_echo": 0.7}))
    monkeypatch.setenv("FLUXTRACK_VCAN_BENCH_JSON", str(f))
    monkeypatch.setattr(suite, "PARTS", [suite.Part("a", lambda q: {"service_samples_per_s": 9}, "a")])
    fig = suite.run_all(None, quick=True, progress=False)
    assert fig["vcan_service_samples_per_s"] == 1234 and fig["vcan_bench_file"] == str(f)
    assert "vcan_service_vs_python_can_echo" in suite.targets_table(fig)
    # a vcan file that reports a key a part reports: an error too
    monkeypatch.setattr(suite, "PARTS", [suite.Part("a", lambda q: {"vcan_service_samples_per_s": 9}, "a")])
    with pytest.raises(suite.DuplicateFigure):
        suite.run_all(None, quick=True, progress=False)


def test_vcan_json_path_is_the_vm_share_in_the_guest(monkeypatch, tmp_path):
    from fluxtrack.tools.bench.suite import vcan_json_path

    monkeypatch.delenv("FLUXTRACK_VCAN_BENCH_JSON", raising=False)
    monkeypatch.setenv("FLUXTRACK_VM_RUNDIR", str(tmp_path / "rw" / "runs" / "20260101-x"))
    assert vcan_json_path() == tmp_path / "rw" / "vcan-bench.json"
    monkeypatch.delenv("FLUXTRACK_VM_RUNDIR")
    monkeypatch.setenv("FLUXTRACK_VM_CACHE", str(tmp_path))
    assert vcan_json_path() == tmp_path / "rw" / "vcan-bench.json"
