"""Two-level voltage-source inverter, averaged over one PWM period.

- Voltage limit of SVPWM in its linear range: |u_s_ab| <= U_DC / sqrt(3), limited circularly
  (the angle of the reference is kept, only its length is cut).
- Dead-time voltage error: each phase loses u_dt * sign(i_phase) (V), i.e. the mean phase
  voltage is pulled against the phase current; optionally a linear zone |i| < i_band (A)
  models the smooth zero crossing that parasitic capacitances give.

Dead-time compensation (optional, u_comp V per phase): the modulator adds u_comp sign(i_x)
back along the *measured* phase current (the same linear zone), as drives do with the nominal
dead time and device drop. The residual is u_dt - u_comp away from the zero crossings and
up to u_dt + u_comp where the measured sign (offset, noise) disagrees with the true one.
Sampling is PWM-synchronous (at the carrier peak, where the current ripple crosses its mean):
the averaged model's current is the sampled one, the ripple does not alias.

What the drive *reports* (DRIVE_SAMPLE U_ALPHA/U_BETA, CSV u_alpha/u_beta) is the reference
after limiting, which is all a real inverter knows; the plant gets that plus the dead-time
error, so estimators see a realistic voltage error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numba import njit

from fluxtrack.core.transforms import SQRT3, clarke3_jit, inverse_clarke3_jit


@njit(cache=True)
def limit_circular(u_a, u_b, u_max):
    """(u_a, u_b) cut to length u_max, angle kept; second return: True if it was limited."""
    mag2 = u_a * u_a + u_b * u_b
    if mag2 > u_max * u_max:
        k = u_max / math.sqrt(mag2)
        return u_a * k, u_b * k, True
    return u_a, u_b, False


@njit(cache=True)
def _sgn(i, i_band):
    if i_band > 0.0 and abs(i) < i_band:
        return i / i_band
    if i > 0.0:
        return 1.0
    if i < 0.0:
        return -1.0
    return 0.0


@njit(cache=True)
def dead_time_error(i_a, i_b, u_dt, i_band):
    """Mean alpha/beta voltage error (V) of dead time for the stator current i_s_ab (A).

    Phase currents by inverse amplitude-invariant Clarke; the per-phase error -u_dt sign(i_x)
    goes back through the Clarke transform (its common mode drops out).
    """
    if u_dt == 0.0:
        return 0.0, 0.0
    i_pa, i_pb, i_pc = inverse_clarke3_jit(i_a, i_b)
    return clarke3_jit(-u_dt * _sgn(i_pa, i_band), -u_dt * _sgn(i_pb, i_band), -u_dt * _sgn(i_pc, i_band))


@njit(cache=True, inline="always")
def apply_into(out, u_in, u_max, i_a, i_b, u_dt, i_band, u_comp=0.0, i_meas_a=0.0, i_meas_b=0.0):
    """Kernel form of `Inverter.apply`: the reference in out[0:2] is limited there (reported),
    and that plus the dead-time error for the true current (i_a, i_b) (A) minus the
    compensation's for the measured current (i_meas_a, i_meas_b) goes into u_in[0:2] (V)."""
    u_a, u_b, _ = limit_circular(out[0], out[1], u_max)
    e_a, e_b = dead_time_error(i_a, i_b, u_dt, i_band)
    c_a, c_b = dead_time_error(i_meas_a, i_meas_b, u_comp, i_band)
    out[0] = u_a
    out[1] = u_b
    u_in[0] = u_a + e_a - c_a
    u_in[1] = u_b + e_b - c_b


@dataclass(frozen=True)
class Inverter:
    """U_DC (V) DC link; u_dt (V) dead-time voltage per phase (= t_dead / T_pwm * U_DC);
    i_band (A) linear zone of the dead-time sign, 0 for a hard sign."""

    U_DC: float
    u_dt: float = 0.0
    i_band: float = 0.0
    u_comp: float = 0.0

    @property
    def u_max(self) -> float:
        """Largest |u_s_ab| in the SVPWM linear range (V)."""
        return self.U_DC / SQRT3

    def apply(
        self, u_ref_ab: tuple[float, float], i_s_ab: tuple[float, float],
        i_meas_ab: tuple[float, float] | None = None,
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """(reported, applied): the limited reference, and that plus the dead-time error of the
        true current i_s_ab minus the compensation along the measured i_meas_ab (default: the
        true current)."""
        u_a, u_b, _ = limit_circular(u_ref_ab[0], u_ref_ab[1], self.u_max)
        e_a, e_b = dead_time_error(i_s_ab[0], i_s_ab[1], self.u_dt, self.i_band)
        im = i_s_ab if i_meas_ab is None else i_meas_ab
        c_a, c_b = dead_time_error(im[0], im[1], self.u_comp, self.i_band)
        return (u_a, u_b), (u_a + e_a - c_a, u_b + e_b - c_b)
