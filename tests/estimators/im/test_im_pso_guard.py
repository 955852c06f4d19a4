"""The PSO tracker's adoption guard: change points, trust region, acceptance, state re-filtering.

Data from the sim_ecu plant (im-stf-paper: R_s and J jump to 1.2x at 1.5 s, 2 rad/s), not from
the estimator's own model."""

import dataclasses

import numpy as np
import pytest

from fluxtrack.core.signals import SampleBatch
from fluxtrack.estimators.im.filters import ImStf, ImStfPso
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.estimators.im.pso import R_R_STEP, ImParamTracker
from fluxtrack.core.errors import ConfigError
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import load_scenario

T_JUMP = 1.5


@pytest.fixture(scope="module")
def traj():
    return run(load_scenario("im-stf-paper").shortened(2.0), seed=2)


def _small(pr, T_s, **kw):
    tun = default_im_tuning(pr, T_s)
    return with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=16, iter_max=25, **kw))


@pytest.fixture(scope="module")
def tracked(traj):
    """stf-pso (sync, small swarm) and the plain STF on the same recorded run."""
    pr, T_s = traj.scenario.params, traj.T_s
    b = SampleBatch(t=traj.t, i_s_ab=traj.i_s_ab, u_s_ab=traj.u_s_ab, w_M_meas=traj.w_M_enc)
    f = ImStfPso(pr, T_s, _small(pr, T_s))
    f.tracker.log = []
    eb = f.run_batch(b)
    gb = ImStf(pr, T_s).run_batch(b)
    yield f, eb, gb
    f.close()


def test_trust_region_bounds_the_step_of_a_round(traj, pso_window):
    """A window that wants R_s +20 % (the plant's 1.2x) from the nominal: the swarm finds it, the
    step taken up is shortened to step_frac of each parameter's scale (R_s, sigma L_s, J, R_R)."""
    pr = traj.scenario.params
    # R_R pinned (it is the plant's): at 2 rad/s a free R_R takes part of the R_s jump in this
    # unguarded swarm (R_s 1.07x), and the test is of the step, not of the search
    s = _small(pr, traj.T_s, prior_std=0.0, track_r_r=False).pso
    win, p = pso_window(traj, int(1.7 / traj.T_s), 1000)
    tr = ImParamTracker(s, "sync")
    R_R = pr.R_r * (pr.L_m / pr.L_r) ** 2  # the tracked rotor resistance (inverse-Gamma)
    anchor = np.array([pr.R_s, pr.L_s, pr.J, R_R])
    r1 = tr.run_round(win, p, anchor, 1, hcnt=20000)
    assert np.array_equal(r1.theta, anchor)  # a candidate is first judged on samples it has not seen
    assert r1.theta_pso[0] == pytest.approx(1.2 * pr.R_s, rel=0.03)
    r2 = tr.run_round(win, p, anchor, 1, hcnt=20000)
    step = s.step_frac * np.array([pr.R_s, pr.sigma * pr.L_s, pr.J, R_R_STEP * R_R])
    assert np.all(np.abs(r2.theta - anchor) <= step * (1.0 + 1e-9))
    assert r2.theta[0] == pytest.approx(pr.R_s + step[0])  # the binding component moves its full step
    assert r2.accepted and tr.rounds_limited >= 1
    assert s.step_scale[1] == pytest.approx(pr.sigma * pr.L_s)  # L_s: the leakage is what the model sees


def test_a_jump_restarts_the_window_and_is_followed_without_a_mixed_fit(traj, tracked):
    f, eb, gb = tracked
    pr, T_s, t = traj.scenario.params, traj.T_s, traj.t
    tr = f.tracker
    k_jump = int(round(T_JUMP / T_s))
    L = tr._sub
    # the change is found by the first round after the jump, located to one sub-block
    assert tr.changes == 1
    assert k_jump - L <= tr.change_at <= k_jump + L
    # no round after the jump fits data from before it (one sub-block of slack)
    rounds = [e for e in tr.log if e["hcnt"] > k_jump + 10 and not e["deferred"]]
    assert rounds
    for e in rounds:
        first = e["hcnt"] - f.hist.shape[0] + e["n0"]
        assert first >= k_jump - L, e
    # R_s within 5 % of its new value within 1 s (here: 0.1 s) and it stays there; never overshoots
    after = t >= T_JUMP
    ok = np.abs(eb.R_s / traj.R_s - 1.0) < 0.05
    t_ok = t[after & ok][0]
    assert t_ok - T_JUMP < 0.2 and np.all(ok[t >= t_ok])
    assert eb.R_s.max() <= 1.2 * pr.R_s * 1.01
    # L_s (constant in the plant) never moves more than a trust-region step's worth
    assert np.abs(eb.L_s / pr.L_s - 1.0).max() < 0.02
    # the rounds before the jump keep the right parameters exactly (no significant gain)
    assert np.all(eb.R_s[t < T_JUMP] == pr.R_s) and np.all(eb.L_s[t < T_JUMP] == pr.L_s)
    assert f.tracker_status["rounds_rejected"] > 0
    # and the speed estimate: no straddle spike; at most half the STF's error (nominal parameters)
    m = after & (t < 2.0)
    e_pso = np.sqrt(np.mean((eb.w_M[m] - traj.w_M[m]) ** 2))
    e_stf = np.sqrt(np.mean((gb.w_M[m] - traj.w_M[m]) ** 2))
    assert e_pso < 0.5 * e_stf
    assert np.abs(eb.w_M[m] - traj.w_M[m]).max() < 0.6 * np.abs(gb.w_M[m] - traj.w_M[m]).max()


def test_taking_up_parameters_also_takes_up_the_refiltered_state(traj):
    """An adopted round hands the state of the filter re-run with the new parameters: without it
    the state is still fitted to the old parameters and the speed swings (the adoption transient)."""
    pr, T_s, t = traj.scenario.params, traj.T_s, traj.t
    b = SampleBatch(t=traj.t, i_s_ab=traj.i_s_ab, u_s_ab=traj.u_s_ab, w_M_meas=traj.w_M_enc)
    res = {}
    for refilter in (True, False):
        f = ImStfPso(pr, T_s, _small(pr, T_s))
        if not refilter:
            f._adopt = lambda r, f=f: f.set_tracked(*r.theta)
        eb = f.run_batch(b)
        m = (t >= T_JUMP) & (t < 1.7)
        res[refilter] = np.abs(eb.w_M[m] - traj.w_M[m]).max()
        f.close()
    assert res[True] < 0.6 * res[False]


def test_tracker_status_and_settings_checks(traj):
    pr, T_s = traj.scenario.params, traj.T_s
    f = ImStfPso(pr, T_s, _small(pr, T_s))
    st = f.tracker_status
    assert {"rounds", "rounds_rejected", "rounds_limited", "rounds_deferred", "changes", "rounds_dropped",
            "rounds_skipped", "speed_ref"} <= set(st)
    assert st["rounds"] == st["rounds_rejected"] == 0
    f.close()
    for bad in ({"step_frac": 0.0}, {"accept_alpha": 1.0}, {"change_alpha": 0.0}, {"scale": (1.0, -1.0, 1.0)}):
        with pytest.raises(ConfigError, match="pso"):
            with_changes(default_im_tuning(pr, T_s), pso=bad)
