"""Tunings derived from the machine for motors other than ours are sane and consistent."""

import numpy as np
import pytest

from fluxtrack.core.signals import Sample
from fluxtrack.estimators.im.filters import ImStf
from fluxtrack.estimators.im.tuning import default_im_tuning, paper_im_tuning
from fluxtrack.core.machines import ImParams, Rating

# Made-up but plausible: a 0.75 kW 4-pole 400 V machine and a 30 kW 4-pole one.
SMALL = ImParams(n_p=2, R_s=10.5, L_s=0.62, R_r=9.0, L_r=0.62, L_m=0.58, J=0.0023,
                               rating=Rating(i_n=2.6, u_n=325.0, w_M_n=148.0, tau_n=5.1))
LARGE = ImParams(n_p=2, R_s=0.11, L_s=0.0345, R_r=0.085, L_r=0.0345, L_m=0.0335, J=0.35,
                               rating=Rating(i_n=80.0, u_n=325.0, w_M_n=154.0, tau_n=195.0))
NO_RATING = ImParams(n_p=3, R_s=0.9, L_s=0.15, R_r=0.8, L_r=0.15, L_m=0.143, J=0.08)


@pytest.mark.parametrize("pr", [SMALL, LARGE, NO_RATING], ids=["0.75kW", "30kW", "derived-rating"])
@pytest.mark.parametrize("T_s", [1e-4, 2.5e-4])
@pytest.mark.parametrize("tau_L_state", [False, True])
def test_derived_tuning_positive_definite_and_scaled(pr, T_s, tau_L_state):
    t = default_im_tuning(pr, T_s, tau_L_state=tau_L_state)
    r = pr.nominal()
    assert len(t.Q) == len(t.P0) == (6 if tau_L_state else 5)
    assert np.all(np.linalg.eigvalsh(np.diag(t.P0)) > 0) and min(t.Q) > 0 and min(t.R) > 0
    # measurement noise: a small fraction of the rated current
    assert 1e-4 * r.i_n < np.sqrt(t.R[0]) < 0.05 * r.i_n
    # per-sample current uncertainty well below the rated current, scaling with T_s
    assert np.sqrt(t.Q[0]) < 0.05 * r.i_n
    assert default_im_tuning(pr, 2 * T_s, tau_L_state=tau_L_state).Q[0] == pytest.approx(4 * t.Q[0])
    # per-sample speed noise below what the rated torque can do in one sample
    acc = r.tau_n * T_s * pr.n_p / pr.J
    assert np.sqrt(t.Q[4]) <= acc
    lo, hi = np.array(t.pso.lo), np.array(t.pso.hi)
    nom = np.array([pr.R_s, pr.L_s, pr.J, pr.R_r])
    assert np.all(lo < nom) and np.all(nom < hi)


@pytest.mark.parametrize("pr", [SMALL, LARGE], ids=["0.75kW", "30kW"])
def test_filter_with_derived_tuning_stays_finite_on_a_rotating_voltage(pr):
    """A rated-amplitude rotating voltage at 25 Hz: the filter stays finite and PD."""
    T_s = 1e-4
    f = ImStf(pr, T_s)
    r = pr.nominal()
    w = 2 * np.pi * 25
    for k in range(3000):
        t = k * T_s
        u = (0.5 * r.u_n * np.cos(w * t), 0.5 * r.u_n * np.sin(w * t))
        e = f.step(Sample(t, k, (0.3 * r.i_n * np.cos(w * t - 1.0), 0.3 * r.i_n * np.sin(w * t - 1.0)), u))
    assert np.isfinite(e.w_M) and f.rejected == 0
    assert np.linalg.eigvalsh(f.covariance).min() > 0


def test_paper_tuning_values():
    t = paper_im_tuning()
    assert t.P0 == (1e-6,) * 4 + (1e-4,) and t.Q == (2e-6,) * 4 + (5e-5,) and t.R == (3e-2, 3e-2)
    assert (t.rho, t.beta, t.discretisation, t.tau_L_state) == (0.95, 1.2, "euler", False)
    assert t.pso.n_particles == 50 and t.pso.iter_max == 200 and t.pso.gamma == 0.2
    assert t.pso.chi == pytest.approx(0.7298, abs=1e-4)
