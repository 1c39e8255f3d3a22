"""Stops that always happen and records that survive (issue #12).

Kill-and-read: a real ``python -m walker_qp.run`` subprocess is sent SIGKILL, SIGTERM,
SIGINT or SIGHUP at a random moment (seeded, printed); the cycle log must be readable
by ``read_cycles`` every time, lose at most the documented bound after SIGKILL, and
after a stop signal show the ramp to rest, the summary (printed and in the log), and
for the CAN backend the halt and NMT stop frames in the CAN log.  A full disk
(RLIMIT_FSIZE), a power cut (the file cut at any byte) and a slow disk (drops counted,
the caller never blocked) complete the set.
"""

from __future__ import annotations

import errno
import itertools
import json
import os
import random
import resource
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from walker_qp import run as run_mod
from walker_qp.config import load_config, merge
from walker_qp.cyclelog import (
    CYCLE_TOPIC,
    FLUSH_PERIOD_S,
    SUMMARY_TOPIC,
    CycleLogWriter,
    ReadReport,
    loss_bound_records,
    read_cycles,
    read_messages,
)
from walker_qp.errors import LogError
from walker_qp.loop import stop_ramp_cycles

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config()
SLOW = merge(CFG, {"control": {"decel_mps2": 0.1}})  # the slowest stop a config may ask for
RNG = random.Random(12)  # the "random moments", reproducible


def start(tmp_path: Path, *argv: str, preexec=None) -> tuple[subprocess.Popen, Path]:
    tmp_path.mkdir(parents=True, exist_ok=True)
    log = tmp_path / "run.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "walker_qp.run", "--json", "--no-progress", "--log", str(log), *argv],
                         cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=preexec)
    return p, log


