"""Which CPUs the sample loop and everything beside it run on (Linux; elsewhere nothing is moved).

Under a real-time policy (SCHED_FIFO / SCHED_RR: the systemd unit's CPUSchedulingPolicy=fifo,
`chrt -f`) the loop only wins against normal tasks up to a point: Linux lends normal (CFS) tasks
that are runnable on a CPU held by real-time work up to 50 ms of every second there (the fair
server since 6.12, RT throttling before). One normal task that the kernel places on the loop's
CPU -- the stf-pso worker (SCHED_IDLE), any busy process of the machine -- then stalls the loop for
tens of ms, and at 10 kHz with the loop ~90 % busy such a backlog takes ~1 s to drain (`fluxtrack
bench`, README "The service per transport"). So with `[realtime] loop_cpu = "auto"`, a real-time
policy and two or more allowed CPUs, `serve`:

1. `keep_off(others)` before the service starts: every thread of the process (numpy's BLAS pool
   started at import too) goes to the other CPUs, and what is started from now on (zenoh's
   runtime, PSO workers) inherits them; `ENV` names them for workers started later;
2. `pin_loop(cpu)` just before the loop runs: the loop's thread alone gets the highest allowed
   CPU (CPU 0 usually carries more of the machine's interrupts and housekeeping).

A worker (thread or process) calls `worker_placement()` when it starts, so one started later from
the pinned loop thread (an algorithm command, a reset) leaves the loop's CPU too. The loop's CPU is
kept free of this service's own work only; other services are the deployment's to place
(systemd CPUAffinity=, isolcpus), as for any real-time process.
"""

from __future__ import annotations

import os

from fluxtrack.core.errors import ConfigError

ENV = "FLUXTRACK_WORKER_CPUS"
"""CPUs (comma-separated) for this service's workers, set by `keep_off`; inherited by child processes."""

LOOP_CPU_CHOICES = ("auto", "off")


def check_setting(setting: object) -> str | int:
    """`setting` if it is a valid loop_cpu ("auto", "off" or a CPU number >= 0), else ConfigError."""
    if setting in LOOP_CPU_CHOICES or (isinstance(setting, int) and not isinstance(setting, bool) and setting >= 0):
        return setting  # type: ignore[return-value]
    raise ConfigError(f"realtime.loop_cpu must be \"auto\", \"off\" or a CPU number >= 0, got {setting!r}")


def _allowed() -> frozenset[int]:
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return frozenset()


def is_realtime() -> bool:
    """True when the calling thread runs under SCHED_FIFO or SCHED_RR."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return False


def plan(setting: str | int, allowed: frozenset[int] | None = None,
         realtime: bool | None = None) -> tuple[int | None, frozenset[int]]:
    """(the loop's CPU, or None for no placement; the CPUs for everything else). `setting`: "auto"
    (the highest allowed CPU, under a real-time policy with >= 2 allowed CPUs), "off", or a CPU
    number (always, if allowed and another CPU is left). ConfigError (one line) for a CPU this
    process may not use."""
    check_setting(setting)
    allowed = _allowed() if allowed is None else frozenset(allowed)
    if setting == "off":
        return None, allowed
    if setting == "auto":
        if len(allowed) < 2 or not (is_realtime() if realtime is None else realtime):
            return None, allowed
        cpu = max(allowed)
    else:
        if setting not in allowed:
            raise ConfigError(f"realtime.loop_cpu {setting} is not one of the CPUs this process may use "
                              f"({', '.join(map(str, sorted(allowed))) or 'none known'})")
        if len(allowed) < 2:
            return None, allowed
        cpu = int(setting)
    return cpu, allowed - {cpu}


def keep_off(others: frozenset[int]) -> None:
    """Every thread of this process on `others` -- those started at import (numpy's BLAS pool
    and the like) too -- and so what is started from now on; `ENV` names them."""
    os.sched_setaffinity(0, others)
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # pragma: no cover - no procfs
        tids = []
    for tid in tids:
        try:
            os.sched_setaffinity(tid, others)
        except OSError:  # a thread that has just ended
            pass
    os.environ[ENV] = ",".join(str(c) for c in sorted(others))


def pin_loop(cpu: int) -> None:
    """The calling thread (the loop) alone on `cpu`."""
    os.sched_setaffinity(0, {cpu})


def worker_placement() -> frozenset[int] | None:
    """A worker thread or process at its start: onto the CPUs `ENV` names (None: no placement
    asked for, or not possible here). Returns the CPUs it now runs on."""
    v = os.environ.get(ENV, "")
    if not v:
        return None
    try:
        cpus = {int(c) for c in v.split(",") if c.strip()}
        os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError, ValueError):  # pragma: no cover - a CPU gone, not Linux
        return None
    return frozenset(cpus)
