"""Codec benchmark: cantools vs the compiled fast path for DRIVE_SAMPLE (and the FD batch).

`bench_codec()` returns medians in microseconds per frame and the speed-up ratios; `fluxtrack
bench` calls it. Each repeat times `n` calls (time.perf_counter_ns) of every contender in turn,
so that a busy machine slows all of them alike; the figures are the medians over `repeats`.

    cantools_decode_us      cantools Message.decode (no E2E)
    fast_decode_e2e_us      Receiver.decode: E2E CRC check + counter supervision + values
    cantools_encode_us      cantools Message.encode (no E2E)
    fast_encode_e2e_us      Encoder.encode: saturation, packing, E2E protect, counter
    decode_ratio, encode_ratio   cantools / fast
    fd_cantools_decode_us, fd_fast_decode_e2e_us, fd_decode_ratio   DRIVE_SAMPLE_FD (7 samples;
                            per frame, so per sample divide by 7)
    fast_decode_batch_us_per_frame   Receiver.decode_batch (numba: E2E CRC + counter supervision +
                            values) over BATCH_FRAMES consecutive DRIVE_SAMPLE frames, per frame
    batch_decode_ratio      cantools_decode_us / fast_decode_batch_us_per_frame
    fd_fast_decode_batch_us_per_frame, fd_batch_decode_ratio   the same for DRIVE_SAMPLE_FD
    loop_overhead_us        the bare timing loop (included in every figure)
"""

from __future__ import annotations

import itertools
import statistics
import time
from typing import Callable

import numpy as np

from fluxtrack.dbc.codec import Codec

BATCH_FRAMES = 15 * 16 * 40  # whole counter cycles (P01 0..14 or nibble 0..15): the array decodes in a loop, all OK


def _time_us(fn: Callable[[], object], n: int) -> float:
    t0 = time.perf_counter_ns()
    for _ in range(n):
        fn()
    return (time.perf_counter_ns() - t0) / n / 1000.0


def _frames(codec: Codec, name: str, count: int) -> list[bytearray]:
    enc = codec.encoder(name)
    if codec.row_names(name):
        rows = [(1.25 + k, -2.5, 120.0 - k, -60.0) for k in range(7)]
        return [bytearray(enc.encode_batch(7 * i, rows)) for i in range(count)]
    return [bytearray(enc.encode(1.25, -2.5, 120.0, -60.0)) for _ in range(count)]


def bench_codec(n: int = 10000, repeats: int = 9) -> dict[str, float]:
    """Medians (us per frame) and ratios; see the module docstring."""
    codec = Codec.load()
    contenders: dict[str, Callable[[], object]] = {}
    receivers = []
    for prefix, name in (("", "DRIVE_SAMPLE"), ("fd_", "DRIVE_SAMPLE_FD")):
        msg = codec.db.get_message_by_name(name)
        fid, fd = codec.frame_id(name), codec.is_fd(name)
        # Frames with consecutive counters, decoded in order: every one is a real OK frame (a
        # repeated frame would be rejected early and flatter the figure).
        frames = _frames(codec, name, 15 * 16 * 4)  # whole cycles too: itertools.cycle stays in sequence
        one = frames[1]
        rx = codec.receiver()
        receivers.append(rx)
        decode, nxt = rx.decode, itertools.cycle(frames).__next__
        for f in frames:
            decode(fid, f, fd)
        contenders[f"{prefix}cantools_decode_us"] = lambda m=msg, d=one: m.decode(d, decode_choices=False)
        contenders[f"{prefix}fast_decode_e2e_us"] = lambda dec=decode, f=fid, x=fd, nx=nxt: dec(f, nx(), x)
        big = frames * (BATCH_FRAMES // len(frames))
        ids = np.full(len(big), fid, np.int64)
        arr = np.frombuffer(b"".join(big), np.uint8).reshape(len(big), -1)
        rx_b = codec.receiver()
        receivers.append(rx_b)
        flags = np.full(len(big), fd)
        assert rx_b.decode_batch(ids, arr, is_fd=flags).ok.all()  # compiled (cached) and warm
        contenders[f"{prefix}fast_decode_batch_us_per_frame"] = (
            lambda r=rx_b, i=ids, a=arr, x=flags: r.decode_batch(i, a, is_fd=x))
    msg = codec.db.get_message_by_name("DRIVE_SAMPLE")
    vals = {"CRC": 0, "COUNTER": 3, "I_A": 1.25, "I_B": -2.5, "U_ALPHA": 120.0, "U_BETA": -60.0}
    enc = codec.encoder("DRIVE_SAMPLE").encode
    contenders["cantools_encode_us"] = lambda: msg.encode(vals)
    contenders["fast_encode_e2e_us"] = lambda: enc(1.25, -2.5, 120.0, -60.0)
    contenders["loop_overhead_us"] = lambda: None
    runs: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(repeats):
        for k, fn in contenders.items():
            if "batch" in k:
                runs[k].append(_time_us(fn, max(n // 2000, 2)) / BATCH_FRAMES)
            else:
                runs[k].append(_time_us(fn, n if not k.startswith("fd_") else max(n // 4, 1)))
    for rx in receivers:  # every benchmarked frame was accepted
        s = rx.stats()
        assert not s.rejected and not s.lost, s
    out = {k: statistics.median(v) for k, v in runs.items()}
    out["decode_ratio"] = out["cantools_decode_us"] / out["fast_decode_e2e_us"]
    out["encode_ratio"] = out["cantools_encode_us"] / out["fast_encode_e2e_us"]
    out["fd_decode_ratio"] = out["fd_cantools_decode_us"] / out["fd_fast_decode_e2e_us"]
    out["batch_decode_ratio"] = out["cantools_decode_us"] / out["fast_decode_batch_us_per_frame"]
    out["fd_batch_decode_ratio"] = out["fd_cantools_decode_us"] / out["fd_fast_decode_batch_us_per_frame"]
    return out


if __name__ == "__main__":
    for k, v in bench_codec().items():
        print(f"{k:34s} {v:8.3f}")
