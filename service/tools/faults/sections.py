"""The built-in sections of the faults report (registered on import)."""

from __future__ import annotations

from fluxtrack.tools.faults import e2e_injection as E
from fluxtrack.tools.faults import health_faults as H
from fluxtrack.tools.faults.fault_report import Section, SectionResult, register


def _rate_row(c: E.DetectionCount) -> dict:
    def exp(p):
        return "-" if p is None else f"{100 * p:.4f} %"

    if c.expected_crc is None:
        crc_ok = "-"
    elif c.exhaustive:  # an exact count: the measured patterns must be exactly the predicted ones
        crc_ok = "yes (exact)" if c.undetected_crc == round(c.expected_crc * c.trials) else "NO"
    elif c.expected_crc == 0:
        crc_ok = "yes" if c.undetected_crc == 0 else "NO"
    else:
        crc_ok = "yes" if E.binomial_consistent(c.undetected_crc, c.trials, c.expected_crc) else "NO"
    return {
        "corruption": c.kind + (" (exhaustive)" if c.exhaustive else ""), "payloads": c.payloads, "trials": c.trials,
        "undetected, CRC only": c.undetected_crc, "rate CRC only [95 % CI]": E.fmt_rate(c.undetected_crc, c.trials),
        "theory CRC": exp(c.expected_crc), "consistent": crc_ok,
        "undetected, CRC + counter": c.undetected_rx, "rate CRC + counter [95 % CI]": E.fmt_rate(c.undetected_rx, c.trials),
        "theory CRC + counter": exp(c.expected_rx),
    }


def e2e_detection(quick: bool) -> SectionResult:
    n_pay = 4 if quick else 30
    frames = E.sample_frames(n_pay + 1, seed=5)
    rows = [_rate_row(E.bit_errors(frames, 1)), _rate_row(E.bit_errors(frames, 2))]
    three = E.bit_errors(frames[:3] if quick else frames[:9], 3)  # exhaustive 41664 per payload
    rows.append(_rate_row(three))
    rows.append(_rate_row(E.bit_errors(E.sample_frames(201 if not quick else 21, seed=6), 3, limit=2000, seed=7)))
    und4, tot4 = E.syndrome_undetected(4)
    und3, tot3 = E.syndrome_undetected(3)
    many = E.sample_frames(200, seed=8)
    n_rand = 50_000 if quick else 1_000_000
    rows.append(_rate_row(E.random_corruption(many, n_rand, "bytes")))
    rows.append(_rate_row(E.random_corruption(many, n_rand, "burst")))
    notes = [
        "Frames: real DRIVE_SAMPLE frames (codec-encoded, E2E P01), every bit of the 8-byte frame (CRC byte included) "
        "may be hit; each corrupted frame is judged as the next frame of a running stream (receiver primed with its predecessor).",
        f"CRC-8 SAE J1850 (0x1D) is primitive, so its Hamming distance over these 80 bits (16-bit data id + 64) is 3: "
        f"every 1- and 2-bit error is detected, but {und3} of {tot3} 3-bit patterns ({100 * und3 / tot3:.3f} %) and "
        f"{und4} of {tot4} 4-bit patterns ({100 * und4 / tot4:.3f} %) are not (computed by linearity, equal to the "
        "exhaustive decode count). The CRC verdict does not depend on the payload (linear code); the counter adds the "
        "payload dependence. On a real bus CAN's own CRC-15 (HD 6) catches wire errors first; E2E guards the path beyond.",
        "Random payload: theory 2^-8 (CRC only) and 3/16 x 2^-8 (a random counter nibble passes for 3 of 16 values: "
        "delta 1..max_delta). k-bit theory: the fraction of k-bit patterns with zero syndrome (by linearity). Burst: 9..64 bits, theory per burst length (2^-7 at 9 bits, 2^-8 above). "
        "'consistent': measured count inside the 99.9 % binomial band of the theory.",
    ]
    return SectionResult("E2E: detection of corrupted frames", rows, notes)


def e2e_masquerade(quick: bool) -> SectionResult:
    m = E.masquerades(drives=(0, 1, 7, 15) if quick else tuple(range(16)), payloads=2 if quick else 3)
    rows = [{"trials": m.trials, "accepted": m.accepted, **{f"rejected {k}": v for k, v in sorted(m.kinds.items())}}]
    notes = ["Real DRIVE_SAMPLE and EST_COMMAND frames of each drive re-sent under every other 8-byte fluxtrack id "
             "of every drive (counter made the expected next one, so only the data id in the CRC can catch it).",
             "All fluxtrack ids share bits 8..10, so two ids differ in the low byte only: an error polynomial of "
             "degree <= 7 is never a multiple of the degree-8 CRC polynomial, so every such masquerade fails the CRC (proof, "
             "and measured)."]
    if m.skipped:
        notes.append("Left out (the codec could not encode a primer): " + "; ".join(m.skipped))
    return SectionResult("E2E: masquerade (payload under another id / drive)", rows, notes)


