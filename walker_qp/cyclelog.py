"""Per-cycle log as MCAP with JSON-schema channels (readable by Foxglove and ``mcap``).

Channels:

* ``/walker/cycle``: one message per control cycle: every input (the raw
  measurement under ``meas``, what :mod:`walker_qp.replay` re-runs), estimate,
  reference, QP result, fallback and timing (the controller's record) plus the
  simulator's ground truth under ``truth`` when there is one.
* ``/walker/summary``: one message at the end with the run's summary.
* ``/walker/config``: the configuration, once, at the start.

Off the control thread
    :meth:`CycleLogWriter.write` only puts the record on a bounded queue; a writer
    thread encodes JSON (orjson: a C encoder, about 12x ``json.dumps`` on a cycle
    record, so the writer holds the GIL for microseconds, not the ~85 us of
    ``json.dumps`` that delayed the control thread), compresses and writes.

The queue's capacity comes from the log-loss bound
    The records a crash can take are the ones still queued plus the ones in the open
    MCAP chunk.  Both are bounded in *cycles*: the queue holds at most
    ``backlog_s`` of cycles at the control rate (:data:`BACKLOG_S`, 50 ms: 10 records at
    200 Hz, 50 at 1 kHz) and the writer closes, writes and flushes its chunk once it
    holds ``flush_period_s`` of cycles or has been open ``flush_period_s`` of wall time
    (:data:`FLUSH_PERIOD_S`, 50 ms), whichever comes first.  So a SIGKILL or an OOM
    kill loses at most ``backlog_s + flush_period_s`` = **100 ms of cycles** whatever
    the load, and the writer's memory is bounded by the same records (RSS flat: before,
    a fixed 8192-record queue let a writer that fell behind hold up to 3870 records,
    +17-25 MB in a 1 h soak, and the loss bound held only while it kept up).

What a full queue does depends on the clock
    * ``realtime=True`` (the loop is paced by the wall clock; a walker on hardware): the
      record is dropped and counted (``dropped``); the loop never waits for the disk.
    * ``realtime=False`` (simulated time: ``run`` without ``--realtime``, trials, soak,
      replay, evaluation): the loop waits for the writer, so no record is lost; waiting
      costs only wall time (``wait_s``).  A writer stalled for
      :data:`STALL_TIMEOUT_S` (a hung disk) is not waited for again: records are
      dropped and counted until it takes one, so a simulation never hangs on its log.

    Every record gets the MCAP ``sequence`` number of its place among the offered
    records (dropped and lost ones included), so a gap in a file, a crash-cut one
    too, shows where records are missing (:attr:`ReadReport.missing`).

What survives a power cut
    ``fsync`` runs on a thread of its own (:class:`_Syncer`): the writer hands each
    chunk to the OS and asks for a sync, it never waits for the disk.  An fsync took
    5.5 ms median, 31 ms p99 and 60 ms at most on the shared development machine (load
    7); done in line it stopped the writer long enough to fill a 50 ms queue, and a
    real-time run dropped 21-92 records in 10 s.  In real time a sync is asked after
    every chunk (~every 50 ms), in simulated time at most every ``flush_period_s`` of
    wall time; a power cut loses what a process kill loses plus the sync in flight
    (about 100 ms plus one fsync's duration in real time; a simulation is re-run
    from its seed).  :func:`read_messages` reads a cut file with the mcap library's
    own linear :class:`StreamReader` (CRCs checked), stopping at the last complete
    chunk.

Disk errors
    An ``OSError`` in the writer (disk full, file-size limit, I/O error) stops
    logging cleanly: the error is kept in ``error``, logged once for the operator,
    later records are counted in ``lost``; :meth:`close` never raises.  The run's
    summary reports them (``faults.log_write_error``); the stop sequence does not
    depend on the log.

Memory
    Chunk indexes are not kept (``IndexType.NONE``: a summary index per 50 ms chunk
    would grow ~18 MB per hour); readers scan the file linearly, which the mcap
    readers do by themselves when a file has no chunk index.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from struct import error as struct_error
from typing import IO, Any

import orjson
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from walker_qp.config import ControlConfig
from walker_qp.errors import LogError
from walker_qp.log import logger

CYCLE_TOPIC = "/walker/cycle"
SUMMARY_TOPIC = "/walker/summary"
CONFIG_TOPIC = "/walker/config"

#: Longest a chunk stays open, in wall time and in cycles at the control rate [s] (half the loss bound).
FLUSH_PERIOD_S = 0.05
#: Longest backlog the queue holds, in cycles at the control rate [s] (the other half of the loss bound).
BACKLOG_S = 0.05
#: Longest a simulated-time run waits for a stalled writer before it drops records instead [s].
STALL_TIMEOUT_S = 10.0
#: Longest a close waits for the writer to drain [s] (a stalled disk must not hold the exit).
CLOSE_TIMEOUT_S = 10.0


def loss_bound_records(rate_hz: float, backlog_s: float = BACKLOG_S, flush_period_s: float = FLUSH_PERIOD_S) -> int:
    """Most records a SIGKILL can take from the log: the queue's capacity plus a full chunk."""
    return _records(backlog_s, rate_hz) + _records(flush_period_s, rate_hz)


