"""Clarke, Park and the angle wrap (fluxtrack.core.transforms), against their definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fluxtrack.core import transforms as T

# amplitude-invariant Clarke as a matrix, written out independently of the module
C = (2.0 / 3.0) * np.array([[1.0, -0.5, -0.5], [0.0, math.sqrt(3.0) / 2.0, -math.sqrt(3.0) / 2.0]])


def balanced(amplitude: float, phi: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """Phases a, b, c of amplitude `amplitude` at angle phi, plus a common offset."""
    return np.stack([amplitude * np.cos(phi - k * 2.0 * math.pi / 3.0) + offset for k in range(3)])


def test_clarke_is_amplitude_invariant_and_drops_the_common_mode() -> None:
    phi = np.linspace(-4.0, 4.0, 101)
    a, b, c = balanced(7.5, phi)
    al, be = T.clarke(a, b)
    np.testing.assert_allclose(al, 7.5 * np.cos(phi), atol=1e-12)
    np.testing.assert_allclose(be, 7.5 * np.sin(phi), atol=1e-12)
    a3, b3, c3 = balanced(7.5, phi, offset=3.0)  # a zero-sequence part: clarke3 removes it
    np.testing.assert_allclose(np.stack(T.clarke3(a3, b3, c3)), C @ np.stack([a3, b3, c3]), atol=1e-12)
    np.testing.assert_allclose(np.stack(T.clarke3(a3, b3, c3)), np.stack([al, be]), atol=1e-12)


def test_inverse_clarke_gives_the_phases_back() -> None:
    phi = np.linspace(-4.0, 4.0, 101)
    a, b, c = balanced(2.0, phi)
    al, be = C @ np.stack([a, b, c])
    np.testing.assert_allclose(np.stack(T.inverse_clarke(al, be)), np.stack([a, b]), atol=1e-12)
    np.testing.assert_allclose(np.stack(T.inverse_clarke3(al, be)), np.stack([a, b, c]), atol=1e-12)
    assert T.inverse_clarke(1.0, 0.0) == (1.0, -0.5)


def test_park_turns_a_rotating_vector_into_a_constant() -> None:
    th = np.linspace(-10.0, 10.0, 201)
    d, q = T.park(3.0 * np.cos(th + 0.4), 3.0 * np.sin(th + 0.4), th)
    np.testing.assert_allclose(d, 3.0 * math.cos(0.4), atol=1e-12)
    np.testing.assert_allclose(q, 3.0 * math.sin(0.4), atol=1e-12)
    al, be = T.inverse_park(d, q, th)
    np.testing.assert_allclose(al, 3.0 * np.cos(th + 0.4), atol=1e-12)
    np.testing.assert_allclose(be, 3.0 * np.sin(th + 0.4), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e4, 1e4))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = T.wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


def test_wrap_angle_boundaries_and_arrays() -> None:
    assert T.wrap_angle(math.pi) == math.pi
    assert T.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert T.wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert T.wrap_angle(-0.5) == -0.5  # in range: unchanged, bit for bit
    x = np.array([-7.0, -math.pi, -0.5, 0.0, math.pi, 4.0, 1e3])
    assert T.wrap_angle(x).tolist() == [T.wrap_angle(float(v)) for v in x]


def test_compiled_forms_are_the_same_functions() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b, c, th = rng.uniform(-50.0, 50.0, 4)
        assert T.clarke_jit(a, b) == T.clarke(a, b)
        assert T.clarke3_jit(a, b, c) == T.clarke3(a, b, c)
        assert T.inverse_clarke_jit(a, b) == T.inverse_clarke(a, b)
        assert T.inverse_clarke3_jit(a, b) == T.inverse_clarke3(a, b)
        assert T.park_jit(a, b, th) == pytest.approx(T.park(a, b, th), abs=1e-12)
        assert T.inverse_park_jit(a, b, th) == pytest.approx(T.inverse_park(a, b, th), abs=1e-12)
        assert T.wrap_angle_jit(th) == T.wrap_angle(th)
