"""Two drives, two services on one vcan bus (`two_drive_run`): drive 0 (induction, stf) and
drive 1 (PMSM, pmsm-ekf), each a sim ECU + its own `fluxtrack serve --drive N` process, plus a
flooding third party. Nothing of one loop may leak into the other: the frames of the other
drive are counted as foreign and never used, and each closed loop is exactly the one the
offline runner computes for it alone, with the CAN path modelled (fluxtrack.tools.demo.can_path_run:
the same codec, input conversion and publish rule, no bus)."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.vcan

SAME_TOL = 1e-9  # lockstep over vcan == offline with the CAN path: the same numbers


@pytest.mark.parametrize("d", [0, 1], ids=["induction-stf", "pmsm-ekf"])
def test_each_loop_equals_its_offline_run(two_drive_run, d):
    from fluxtrack.tools.demo import can_path_run, compare_runs

    r = two_drive_run.drives[d]
    ref = can_path_run(r.plan.scenario, r.plan.algorithm, fd=False)
    diff = compare_runs(r.record, ref)
    assert diff["n"] == r.plan.scenario.n_samples
    assert diff["w_M_max"] <= SAME_TOL and diff["i_s_max"] <= SAME_TOL and diff["u_s_max"] <= SAME_TOL, diff


def test_no_cross_counted_frames(two_drive_run):
    runs = two_drive_run.drives
    drive2_inputs = two_drive_run.flood_sent["drive2_input"]
    for d, other in ((0, 1), (1, 0)):
        c, o = runs[d].counters, runs[other].ecu
        svc = runs[d].service
        assert list(svc["drives"]) == [str(d)]  # each service serves its own drive only
        # own drive: exactly its ECU's input frames (every frame but SIM_TRUTH) and samples
        assert c["frames_in"] == runs[d].ecu["frames"] - runs[d].ecu["samples"]
        assert c["samples"] == runs[d].ecu["samples"]
        # the other drive's input frames pass the kernel filter (all 16 drive ids, by design) and
        # are counted, with drive 2's from the flood, as foreign -- never as samples
        assert svc["service"]["foreign_drive"] == (o["frames"] - o["samples"]) + drive2_inputs
        assert c["foreign_drive"] == svc["service"]["foreign_drive"]
    # each ECU took only its own service's estimates
    for d in (0, 1):
        assert runs[d].ecu["est_received"] == runs[d].counters["published"]
        assert runs[d].ecu["est_rejected"] == 0
