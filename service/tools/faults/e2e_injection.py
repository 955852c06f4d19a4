"""E2E fault injection: corrupted, repeated, skipped, reordered, delayed and masqueraded frames.

Every frame is a real codec-encoded fluxtrack frame (`fluxtrack.dbc.codec.Encoder`, AUTOSAR E2E P01) and
every verdict comes from `Receiver.decode` (or, for "CRC only", from `fluxtrack.dbc.e2e.check`, the same C
check the receiver uses). Figures returned here are counts; `report.py` turns them into tables.

    frames = sample_frames(n, seed)                 # [(wire id, bytes)] DRIVE_SAMPLE, drive 0
    bit_errors(frames, k, limit=None, seed)         # k-bit flips over the whole 8-byte frame
    random_corruption(frames, trials, mode, seed)   # "bytes" (random payload) or "burst" (9..64 bit)
    masquerades(drives=range(16))                   # payload under other ids / other drives
    syndrome_undetected(k)                          # k-bit patterns the CRC misses (by linearity)
    sequence_faults(settings)                       # the service's supervision, per fault case
    clopper_pearson(k, n), binomial_consistent(k, n, p)

Why the CRC figures do not depend on the payload: P01's CRC-8 (0x1D, init 0, no final xor, data
id prepended) is linear, so a flipped pattern e goes undetected iff crc(e) equals e's bits in the
CRC byte, whatever the frame. The exhaustive runs still use many real payloads (the counter check
does depend on the payload: on which counter value the corrupted frame carries).

Sequence faults are measured with `fluxtrack.runtime.supervision.DriveSupervisor`, driven exactly as
`service/runtime/pipeline.py` (`DrivePipe.on_sample`/`step`) drives it: decode -> (lost, INITIAL after a resync =
discontinuity) -> `on_sample` -> `publish_state`; the estimator's own state is taken as VALID so
that only the supervision's reaction is measured.
"""

from __future__ import annotations

import itertools
import random
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

from fluxtrack.dbc.codec import Codec
from fluxtrack.dbc.e2e import check as e2e_check
from fluxtrack.dbc.e2e import protect as e2e_protect
from fluxtrack.runtime.config import SupervisionConfig
from fluxtrack.core.signals import EstimatorState
from fluxtrack.runtime.supervision import DriveSupervisor

FRAME_BITS = 64
CRC_BITS = 8
Frame = tuple[int, bytes]


# ------------------------------------------------------------------------------ frames

def sample_frames(n: int, seed: int = 0, drive_id: int = 0, name: str = "DRIVE_SAMPLE") -> list[Frame]:
    """n consecutive frames of `name` from one encoder (counters 0, 1, ..., 14, 0, ...), values
    drawn over most of each signal's range (A, V): realistic-looking, all different."""
    codec = Codec.load(drive_id)
    enc = codec.encoder(name)
    rnd = random.Random(seed)
    out = []
    for _ in range(n):
        if name == "DRIVE_SAMPLE":
            vals = (rnd.uniform(-100, 100), rnd.uniform(-100, 100), rnd.uniform(-500, 500), rnd.uniform(-500, 500))
        elif name == "EST_COMMAND":
            vals = (rnd.randrange(0, 6), rnd.randrange(0, 2), rnd.randrange(0, 3))
        else:
            raise ValueError(f"sample_frames: no value generator for {name}")
        out.append((enc.frame_id, enc.encode(*vals)))
    return out


def flip(data: bytes, bits: Iterable[int]) -> bytes:
    """`data` with the given bit positions (0 = LSB of byte 0) inverted."""
    b = bytearray(data)
    for i in bits:
        b[i >> 3] ^= 1 << (i & 7)
    return bytes(b)


class _Primed:
    """A receiver whose counter reference is one good frame: the frame under test is judged
    exactly as the next frame of a running stream (delta 1 if uncorrupted)."""

    def __init__(self, drive_id: int = 0) -> None:
        self.rx = Codec.load(drive_id).receiver()

    def judge(self, prev: Frame, frame_id: int, data: bytes):
        rx = self.rx
        rx.resync()
        first = rx.decode(prev[0], prev[1], False)
        assert first.ok, first  # the previous frame is a real, good frame
        return rx.decode(frame_id, data, False)


# ------------------------------------------------------------------------------ bit errors