def e2e_sequence(quick: bool) -> SectionResult:
    from fluxtrack.runtime.config import SupervisionConfig

    st = SupervisionConfig()
    res = E.sequence_faults(st)
    rows = [{"fault": r.name, "what": r.description, "rejected": r.rejected, "lost (counted)": r.lost,
             "slots to DEGRADED": "-" if r.to_degraded is None else r.to_degraded,
             "good frames to VALID": "-" if r.recover is None else r.recover,
             "stale accepted": r.stale, "stale published VALID": r.stale_valid,
             "numbering offset": r.offset, "worst state": r.max_state.lower()} for r in res]
    m = E.counter_modulo()
    notes = [
        "Measured with fluxtrack.runtime.supervision.DriveSupervisor driven as service/runtime/pipeline.py does (decode -> lost / INITIAL -> "
        f"on_sample -> publish_state; tick at every slot), SupervisionConfig defaults (coast {st.coast_cycles}, "
        f"recover {st.recover_samples}, fault {st.fault_cycles} periods), receiver max_delta 3, resync 3, counter modulo {m}; "
        "the estimator's own state taken as VALID.",
        "A gap of 3+ frames exceeds the receiver's max_delta: 2 more good frames are rejected (WRONG_SEQUENCE) before the "
        "resync, the gap length is then unknown, the estimate is DEGRADED for recover_samples and the sample numbering "
        "keeps the offset shown. So supervision's coast_cycles (10) only applies to gaps <= max_delta - 1 on classic "
        "frames; raising the receiver's max_delta to coast_cycles + 1 would coast them (cost: older frames accepted).",
        f"Counter aliasing (inherent to a 4-bit counter): a frame delayed by {m - 3}..{m - 1} frames, or a replay of old "
        "frames whose counters happen to continue the sequence, is accepted as fresh and published VALID (see 'stale "
        f"published VALID'); a silence of exactly {m} frames is taken as no gap. E2E P01 has no freshness value: only "
        "timestamps (silence vs counter gap, a service check) or SecOC-style freshness could catch these.",
    ]
    return SectionResult("E2E: sequence faults through the service supervision", rows, notes)


def health_section(quick: bool) -> SectionResult:
    res = H.run_cases(quick)
    rows = H.results_rows(res)
    from fluxtrack.runtime.health import HealthConfig, nis_band

    s = HealthConfig()
    lo, hi = nis_band(s.window, s.nis_alpha)
    notes = [
        f"HealthConfig defaults: checks every {s.check_every} samples, window {s.window} samples, chi-square band of the "
        f"mean NIS [{lo:.2f}, {hi:.2f}] (alpha {s.nis_alpha}), speed tolerance 5 % of w_M_n (encoder), "
        f"t_detect {s.t_detect * 1e3:.0f} ms, t_clear {s.t_clear * 1e3:.0f} ms, t_retry {s.t_retry * 1e3:.0f} ms.",
        "Times from the fault onset (0: the estimator got the wrong machine TOML from the start; the plant-step cases: "
        "the step at 1.5 s). 'estimate wrong after': the 20 ms mean of |w_M - truth| first above the tolerance.",
        "Wrong n_p, and for the IM R_r (steady state) and J (absorbed by the tau_L state), are invisible in the NIS: "
        "n_p does not enter the electrical model. They are caught by the encoder plausibility check only; without an "
        "encoder they are undetectable from currents and voltages (measured NIS unchanged).",
        "The shipped tunings run below the chi-square band (mean NIS ~0.3: R larger than the simulated sensor noise): "
        "counted as nis_low, never an alarm.",
    ]
    for r in res:
        if r.events:
            notes.append(f"{r.case.name}: " + "; ".join(r.events[:4]) + (" ..." if len(r.events) > 4 else ""))
    return SectionResult("Estimator health under wrong parameters", rows, notes)


def health_cost(quick: bool) -> SectionResult:
    rows = []
    for algo in ("stf", "pmsm-ekf"):
        b = H.bench_health(n=5000 if quick else 20000, repeats=3 if quick else 5, algorithm=algo)
        rows.append({"algorithm": algo, "step (us/sample)": b["step_us"], "step + health (us/sample)": b["guarded_us"],
                     "overhead": f"{100 * b['overhead']:.1f} %", "pipeline (us/sample)": b["pipeline_us"],
                     "pipeline + health": b["pipeline_guarded_us"], "pipeline overhead": f"{100 * b['pipeline_overhead']:.1f} %"})
    return SectionResult("Health supervision cost (hot path)", rows,
                         ["Medians of the per-sample time over recorded samples; health adds two additions per sample "
                          "and the checks every check_every samples (eigenvalues of P every cov_every-th). 'pipeline': decode "
                          "DRIVE_SAMPLE -> Sample -> step -> encode EST_STATE, the service's per-sample path without bus I/O."])


register(Section("e2e", e2e_detection, 3.0))
register(Section("masquerade", e2e_masquerade, 0.5))
register(Section("sequence", e2e_sequence, 0.5))
register(Section("health", health_section, 6.0))
register(Section("cost", health_cost, 1.0))


def _timeouts(quick: bool) -> SectionResult:
    from fluxtrack.tools.faults import timeouts

    return timeouts.section(quick)


def _bus(quick: bool) -> SectionResult:
    from fluxtrack.tools.faults import bus_faults

    return bus_faults.section(quick)


def _soak(quick: bool, bars: bool = True) -> SectionResult:
    from fluxtrack.tools.faults import soak

    return soak.section(quick, bars=bars)


register(Section("timeouts", _timeouts, 2.0))
register(Section("bus", _bus, 1.0))
register(Section("soak", _soak, 1.0, own_bar=True))