def wait_for_cycles(p: subprocess.Popen, log: Path, n: int = 20, timeout_s: float = 60.0) -> None:
    """Until the log holds ``n`` cycles (read while it is written: the crash reader at work)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert p.poll() is None, p.communicate()
        if log.exists():
            try:
                if len(read_cycles(log)) >= n:
                    return
            except LogError:
                pass  # header not flushed yet
        time.sleep(0.05)
    p.kill()
    pytest.fail("the run never started logging")


def finish(p: subprocess.Popen, timeout_s: float = 60.0) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=timeout_s)
    return p.returncode, out, err


def consecutive(cycles: list[dict]) -> bool:
    return [c["cycle"] for c in cycles] == list(range(len(cycles)))


def accounted(cycles: list[dict], rep: ReadReport) -> int:
    """Cycles missing from a real-time log, each a visible gap (a counted drop, never a silent one).

    A real-time run drops a record rather than wait for a writer the machine starves of CPU;
    the cycles left are in order and every hole is one the MCAP sequence numbers show.
    """
    idx = [c["cycle"] for c in cycles]
    assert idx[0] == 0 and all(b > a for a, b in itertools.pairwise(idx)), "cycles out of order or repeated"
    holes = idx[-1] + 1 - len(idx)
    assert rep.missing >= holes
    return holes


def test_sigkill_at_random_moments_leaves_a_readable_log_within_the_loss_bound(tmp_path: Path):
    runs = [start(tmp_path / f"k{i}", "--backend", "memory", "--realtime", "--duration", "60") for i in range(2)]
    for i, (p, log) in enumerate(runs):  # two runs side by side, killed at different random moments
        wait_for_cycles(p, log)
        time.sleep(RNG.uniform(0.05, 1.0))
        t_kill = time.time()
        p.send_signal(signal.SIGKILL)
        rc, _, _ = finish(p)
        assert rc == -signal.SIGKILL
        rep = ReadReport()
        cycles = read_cycles(log, rep)
        assert not rep.complete and len(cycles) >= 20
        accounted(cycles, rep)
        loss_s = t_kill - cycles[-1]["wall_time_s"]
        print(f"SIGKILL run {i}: {len(cycles)} cycles readable, the last one {loss_s * 1e3:.0f} ms before the kill "
              f"(bound: flush period {FLUSH_PERIOD_S * 1e3:.0f} ms + backlog)")
        assert loss_s < 0.5  # design bound 50 ms + one cycle; generous for a loaded 2-core machine


#: (signals sent one after the other, the name the summary must report)
STOPS = [((signal.SIGTERM, signal.SIGINT, signal.SIGHUP), "SIGTERM"), ((signal.SIGINT,), "SIGINT"),
         ((signal.SIGHUP,), "SIGHUP")]


def test_stop_signals_ramp_to_rest_then_write_the_summary(tmp_path: Path):
    """SIGINT, SIGTERM and SIGHUP: the same stop; signals during the stop are counted, never an abort."""
    slow = tmp_path / "slow_stop.toml"  # a ~5 s ramp from walking speed: time to signal again during it
    slow.write_text(f"[control]\ndecel_mps2 = {SLOW.control.decel_mps2}\n")
    runs = [start(tmp_path / name, "--backend", "memory", "--realtime", "--duration", "60", "--config", str(slow))
            for _, name in STOPS]
    for (sigs, _), (p, log) in zip(STOPS, runs, strict=True):
        wait_for_cycles(p, log, 200)  # up to walking speed, so the stop lasts
        time.sleep(RNG.uniform(0.0, 0.5))
        p.send_signal(sigs[0])
        if len(sigs) > 1:  # the others once the stop is under way (Python runs pending handlers by number)
            t_end = time.monotonic() + 20.0
            while not any("stop_requested" in c["faults"] for c in read_cycles(log)[-50:]):
                assert time.monotonic() < t_end, "the stop never started"
                time.sleep(0.05)
            for s in sigs[1:]:
                p.send_signal(s)
                time.sleep(0.05)
    for (sigs, name), (p, log) in zip(STOPS, runs, strict=True):
        rc, out, err = finish(p)
        assert rc == 128 + sigs[0], err
        assert "Traceback" not in err
        summary = json.loads(out)
        assert summary["stopped_by"] == name and summary["stop_signals"] == len(sigs)
        rep = ReadReport()
        cycles = read_cycles(log, rep)
        assert rep.complete and len(cycles) + summary["log_dropped"] == summary["cycles"]
        assert accounted(cycles, rep) == summary["log_dropped"] == rep.missing
        (logged,) = list(read_messages(log, SUMMARY_TOPIC))
        assert logged["stopped_by"] == name and logged["cycles"] == summary["cycles"]
        ramp = [c for c in cycles if "stop_requested" in c["faults"]]
        assert 1 <= len(ramp) <= stop_ramp_cycles(SLOW) and ramp[-1] is cycles[-1]
        assert cycles[-1]["u_cmd"] == [0.0, 0.0, 0.0]  # at rest
        seq = [cycles[cycles.index(ramp[0]) - 1], *ramp]
        u = np.array([c["u_cmd"] for c in seq])
        gap = np.diff([c["cycle"] for c in seq])  # 1 unless the log dropped records in between
        dv = np.hypot(*np.diff(u[:, :2], axis=0).T)
        assert np.all(dv <= SLOW.control.decel_mps2 * SLOW.dt_s * gap * (1 + 1e-9))  # the deceleration bound


def test_the_command_line_keeps_its_stop_handlers_to_the_end():
    """A signal after the stop ramp (while the summary is written, or at interpreter exit) is counted:
    the command line leaves its handlers installed; in-process callers get theirs back."""
    before = {s: signal.getsignal(s) for s in run_mod.STOP_SIGNALS}
    try:
        req = run_mod.StopRequest()
        with run_mod.stop_signals(req):
            assert signal.getsignal(signal.SIGHUP) == req.handle
        assert {s: signal.getsignal(s) for s in run_mod.STOP_SIGNALS} == before
        cli = run_mod.StopRequest()
        with run_mod.stop_signals(cli, restore=False):
            pass
        assert all(signal.getsignal(s) == cli.handle for s in run_mod.STOP_SIGNALS)
        os.kill(os.getpid(), signal.SIGHUP)  # after the block: counted, not the default action
        assert cli.count == 1 and cli.name == "SIGHUP"
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def test_sigterm_on_the_can_backend_sends_the_stop_frames(tmp_path: Path):
    p, log = start(tmp_path, "--realtime", "--duration", "60")
    wait_for_cycles(p, log, 40)
    time.sleep(RNG.uniform(0.0, 0.5))
    p.send_signal(signal.SIGTERM)
    rc, out, err = finish(p)
    assert rc == 128 + signal.SIGTERM, err
    summary = json.loads(out)
    assert summary["stopped_by"] == "SIGTERM"
    frames = (tmp_path / "run.can.log").read_text().splitlines()
    tx = [ln.split()[2] for ln in frames if ln.endswith(" T")]
    halts = [f for f in tx if f[:3] in ("201", "202", "203", "204") and f[4:8] == "0F01"]
    assert len(halts) >= 4 * CFG.can.stop_cycles  # halt RPDOs to the four drives
    nmt = [f for f in tx if f.startswith("000#02")]
    assert {f[6:8] for f in nmt} >= {"01", "02", "03", "04", "10"}  # NMT stop to every node
    assert tx.index(nmt[0]) > len(tx) - len(tx) // 2  # at the end of the traffic
    cycles = read_cycles(log)
    assert cycles[-1]["u_cmd"] == [0.0, 0.0, 0.0]


FSIZE = 150_000  # bytes: the "disk" fills a few seconds into the walk


def _limit_file_size() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE, FSIZE))


def test_full_disk_stops_logging_cleanly_and_the_walk_still_stops(tmp_path: Path):
    p, log = start(tmp_path, "--backend", "memory", "--duration", "6", preexec=_limit_file_size)
    rc, out, err = finish(p)
    assert rc == 0, err
    assert "Traceback" not in err and "cycle log stopped" in err  # the operator is told
    s = json.loads(out)
    assert s["faults"]["log_write_error"] == 1 and not s["log_complete"] and s["log_lost"] > 0
    assert s["cycles"] == 1200  # the walk did not depend on the log
    cycles = read_cycles(log)
    assert 0 < len(cycles) < s["cycles"] and consecutive(cycles)
    assert log.stat().st_size <= FSIZE


def test_power_cut_at_any_byte_reads_a_prefix(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A file cut anywhere (or with a zero-filled or garbage tail, as a power cut leaves it) reads as a prefix."""
    log = tmp_path / "full.mcap"
    assert run_mod.main(["--backend", "memory", "--duration", "1", "--no-progress", "--log", str(log)]) == 0
    capsys.readouterr()
    full = read_cycles(log)
    data = log.read_bytes()
    cut_file = tmp_path / "cut.mcap"
    rng = np.random.default_rng(5)
    cuts = sorted({*rng.integers(0, len(data), 25).tolist(), 0, 7, 8, 9, len(data) - 1})
    seen = 0
    for cut in cuts:
        for tail in (b"", b"\x00" * 4096, bytes(rng.integers(0, 256, 300, dtype=np.uint8))):
            cut_file.write_bytes(data[:cut] + tail)
            try:
                got = read_cycles(cut_file)
            except LogError:
                assert cut < 64, cut  # only a file cut inside its header is not a log at all
                continue
            assert got == full[: len(got)]
            seen = max(seen, len(got))
    assert seen > 0.8 * len(full)