def _records(span_s: float, rate_hz: float) -> int:
    """Cycles in ``span_s`` at ``rate_hz`` (at least one)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    return max(1, math.floor(span_s * rate_hz + 1e-9))


_OBJECT_SCHEMA = {"type": "object", "additionalProperties": True}
CYCLE_SCHEMA = {
    "title": "walker_qp.Cycle",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "measurement time [s]"},
        "state": {"type": "string", "description": "fall-prevention state"},
        "meas": {"type": "object", "description": "raw measurement the controller was given (replay input)"},
        "u_ref": {"type": "array", "items": {"type": "number"}, "description": "admittance twist (m/s, m/s, rad/s)"},
        "u_cmd": {"type": "array", "items": {"type": "number"}, "description": "filtered twist sent"},
        "wheel_cmd_mps": {"type": "array", "items": {"type": "number"}, "description": "wheel commands [m/s]"},
        "qp_source": {"type": "string", "description": "qp or fallback"},
        "qp_solve_us": {"type": "number", "description": "QP build+solve in the backend [us]"},
        "step_us": {"type": "number", "description": "whole controller step [us]"},
        "truth": {"type": "object", "description": "simulator ground truth"},
    },
    "additionalProperties": True,
}


def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def encode(obj: Any) -> bytes:
    """Strict JSON bytes (non-finite numbers become ``null``), encoded by orjson.

    orjson writes NaN and infinities as ``null`` (as :func:`_clean` does), numpy arrays and
    scalars natively; what it refuses (an integer beyond 64 bits, a non-string key it cannot
    convert) goes through the standard library the same way, so no record is unencodable.
    """
    try:
        return orjson.dumps(obj, default=_default, option=_ORJSON_OPTIONS)
    except TypeError:  # orjson.JSONEncodeError is a TypeError
        return json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False, default=_default).encode()


def dumps(obj: Any) -> str:
    """Strict JSON text (no bare ``NaN``/``Infinity``: non-finite numbers become ``null``)."""
    return encode(obj).decode()


def _default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return _clean(obj.tolist())
    try:
        v = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    return v if math.isfinite(v) else None


class _Syncer:
    """``os.fsync`` on a thread of its own: a slow disk delays durability, never the writer.

    Requests coalesce: one sync in flight and at most one pending.  An ``OSError`` is kept
    in ``error`` for the writer to act on (the writer stops logging cleanly).
    """

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._wanted = threading.Event()
        self._stopping = False
        self.error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name="cyclelog-fsync", daemon=True)
        self._thread.start()

    def request(self) -> None:
        self._wanted.set()

    def stop(self, timeout_s: float) -> None:
        """End the thread after the sync in flight (wait at most ``timeout_s`` [s])."""
        self._stopping = True
        self._wanted.set()
        if timeout_s > 0:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            self._wanted.clear()
            if self._stopping:
                return
            try:
                os.fsync(self._fd)
            except OSError as e:
                self.error = e
                return


class CycleLogWriter:
    """Append-only MCAP cycle log, written by its own thread from a queue bounded by the loss bound.

    Parameters
    ----------
    path
        Output file (parent folders are created).
    rate_hz
        Control rate [Hz]: sizes the queue (``backlog_s`` of cycles) and the chunks
        (``flush_period_s`` of cycles); default ``control.rate_hz``'s default.
    realtime
        True (a loop paced by the wall clock must say so): a full queue drops and counts the
        record, the caller never waits.  False (default, simulated time): the caller waits
        for the writer, no record is lost.
    chunk_size
        Uncompressed bytes per MCAP chunk at most (a chunk also closes at ``flush_period_s``
        of cycles or of wall time).
    flush_period_s
        Longest a chunk stays open [s] (:data:`FLUSH_PERIOD_S`), in cycles and in wall time.
    backlog_s
        Queue capacity in time of cycles [s] (:data:`BACKLOG_S`).
    queue_size
        Capacity in records instead of ``backlog_s`` (tests).
    fsync
        ``os.fsync`` after chunk writes (survives a power cut, not only a process kill).

    Raises
    ------
    LogError
        If the file cannot be created (unwritable folder, a directory in the way...).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rate_hz: float | None = None,
        realtime: bool = False,
        chunk_size: int = 256 * 1024,
        flush_period_s: float = FLUSH_PERIOD_S,
        backlog_s: float = BACKLOG_S,
        queue_size: int | None = None,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        rate_hz = ControlConfig().rate_hz if rate_hz is None else rate_hz
        self.rate_hz = rate_hz
        self.realtime = bool(realtime)
        self.capacity = queue_size if queue_size is not None else _records(backlog_s, rate_hz)
        self.chunk_records = _records(flush_period_s, rate_hz)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f: IO[bytes] = open(self.path, "wb")
            self._w = Writer(
                self._f,
                chunk_size=chunk_size,
                compression=CompressionType.ZSTD,
                index_types=IndexType.NONE,
                use_summary_offsets=False,
            )
            self._w.start(profile="", library="walker_qp")
            self._channels: dict[str, int] = {}
            for topic, schema in (
                (CYCLE_TOPIC, CYCLE_SCHEMA),
                (SUMMARY_TOPIC, _OBJECT_SCHEMA),
                (CONFIG_TOPIC, _OBJECT_SCHEMA),
            ):
                sid = self._w.register_schema(
                    name=topic.strip("/").replace("/", "."), encoding="jsonschema", data=json.dumps(schema).encode()
                )
                self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._w.flush()
        except OSError as e:
            raise LogError(f"cannot write cycle log {self.path}: {e.strerror or e}") from e
        self.flush_period_s = flush_period_s
        self.fsync = fsync
        self._q: queue.Queue[tuple[int, str, float, Any] | None] = queue.Queue(maxsize=self.capacity)
        self._offered = 0  # the next record's sequence number (its place among all offered records)
        self._stalled = False  # simulated time: the writer did not take a record for STALL_TIMEOUT_S
        self.written = 0
        self.dropped = 0  # queue full: the loop went on without waiting (real time, or a stalled writer)
        self.lost = 0  # queued or offered after a disk error
        self.queue_peak = 0
        self.wait_s = 0.0  # simulated time: wall time the caller waited for the writer
        self.error: str | None = None
        self.closed = False
        self._syncer = _Syncer(self._f.fileno()) if fsync else None
        self._thread = threading.Thread(target=self._run, name="cyclelog", daemon=True)
        self._thread.start()

    # -- the control thread's side ------------------------------------------------------------------
    def write(self, topic: str, t_s: float, message: dict[str, Any], wait: bool = False) -> bool:
        """Queue one JSON message stamped ``t_s`` [s].

        In real time it never blocks (a full queue drops the record); in simulated time, or with
        ``wait`` (a record written outside the control loop: the configuration, the summary), it
        waits for room (at most :data:`STALL_TIMEOUT_S`, then drops while the writer stalls).

        Returns
        -------
        bool
            False if the record was dropped or logging has stopped (an error, or closed).
        """
        seq = self._offered
        self._offered += 1
        if self.error is not None or self.closed:
            self.lost += 1
            return False
        item = (seq, topic, t_s, message)
        try:
            self._q.put_nowait(item)
        except queue.Full:
            if (self.realtime and not wait) or self._stalled:
                self.dropped += 1
                return False
            t0 = time.perf_counter()
            try:
                self._q.put(item, timeout=STALL_TIMEOUT_S)
            except queue.Full:
                self._stalled = True
                self.dropped += 1
                logger.error(
                    "cycle log: the writer took no record for %.0f s (disk stalled?); records are dropped "
                    "and counted until it does",
                    STALL_TIMEOUT_S,
                )
                return False
            finally:
                self.wait_s += time.perf_counter() - t0
        self._stalled = False
        n = self._q.qsize()
        if n > self.queue_peak:
            self.queue_peak = n
        return True

    def write_config(self, cfg: Any) -> None:
        self.write(CONFIG_TOPIC, 0.0, dataclasses.asdict(cfg), wait=True)  # before the loop: no deadline yet

    def stats(self) -> dict[str, Any]:
        """Counters for the run summary."""
        return {
            "log_messages_written": self.written,
            "log_dropped": self.dropped,
            "log_lost": self.lost,
            "log_queue_peak": self.queue_peak,
            "log_queue_capacity": self.capacity,
            "log_wait_s": round(self.wait_s, 3),
            "log_error": self.error,
        }

    # -- the writer thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        in_chunk = 0  # records in the open chunk
        chunk_t0 = 0.0  # when the open chunk got its first record (wall, monotonic)
        synced_t = time.monotonic()  # last fsync asked for
        unsynced = False  # chunks written since the last fsync
        while True:
            due = math.inf
            if in_chunk:
                due = chunk_t0 + self.flush_period_s
            if unsynced:
                due = min(due, synced_t + self.flush_period_s)
            item: tuple[Any, ...] | None
            try:
                item = self._q.get(timeout=None if due == math.inf else max(0.0, due - time.monotonic()))
            except queue.Empty:
                item = ()  # a chunk or an fsync is due
            if item is None:
                break
            if self.error is not None:
                if item:
                    self.lost += 1
                continue
            try:
                if item:
                    seq, topic, t_s, message = item
                    ns = int(max(t_s, 0.0) * 1e9) if math.isfinite(t_s) else 0
                    self._w.add_message(
                        self._channels[topic], log_time=ns, data=encode(message), publish_time=ns, sequence=seq
                    )
                    self.written += 1
                    if not in_chunk:
                        chunk_t0 = time.monotonic()
                    in_chunk += 1
                now = time.monotonic()
                if in_chunk and (in_chunk >= self.chunk_records or now - chunk_t0 >= self.flush_period_s):
                    self._flush()
                    in_chunk, unsynced = 0, True
                if self._syncer is None:
                    unsynced = False
                elif self._syncer.error is not None:
                    raise self._syncer.error
                elif unsynced and (self.realtime or now - synced_t >= self.flush_period_s):
                    self._syncer.request()
                    synced_t, unsynced = now, False
            except OSError as e:
                self._fail(e)
            except Exception as e:  # an unencodable record: counted, never fatal
                self.lost += 1
                logger.warning("cycle log: record not written (%s: %s)", type(e).__name__, e)

    def _flush(self) -> None:
        """Close the chunk and hand it to the OS (what a process kill cannot take)."""
        self._w.flush()
        # chunk indexes are not written (IndexType.NONE) but the writer keeps them: drop them (flat memory)
        indices = getattr(self._w, "_Writer__chunk_indices", None)
        if isinstance(indices, list):
            indices.clear()

    def _fail(self, e: OSError) -> None:
        self.error = f"{self.path}: {e.strerror or e}"
        self.lost += 1
        if self._syncer is not None:
            self._syncer.stop(timeout_s=0.0)
        logger.error(
            "cycle log stopped: %s; records up to the last flush are readable, the walker is unaffected", self.error
        )
        try:
            self._f.close()
        except OSError:
            pass

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Drain the queue, write the MCAP footer and close (idempotent; never raises)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self.error = self.error or f"{self.path}: writer stalled for {timeout_s:.0f} s at close"
            logger.error("cycle log: %s", self.error)
            return
        if self._syncer is not None:
            self._syncer.stop(timeout_s)
        if self.error is None:
            try:
                if self._syncer is not None and self._syncer.error is not None:
                    raise self._syncer.error
                self._w.finish()
                if self.fsync:
                    os.fsync(self._f.fileno())
                self._f.close()
            except OSError as e:
                self._fail(e)

    def __enter__(self) -> CycleLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclasses.dataclass
