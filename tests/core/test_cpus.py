"""CPU placement of the sample loop (fluxtrack.core.cpus): the plan, and a real `fluxtrack serve`
under SCHED_FIFO whose loop thread runs alone on its CPU while its other threads and its stf-pso
worker process keep off it."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fluxtrack.core import cpus
from fluxtrack.core.errors import ConfigError
from fluxtrack.runtime.config import DEFAULT_CONFIG


def test_the_plan_gives_a_real_time_loop_the_highest_cpu_and_the_rest_to_everything_else():
    assert cpus.plan("auto", frozenset({0, 1}), realtime=True) == (1, frozenset({0}))
    assert cpus.plan("auto", frozenset({0, 2, 3}), realtime=True) == (3, frozenset({0, 2}))
    assert cpus.plan("auto", frozenset({0, 1}), realtime=False) == (None, frozenset({0, 1}))  # normal policy
    assert cpus.plan("auto", frozenset({3}), realtime=True) == (None, frozenset({3}))  # one CPU: nowhere else
    assert cpus.plan("off", frozenset({0, 1}), realtime=True) == (None, frozenset({0, 1}))
    assert cpus.plan(0, frozenset({0, 1}), realtime=False) == (0, frozenset({1}))
    with pytest.raises(ConfigError, match=r"realtime.loop_cpu 5 is not one of the CPUs this process may use \(0, 1\)"):
        cpus.plan(5, frozenset({0, 1}))


def test_a_worker_started_from_the_pinned_loop_moves_off_its_cpu():
    """In a child process (affinity is per thread): the loop thread pinned to one CPU starts a
    worker thread, which inherits that CPU and leaves it for the ones keep_off named."""
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        pytest.skip("one CPU: no placement possible")
    code = textwrap.dedent("""
        import os, threading
        from fluxtrack.core import cpus
        loop, others = cpus.plan("auto", realtime=True)
        cpus.keep_off(others)
        cpus.pin_loop(loop)
        seen = {}
        def worker():
            seen["inherited"] = sorted(os.sched_getaffinity(0))
            cpus.worker_placement()
            seen["placed"] = sorted(os.sched_getaffinity(0))
        t = threading.Thread(target=worker); t.start(); t.join()
        import json
        print(json.dumps([loop, sorted(others), seen["inherited"], seen["placed"], sorted(os.sched_getaffinity(0))]))
    """)
    env = {k: v for k, v in os.environ.items() if k != cpus.ENV}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    loop, others, inherited, placed, main = json.loads(out.stdout)
    assert loop == allowed[-1] and others == allowed[:-1]
    assert inherited == [loop]  # the new thread inherited the loop's CPU
    assert placed == others     # and moved off it
    assert main == [loop]       # the loop stays where it is


def _allowed_list(path: Path) -> set[int]:
    """Cpus_allowed_list of /proc/<pid>[/task/<tid>]/status as a set."""
    line = next(x for x in path.read_text().splitlines() if x.startswith("Cpus_allowed_list:"))
    out: set[int] = set()
    for part in line.split(":", 1)[1].strip().split(","):
        a, _, b = part.partition("-")
        out.update(range(int(a), int(b or a) + 1))
    return out


def test_serve_under_sched_fifo_runs_its_loop_alone_on_one_cpu(kit, tmp_path):
    allowed = sorted(os.sched_getaffinity(0))
    if os.geteuid() != 0 or not shutil.which("chrt") or len(allowed) < 2:
        pytest.skip("needs root (chrt -f) and two CPUs")
    summary, ready = tmp_path / "summary.json", tmp_path / "ready"
    proc = subprocess.Popen(
        ["chrt", "-f", "10", sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(DEFAULT_CONFIG),
         "-i", "virtual", "-c", "cpus-test", "--algorithm", "stf-pso", "--no-zenoh",
         "--summary", str(summary), "--ready-file", str(ready)],
        cwd=kit.ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # the first test of a clean clone: serve (and its worker) may compile every numba kernel
        # cold, under SCHED_FIFO on a busy machine -- the ready file is the protocol, the bound generous
        assert kit.wait_for(lambda: ready.exists() or proc.poll() is not None, 300.0), "serve did not start"
        assert proc.poll() is None, proc.communicate()[1]
        loop_cpu = allowed[-1]
        # the loop pins itself right after the ready file: wait for that, by its own mask
        main = Path(f"/proc/{proc.pid}/task/{proc.pid}/status")
        assert kit.wait_for(lambda: _allowed_list(main) == {loop_cpu}, 30.0), _allowed_list(main)
        threads = [t for t in Path(f"/proc/{proc.pid}/task").iterdir() if t.name != str(proc.pid)]
        assert threads and all(loop_cpu not in _allowed_list(t / "status") for t in threads)
        children = {int(c) for t in Path(f"/proc/{proc.pid}/task").iterdir()
                    for c in (t / "children").read_text().split()}
        assert children, "stf-pso in serve runs its PSO worker process"
        for c in children:
            assert loop_cpu not in _allowed_list(Path(f"/proc/{c}/status")), c
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert json.loads(summary.read_text())["loop_cpu"] == loop_cpu
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_serve_at_normal_priority_moves_nothing(kit, tmp_path):
    summary = tmp_path / "summary.json"
    out = subprocess.run(
        [sys.executable, "-m", "fluxtrack.cli", "serve", "--config", str(DEFAULT_CONFIG), "-i", "virtual",
         "-c", "cpus-test-2", "--no-zenoh", "--duration", "0.2", "--summary", str(summary)],
        cwd=kit.ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert json.loads(summary.read_text())["loop_cpu"] is None
