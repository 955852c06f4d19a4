"""The service bench's rule (README): a run counts only when every sample was acknowledged and
the service reports 0 samples lost and 0 rejected; a run that breaks it is failed, not a rate."""

from fluxtrack.tools.bench.service import run_counts
from fluxtrack.tools.bench.suite import targets_table


def test_a_clean_run_counts() -> None:
    assert run_counts(20000, 20000, 0, 0) is None


def test_each_breach_fails_the_run_and_says_why() -> None:
    assert run_counts(20000, 19999, 0, 0) == "1 of 20000 samples not acknowledged"
    assert run_counts(20000, 20000, 3, 0) == "service lost 3"
    assert run_counts(20000, 20000, 0, 2) == "service rejected 2"
    assert run_counts(100, 90, 1, 1) == "10 of 100 samples not acknowledged; service lost 1; service rejected 1"


def test_a_failed_figure_is_shown_failed_not_as_a_rate() -> None:
    table = targets_table({"service_samples_per_s": None, "service_fd_samples_per_s": 58000})
    rows = {ln.split("|")[1].strip(): ln for ln in table.splitlines()[2:]}
    cells = [c.strip() for c in rows["`service_samples_per_s`"].split("|")]
    assert cells[2] == "FAILED" and cells[4] == "NO"
    assert "| yes |" in rows["`service_fd_samples_per_s`"]
