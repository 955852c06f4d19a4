"""One induction machine in its three equivalent circuits (T, Gamma, inverse-Gamma machine TOMLs):
the estimators run on the same simulated drive give the same speed, and the rotor flux scaled by
the circuit's rotor-side factor a (fluxtrack.core.machines: gamma a = L_s / L_m, inverse-gamma
a = L_m / L_r)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fluxtrack.core.machines import im_circuit, load_machine
from fluxtrack.core.signals import SampleBatch
from fluxtrack.estimators.base import create
from fluxtrack.estimators.im.model import moved_inductances
from fluxtrack.estimators.im.tuning import default_im_tuning, with_changes
from fluxtrack.sim_ecu.drive import run
from fluxtrack.sim_ecu.scenario import MACHINE_DIR, load_scenario

def _referral(p, L_s: np.ndarray) -> np.ndarray:
    """L_m / L_r of the machine p with its L_s moved to each of L_s (``moved_inductances``)
    over the file's."""
    out = np.empty(len(L_s))
    for k, v in enumerate(L_s):
        L_m, L_r, _ = moved_inductances.py_func(float(v), p.L_s, p.L_m, p.L_r, p.R_r, 1.0)
        out[k] = (L_m / L_r) / (p.L_m / p.L_r)
    return out


W_TOL = 1e-9      # rad/s: the forms differ only by float rounding of the converted values (seen: 1.3e-13)
PSI_RTOL = 1e-9   # relative, on the flux magnitude


@pytest.fixture(scope="module")
def drive():
    """im-stf-paper to 2.4 s: 2 rad/s, the R_s/J jump at 1.5 s, the step to 80 rad/s at 2 s."""
    return run(load_scenario("im-stf-paper").shortened(2.4), seed=1)


@pytest.fixture(scope="module")
def forms(tmp_path_factory):
    """The shipped T-model im-paper and the same machine written as Gamma and inverse-Gamma
    machine files (by hand-checkable formulas, not by the loader's own conversion)."""
    base = load_machine("im-paper")
    p = base.params
    text = (MACHINE_DIR / "im-paper.toml").read_text()
    head, rest = text.split("[rating]", 1)
    tmp = tmp_path_factory.mktemp("circuits")
    g, ig = p.L_s / p.L_m, p.L_m / p.L_r
    values = {
        "gamma": {"R_s": p.R_s, "R_R": g * g * p.R_r, "L_M": p.L_s, "L_l": g * g * p.L_r - p.L_s},
        "inverse-gamma": {"R_s": p.R_s, "R_R": ig * ig * p.R_r, "L_sgm": p.L_s - p.L_m**2 / p.L_r,
                          "L_M": p.L_m**2 / p.L_r},
    }
    out = {"T": (base, 1.0)}
    for model, a in (("gamma", g), ("inverse-gamma", ig)):
        v = values[model]
        assert v == pytest.approx(im_circuit(p, model), rel=1e-12)  # the loader's inverse agrees
        f = tmp / f"{model}.toml"
        f.write_text(f'[machine]\ntype = "induction"\nmodel = "{model}"\nn_p = {p.n_p}\n'
                     + "".join(f"{k} = {x!r}\n" for k, x in v.items())
                     + f"J = {p.J!r}\nB = {p.B!r}\n\n[rating]{rest}")
        out[model] = (load_machine(f), a)
    return out


def test_the_forms_load_as_t_models_with_one_leakage_zero(forms):
    t = forms["T"][0].params
    g, ig = forms["gamma"][0].params, forms["inverse-gamma"][0].params
    assert g.L_m == g.L_s and ig.L_m == ig.L_r  # zero stator / zero rotor leakage
    for q in (g, ig):  # the circuit invariants
        assert q.sigma == pytest.approx(t.sigma, rel=1e-12) and q.T_r == pytest.approx(t.T_r, rel=1e-12)
        assert q.L_m**2 / q.L_r == pytest.approx(t.L_m**2 / t.L_r, rel=1e-12)
        assert q.nominal() == t.nominal()  # the shipped [rating]


@pytest.mark.parametrize("algorithm", ["ekf", "stf", "stf-pso"])
def test_three_forms_give_the_same_speed_and_the_documented_flux(drive, forms, algorithm):
    b = SampleBatch(t=drive.t, i_s_ab=drive.i_s_ab, u_s_ab=drive.u_s_ab, w_M_meas=drive.w_M_enc)
    res = {}
    for model, (spec, a) in forms.items():
        tun = default_im_tuning(spec.params, spec.T_s)
        if algorithm == "stf-pso":  # rounds small enough for a unit test; the encoder as reference
            tun = with_changes(tun, pso=dataclasses.replace(tun.pso, n_particles=16, iter_max=25))
        est = create(algorithm, spec.params, spec.T_s, tun, realtime=False)
        try:
            res[model] = (est.run_batch(b), a)
        finally:
            est.close()
    ref = res["T"][0]
    late = (drive.t > 0.5) & ((drive.t < 2.0) | (drive.t > 2.2))  # settled, the speed step left out
    # the estimate is a real one (so that equal means something): it follows the drive
    assert np.sqrt(np.mean((ref.w_M[late] - drive.w_M[late]) ** 2)) < 1.0
    if algorithm == "stf-pso":
        assert np.max(np.abs(ref.R_s[drive.t > 2.0] / drive.R_s[drive.t > 2.0] - 1)) < 0.1  # it tracked
    for model in ("gamma", "inverse-gamma"):
        eb, a = res[model]
        assert np.max(np.abs(eb.w_M - ref.w_M)) < W_TOL, model
        assert np.max(np.abs(eb.R_s - ref.R_s)) < 1e-6 * ref.R_s.max() and np.max(np.abs(eb.J - ref.J)) < 1e-6
        # the published flux is the circuit's own: a x the T-model's; its angle is the same.
        # Where stf-pso moved L_s, the step is the main flux's and each circuit keeps its form
        # (model.moved_inductances), so a follows the moved L_m / L_r of both
        mag, mag_ref = np.hypot(*eb.psi_r_ab.T), np.hypot(*ref.psi_r_ab.T)
        ok = mag_ref > 0.05
        assert ok.mean() > 0.9
        a_t = a * _referral(forms["T"][0].params, ref.L_s) / _referral(forms[model][0].params, eb.L_s)
        np.testing.assert_allclose(mag[ok], a_t[ok] * mag_ref[ok], rtol=PSI_RTOL)
        d = np.angle(np.exp(1j * (eb.theta_e - ref.theta_e)))
        assert np.max(np.abs(d[ok])) < 1e-6
        assert abs(a - 1.0) > 0.05  # the forms really differ (the flux check is not vacuous)
