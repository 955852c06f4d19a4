"""The PSO tracker in a worker process (the real-time mode of serve) and the warm-started
"realtime" preset: the worker process runs exactly the rounds the inline tracker runs; a warm
round costs a fraction of the paper's; the paper's settings stay available as a preset.

Data from the sim_ecu plant (im-stf-paper: R_s and J jump to 1.2x at 1.5 s), not from the
estimator's own model."""

import dataclasses

import numpy as np
import pytest

from fluxtrack.core.errors import ConfigError
from fluxtrack.estimators.base import create
from fluxtrack.estimators.im.pso import N_TH, ImParamTracker
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario


@pytest.fixture(scope="module")
def traj():
    return run(load_scenario("im-stf-paper").shortened(2.0), seed=2)


def test_worker_process_runs_the_same_rounds_as_the_inline_tracker(traj, pso_window):
    """Windows before and across the R_s/J jump, handed one at a time: the process-mode tracker
    (shared-memory window, a fresh interpreter) returns bit for bit the inline tracker's results,
    its counters come back with them, and its reset starts afresh like a new tracker."""
    pr, T_s = traj.scenario.params, traj.T_s
    s = dataclasses.replace(default_im_tuning(pr, T_s).pso, n_particles=16, iter_max=25, iter_warm=5,
                            preset="realtime")
    anchor = np.array([pr.R_s, pr.L_s, pr.J])
    ends = [int(t / T_s) for t in (1.3, 1.325, 1.35, 1.6, 1.625, 1.65, 1.675)]
    jobs = [(pso_window(traj, k, s.window), 10000 + k) for k in ends]
    sync, proc = ImParamTracker(s, "sync"), ImParamTracker(s, "process")
    try:
        assert proc.mode == "process" and not proc.busy
        for ((win, p), hcnt) in jobs:
            a = sync.run_round(win, p, anchor, 1, hcnt)
            assert proc.submit(win, p, anchor, 1, hcnt)
            assert proc.busy
            assert not proc.submit(win, p, anchor, 1, hcnt)  # busy: dropped and counted
            assert proc.wait_idle(120.0)
            b = proc.poll()
            assert proc.poll() is None  # handed over once
            if a is None:
                assert b is None
                continue
            assert np.array_equal(a.theta, b.theta) and np.array_equal(a.theta_pso, b.theta_pso)
            assert a.fitness == b.fitness and a.change_at == b.change_at and a.rows == b.rows
            anchor = a.theta
        st = proc.status()
        assert st == {**sync.status(), "rounds_dropped": len(jobs)}
        assert st["rounds"] >= 5
        assert len(proc.round_cpu_s) == st["rounds"] + st["rounds_deferred"]
        proc.reset()
        assert proc.status()["rounds"] == 0 and proc.dropped == 0
        win, p = jobs[0][0]
        fresh = ImParamTracker(s, "sync").run_round(win, p, np.array([pr.R_s, pr.L_s, pr.J]), 1, 1)
        proc.submit(win, p, np.array([pr.R_s, pr.L_s, pr.J]), 1, 1)
        assert proc.wait_idle(120.0)
        assert np.array_equal(proc.poll().theta_pso, fresh.theta_pso)
        done = proc.status()
        assert done["rounds"] == 1
    finally:
        proc.close()
    assert proc._proc is None
    # serve writes its summary after closing the estimator: the counters survive the worker
    assert proc.status() == done


