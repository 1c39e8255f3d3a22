"""Real-time support on Linux: absolute-deadline pacing, SCHED_FIFO, CPU pinning, mlockall.

* :class:`Pacer` sleeps to absolute deadlines on ``CLOCK_MONOTONIC``
  (``clock_nanosleep(..., TIMER_ABSTIME)`` through ctypes, so a slow cycle never
  shifts the grid), measures each wake-up's lateness and counts late cycles.
* :func:`configure_realtime` asks for ``SCHED_FIFO``, pins the calling thread to
  one CPU and locks memory, each only when permitted; what was refused comes
  back as a clear sentence instead of an exception.
* Threads started afterwards (receive notifier, traffic log, simulated node)
  inherit the policy on purpose: with one interpreter lock, a helper thread at
  normal priority that is preempted while holding it would stall the control
  thread (priority inversion).  :func:`demote_helpers` then puts every other
  thread of the process below the control thread, on its CPU: a
  helper still cannot be preempted by another process while it holds the lock,
  and the control thread, woken at its deadline, preempts it.
* The interpreter's switch interval (how long a thread that wants the lock
  waits before it asks the holder to drop it; 5 ms by default) is set to
  :data:`SWITCH_INTERVAL_S` for a real-time run: a SCHED_FIFO control thread
  otherwise waits up to 5 ms for a helper thread's lock (issue #13).

* OpenBLAS (numpy's and scipy's) is held to one thread in a real-time process
  (:func:`single_thread_blas`), and warmed up before memory is locked: its worker
  threads, created at normal priority, made the SCHED_FIFO control thread spin
  until they ran (a first controller step of 28-165 ms, where one thread takes
  0.6 ms), and its first buffer, allocated after ``mlockall``, cost 12 ms.

The garbage collector is kept out of the loop by the loop itself
(``walker_qp.loop.run_loop`` disables it and collects between cycles).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_MCL_CURRENT, _MCL_FUTURE = 1, 2


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        lib.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
        return lib
    except (OSError, AttributeError):
        return None


_LIBC = _libc()


def sleep_until(deadline_s: float) -> None:
    """Sleep until ``time.monotonic() >= deadline_s`` (absolute, CLOCK_MONOTONIC)."""
    if _LIBC is not None:
        ts = _Timespec(int(deadline_s), int((deadline_s % 1.0) * 1e9))
        while _LIBC.clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(ts), None) == 4:  # EINTR
            pass
        return
    delay = deadline_s - time.monotonic()
    if delay > 0:
        time.sleep(delay)


@dataclass
class Pacer:
    """Absolute-deadline pacing on ``time.monotonic``.

    Parameters
    ----------
    period_s
        Cycle period [s].
    late_after_s
        A wake-up later than this after its deadline is a late cycle (default 10 % of the period).
    spin_s
        Sleep until ``deadline - spin_s`` and busy-wait the rest (0: no spinning).
    """

    period_s: float
    late_after_s: float | None = None
    spin_s: float = 0.0
    next_deadline_s: float = math.nan
    cycles: int = 0
    late_cycles: int = 0
    skipped: int = 0
    lateness_s: list[float] = field(default_factory=list)

    def start(self, t0_s: float | None = None) -> float:
        """Start the grid: the first deadline is one period after ``t0_s`` (default now)."""
        t0 = time.monotonic() if t0_s is None else t0_s
        self.next_deadline_s = t0 + self.period_s
        return t0

    def wait(self) -> float:
        """Sleep to the next deadline; returns the lateness of this wake-up [s].

        When the caller is more than a whole period behind, the missed slots are
        skipped (counted) so the grid is kept and no burst of catch-up cycles follows.
        """
        if math.isnan(self.next_deadline_s):
            self.start()
        deadline = self.next_deadline_s
        now = time.monotonic()
        if now < deadline:
            if self.spin_s > 0.0:
                if deadline - self.spin_s > now:
                    sleep_until(deadline - self.spin_s)
                while time.monotonic() < deadline:
                    pass
            else:
                sleep_until(deadline)
            now = time.monotonic()
        late = now - deadline
        self.cycles += 1
        self.lateness_s.append(late)
        if late > (self.late_after_s if self.late_after_s is not None else 0.1 * self.period_s):
            self.late_cycles += 1
        self.next_deadline_s = deadline + self.period_s
        if now >= self.next_deadline_s:
            missed = int((now - deadline) // self.period_s)
            self.skipped += missed
            self.next_deadline_s = deadline + (missed + 1) * self.period_s
        return late

    def stats(self) -> dict[str, Any]:
        """Late cycles and wake-up jitter [us]."""
        out: dict[str, Any] = {"cycles": self.cycles, "late_cycles": self.late_cycles, "skipped_cycles": self.skipped}
        if self.lateness_s:
            lat = np.asarray(self.lateness_s) * 1e6
            out.update(
                jitter_us_p50=float(np.percentile(lat, 50)),
                jitter_us_p99=float(np.percentile(lat, 99)),
                jitter_us_max=float(lat.max()),
            )
        return out


_ORIGINAL: dict[str, Any] = {}

#: Thread names of the receive threads (python-can's ``Notifier``), ranked above the other helpers.
RECEIVE_THREADS = ("Notifier for bus",)

#: Nice value of the helper threads (log writers) of a SCHED_FIFO process (:func:`demote_helpers`).
HELPER_NICE = -20

#: The interpreter's switch interval in a real-time run [s] (CPython's default is 5 ms).
SWITCH_INTERVAL_S = 0.0001


#: Names under which the OpenBLAS builds numpy and scipy ship export ``openblas_set_num_threads``.
_BLAS_SET_THREADS = (
    "openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "scipy_openblas_set_num_threads64_",
)


_BLAS_BEFORE: dict[str, tuple[Any, int]] = {}


def single_thread_blas() -> int:
    """Hold every OpenBLAS loaded in this process to one thread; returns how many libraries were set.

    The control step's products are of 3x3 to 10x10 matrices: a second BLAS thread cannot make
    them faster, and in a real-time process it is a thread at normal priority the SCHED_FIFO
    control thread waits for.  What ``threadpoolctl`` does, for the one library family numpy and
    scipy ship (found in ``/proc/self/maps``).
    """
    done = 0
    seen: set[str] = set()
    try:
        with open("/proc/self/maps") as f:
            paths = [ln.split()[5] for ln in f if len(ln.split()) >= 6]
    except OSError:
        return 0
    for path in paths:
        if "openblas" not in path.lower() or path in seen:
            continue
        seen.add(path)
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SET_THREADS:
            fn = getattr(lib, name, None)
            if fn is None:
                continue
            fn.argtypes = [ctypes.c_int]
            fn.restype = None
            get = getattr(lib, name.replace("_set_", "_get_"), None)
            if get is not None:
                get.restype = ctypes.c_int
                _BLAS_BEFORE.setdefault(path, (fn, int(get())))
            fn(1)
            done += 1
            break
    # warm-up: the first product allocates BLAS's buffer; before mlockall that is a plain allocation
    np.dot(np.ones((10, 3)), np.ones((3, 10)))
    return done


def configure_realtime(fifo_priority: int = 0, cpu: int = -1, lock_memory: bool = True) -> dict[str, str]:
    """Ask for real-time scheduling for the calling thread (and the threads it starts).

    Parameters
    ----------
    fifo_priority
        ``SCHED_FIFO`` priority 1-99 (0: keep normal scheduling).
    cpu
        Pin to this CPU (-1: no pinning).
    lock_memory
        ``mlockall`` (no page faults in the loop) when ``fifo_priority > 0``.

    Returns
    -------
    dict
        ``{"sched_fifo": ..., "cpu": ..., "mlockall": ...}``: what was applied,
        or a sentence saying why not and how to permit it.  Never raises.
    """
    out: dict[str, str] = {}
    _ORIGINAL.setdefault("switch", sys.getswitchinterval())
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if single_thread_blas():
        out["blas"] = "OpenBLAS held to one thread"
    linux = sys.platform.startswith("linux") and hasattr(os, "sched_setscheduler")
    if fifo_priority > 0:
        if not linux:
            out["sched_fifo"] = "not available on this platform; normal scheduling"
        else:
            try:
                _ORIGINAL.setdefault("policy", (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                out["sched_fifo"] = f"SCHED_FIFO priority {fifo_priority}"
            except (PermissionError, OSError) as e:
                out["sched_fifo"] = (
                    f"SCHED_FIFO priority {fifo_priority} not permitted ({e.strerror or e}); normal "
                    "scheduling. Permit it with CAP_SYS_NICE (sudo setcap cap_sys_nice+ep $(which "
                    "python3)) or an rtprio limit ('@realtime - rtprio 90' in "
                    "/etc/security/limits.conf, then log in again)"
                )
        if lock_memory:
            if _LIBC is None:
                out["mlockall"] = "not available on this platform"
            elif _LIBC.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
                _ORIGINAL["mlock"] = True
                out["mlockall"] = "memory locked"
            else:
                err = ctypes.get_errno()
                out["mlockall"] = (
                    f"mlockall refused ({os.strerror(err)}); page faults possible. Raise the memlock "
                    "limit ('@realtime - memlock unlimited' in /etc/security/limits.conf)"
                )
    if cpu >= 0:
        if not hasattr(os, "sched_setaffinity"):
            out["cpu"] = "CPU pinning not available on this platform"
        else:
            try:
                _ORIGINAL.setdefault("affinity", os.sched_getaffinity(0))
                os.sched_setaffinity(0, {cpu})
                out["cpu"] = f"pinned to CPU {cpu}"
            except OSError as e:
                out["cpu"] = (
                    f"cannot pin to CPU {cpu} ({e.strerror or e}); available: {sorted(os.sched_getaffinity(0))}"
                )
    return out


def demote_helpers(control_thread: threading.Thread | None = None, receive: tuple[str, ...] = RECEIVE_THREADS) -> int:
    """Every other thread of this process below ``control_thread`` (default: the caller), on its CPU,
    when :func:`configure_realtime` gave it SCHED_FIFO; returns how many were set.

    The receive threads (names starting with one of ``receive``: python-can's notifiers, which run
    at start-up and for the stop sequence) one SCHED_FIFO priority below the control thread; every
    other thread (the log writers) at normal scheduling with nice :data:`HELPER_NICE`: the control
    thread, woken at its deadline, preempts them all, and a log writer that holds the interpreter
    lock is the next to run on that CPU when the control thread waits for the lock (its weight is
    ~90 times a nice-0 process's), so it drops the lock within a switch interval.  The writers do
    not count against the kernel's real-time budget (``sched_rt_runtime_us``: 95 % of each second
    per CPU): at 1 kHz on this machine the control thread alone takes 60-77 % of its CPU, and with
    the writers at SCHED_FIFO too the CPU's real-time threads were throttled for 50 ms once a
    second (stale measurements, a latched stop; a SCHED_FIFO 90 probe on that CPU saw the same
    50 ms stalls).

    Before (issue #13): threads created before the real-time setup (the cycle log's writers) ran at
    normal priority, and another process could preempt one holding the lock, stalling the control
    thread for a scheduler slice; threads created after it had the control thread's own priority,
    and SCHED_FIFO threads of equal priority do not preempt each other, so the control thread woken
    at its deadline, or a frame's decoding, waited for the cycle log's compression of a chunk
    (every 50 ms: 171 of 20 000 cycles with late frames at 1 kHz, each 50 cycles apart).
    """
    if "policy" not in _ORIGINAL or not hasattr(os, "sched_setscheduler"):
        return 0
    me = control_thread or threading.current_thread()
    try:
        prio = os.sched_getparam(me.native_id or 0).sched_priority
        cpus = os.sched_getaffinity(me.native_id or 0)
    except OSError:
        return 0
    if prio <= 2:
        return 0
    done = 0
    for t in threading.enumerate():
        if t is me or not t.native_id:
            continue
        try:
            if t.name.startswith(receive):
                os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(prio - 1))
            else:
                os.sched_setscheduler(t.native_id, os.SCHED_OTHER, os.sched_param(0))
                try:
                    os.setpriority(os.PRIO_PROCESS, t.native_id, HELPER_NICE)
                except OSError:  # not permitted: the nice value stays
                    pass
            if "affinity" in _ORIGINAL:
                os.sched_setaffinity(t.native_id, cpus)
            done += 1
        except OSError:  # a thread that just ended
            pass
    return done


def _undo() -> None:
    try:
        if "policy" in _ORIGINAL:
            policy, prio = _ORIGINAL["policy"]
            os.sched_setscheduler(0, policy, os.sched_param(prio))
        if "affinity" in _ORIGINAL:
            os.sched_setaffinity(0, _ORIGINAL["affinity"])
    except (OSError, AttributeError):
        pass


def restore() -> None:
    """Undo :func:`configure_realtime` for the calling thread (end of a run; tests)."""
    _undo()
    if "switch" in _ORIGINAL:
        sys.setswitchinterval(_ORIGINAL["switch"])
    for fn, n in _BLAS_BEFORE.values():
        fn(n)
    _BLAS_BEFORE.clear()
    if _ORIGINAL.pop("mlock", False) and _LIBC is not None:
        _LIBC.munlockall()
    _ORIGINAL.clear()
