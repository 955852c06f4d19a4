"""Codec benchmark: cantools vs the compiled fast path for DRIVE_SAMPLE (and the FD batch).

`bench_codec()` returns medians in microseconds per frame (median over `repeats` runs of
`n` calls, time.perf_counter_ns) and the speed-up ratios; `fluxtrack bench` calls it.

    cantools_decode_us      cantools Message.decode (no E2E)
    fast_decode_e2e_us      Receiver.decode: E2E CRC check + counter supervision + values
    cantools_encode_us      cantools Message.encode (no E2E)
    fast_encode_e2e_us      Encoder.encode: saturation, packing, E2E protect, counter
    decode_ratio, encode_ratio   cantools / fast
    fd_cantools_decode_us, fd_fast_decode_e2e_us, fd_decode_ratio   DRIVE_SAMPLE_FD (7 samples)
"""

from __future__ import annotations

import statistics
import time
from typing import Callable

from dbc.codec import Codec


def _median_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter_ns() - t0) / n / 1000.0)
    return statistics.median(runs)


def _frames(codec: Codec, name: str, count: int) -> list[bytes]:
    enc = codec.encoder(name)
    if codec.row_names(name):
        rows = [(1.25 + k, -2.5, 120.0 - k, -60.0) for k in range(7)]
        return [enc.encode_batch(7 * i, rows) for i in range(count)]
    return [enc.encode(1.25, -2.5, 120.0, -60.0) for _ in range(count)]


def bench_codec(n: int = 20000, repeats: int = 7) -> dict[str, float]:
    """Medians (us per frame) and ratios; see the module docstring."""
    codec = Codec.load()
    out: dict[str, float] = {}
    for prefix, name, nn in (("", "DRIVE_SAMPLE", n), ("fd_", "DRIVE_SAMPLE_FD", max(n // 4, 1))):
        msg = codec.db.get_message_by_name(name)
        fid, fd = codec.frame_id(name), codec.is_fd(name)
        # A run of frames with consecutive counters, decoded in order so that every frame is a
        # real OK frame (a repeated frame would be rejected early and flatter the figure).
        frames = [bytearray(f) for f in _frames(codec, name, 15 * 64)]
        one = frames[1]
        out[f"{prefix}cantools_decode_us"] = _median_us(lambda: msg.decode(one, decode_choices=False), nn, repeats)
        rx = codec.receiver()
        decode = rx.decode
        state = {"i": 0}
        m = len(frames)

        def fast_decode() -> object:
            i = state["i"]
            state["i"] = i + 1 if i + 1 < m else 0
            return decode(fid, frames[i], fd)

        # Measure the iteration overhead (index bookkeeping) and subtract it.
        dummy = {"i": 0}

        def overhead() -> object:
            i = dummy["i"]
            dummy["i"] = i + 1 if i + 1 < m else 0
            return frames[i]

        for _ in range(m):  # prime: one full pass, then steady state
            fast_decode()
        r = fast_decode()
        assert r.ok, r
        base = _median_us(overhead, nn, repeats)
        out[f"{prefix}fast_decode_e2e_us"] = max(_median_us(fast_decode, nn, repeats) - base, 1e-3)
        stats = rx.stats()
        assert not stats.rejected, stats  # every benchmarked frame was accepted
        out[f"{prefix}decode_ratio"] = out[f"{prefix}cantools_decode_us"] / out[f"{prefix}fast_decode_e2e_us"]
        if prefix:
            continue
        vals = {"CRC": 0, "COUNTER": 3, "I_A": 1.25, "I_B": -2.5, "U_ALPHA": 120.0, "U_BETA": -60.0}
        out["cantools_encode_us"] = _median_us(lambda: msg.encode(vals), n, repeats)
        enc = codec.encoder(name).encode
        out["fast_encode_e2e_us"] = _median_us(lambda: enc(1.25, -2.5, 120.0, -60.0), n, repeats)
        out["encode_ratio"] = out["cantools_encode_us"] / out["fast_encode_e2e_us"]
    return out


if __name__ == "__main__":
    for k, v in bench_codec().items():
        print(f"{k:24s} {v:8.3f}")