def test_a_hung_fsync_delays_durability_never_the_writer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """fsync runs on its own thread: while one hangs, a real-time writer keeps taking every record."""
    import threading

    import walker_qp.cyclelog as cyclelog

    release, entered = threading.Event(), threading.Event()
    real_fsync = os.fsync

    def hung_fsync(fd: int) -> None:  # a disk that takes as long as the test wants for one sync
        entered.set()
        release.wait(30.0)
        real_fsync(fd)

    monkeypatch.setattr(cyclelog.os, "fsync", hung_fsync)
    w = CycleLogWriter(tmp_path / "hung.mcap", rate_hz=200.0, realtime=True, fsync=True)
    n = 20 * w.capacity  # far more than the queue holds while the sync hangs
    t_end = time.monotonic() + 20.0
    for i in range(n):
        w.write(CYCLE_TOPIC, i * 0.005, {"cycle": i})
        if i == 2 * w.chunk_records:
            assert entered.wait(10.0)  # a sync is in flight and hangs from here on
        while w.written < i + 1 and time.monotonic() < t_end:  # the writer takes each record
            time.sleep(0.001)
    try:
        assert w.written == n and w.dropped == 0 and not release.is_set()
    finally:
        release.set()
        w.close()
    assert w.error is None and len(read_cycles(tmp_path / "hung.mcap")) == n


