"""Parameter-tracking switch (set_tracking / tracking) and stf-pso's real-time mode."""

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fluxtrack.core.signals import SampleBatch, Sample, SpeedReference
from fluxtrack.estimators.base import create, names
from fluxtrack.estimators.im import kernels as K
from fluxtrack.estimators.im.filters import ImStfPso
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.core.errors import ConfigError
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario


@pytest.fixture(scope="module")
def traj():
    """im-stf-paper to 1.9 s with the encoder speed: R_s/J jump to 1.2x at 1.5 s."""
    return run(load_scenario("im-stf-paper").shortened(1.9), seed=3)


def _batch(tr, sl):
    return SampleBatch(t=tr.t[sl], i_s_ab=tr.i_s_ab[sl], u_s_ab=tr.u_s_ab[sl], w_M_meas=tr.w_M_enc[sl])


def _converged_untracked(f, tr) -> int:
    """The first 0.9 s through f with its tracking off (the filter converged on nominal
    parameters), then tracking on: the index of the next sample to step."""
    k0 = int(0.9 / tr.T_s)
    f.set_tracking(False)
    f.run_batch(_batch(tr, slice(0, k0)))
    f.set_tracking(True)
    return k0


def _S(tr, k):
    return Sample(float(tr.t[k]), k, tuple(tr.i_s_ab[k]), tuple(tr.u_s_ab[k]), float(tr.w_M_enc[k]))


def _small(pr, T_s, **pso):
    tun = default_im_tuning(pr, T_s)
    return with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=8, iter_max=5, **pso))


def test_set_tracking_on_every_estimator(traj):
    im = traj.scenario.params
    pm = load_scenario("pmsm-load-step").params
    for name in names():
        pr = im if name in names("induction") else pm
        est = create(name, pr, 1e-4, realtime=False)
        try:
            if name == "stf-pso":
                assert est.tracking is True
                assert est.set_tracking(False) is False and est.tracking is False
                est.reset()
                assert est.tracking is False  # a switch, kept over reset
                assert est.set_tracking(True) is True and est.tracking is True
            else:
                assert est.tracking is False
                assert est.set_tracking(True) is False and est.tracking is False
        finally:
            est.close()