@dataclass(frozen=True)
class DetectionCount:
    """Trials of one corruption kind: undetected by the CRC alone / by the whole receiver."""

    kind: str
    trials: int
    undetected_crc: int
    undetected_rx: int
    payloads: int = 0
    exhaustive: bool = False
    expected_crc: float | None = None  # theoretical undetected probability, CRC only
    expected_rx: float | None = None   # same with the counter check (random counter nibble)


def bit_errors(frames: Sequence[Frame], k: int, limit: int | None = None, seed: int = 1,
               progress: Callable[[int], None] | None = None) -> DetectionCount:
    """Flip k bits of frame j (j >= 1; frame j-1 primes the counter) for every k-subset of the 64
    bits (exhaustive) or `limit` random k-subsets per frame. A pattern counts as undetected when
    the CRC passes (CRC only) / when the receiver accepts the frame (CRC + counter)."""
    rnd = random.Random(seed)
    primed = _Primed()
    combos = list(itertools.combinations(range(FRAME_BITS), k)) if limit is None else None
    trials = und_crc = und_rx = 0
    for j in range(1, len(frames)):
        fid, data = frames[j]
        pats = combos if combos is not None else [tuple(rnd.sample(range(FRAME_BITS), k)) for _ in range(limit)]
        for pat in pats:
            bad = flip(data, pat)
            trials += 1
            if e2e_check(bad, fid):
                und_crc += 1
            if primed.judge(frames[j - 1], fid, bad).ok:
                und_rx += 1
        if progress is not None:
            progress(len(pats))
    und, tot = syndrome_undetected(k, frames[0]) if k <= 3 else (None, None)
    return DetectionCount(f"{k}-bit", trials, und_crc, und_rx, payloads=len(frames) - 1, exhaustive=limit is None,
                          expected_crc=None if und is None else und / tot, expected_rx=0.0 if und == 0 else None)


def syndrome_undetected(k: int, frame: Frame | None = None) -> tuple[int, int]:
    """(undetected, total) k-bit patterns over the 64-bit frame, computed by linearity: the
    syndrome of a pattern is the XOR of its single-bit syndromes, and it is undetected iff that is
    0. Validated against real checks for k <= 3 in the tests."""
    fid, data = frame if frame is not None else sample_frames(1)[0]
    syn = []
    for i in range(FRAME_BITS):
        b = bytearray(flip(data, (i,)))
        got = b[0]
        e2e_protect(b, fid)
        syn.append(got ^ b[0])
    und = tot = 0
    for pat in itertools.combinations(syn, k):
        tot += 1
        x = 0
        for s in pat:
            x ^= s
        und += x == 0
    return und, tot


# ------------------------------------------------------------------------------ random corruption

def _burst(rnd: random.Random, data: bytes, lo: int = CRC_BITS + 1, hi: int = FRAME_BITS) -> bytes:
    """A burst: length L in lo..hi bits at a random position, first and last bit flipped,
    the bits between random."""
    L = rnd.randint(lo, hi)
    start = rnd.randint(0, FRAME_BITS - L)
    bits = [start, start + L - 1] + [start + i for i in range(1, L - 1) if rnd.getrandbits(1)]
    return flip(data, bits)


def burst_expected(lo: int = CRC_BITS + 1, hi: int = FRAME_BITS) -> float:
    """Undetected probability of `_burst` for a CRC of degree r = 8 with a constant term: bursts
    of length <= r are all detected, of length r + 1 a fraction 2^-(r-1) is missed, longer ones
    2^-r (lengths uniform over lo..hi)."""
    r = CRC_BITS
    ps = [0.0 if L <= r else (2.0 ** -(r - 1) if L == r + 1 else 2.0 ** -r) for L in range(lo, hi + 1)]
    return sum(ps) / len(ps)