def test_slow_disk_counts_drops_and_never_blocks_the_caller(tmp_path: Path):
    w = CycleLogWriter(tmp_path / "slow.mcap", realtime=True, queue_size=8, fsync=False)
    sink_s = 0.01
    real = w._w.add_message

    def slow(*a, **k):
        time.sleep(sink_s)  # a disk that takes 10 ms per record
        return real(*a, **k)

    w._w.add_message = slow  # type: ignore[method-assign]
    times = []
    for i in range(200):
        t0 = time.perf_counter()
        w.write(CYCLE_TOPIC, i * 0.005, {"cycle": i})
        times.append(time.perf_counter() - t0)
    t_end = time.monotonic() + 10.0
    while not w._q.empty() and time.monotonic() < t_end:  # the sink catches up, then one more record
        time.sleep(sink_s)
    assert w.write(CYCLE_TOPIC, 1.0, {"cycle": 200})
    w.close()
    st = w.stats()
    assert st["log_dropped"] > 100 and st["log_messages_written"] + st["log_dropped"] == 201
    # the writes together took a small part of what the sink needed for them: none waited for it
    # (a bound on the sum, not on each write: a loaded machine may preempt any one of them)
    assert sum(times) < 0.1 * len(times) * sink_s
    rep = ReadReport()
    cycles = read_cycles(tmp_path / "slow.mcap", rep)
    assert len(cycles) == st["log_messages_written"] and st["log_queue_peak"] <= 8
    # the MCAP sequence number is the record's place among the offered ones: every drop is a visible gap
    assert rep.missing == st["log_dropped"] and cycles[-1]["cycle"] == 200


def test_the_summary_of_a_realtime_run_waits_for_room_where_cycles_are_dropped(tmp_path: Path):
    """A record written after the loop (the summary, the configuration before it) waits for the
    writer; a cycle record never does.  Under load the summary of a real-time run used to be dropped
    behind a full queue of cycles, counted among the cycles' drops (one more than the gaps: the
    SIGINT/SIGTERM stop test saw 837 logged + 9 dropped against 845 cycles)."""
    w = CycleLogWriter(tmp_path / "end.mcap", realtime=True, queue_size=4, fsync=False)
    _slow_sink(w, 0.005)
    for i in range(40):  # far faster than the sink: the queue stays full
        w.write(CYCLE_TOPIC, i * 0.001, {"cycle": i})
    dropped_cycles = w.dropped
    assert dropped_cycles > 20 and w._q.full()
    assert w.write(SUMMARY_TOPIC, 0.04, {"cycles": 40}, wait=True)  # waited for room
    assert w.dropped == dropped_cycles
    w.close()
    rep = ReadReport()
    cycles = read_cycles(tmp_path / "end.mcap", rep)
    assert len(cycles) + w.dropped == 40 and rep.missing == w.dropped
    assert list(read_messages(tmp_path / "end.mcap", SUMMARY_TOPIC)) == [{"cycles": 40}]


def _slow_sink(w: CycleLogWriter, sink_s: float) -> None:
    real = w._w.add_message

    def slow(*a, **k):
        time.sleep(sink_s)  # a disk (or a loaded machine) slower than the loop
        return real(*a, **k)

    w._w.add_message = slow  # type: ignore[method-assign]


