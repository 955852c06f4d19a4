"""The compiled covariance check (service/runtime/health.py `_cov_kernel`, cyclic Jacobi) against LAPACK's
eigvalsh, and the reasons check_covariance gives."""

from __future__ import annotations

import numpy as np

from fluxtrack.runtime.health import _cov_kernel, check_covariance


def _sym(rng, n, ev):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    P = (Q * ev) @ Q.T
    return 0.5 * (P + P.T)


def test_extreme_eigenvalues_match_lapack():
    rng = np.random.default_rng(0)
    for _ in range(500):
        n = int(rng.integers(1, 8))
        ev = 10.0 ** rng.uniform(-8, 3, n) * np.where(rng.random(n) < 0.2, -1.0, 1.0)
        P = _sym(rng, n, ev)
        code, lo, hi = _cov_kernel(P, 1e-6)
        ref = np.linalg.eigvalsh(P)
        assert code == 0
        scale = np.abs(ref).max()
        assert abs(lo - ref[0]) <= 1e-12 * scale and abs(hi - ref[-1]) <= 1e-12 * scale


def test_smallest_eigenvalue_to_relative_accuracy_when_positive_definite():
    # the condition-number check needs the smallest eigenvalue itself, not just to |P| accuracy
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = int(rng.integers(2, 8))
        ev = 10.0 ** rng.uniform(-7, 3, n)
        code, lo, hi = _cov_kernel(_sym(rng, n, ev), 1e-6)
        assert code == 0 and abs(lo / ev.min() - 1.0) < 1e-4 and abs(hi / ev.max() - 1.0) < 1e-9


def test_reasons():
    assert check_covariance(np.diag([1.0, 2.0, 0.0])) is None  # a frozen state is left out
    assert check_covariance(np.zeros((3, 3))) == "covariance empty"
    assert check_covariance(np.diag([np.nan, 1.0])) == "covariance not finite"
    assert check_covariance(np.array([[1.0, 0.5], [0.4, 1.0]])).startswith("covariance asymmetric (1.0e-01")
    assert "smallest eigenvalue -1.00e+00" in check_covariance(np.array([[1.0, 2.0], [2.0, 1.0]]))
    assert "condition number 1.0e+13" in check_covariance(np.diag([1.0, 1e-13]))
    assert check_covariance(np.diag([1.0, 1e-11])) is None
