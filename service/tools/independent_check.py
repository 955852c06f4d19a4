"""fluxtrack on data from a simulator it has never seen: motulator's sensorless 2.2 kW drive.

`python -m fluxtrack.tools.independent_check --out DIR [--seed N] [--right-file]`: writes
samples.csv, machine.toml, estimates_<algorithm>.csv, report.md (the table) and speed.png.

motulator (Aalto University's drive simulator, a test dependency pinned to 0.5.0) runs its own
example machine in its own closed loop: a 2.2 kW, 400 V, 4-pole induction motor whose main flux
saturates (its stator inductance curve after Qu et al. 2012), sensorless current-vector control
with its reduced-order flux observer, one sample of computational delay. We change three things,
the same for its observer and for fluxtrack:
- the **parameter file** both are given is wrong against the machine, as in the `im-real-*`
  scenarios: R_s x1.25, R_R x0.8, L_M x0.9 of motulator's own inverse-Gamma estimates
  (`--right-file`: its estimates as they are);
- the **current sensors** add white noise of 0.3 % of the rated peak current per phase, from
  0.1 s on (the drive magnetises first: with the noise from the first sample, motulator's own
  observer runs its speed to ~2,300 rad/s electrical at standstill and the drive never starts);
- the run: magnetise, 0.5 pu speed from 0.2 s, rated load from 0.75 s (motulator's example),
  then 0.1 pu from 1.5 s under that load.

From its record we write what a drive would put on the bus: per sample k the current at t_k (as
both observers saw it) and the mean voltage over [t_k - T_s, t_k) (the duty ratios it computed
two samples earlier, its one-sample delay, times u_dc, back through Clarke); the true speed as
the truth column. fluxtrack reads that file through `fluxtrack replay`'s own path (the sample CSV
and a machine TOML, no encoder column) and its speed errors are set beside those of motulator's
observer over the same segments. Nothing of fluxtrack's is tuned to this machine: the machine
TOML is the (wrong) parameter file and the rating.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluxtrack.core.errors import ConfigError
from fluxtrack.tools import metrics as M

WRONG_FILE = {"R_s": 1.25, "R_R": 0.8, "L_M": 0.9}
NOISE_FRAC = 0.003  # of the rated peak current, per phase
NOISE_FROM = 0.1  # s
T_S = 250e-6  # motulator's default sampling period
T_STOP = 2.5
SEGMENTS = {
    "0.5 pu unloaded": (0.4, 0.75),
    "rated load step": (0.75, 1.0),
    "0.5 pu rated load": (1.0, 1.5),
    "down to 0.1 pu": (1.5, 1.8),
    "0.1 pu rated load": (1.8, 2.5),
}


@dataclass
class OtherRun:
    """What motulator's drive did: per sample t (s), i_s_ab [n, 2] (A, with the sensor noise),
    u_s_ab [n, 2] (V, the mean over the period before t), w_M (true, rad/s mechanical), w_M_obs
    (motulator's observer, rad/s mechanical); file: the inverse-Gamma parameter file both got."""

    t: np.ndarray
    i_s_ab: np.ndarray
    u_s_ab: np.ndarray
    w_M: np.ndarray
    w_M_obs: np.ndarray
    file: dict[str, float]
    rating: dict[str, float]


def _motulator():
    try:
        import motulator.drive.control.im as control
        from motulator.common.utils import abc2complex
        from motulator.drive import model, utils
    except ImportError as exc:
        raise ConfigError(f"the independent check needs motulator 0.5 (pip install 'motulator==0.5.0'): {exc}") from None
    return control, model, utils, abc2complex


def simulate(seed: int = 1, right_file: bool = False, t_stop: float = T_STOP) -> OtherRun:
    """Run motulator's sensorless drive (module docstring) and return its record."""
    control, model, utils, abc2complex = _motulator()
    nom = utils.NominalValues(U=400, I=5, f=50, P=2.2e3, tau=14.6)
    n_p = 2
    base = utils.BaseValues.from_nominal(nom, n_p=n_p)

    def L_s(psi, L_su=0.34, beta=0.84, S=7.0):  # motulator's saturation curve (its example)
        return L_su / (1.0 + (beta * psi) ** S)

    machine = model.InductionMachine(utils.InductionMachinePars(n_p=n_p, R_s=3.7, R_r=2.5, L_ell=0.023, L_s=L_s))
    mechanics = model.StiffMechanicalSystem(J=0.015, tau_L=lambda t: (t > 0.75) * nom.tau)
    mdl = model.Drive(model.VoltageSourceConverter(u_dc=540.0), machine, mechanics)
    est = {"R_s": 3.7, "R_R": 2.1, "L_sgm": 0.021, "L_M": 0.224}
    if not right_file:
        est = {k: float(v * WRONG_FILE.get(k, 1.0)) for k, v in est.items()}
    par = utils.InductionMachineInvGammaPars(n_p=n_p, **est)
    cfg = control.CurrentReferenceCfg(par, max_i_s=1.5 * base.i, nom_u_s=base.u, nom_w_s=base.w)
    ctrl = control.CurrentVectorControl(par, cfg, J=0.015, T_s=T_S, sensorless=True)
    ctrl.ref.w_m = lambda t: (0.5 * base.w if t < 1.5 else 0.1 * base.w) if t > 0.2 else 0.0

    rng = np.random.default_rng(seed)
    sigma = NOISE_FRAC * base.i
    clean = machine.meas_currents
    machine.meas_currents = lambda: clean() + (rng.normal(0.0, sigma, 3) if mdl.t0 >= NOISE_FROM else 0.0)

    rec: list[tuple[float, complex, np.ndarray, float, float, float]] = []

    class _Recorder:
        """motulator's Simulation calls the control system once per sample: note what it saw."""

        def __call__(self, m):
            t, w_M = m.t0, m.mechanics.meas_speed()
            T_s, d_abc = ctrl(m)
            fbk = ctrl._data.fbk  # the feedback it just used (measured current, its estimate)
            rec.append((t, fbk.i_ss[-1], np.array(d_abc, dtype=float), w_M, fbk.w_m[-1] / n_p,
                        m.converter.meas_dc_voltage()))
            return T_s, d_abc

        def post_process(self):
            ctrl.post_process()

    model.Simulation(mdl, _Recorder()).simulate(t_stop=t_stop)
    n = len(rec)
    t = np.array([r[0] for r in rec])
    i = np.array([r[1] for r in rec])
    d = np.array([r[2] for r in rec]) * np.array([r[5] for r in rec])[:, None]
    u = np.array([abc2complex(row) for row in d])
    # the voltage over [t_{k-1}, t_k) is what was computed at t_{k-2} (one sample of delay)
    k = np.arange(2, n)
    return OtherRun(
        t=t[k], i_s_ab=np.column_stack([i.real, i.imag])[k], u_s_ab=np.column_stack([u.real, u.imag])[k - 2],
        w_M=np.array([r[3] for r in rec])[k], w_M_obs=np.array([r[4] for r in rec])[k], file=dict(est),
        rating={"i_n": float(base.i), "u_n": float(base.u), "w_M_n": 2.0 * math.pi * 1430.0 / 60.0,
                "tau_n": float(nom.tau)})


def machine_toml(run: OtherRun) -> str:
    """The drive's parameter file as fluxtrack's machine TOML: inverse-Gamma values are a T-model
    with no rotor leakage (L_m = L_r = L_M, L_s = L_M + L_sgm, R_r = R_R)."""
    f, r = run.file, run.rating
    return (
        "# motulator's 2.2 kW induction motor: the parameter file of the independent check\n"
        "[machine]\ntype = \"induction\"\nn_p = 2\n"
        f"R_s = {f['R_s']!r}\nL_s = {f['L_M'] + f['L_sgm']!r}\nR_r = {f['R_R']!r}\nL_r = {f['L_M']!r}\nL_m = {f['L_M']!r}\n"
        "J = 0.015\nB = 0.0\n"
        f"[rating]\ni_n = {r['i_n']!r}\nu_n = {r['u_n']!r}\nw_M_n = {r['w_M_n']!r}\ntau_n = {r['tau_n']!r}\n"
        f"[sample]\nT_s = {T_S!r}\n")


def write_samples(run: OtherRun, path: Path) -> None:
    """The sample CSV of `fluxtrack replay` (t, i_alpha, i_beta, u_alpha, u_beta; truth w_M)."""
    data = np.column_stack([run.t, run.i_s_ab, run.u_s_ab, run.w_M])
    np.savetxt(path, data, delimiter=",", header="t,i_alpha,i_beta,u_alpha,u_beta,w_M", comments="", fmt="%.9g")


def speed_rms(t: np.ndarray, w_hat: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """Speed-error RMS (rad/s mechanical) per segment (NaN beyond a shortened run), and over
    all of them ("all": the segments' union, the start-up left out)."""
    rows = M.segment_metrics(t, {"w_M": w_hat}, {"w_M": w}, SEGMENTS)
    out = {name: math.nan for name in SEGMENTS}
    out.update({r.segment: r.w_M_rms for r in rows if r.segment != "all"})
    every = np.zeros(t.shape, dtype=bool)
    for t0, t1 in SEGMENTS.values():
        every |= (t >= t0) & (t < t1)
    out["all"] = M.rms(M.speed_error(w_hat[every], w[every]))
    return out


def check(out: Path, algorithms: tuple[str, ...] = ("ekf", "stf", "stf-pso"), seed: int = 1,
          right_file: bool = False, t_stop: float = T_STOP) -> dict[str, dict[str, float]]:
    """Simulate, write samples.csv and machine.toml to `out`, replay each algorithm over them:
    {"motulator observer": rms, algorithm: rms, ...} (`speed_rms`)."""
    from fluxtrack.tools.replay import replay

    out.mkdir(parents=True, exist_ok=True)
    run = simulate(seed, right_file, t_stop)
    samples, toml = out / "samples.csv", out / "machine.toml"
    write_samples(run, samples)
    toml.write_text(machine_toml(run))
    table = {"motulator observer": speed_rms(run.t, run.w_M_obs, run.w_M)}
    curves = {"motulator observer": (run.t, run.w_M_obs)}
    for a in algorithms:
        est, rec, _ = replay(str(samples), str(toml), a, str(out / f"estimates_{a}.csv"))
        table[a] = speed_rms(est.t, est.w_M, rec.truth["w_M"])
        curves[a] = (est.t, est.w_M)
    plot(run, curves, out / "speed.png")
    (out / "report.md").write_text(markdown(table) + "\n")
    return table


def plot(run: OtherRun, curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path) -> None:
    """speed.png: the true speed and each observer's estimate (top), their errors (bottom),
    the segments shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_e) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
    ax.plot(run.t, run.w_M, "k", lw=1.5, label="true (motulator's machine)")
    for name, (t, w) in curves.items():
        ax.plot(t, w, lw=0.8, label=name)
        ax_e.plot(t, w - np.interp(t, run.t, run.w_M), lw=0.8, label=name)
    for i, (t0, t1) in enumerate(SEGMENTS.values()):
        for a in (ax, ax_e):
            a.axvspan(t0, t1, color="0.9" if i % 2 else "0.95", zorder=0)
    ax.set_ylabel("w_M (rad/s)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("independent check: motulator's sensorless drive, the same wrong parameter file for both")
    ax_e.set_ylabel("speed error (rad/s)")
    ax_e.set_xlabel("t (s)")
    ax_e.set_ylim(-5.0, 5.0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(table: dict[str, dict[str, float]]) -> str:
    cols = [*SEGMENTS, "all"]
    lines = ["| speed RMS (rad/s) | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for name, row in table.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.2f}" for c in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fluxtrack.tools.independent_check", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, metavar="DIR", help="directory for samples.csv, machine.toml, estimates")
    p.add_argument("--seed", type=int, default=1, help="sensor-noise seed")
    p.add_argument("--right-file", action="store_true", help="give both observers motulator's own parameter estimates")
    p.add_argument("--algorithms", default="ekf,stf,stf-pso", help="fluxtrack algorithms to replay (comma-separated)")
    args = p.parse_args(argv)
    try:
        table = check(Path(args.out), tuple(a for a in args.algorithms.split(",") if a), args.seed, args.right_file)
    except ConfigError as exc:
        print(f"independent_check: error: {exc}", file=sys.stderr)
        return 2
    print(markdown(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
