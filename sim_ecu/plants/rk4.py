"""The plants' integrator: classic RK4 with sub-steps, written once for any plant derivative.

`make_rk4_step(derivative)` compiles the sub-step loop around one plant's
`derivative(x, u, p, imposed, dx)` (an njit function, called directly). The plant's own `step`
(njit, cache=True) calls the result and wraps its angle state. The loop is inlined into that
step (the compiled code is the hand-written loop's, at its cost) and cached with it: a closure
is not cached on its own (numba keys its cache on the captured dispatcher, new in every
process), and numba does not see edits here, so touch the plant modules (or clear their
__pycache__) after changing this file.
"""

from __future__ import annotations

from numba import njit


def make_rk4_step(derivative):
    """An njit `rk4_step(x, u, p, T_s, n_sub, imposed, work)` over `derivative`.

    It advances x in place over T_s with the input u held, n_sub RK4 sub-steps of T_s / n_sub;
    work: preallocated (5, len(x)) scratch array (no allocation).
    """

    @njit(inline="always")
    def rk4_step(x, u, p, T_s, n_sub, imposed, work):
        h = T_s / n_sub
        k1 = work[0]
        k2 = work[1]
        k3 = work[2]
        k4 = work[3]
        xt = work[4]
        n = x.shape[0]
        for _ in range(n_sub):
            derivative(x, u, p, imposed, k1)
            for i in range(n):
                xt[i] = x[i] + 0.5 * h * k1[i]
            derivative(xt, u, p, imposed, k2)
            for i in range(n):
                xt[i] = x[i] + 0.5 * h * k2[i]
            derivative(xt, u, p, imposed, k3)
            for i in range(n):
                xt[i] = x[i] + h * k3[i]
            derivative(xt, u, p, imposed, k4)
            for i in range(n):
                x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])

    return rk4_step
