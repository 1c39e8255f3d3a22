"""Absolute-deadline pacing, late-cycle counting and the real-time requests."""

from __future__ import annotations

import ctypes
import sys
import time

import numpy as np

from hw import realtime


def _blas_threads() -> list[int]:
    """Thread count of every OpenBLAS loaded in this process (numpy's, scipy's)."""
    out = []
    with open("/proc/self/maps") as f:
        paths = sorted({ln.split()[5] for ln in f if len(ln.split()) >= 6 and "openblas" in ln.split()[5].lower()})
    for path in paths:
        lib = ctypes.CDLL(path)
        for name in realtime._BLAS_SET_THREADS:
            get = getattr(lib, name.replace("_set_", "_get_"), None)
            if get is not None:
                get.restype = ctypes.c_int
                out.append(int(get()))
                break
    return out


def test_a_realtime_process_runs_one_blas_thread_and_a_short_switch_interval_until_restored():
    np.dot(np.ones((4, 4)), np.ones((4, 4)))  # numpy's OpenBLAS is loaded
    before, switch = _blas_threads(), sys.getswitchinterval()
    assert before and switch == 0.005
    try:
        got = realtime.configure_realtime(0, -1)
        assert got["blas"] == "OpenBLAS held to one thread"
        assert _blas_threads() == [1] * len(before)
        assert abs(sys.getswitchinterval() - 1e-4) < 1e-9 and realtime.SWITCH_INTERVAL_S == 1e-4  # (stored in us)
    finally:
        realtime.restore()
    assert _blas_threads() == before and sys.getswitchinterval() == switch


def test_pacer_keeps_the_grid_and_counts_late_cycles():
    p = realtime.Pacer(0.002)
    t0 = p.start()
    for _ in range(10):
        late = p.wait()
        assert late >= 0.0 and time.monotonic() >= t0
    assert p.cycles == 10
    # a cycle that overran by more than two periods: counted late, the missed slots skipped, the grid kept
    grid = p.next_deadline_s
    p.next_deadline_s = grid - 3 * 0.002  # as if three deadlines had passed unserved
    late = p.wait()
    assert late >= 0.004 and p.late_cycles >= 1 and p.skipped >= 1
    k = round((p.next_deadline_s - grid) / 0.002)
    assert k >= 0 and abs(p.next_deadline_s - grid - k * 0.002) < 1e-9 and p.next_deadline_s > time.monotonic() - 0.002
    s = p.stats()
    assert s["jitter_us_max"] >= 4000 and s["late_cycles"] == p.late_cycles


def test_sleep_until_is_absolute():
    target = time.monotonic() + 0.003
    realtime.sleep_until(target)
    assert time.monotonic() >= target
    realtime.sleep_until(time.monotonic() - 1.0)  # in the past: returns at once


def test_realtime_requests_never_raise_and_say_what_happened():
    try:
        assert set(realtime.configure_realtime(0, -1)) <= {"blas"}  # no scheduling asked: nothing else
    finally:
        realtime.restore()
    try:
        got = realtime.configure_realtime(5, cpu=0, lock_memory=False)
        assert got["sched_fifo"].startswith(("SCHED_FIFO priority 5", "SCHED_FIFO priority 5 not permitted",
                                             "not available"))
        assert got["cpu"].startswith(("pinned to CPU 0", "cannot pin", "CPU pinning not available"))
        bad = realtime.configure_realtime(0, cpu=4095)
        assert "cannot pin to CPU 4095" in bad["cpu"] or "not available" in bad["cpu"]
    finally:
        realtime.restore()
