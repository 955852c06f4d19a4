"""An independent numpy strong tracking filter for the induction machine, for tests only.

Written from the equations (shared/notes/models.md: the T-model in the stator frame, the STF of
Zhou, Xi & Zhang as the IM paper uses it), not from the compiled kernel: plain matrices, no
scratch layouts. Per sample k (voltage u_k, current i_k):

    x- = f_d(x, u_k)                          Heun (or Euler) step of the continuous model
    F  = d f_d / d x                          exact Jacobian of that step
    gamma = i_k - H x-
    V  = gamma gamma^T (first sample), else (rho V + gamma gamma^T) / (1 + rho)
    M  = H F P F^T H^T,  N = V - H Q H^T - beta R,  lambda = min(lam_max, max(1, tr N / tr M))
    P- = lambda F P F^T + Q
    K  = P- H^T (H P- H^T + R)^-1,  x = x- + K gamma,  P = (I - K H) P- (I - K H)^T + K R K^T

lambda is held at 1 while `fade_allowed` is False (the service's rule: no fading before the
filter has converged); with lam_max = 1 this is the plain EKF.
"""

from __future__ import annotations

import numpy as np


class ReferenceImStf:
    def __init__(self, params, T_s: float, tuning) -> None:
        self.p, self.T = params, float(T_s)
        self.nx = nx = len(tuning.Q)
        self.Q = np.diag(np.asarray(tuning.Q, float))
        self.R = np.diag(np.asarray(tuning.R, float))
        self.P = np.diag(np.asarray(tuning.P0, float))
        self.x = np.asarray(tuning.x0[:nx], float).copy()
        self.rho, self.beta, self.lam_max = tuning.rho, tuning.beta, tuning.lam_max
        if tuning.discretisation not in ("heun", "euler"):
            raise ValueError(f"the reference STF discretises by Heun or Euler, not {tuning.discretisation!r}")
        self.heun = tuning.discretisation == "heun"
        self.H = np.eye(2, nx)
        self.V: np.ndarray | None = None
        self.lam = 1.0

    # the machine, electrical speed w = n_p w_M, rotor flux psi (models.md)
    def _consts(self):
        p = self.p
        sigma = 1.0 - p.L_m**2 / (p.L_s * p.L_r)
        T_r = p.L_r / p.R_r
        eta = p.L_m / (sigma * p.L_s * p.L_r)
        xi = (p.R_s * p.L_r**2 + p.R_r * p.L_m**2) / (sigma * p.L_s * p.L_r**2)
        return sigma, T_r, eta, xi

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        p = self.p
        sigma, T_r, eta, xi = self._consts()
        ia, ib, pa, pb, w = x[:5]
        tau_L = x[5] if self.nx == 6 else 0.0
        tau_M = 1.5 * p.n_p * (p.L_m / p.L_r) * (pa * ib - pb * ia)
        d = np.array([
            -xi * ia + (eta / T_r) * pa + eta * w * pb + u[0] / (sigma * p.L_s),
            -xi * ib + (eta / T_r) * pb - eta * w * pa + u[1] / (sigma * p.L_s),
            (p.L_m / T_r) * ia - pa / T_r - w * pb,
            (p.L_m / T_r) * ib - pb / T_r + w * pa,
            # J dw_M/dt = tau_M - tau_L - B w_M, in electrical speed
            p.n_p * (tau_M - tau_L - p.B * w / p.n_p) / p.J,
            0.0,
        ])
        return d[: self.nx]

    def A(self, x: np.ndarray) -> np.ndarray:
        """df/dx of the continuous model."""
        p = self.p
        sigma, T_r, eta, xi = self._consts()
        ia, ib, pa, pb, w = x[:5]
        kt = p.n_p * 1.5 * p.n_p * (p.L_m / p.L_r) / p.J
        A = np.zeros((6, 6))
        A[0] = [-xi, 0.0, eta / T_r, eta * w, eta * pb, 0.0]
        A[1] = [0.0, -xi, -eta * w, eta / T_r, -eta * pa, 0.0]
        A[2] = [p.L_m / T_r, 0.0, -1.0 / T_r, -w, -pb, 0.0]
        A[3] = [0.0, p.L_m / T_r, w, -1.0 / T_r, pa, 0.0]
        A[4] = [-kt * pb, kt * pa, kt * ib, -kt * ia, -p.B / p.J, -p.n_p / p.J]
        return A[: self.nx, : self.nx]

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T, I = self.T, np.eye(self.nx)
        k1 = self.f(x, u)
        x1 = x + T * k1
        A1 = self.A(x)
        if not self.heun:
            return x1, I + T * A1
        x2 = x + 0.5 * T * (k1 + self.f(x1, u))
        return x2, I + 0.5 * T * (A1 + self.A(x1) @ (I + T * A1))

    def step(self, i_s, u_s, fade_allowed: bool) -> np.ndarray:
        u, y = np.asarray(u_s, float), np.asarray(i_s, float)
        H, Q, R = self.H, self.Q, self.R
        xp, F = self.predict(self.x, u)
        FPF = F @ self.P @ F.T
        g = y - H @ xp
        gg = np.outer(g, g)
        self.V = gg if self.V is None else (self.rho * self.V + gg) / (1.0 + self.rho)
        M = H @ FPF @ H.T
        N = self.V - H @ Q @ H.T - self.beta * R
        lam = max(1.0, np.trace(N) / np.trace(M))
        self.lam = min(lam, self.lam_max) if fade_allowed else 1.0
        Pp = self.lam * FPF + Q
        S = H @ Pp @ H.T + R
        K = Pp @ H.T @ np.linalg.inv(S)
        self.x = xp + K @ g
        IKH = np.eye(self.nx) - K @ H
        P = IKH @ Pp @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        return self.x