def test_simulated_time_waits_for_a_slow_writer_loses_nothing_and_holds_a_bounded_backlog(tmp_path: Path):
    """Not real time (sim, soak, replay): a full queue waits for the writer, so no record is lost, and
    the backlog (the memory a writer that falls behind holds) is the loss bound's, not the run's length.

    Before, a fixed 8192-record queue held every record a slow writer had not taken yet (3870 in a
    1 h soak, +17-25 MB RSS) and the loss bound held only while the writer kept up."""
    rate_hz = 200.0
    w = CycleLogWriter(tmp_path / "sim.mcap", rate_hz=rate_hz, realtime=False, fsync=False)
    assert w.capacity == 10 and w.chunk_records == 10  # 50 ms + 50 ms of cycles at 200 Hz
    _slow_sink(w, 0.001)
    n, width = 300, 500
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        for i in range(n):  # a fresh ~16 kB record each cycle, dropped by the caller at once
            w.write(CYCLE_TOPIC, i / rate_hz, {"cycle": i, "x": [i + 0.5] * width})
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    w.close()
    st = w.stats()
    assert st["log_dropped"] == 0 and st["log_lost"] == 0 and st["log_messages_written"] == n
    assert st["log_queue_peak"] <= w.capacity and st["log_wait_s"] > 0  # the caller waited, and only it
    rep = ReadReport()
    cycles = read_cycles(tmp_path / "sim.mcap", rep)
    assert consecutive(cycles) and len(cycles) == n and rep.missing == 0 and rep.complete
    record_bytes = width * 32  # one float object + its list slot
    assert peak < 4 * (w.capacity + w.chunk_records) * record_bytes, f"{peak / 1e6:.1f} MB traced"


_KILL_CHILD = """
import mmap, struct, sys, time
from walker_qp.cyclelog import CYCLE_TOPIC, CycleLogWriter
path, counter, rate_hz = sys.argv[1], sys.argv[2], float(sys.argv[3])
w = CycleLogWriter(path, rate_hz=rate_hz, realtime=False, fsync=False)
real = w._w.add_message
def slow(*a, **k):  # the writer always behind: the queue stays full
    time.sleep(0.002)
    return real(*a, **k)
w._w.add_message = slow
with open(counter, "r+b") as f:
    m = mmap.mmap(f.fileno(), 8)
    i = 0
    while True:
        w.write(CYCLE_TOPIC, i / rate_hz, {"cycle": i, "pad": [0.25] * 50})
        i += 1
        m[:8] = struct.pack("<q", i)  # records offered and returned so far
"""


@pytest.mark.parametrize("rate_hz", [200.0, 1000.0])
def test_sigkill_of_a_writer_that_is_behind_loses_at_most_the_bound(tmp_path: Path, rate_hz: float):
    """SIGKILL while the writer is behind (sink slower than the loop, as on a loaded machine): what
    the file lacks is at most the queue plus one chunk, 100 ms of cycles at the control rate.
    Before, the backlog grew with the run (up to 8192 records) and the kill took all of it."""
    log, counter = tmp_path / "k.mcap", tmp_path / "offered"
    counter.write_bytes(bytes(8))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(log), str(counter), str(rate_hz)], env=env,
                         stderr=subprocess.PIPE)
    bound = loss_bound_records(rate_hz)
    assert bound == round(0.1 * rate_hz)
    t_end = time.monotonic() + 60.0
    while struct.unpack("<q", counter.read_bytes())[0] < 3 * bound:
        assert p.poll() is None and time.monotonic() < t_end, p.communicate()
        time.sleep(0.02)
    time.sleep(RNG.uniform(0.1, 0.6))
    p.send_signal(signal.SIGKILL)
    p.wait(30)
    offered = struct.unpack("<q", counter.read_bytes())[0]
    rep = ReadReport()
    cycles = read_cycles(log, rep)
    assert not rep.complete and consecutive(cycles) and rep.missing == 0
    lost = offered - len(cycles)
    print(f"{rate_hz:.0f} Hz: {offered} offered, {len(cycles)} readable after SIGKILL, lost {lost} (bound {bound})")
    assert 0 <= lost <= bound


def test_disk_error_in_the_writer_is_counted_never_raised(tmp_path: Path):
    w = CycleLogWriter(tmp_path / "e.mcap", fsync=False)
    w.write(CYCLE_TOPIC, 0.0, {"cycle": 0})
    time.sleep(0.2)  # let the first record and its flush reach the disk

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    w._w.add_message = full  # type: ignore[method-assign]
    for i in range(1, 50):
        w.write(CYCLE_TOPIC, i * 0.005, {"cycle": i})
    w.close()  # never raises
    assert w.error is not None and "No space left" in w.error
    assert w.stats()["log_lost"] >= 1 and w.stats()["log_messages_written"] >= 1
    assert read_cycles(tmp_path / "e.mcap")[0] == {"cycle": 0}
