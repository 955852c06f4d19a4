"""The recorder's writer thread: the loop only queues frames; everything queued is written, in
order, by `close()`; a full queue drops (counted) instead of blocking."""

from __future__ import annotations

import threading

import can

from fluxtrack.runtime.recorder import Recorder


def _msgs(n: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x100 + (k % 3), data=k.to_bytes(4, "little") + bytes(4),
                        is_extended_id=False, timestamp=1000.0 + k * 1e-4) for k in range(n)]


def test_everything_added_is_written_in_order(tmp_path):
    path = tmp_path / "rx.log"
    rec = Recorder(path, interval_s=0.001)
    msgs = _msgs(20000)
    for m in msgs:
        rec.add(m)  # while the writer writes
    rec.close()
    assert rec.added == rec.written == len(msgs) and rec.dropped == 0
    got = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in msgs]


def test_a_full_queue_drops_and_counts_never_blocks(tmp_path):
    path = tmp_path / "rx.log"
    rec = Recorder(path, max_pending=64)
    gate = threading.Event()
    inner = rec._writer.on_message_received

    def slow(m):  # a disk that is stuck until the test lets it go
        gate.wait(10.0)
        inner(m)

    rec._writer.on_message_received = slow
    msgs = _msgs(1000)
    for m in msgs:
        rec.add(m)  # returns at once even though nothing can be written
    assert rec.dropped > 0 and rec.added + rec.dropped == len(msgs)
    gate.set()
    rec.close()
    assert rec.written == rec.added
    got = [int.from_bytes(bytes(m.data)[:4], "little") for m in can.LogReader(str(path))]
    assert got == sorted(got) and len(got) == rec.written  # the kept ones, in order