def test_tracking_off_holds_the_parameters_and_on_resumes(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    t = traj.t
    f = ImStfPso(pr, T_s, _small(pr, T_s))
    assert f.set_tracking(False) is False
    off = f.run_batch(_batch(traj, slice(0, None)))
    assert f.tracker.swarm.rounds == 0
    assert np.all(off.R_s == pr.R_s) and np.all(off.L_s == pr.L_s)
    assert np.all(off.extra["speed_ref"] == SpeedReference.NONE)
    g = ImStfPso(pr, T_s, _small(pr, T_s))
    on = g.run_batch(_batch(traj, slice(0, None)))
    assert g.tracker.swarm.rounds > 0
    # the plant's R_s is 1.2x from 1.5 s: only the tracking filter follows it
    late = t > 1.8
    assert np.abs(on.R_s[late] / traj.R_s[late] - 1.0).max() < 0.05
    assert np.all(on.extra["speed_ref"] == SpeedReference.ENCODER)
    # switched on again: rounds resume (they had stopped, the history kept recording)
    f.set_tracking(True)
    k = len(t) - 1
    e = f.step(_S(traj, k))
    assert f.tracker.swarm.rounds == 1 and e.speed_ref == SpeedReference.ENCODER
    f.close(), g.close()


def test_create_chooses_process_for_real_time_and_sync_offline(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    cases = [({}, True, "process"), ({}, False, "sync"), ({"mode": "sync"}, True, "sync"),
             ({"mode": "thread"}, False, "thread")]
    for pso, realtime, mode in cases:
        tun = with_changes(default_im_tuning(pr, T_s), pso=pso)  # a [drive.tuning.pso] table
        est = create("stf-pso", pr, T_s, tun, realtime=realtime)
        assert est.mode == mode and est.tracker.mode == mode, (pso, realtime)
        est.close()
    est = create("stf-pso", pr, T_s)
    assert est.mode == "process" and est.realtime
    est.close()
    assert ImStfPso(pr, T_s).mode == "sync"  # direct construction: offline
    with pytest.raises(ConfigError, match="unknown key 'modus'"):
        with_changes(default_im_tuning(pr, T_s), pso={"modus": "sync"})
    with pytest.raises(ConfigError, match="pso.mode"):
        with_changes(default_im_tuning(pr, T_s), pso={"mode": "fast"})


def test_a_round_due_while_the_worker_is_busy_waits_for_it_until_the_next_is_due(traj):
    """Rounds keep their schedule: a round due while the worker is busy waits, starts at the first
    sample the worker is idle (on the newest window), and is dropped only when the next round
    comes due first. The worker is held at a gate, so nothing here depends on how fast it is."""
    import threading

    pr, T_s = traj.scenario.params, traj.T_s
    tun = with_changes(default_im_tuning(pr, T_s), pso={"mode": "thread", "n_particles": 10, "iter_max": 10})
    f = create("stf-pso", dataclasses.replace(pr, R_s=1.25 * pr.R_s), T_s, tun)
    gate = threading.Event()
    run_round = f.tracker.run_round
    started: list[int] = []

    def gated(*a, **kw):
        gate.wait(60.0)
        started.append(int(a[4]))  # hcnt: the window the round was handed
        return run_round(*a, **kw)

    f.tracker.run_round = gated
    try:
        k0 = _converged_untracked(f, traj)
        period = f.tuning.pso.period
        k = k0
        while f.rounds_due < 1:
            f.step(_S(traj, k))
            k += 1
        assert f.tracker.busy and not f.round_waiting
        for _ in range(period):  # the second round comes due: it waits
            f.step(_S(traj, k))
            k += 1
        assert f.rounds_due == 2 and f.round_waiting and f.dropped_rounds == 0
        for _ in range(period):  # the third: the second, still waiting, is dropped
            f.step(_S(traj, k))
            k += 1
        assert f.rounds_due == 3 and f.round_waiting and f.dropped_rounds == 1
        gate.set()
        assert f.tracker.wait_idle(60.0)
        f.step(_S(traj, k))  # the worker is idle: the waiting round starts now, on this window
        hcnt_now = int(f.st[K.ST_HCNT])
        k += 1
        assert not f.round_waiting
        assert f.tracker.wait_idle(60.0)
        f.step(_S(traj, k))
        assert f.tracker.swarm.rounds == 2 and f.dropped_rounds == 1 and f.rounds_due == 3
        assert started[-1] == hcnt_now  # the newest window, not the one of its due sample
        assert f.tracker_status["rounds_done"] + f.tracker_status["rounds_dropped"] == f.tracker_status["rounds_due"]
    finally:
        gate.set()
        f.close()


def test_thread_mode_drops_and_counts_rounds_it_cannot_keep_up_with(traj):
    """The paper's swarm (50 x 200, ~0.2 s a round) fed at full speed: one round in flight, one
    waiting for it, the rounds due meanwhile dropped and counted; the result is taken up once it
    is there."""
    pr, T_s = traj.scenario.params, traj.T_s
    # R_s 25 % off: the rounds have something to correct (a right R_s is kept: no significant gain)
    tun = with_changes(default_im_tuning(pr, T_s), pso={"mode": "thread"})
    tun_start_R_s = 1.25 * pr.R_s
    f = create("stf-pso", dataclasses.replace(pr, R_s=tun_start_R_s), T_s, tun)
    try:
        k0 = _converged_untracked(f, traj)
        period = f.tuning.pso.period
        n = 10 * period
        for k in range(k0, k0 + n):
            f.step(_S(traj, k))
        due = n // period
        assert f.dropped_rounds == f.tracker.dropped >= 1
        # the round in flight finishes (no sample meanwhile: nothing new starts); then every due
        # round is run, dropped or the one still waiting (swarm.rounds counts a round before its
        # re-filter is done, so it is read with the worker idle)
        waiting = f.round_waiting
        assert f.tracker.wait_idle(60.0)
        assert f.tracker.swarm.rounds + f.dropped_rounds + int(waiting) == due
        # a round's candidate is taken up after the next round has judged it on new samples. How
        # many rounds ran above depends on the machine's speed (a fast one may already have R_s
        # at the plant's, after which candidates are rightly rejected): so the test is against the
        # file's R_s, which any taken-up round has left
        k = k0 + n
        for _ in range(4):
            if f.p[0] != tun_start_R_s:
                break
            for k in range(k, k + period):
                f.step(_S(traj, k))
            assert f.tracker.wait_idle(60.0)
            k += 1
            f.step(_S(traj, k))
        assert f.p[0] != tun_start_R_s  # a finished round taken up between samples
        # towards the plant's R_s, by more than noise: measured 1.125 (a round moves at most
        # step_frac = 10 % of the scale); a round that did nothing stays at 1.25
        assert abs(f.p[0] / pr.R_s - 1.0) <= 0.15
        # a round in flight when tracking is switched off is not taken up
        k += 1
        for k in range(k, k + period):
            f.step(_S(traj, k))
        assert f.tracker.busy or f.tracker.swarm.rounds > 1
        f.set_tracking(False)
        assert f.tracker.wait_idle(60.0)
        before = (f.p[0], f.p[1], f.p[2])
        f.step(_S(traj, k + 1))
        assert (f.p[0], f.p[1], f.p[2]) == before
    finally:
        f.close()


_WORKER_POLICY = r"""
import os, sys, threading, time
import numpy as np
from fluxtrack.estimators.im.pso import ImParamTracker
from fluxtrack.estimators.im.tuning import default_im_tuning
from fluxtrack.core.machines import load_machine
pr = load_machine(sys.argv[1]).params
s = default_im_tuning(pr, 1e-4).pso
t = ImParamTracker(s, "thread")
t._ensure_thread()
deadline = time.monotonic() + 10.0
while time.monotonic() < deadline:  # the worker sets its own policy first thing
    tid = t._thread.native_id
    if tid is not None and os.getpriority(os.PRIO_PROCESS, tid) == 19:
        break
    time.sleep(0.01)
print(os.sched_getscheduler(threading.get_native_id()), os.sched_getscheduler(tid), os.getpriority(os.PRIO_PROCESS, tid))
t.close()
"""


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("chrt") is None, reason="SCHED_FIFO needs root and chrt")
def test_worker_leaves_a_real_time_policy_to_the_sample_loop(tmp_path):
    """Under SCHED_FIFO (systemd CPUSchedulingPolicy=fifo, chrt) a new thread inherits the
    policy and nice is ignored: the PSO worker must fall back to SCHED_OTHER at nice 19, or a
    0.2 s round would compete with the sample loop at real-time priority."""
    machine = Path(__file__).resolve().parents[3] / "sim_ecu" / "machines" / "im-paper.toml"
    out = subprocess.run(["chrt", "-f", "5", sys.executable, "-c", _WORKER_POLICY, str(machine)],
                         capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[3])
    assert out.returncode == 0, out.stderr
    main_policy, worker_policy, worker_nice = map(int, out.stdout.split())
    assert main_policy == os.SCHED_FIFO  # the sample loop keeps its real-time policy
    assert worker_policy == os.SCHED_OTHER and worker_nice == 19


_PROCESS_POLICY = r"""
import os, sys, threading, time
from fluxtrack.estimators.im.pso import ImParamTracker
from fluxtrack.estimators.im.tuning import default_im_tuning
from fluxtrack.core.machines import load_machine
pr = load_machine(sys.argv[1]).params
t = ImParamTracker(default_im_tuning(pr, 1e-4).pso, "process")
t.start()
pid = t._proc.proc.pid
deadline = time.monotonic() + 30.0
while time.monotonic() < deadline and os.sched_getscheduler(pid) != os.SCHED_IDLE:
    time.sleep(0.01)  # the worker sets its own policy first thing
print(os.sched_getscheduler(threading.get_native_id()), os.sched_getscheduler(pid))
t.close()
"""


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("chrt") is None, reason="SCHED_FIFO needs root and chrt")
def test_worker_process_runs_sched_idle_beside_a_real_time_loop():
    """The worker process (serve's mode) leaves SCHED_FIFO for SCHED_IDLE: a task waking on its
    CPU (the bus's receive path, the feeder) takes it at once (README "Real time": the loop's p99
    with stf-pso 913 -> 155 us, medians of five runs)."""
    machine = Path(__file__).resolve().parents[3] / "sim_ecu" / "machines" / "im-paper.toml"
    out = subprocess.run(["chrt", "-f", "5", sys.executable, "-c", _PROCESS_POLICY, str(machine)],
                         capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[3])
    assert out.returncode == 0, out.stderr
    main_policy, worker_policy = map(int, out.stdout.split())
    assert main_policy == os.SCHED_FIFO
    assert worker_policy == os.SCHED_IDLE
