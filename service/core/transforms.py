"""Clarke and Park transforms and the angle wrap: the one implementation of each.

Amplitude-invariant Clarke (a phase current of amplitude I gives |i_s_ab| = I):

    clarke(a, b)           two phases, a + b + c = 0:  alpha = a, beta = (a + 2 b)/sqrt(3)
    clarke3(a, b, c)       three phases, zero sequence removed:
                           alpha = (2 a - b - c)/3, beta = (b - c)/sqrt(3)
    inverse_clarke(al, be) -> (a, b):  a = alpha, b = (sqrt(3) beta - alpha)/2
    inverse_clarke3(al, be) -> (a, b, c), zero-sequence free
    park(al, be, theta)    -> (d, q), the stationary frame turned into the frame at angle theta
    inverse_park(d, q, theta) -> (alpha, beta)
    wrap_angle(theta)      to (-pi, pi]

Plain arithmetic on floats or numpy arrays alike (numpy's ceil/cos/sin). Numba kernels
call the `*_jit` forms: numba compiles these same functions and inlines them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SQRT3 = math.sqrt(3.0)
TWO_PI = 2.0 * math.pi


def clarke(a, b):
    """(alpha, beta) of two phase quantities (the third is -a - b)."""
    return a, (a + 2.0 * b) / SQRT3


def clarke3(a, b, c):
    """(alpha, beta) of three phase quantities; their common mode drops out."""
    return (2.0 * a - b - c) / 3.0, (b - c) / SQRT3


def inverse_clarke(alpha, beta):
    """(a, b) phase quantities of (alpha, beta), zero-sequence free (c = -a - b)."""
    return alpha, 0.5 * (SQRT3 * beta - alpha)


def inverse_clarke3(alpha, beta):
    """(a, b, c) phase quantities of (alpha, beta), zero-sequence free."""
    return alpha, 0.5 * (SQRT3 * beta - alpha), -0.5 * (SQRT3 * beta + alpha)


def park(alpha, beta, theta):
    """(d, q): the stationary-frame (alpha, beta) turned into the frame at angle theta (rad)."""
    c = np.cos(theta)
    s = np.sin(theta)
    return c * alpha + s * beta, -s * alpha + c * beta


def inverse_park(d, q, theta):
    """(alpha, beta) of (d, q) in the frame at angle theta (rad)."""
    c = np.cos(theta)
    s = np.sin(theta)
    return c * d - s * q, s * d + c * q


def wrap_angle(theta):
    """theta (rad) wrapped to (-pi, pi]; values already there come back unchanged."""
    return theta - TWO_PI * np.ceil((theta - math.pi) / TWO_PI)


# The same functions compiled, for numba kernels (inlined into the caller).
clarke_jit = njit(cache=True, nogil=True, inline="always")(clarke)
clarke3_jit = njit(cache=True, nogil=True, inline="always")(clarke3)
inverse_clarke_jit = njit(cache=True, nogil=True, inline="always")(inverse_clarke)
inverse_clarke3_jit = njit(cache=True, nogil=True, inline="always")(inverse_clarke3)
park_jit = njit(cache=True, nogil=True, inline="always")(park)
inverse_park_jit = njit(cache=True, nogil=True, inline="always")(inverse_park)
wrap_angle_jit = njit(cache=True, nogil=True, inline="always")(wrap_angle)