def random_corruption(frames: Sequence[Frame], trials: int, mode: str = "bytes", seed: int = 2,
                      progress: Callable[[int], None] | None = None) -> DetectionCount:
    """mode "bytes": all 8 bytes replaced by random bytes (theory: CRC 2^-8; with the counter
    nibble also random, 3 accepted deltas of 16 nibble values: 3/16 * 2^-8); "burst": a random
    burst of 9..64 bits (theory for the CRC in `burst_expected`). A trial whose corrupted bytes
    equal the original is redrawn."""
    rnd = random.Random(seed)
    primed = _Primed()
    und_crc = und_rx = 0
    n = len(frames)
    step = max(1, trials // 100)
    for t in range(trials):
        j = 1 + t % (n - 1)
        fid, data = frames[j]
        while True:
            bad = rnd.randbytes(len(data)) if mode == "bytes" else _burst(rnd, data)
            if bad != data:
                break
        if e2e_check(bad, fid):
            und_crc += 1
            # only a frame with a right CRC can pass the receiver: skip the rest (same verdict)
            if primed.judge(frames[j - 1], fid, bad).ok:
                und_rx += 1
        if progress is not None and (t + 1) % step == 0:
            progress(step)
    if mode == "bytes":
        exp_crc, exp_rx = 2.0 ** -8, 2.0 ** -8 * 3.0 / 16.0
    elif mode == "burst":
        exp_crc, exp_rx = burst_expected(), None
    else:
        raise ValueError(f"mode must be 'bytes' or 'burst', not {mode!r}")
    return DetectionCount(f"random {mode}", trials, und_crc, und_rx, payloads=n - 1,
                          expected_crc=exp_crc, expected_rx=exp_rx)


# ------------------------------------------------------------------------------ masquerade

@dataclass(frozen=True)
class MasqueradeCount:
    """Payloads of one message/drive sent under another id (same length) or received by another
    drive: how many the receiver accepted (must be 0), by rejection kind."""

    trials: int
    accepted: int
    kinds: dict[str, int]
    skipped: tuple[str, ...] = ()  # target messages the codec could not encode a primer for


def masquerades(drives: Sequence[int] = tuple(range(16)), names: Sequence[str] = ("DRIVE_SAMPLE", "EST_COMMAND"),
                payloads: int = 3, seed: int = 3) -> MasqueradeCount:
    """For each source drive and message: real frames, re-sent (a) under every other 8-byte
    fluxtrack id of every drive, received by that drive (wrong id / data id -> BAD_CRC; another
    drive's id -> FOREIGN_DRIVE for the receiving drive); (b) with the id rewritten to the
    receiving drive's same message (a peer impersonating drive d with drive s's protected payload).
    Every receiver is primed with a good frame of the target message, so the counter would pass."""
    codecs = {d: Codec.load(d) for d in drives}
    rxs = {d: codecs[d].receiver() for d in drives}
    classic = [n for n in codecs[drives[0]].names if codecs[drives[0]].length(n) == 8 and not codecs[drives[0]].is_fd(n)]
    primers: dict[tuple[int, str], Frame] = {}
    skipped: list[str] = []
    for n in list(classic):
        try:
            for d in drives:
                enc = codecs[d].encoder(n)
                primers[(d, n)] = (enc.frame_id, enc.encode_dict({}))
        except ValueError as exc:  # reported, not hidden: the table names what was left out
            skipped.append(f"{n} ({str(exc).splitlines()[0]})")
            classic.remove(n)
    trials = accepted = 0
    kinds: dict[str, int] = {}
    for s in drives:
        for name in names:
            for fid, data in sample_frames(payloads, seed + s, drive_id=s, name=name):
                for d in drives:
                    rx = rxs[d]
                    for target in classic:
                        tid = codecs[d].frame_id(target)
                        if d == s and target == name:
                            continue  # the genuine frame
                        rx.resync()
                        rx.decode(*primers[(d, target)], False)
                        # the primer has counter 0; make the masquerading frame's counter the
                        # next one so that only the CRC can catch it
                        b = bytearray(data)
                        b[1] = (b[1] & 0xF0) | 1
                        e2e_protect(b, fid)  # still protected for its own (source) id
                        r = rx.decode(tid, bytes(b), False)
                        trials += 1
                        if r.ok:
                            accepted += 1
                        else:
                            kinds[r.kind.name] = kinds.get(r.kind.name, 0) + 1
    return MasqueradeCount(trials, accepted, kinds, tuple(skipped))


# ------------------------------------------------------------------------------ sequence faults

@dataclass
class SlotRecord:
    """What the service shows at one frame slot."""

    accepted: bool
    state: EstimatorState      # published estimate's state, or the silent state (tick) when none
    stale: bool                # accepted data not newer than data accepted before (replayed, late)
    offset: int                # service's sample number minus the sender's (after this slot)


class SupervisedLink:
    """DRIVE_SAMPLE frames -> Receiver -> DriveSupervisor, as `service/runtime/pipeline.py` DrivePipe does it.

    `feed(frame_id, data, true_index, t_rx)`: one frame on the wire; `true_index` is the sample
    number the sender gave it (to find accepted data the service numbers wrongly)."""

    def __init__(self, settings: SupervisionConfig | None = None, T_s: float = 1e-4) -> None:
        from fluxtrack.dbc.codec import E2EStatus

        self.rx = Codec.load(0).receiver()
        self.settings = settings or SupervisionConfig()
        self.sup = DriveSupervisor(0, T_s, self.settings)
        self.sup.last_rx = 0.0
        self.T_s = T_s
        self.seq = -1
        self.newest = -1  # newest sender sample number accepted so far
        self._INITIAL = E2EStatus.INITIAL

    def feed(self, frame_id: int, data: bytes, true_index: int, t_rx: float) -> SlotRecord:
        sup = self.sup
        sup.frames_in += 1
        r = self.rx.decode(frame_id, data, False)
        if not r.ok:
            sup.reject(r.kind.name, r.detail)
            sup.tick(t_rx)
            return SlotRecord(False, sup.current_state, False, self.seq - self.newest)
        sup.decoded += 1
        lost = r[3]
        disc = r[4] is self._INITIAL and self.seq >= 0
        self.seq += 1 + lost
        stale = true_index <= self.newest
        self.newest = max(self.newest, true_index)
        act = sup.on_sample(lost, disc, t_rx)
        if act == 2:  # RESET: the estimator restarts (INIT), as the service does
            sup.state = EstimatorState.INIT
            return SlotRecord(True, EstimatorState.INIT, stale, self.seq - true_index)
        state = sup.publish_state(EstimatorState.VALID)
        sup.state = state
        return SlotRecord(True, state, stale, self.seq - true_index)

    def silent(self, t: float) -> SlotRecord:
        """A slot in which nothing arrives."""
        self.sup.tick(t)
        return SlotRecord(False, self.sup.current_state, False, self.seq - self.newest)


@dataclass(frozen=True)
class SequenceFault:
    """One fault case: `inject(frames, i0) -> (plan, n_fault)`: the slots from frame i0 on, each a
    (frame, or None = nothing arrives; the sender's sample number), of which the first n_fault
    slots are the fault and the rest good frames."""

    name: str
    description: str
    inject: Callable[[list[Frame], int], tuple[list[tuple[Frame | None, int]], int]]


@dataclass(frozen=True)
class SequenceResult:
    name: str
    description: str
    rejected: int
    lost: int                 # samples the service counts as lost
    to_degraded: int | None   # slots from the first faulty slot to the first DEGRADED/FAULT slot
    recover: int | None       # good frames after the fault until a VALID estimate again
    stale: int                # accepted frames older than data already used (replay / late)
    stale_valid: int          # ... of them published as VALID (the unsafe case)
    offset: int               # sample numbering error after the fault (unknown gap: resync)
    max_state: str


def _corrupt(fr: Frame) -> Frame:
    return fr[0], flip(fr[1], (20,))


def _rest(fr: list[Frame], i: int) -> list[tuple[Frame | None, int]]:
    return [(fr[j], j) for j in range(i, len(fr))]


def _faults() -> list[SequenceFault]:
    def corrupt_burst(n: int):
        return lambda fr, i0: ([(_corrupt(fr[i]), i) for i in range(i0, i0 + n)] + _rest(fr, i0 + n), n)

    def silence(n: int):
        return lambda fr, i0: ([(None, i) for i in range(i0, i0 + n)] + _rest(fr, i0 + n), n)

    def skip(n: int):  # the counter jumps, no time gap: the sender skipped samples
        return lambda fr, i0: (_rest(fr, i0 + n), 0)

    def repeat(fr, i0):
        return [(fr[i0 - 1], i0 - 1)] + _rest(fr, i0), 1

    def swap(fr, i0):
        return [(fr[i0 + 1], i0 + 1), (fr[i0], i0)] + _rest(fr, i0 + 2), 2

    def delay(d: int):
        def f(fr, i0):  # frame i0 held back, sent after frame i0 + d
            return [(fr[i], i) for i in range(i0 + 1, i0 + d + 1)] + [(fr[i0], i0)] + _rest(fr, i0 + d + 1), d + 1
        return f

    def replay(n: int):
        def f(fr, i0):  # n old frames (from 30 back) replayed, then the stream goes on
            return [(fr[i0 - 30 + j], i0 - 30 + j) for j in range(n)] + _rest(fr, i0), n
        return f

    def masquerade(fr, i0):  # drive 1's genuine frame (its own protection) on drive 0's id
        other = sample_frames(1, 9, drive_id=1)[0]
        b = bytearray(other[1])
        b[1] = (b[1] & 0xF0) | (i0 % 15)  # the counter drive 0 expects next
        e2e_protect(b, other[0])
        return [((fr[i0][0], bytes(b)), i0)] + _rest(fr, i0 + 1), 1

    m = counter_modulo()
    cases = [SequenceFault(f"corrupt x{n}", f"{n} consecutive frame(s) with a bit error", corrupt_burst(n))
             for n in (1, 2, 3, 5, 30)]
    cases += [SequenceFault(f"silence {n}", f"{n} frame(s) lost on the bus (slots empty)", silence(n))
              for n in (1, 2, 3, 10, 11, m, m + 1, 40)]
    cases += [
        SequenceFault("skip 2", "sender skips 2 samples (counter +3, no time gap)", skip(2)),
        SequenceFault("skip 20", "sender skips 20 samples (counter jump, no time gap)", skip(20)),
        SequenceFault("repeat", "the previous frame sent again", repeat),
        SequenceFault("swap", "two frames out of order", swap),
        SequenceFault("delay 2", "one frame arrives 2 frames late", delay(2)),
        SequenceFault(f"delay {m - 3}", f"one frame arrives {m - 3} frames late (counter alias, delta 3)", delay(m - 3)),
        SequenceFault(f"delay {m - 1}", f"one frame arrives {m - 1} frames late (counter alias, delta 1)", delay(m - 1)),
        SequenceFault("replay 5", "5 old frames replayed (from 30 back)", replay(5)),
        SequenceFault("masquerade", "drive 1's protected frame under drive 0's id", masquerade),
    ]
    return cases


def counter_modulo() -> int:
    """The counter modulo the codec's receivers use (15: AUTOSAR P01 0..14; 16: 0..15)."""
    sup = Codec.load(0).receiver().supervisor("DRIVE_SAMPLE")
    return int(getattr(sup, "modulo", 15))


def sequence_fault_cases() -> list[SequenceFault]:
    """The fault cases of `sequence_faults` (built for the codec's counter modulo)."""
    return _faults()


def run_sequence_fault(fault: SequenceFault, settings: SupervisionConfig | None = None,
                       n_before: int = 60, n_after: int = 200, T_s: float = 1e-4) -> SequenceResult:
    """A good stream, then `fault` from frame n_before on, then good frames; see SequenceResult."""
    frames = sample_frames(n_before + n_after + 60, seed=11)
    link = SupervisedLink(settings, T_s)
    for i in range(n_before):
        s = link.feed(*frames[i], i, i * T_s)
        if s.state is not EstimatorState.VALID:
            raise RuntimeError(f"the good stream before the fault is not valid at frame {i}: {link.sup.last_detail}")
    plan, n_fault = fault.inject(frames, n_before)
    recs: list[SlotRecord] = []
    for k, (fr, idx) in enumerate(plan[: n_after]):
        t = (n_before + k) * T_s
        recs.append(link.silent(t) if fr is None else link.feed(fr[0], fr[1], idx, t))
    to_degr = next((k for k, s in enumerate(recs) if s.state >= EstimatorState.DEGRADED), None)
    recover = next((k - n_fault for k in range(n_fault, len(recs))
                    if recs[k].accepted and recs[k].state is EstimatorState.VALID), None)
    sup = link.sup
    return SequenceResult(
        fault.name, fault.description, rejected=sum(sup.rejected.values()), lost=sup.samples_lost,
        to_degraded=to_degr, recover=recover, stale=sum(s.stale for s in recs),
        stale_valid=sum(s.stale and s.state is EstimatorState.VALID for s in recs),
        offset=recs[-1].offset if recs else 0, max_state=max((s.state for s in recs), default=EstimatorState.VALID).name)


def sequence_faults(settings: SupervisionConfig | None = None) -> list[SequenceResult]:
    return [run_sequence_fault(f, settings) for f in _faults()]


# ------------------------------------------------------------------------------ statistics

def clopper_pearson(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    """Exact binomial confidence interval of k successes in n trials."""
    from scipy.stats import beta

    a = 1.0 - conf
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def binomial_consistent(k: int, n: int, p: float, conf: float = 0.999) -> bool:
    """True when k of n is within the two-sided `conf` band of Binomial(n, p)."""
    from scipy.stats import binom

    a = 1.0 - conf
    return bool(binom.ppf(a / 2, n, p) <= k <= binom.ppf(1 - a / 2, n, p))


def fmt_rate(k: int, n: int) -> str:
    lo, hi = clopper_pearson(k, n)
    return f"{100.0 * k / n:.4f} % [{100.0 * lo:.4f}, {100.0 * hi:.4f}]" if n else "-"