class ReadReport:
    """How a log read ended: complete, or cut short (crash, full disk) and recovered up to ``messages``."""

    messages: int = 0
    complete: bool = False
    stopped_by: str = ""
    #: Sequence numbers absent between the file's messages (records dropped or lost before the disk).
    missing: int = 0


def read_messages(
    path: str | Path, topic: str = CYCLE_TOPIC, report: ReadReport | None = None
) -> Iterator[dict[str, Any]]:
    """Decode the JSON messages of one topic, in file order.

    Reads with the mcap library's linear :class:`~mcap.stream_reader.StreamReader`
    (chunk CRCs checked), so a file cut anywhere (SIGKILL, power cut, full disk)
    yields every message of its complete chunks and stops at the cut; ``report``
    says whether the file ended with its footer or where the read stopped.

    Raises
    ------
    LogError
        If the file is missing or is not an MCAP file at all.
    """
    rep = report if report is not None else ReadReport()
    try:
        f = open(path, "rb")
    except OSError as e:
        raise LogError(f"cannot read cycle log {path}: {e.strerror or e}") from e
    with f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        wanted: set[int] = set()
        it = reader.records
        seen = 0
        last_seq = -1
        while True:
            try:
                rec = next(it)
                seen += 1
            except StopIteration:
                rep.complete = True
                return
            except (McapError, ValueError, EOFError, OSError, struct_error, Exception) as e:
                # a cut or torn tail: short read, bad length, CRC mismatch, undecodable chunk (ZstdError)
                if seen == 0:
                    raise LogError(f"{path}: not an MCAP file, or cut before its header ({type(e).__name__})") from e
                rep.stopped_by = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                logger.warning(
                    "%s: log cut short (%s); recovered the %d messages before the cut",
                    path,
                    rep.stopped_by,
                    rep.messages,
                )
                return
            if isinstance(rec, Channel):
                if rec.topic == topic:
                    wanted.add(rec.id)
            elif isinstance(rec, Message):
                if rec.sequence > last_seq + 1:
                    rep.missing += rec.sequence - last_seq - 1
                last_seq = max(last_seq, rec.sequence)
                if rec.channel_id in wanted:
                    rep.messages += 1
                    yield _decode(rec.data)


def _decode(data: bytes) -> Any:
    """One message's JSON (orjson; the standard library for what orjson refuses, e.g. a 100-digit integer)."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def read_cycles(path: str | Path, report: ReadReport | None = None) -> list[dict[str, Any]]:
    """All cycle records of a log (also of one cut short by a crash: see :func:`read_messages`)."""
    return list(read_messages(path, CYCLE_TOPIC, report))
