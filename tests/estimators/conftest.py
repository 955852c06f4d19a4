"""Shared helpers of the estimator tests."""

import numpy as np
import pytest

from fluxtrack.estimators.im import kernels as K
from fluxtrack.core.signals import SampleBatch
from fluxtrack.estimators.im.filters import ImStf


def record_window(tr, k0: int, N: int, ref_params=None):
    """(window, packed params): N samples of sim trajectory `tr` from k0 as the PSO tracker's
    history ring holds them, recorded by an STF run with `ref_params` (default: the scenario's
    nominal parameters) from sample 0."""
    pr = tr.scenario.params if ref_params is None else ref_params
    f = ImStf(pr, tr.T_s)
    sl = slice(0, k0 + N)
    eb = f.run_batch(SampleBatch(t=tr.t[sl], i_s_ab=tr.i_s_ab[sl], u_s_ab=tr.u_s_ab[sl]))
    w = np.zeros((N, K.N_H))
    s = slice(k0, k0 + N)
    w[:, 0:2], w[:, 2:4], w[:, 4] = tr.u_s_ab[s], tr.i_s_ab[s], tr.w_M_enc[s] * pr.n_p
    w[:, 5:7], w[:, 7:9], w[:, 9] = eb.extra["i_s_ab_hat"][s], eb.psi_r_ab[s], eb.w_m[s]
    return w, f.p


@pytest.fixture(scope="session")
def pso_window():
    """`record_window` (a fixture, so test modules need not import each other)."""
    return record_window
