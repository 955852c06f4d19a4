"""Inverter: SVPWM linear voltage limit (circular, angle kept) and the dead-time error."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fluxtrack.sim_ecu.inverter import Inverter, dead_time_error, limit_circular


def test_limit_is_u_dc_over_sqrt3_and_keeps_the_angle():
    inv = Inverter(U_DC=560.0)
    assert inv.u_max == 560.0 / math.sqrt(3)
    for ang in np.linspace(-3, 3, 13):
        u = (1000 * math.cos(ang), 1000 * math.sin(ang))
        (ua, ub), _ = inv.apply(u, (0.0, 0.0))
        assert math.hypot(ua, ub) == pytest.approx(inv.u_max, rel=1e-12)
        assert math.atan2(ub, ua) == pytest.approx(ang, abs=1e-12)
    # inside the limit: untouched
    assert limit_circular(100.0, -50.0, inv.u_max) == (100.0, -50.0, False)


@settings(max_examples=200, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50))
def test_dead_time_error_opposes_the_current(i_a, i_b):
    e_a, e_b = dead_time_error(i_a, i_b, 3.0, 0.0)
    if math.hypot(i_a, i_b) > 1e-9:
        assert e_a * i_a + e_b * i_b < 0  # always absorbs power: pulls the voltage against i
        # magnitude between the hexagon's inner and outer radius: 4/3 u_dt * (sqrt3/2 .. 1)
        assert 4 / 3 * 3.0 * math.sqrt(3) / 2 - 1e-9 <= math.hypot(e_a, e_b) <= 4 / 3 * 3.0 + 1e-9


def test_dead_time_error_on_the_phase_a_axis():
    e_a, e_b = dead_time_error(2.0, 0.0, 3.0, 0.0)  # i_a = 2, i_b = i_c = -1
    assert abs(e_a + 4 / 3 * 3.0) < 1e-12 and abs(e_b) < 1e-12
    e_a, e_b = dead_time_error(-2.0, 0.0, 3.0, 0.0)
    assert abs(e_a - 4 / 3 * 3.0) < 1e-12


def test_dead_time_band_is_linear_near_zero_and_reported_voltage_excludes_it():
    inv = Inverter(U_DC=310.0, u_dt=2.0, i_band=0.5)
    small = dead_time_error(0.01, 0.0, 2.0, 0.5)
    large = dead_time_error(0.02, 0.0, 2.0, 0.5)
    assert abs(large[0] - 2 * small[0]) < 1e-12  # linear zone
    reported, applied = inv.apply((10.0, 5.0), (3.0, 0.0))
    assert reported == (10.0, 5.0)
    assert applied[0] < reported[0]  # the plant sees the error, the report does not
