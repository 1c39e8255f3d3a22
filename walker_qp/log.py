"""The package logger and a rate limiter for warnings inside the control loop."""

from __future__ import annotations

import logging
import time

logger = logging.getLogger("walker_qp")


class RateLimitedLog:
    """Emit at most one record per ``key`` every ``period_s``; count the rest.

    The control loop must not flood the log (or spend its budget formatting
    messages) when a fault persists; the suppressed count is reported with the
    next record of the same key.
    """

    def __init__(self, period_s: float = 1.0, log: logging.Logger = logger) -> None:
        self.period_s = period_s
        self.log = log
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" (+{n} suppressed)" if n else ""
        self.log.warning(msg + suffix, *args)
