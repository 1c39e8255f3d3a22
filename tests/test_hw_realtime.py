"""Absolute-deadline pacing, late-cycle counting and the real-time requests."""

from __future__ import annotations

import time

from hw import realtime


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
    assert realtime.configure_realtime(0, -1) == {}
    try:
        got = realtime.configure_realtime(5, cpu=0, lock_memory=False)
        assert got["sched_fifo"].startswith(("SCHED_FIFO priority 5", "SCHED_FIFO priority 5 not permitted",
                                             "not available"))
        assert got["cpu"].startswith(("pinned to CPU 0", "cannot pin", "CPU pinning not available"))
        bad = realtime.configure_realtime(0, cpu=4095)
        assert "cannot pin to CPU 4095" in bad["cpu"] or "not available" in bad["cpu"]
    finally:
        realtime.restore()