def test_warm_rounds_run_iter_warm_iterations_and_the_paper_preset_iter_max(traj, pso_window):
    """The realtime preset's first (cold) round iterates iter_cold times (at most iter_max), every
    later one iter_warm times: (1 + iter_warm) x particles candidates instead of (1 + iter_max) x
    particles (counted through the random numbers drawn); the paper preset draws iter_max every
    round."""
    pr, T_s = traj.scenario.params, traj.T_s
    base = default_im_tuning(pr, T_s).pso
    assert (base.preset, base.n_particles, base.iter_max) == ("realtime", 50, 200) and base.iter_warm < 20
    assert base.iter_warm < base.iter_cold < base.iter_max
    win, p = pso_window(traj, int(1.4 / T_s), base.window)
    anchor = np.array([pr.R_s, pr.L_s, pr.J])
    draws = {}
    for preset, cold in (("realtime", 40), ("realtime", 12), ("paper", 12)):
        s = dataclasses.replace(base, n_particles=8, iter_max=40, iter_warm=4, iter_cold=cold, preset=preset)
        tr = ImParamTracker(s, "sync")
        n = []
        for _ in range(3):
            before = tr.swarm.rng.bit_generator.state["state"]["state"]
            tr.swarm.round(win, p, anchor, 1)
            after = tr.swarm.rng.bit_generator.state["state"]["state"]
            n.append((before, after))
        g = np.random.default_rng(s.seed)
        sizes = []
        for b, a in n:  # how many uniforms each round drew: replay the generator
            k = 0
            while g.bit_generator.state["state"]["state"] != a:
                g.random()
                k += 1
            sizes.append(k)
        draws[preset, cold] = sizes
    # per round: 2 x iterations x particles x the searched parameters' uniforms (+ the start /
    # immigrant draws): 3, or 4 with track_r_r
    d = N_TH if base.track_r_r else N_TH - 1
    rt, rt12, paper = draws["realtime", 40], draws["realtime", 12], draws["paper", 12]
    assert rt[1] - 2 * 4 * 8 * d == paper[1] - 2 * 40 * 8 * d and rt12[2] == rt[2]
    assert rt[0] == paper[0]  # iter_cold 40 = iter_max: the same cold round
    assert rt12[0] - 2 * 12 * 8 * d == paper[0] - 2 * 40 * 8 * d  # iter_cold 12: a cheaper one
    with pytest.raises(ConfigError, match="pso.preset"):
        with_changes(default_im_tuning(pr, T_s), pso={"preset": "fast"})
    with pytest.raises(ConfigError, match="pso.iter_warm"):
        with_changes(default_im_tuning(pr, T_s), pso={"iter_warm": 0})
    with pytest.raises(ConfigError, match="pso.iter_cold"):
        with_changes(default_im_tuning(pr, T_s), pso={"iter_cold": 2.5})


def test_realtime_estimator_defaults_to_the_worker_process(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    est = create("stf-pso", pr, T_s)
    try:
        assert est.realtime and est.mode == "process"
        est.mode = "thread"  # switched at run time: a thread-mode tracker instead
        assert est.tracker.mode == "thread"
    finally:
        est.close()


def test_the_worker_warms_up_before_its_first_round_and_says_so(traj):
    """Created for real time, stf-pso's worker process loads its kernels at once (a throwaway
    round on a synthetic window, not counted) and marks the shared header when done;
    ``wait_ready`` waits for that (serve does, before its ready file), so the first round due
    finds the worker ready. A tracker with no warm-up asked for is ready at once."""
    pr, T_s = traj.scenario.params, traj.T_s
    est = create("stf-pso", pr, T_s)
    try:
        assert est.mode == "process"
        assert est.wait_ready(120.0)
        assert est.tracker._proc.hdr[2] == 1.0  # noqa: SLF001 - the worker's own mark
        st = est.tracker_status
        assert st["rounds"] == st["rounds_due"] == st["rounds_dropped"] == 0  # no round counted
    finally:
        est.close()
    bare = ImParamTracker(default_im_tuning(pr, T_s).pso, "process")
    try:
        bare.start()  # no filter to warm up with
        assert bare.wait_ready(0.0)
    finally:
        bare.close()
    assert create("stf", pr, T_s).wait_ready(0.0)


def test_excitation_test_holds_what_the_window_does_not_inform(pso_window):
    """The Fisher information per parameter (the fitness's curvature over one trust-region step)
    decides what a round may move: J only in windows where the drive accelerates the rotor (the
    2 -> 80 rad/s step at 2 s), not at a constant 2 or 80 rad/s; R_s in every window with the
    encoder as speed reference. A held parameter is counted and stays at the current value."""
    traj = run(load_scenario("im-stf-paper").shortened(3.0), seed=2)
    pr, T_s = traj.scenario.params, traj.T_s
    s = default_im_tuning(pr, T_s).pso
    tr = ImParamTracker(s, "sync")
    th = np.array([pr.R_s, pr.L_s, pr.J])
    ex = {}
    for t_end in (1.4, 2.05, 2.3, 2.8):
        w, p = pso_window(traj, int(t_end / T_s) - s.window, s.window)
        ex[t_end] = tr.excitation(th, p, w, 1)
    assert [ex[t][2] for t in (1.4, 2.05, 2.3, 2.8)] == [False, True, True, False]
    assert all(ex[t][0] for t in ex)
    # a round on a constant-speed window holds J, whatever the swarm found
    w, p = pso_window(traj, int(1.4 / T_s) - s.window, s.window)
    r = tr.run_round(w, p, th, 1, hcnt=20000)
    assert tr.rounds_held[2] == 1 and tr.status()["held_J"] == 1
    assert r.theta[2] == th[2]
