"""Per-cycle log as MCAP with JSON-schema channels (readable by Foxglove and ``mcap``).

Channels:

* ``/walker/cycle``: one message per control cycle: every input, estimate,
  reference, QP result, fallback and timing (the controller's record) plus the
  simulator's ground truth under ``truth`` when there is one.
* ``/walker/summary``: one message at the end with the run's summary.
* ``/walker/config``: the configuration, once, at the start.

Chunks are small (64 KiB) and the file is flushed after each one is written, so
a crash loses at most the last chunk.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from walker_qp.errors import WalkerError

CYCLE_TOPIC = "/walker/cycle"
SUMMARY_TOPIC = "/walker/summary"
CONFIG_TOPIC = "/walker/config"

_OBJECT_SCHEMA = {"type": "object", "additionalProperties": True}
CYCLE_SCHEMA = {
    "title": "walker_qp.Cycle",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "measurement time [s]"},
        "state": {"type": "string", "description": "fall-prevention state"},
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


class CycleLogWriter:
    """Append-only MCAP writer for the cycle log.

    Parameters
    ----------
    path
        Output file (parent folders are created).
    chunk_size
        Bytes per MCAP chunk; the file is flushed whenever a chunk is written.
    """

    def __init__(self, path: str | Path, chunk_size: int = 64 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._f: IO[bytes] = open(self.path, "wb")
        except OSError as e:
            raise WalkerError(f"cannot write cycle log {self.path}: {e}") from e
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="walker_qp")
        self._channels: dict[str, int] = {}
        for topic, schema in ((CYCLE_TOPIC, CYCLE_SCHEMA), (SUMMARY_TOPIC, _OBJECT_SCHEMA), (CONFIG_TOPIC, _OBJECT_SCHEMA)):
            sid = self._w.register_schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                          data=json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._seq = 0
        self._size = 0
        self.closed = False

    def write(self, topic: str, t_s: float, message: dict[str, Any]) -> None:
        """Write one JSON message stamped ``t_s`` (simulation or wall time) [s]."""
        data = json.dumps(_clean(message), separators=(",", ":")).encode()
        ns = int(max(t_s, 0.0) * 1e9)
        self._w.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns, sequence=self._seq)
        self._seq += 1
        pos = self._f.tell()
        if pos != self._size:  # a chunk went out: push it to the disk
            self._size = pos
            self._f.flush()

    def write_config(self, cfg: Any) -> None:
        self.write(CONFIG_TOPIC, 0.0, dataclasses.asdict(cfg))

    def close(self) -> None:
        if not self.closed:
            self._w.finish()
            self._f.close()
            self.closed = True

    def __enter__(self) -> CycleLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_messages(path: str | Path, topic: str = CYCLE_TOPIC) -> Iterator[dict[str, Any]]:
    """Decode the JSON messages of one topic, in log order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, _channel, message in reader.iter_messages(topics=[topic]):
            yield json.loads(message.data)


def read_cycles(path: str | Path) -> list[dict[str, Any]]:
    """All cycle records of a log (what the ch. 8 metrics are computed from)."""
    return list(read_messages(path, CYCLE_TOPIC))
