"""Gateway log lines as records on ``/gateway/log`` (``foxglove.Log``), logged like data.

So a drive's log shows what the gateway said, next to what it measured, in Foxglove's
Log panel and in ``sungate log cat --topic /gateway/log``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from gateway.core.record import Record

TOPIC = "/gateway/log"

# foxglove.LogLevel: UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5
_LEVELS = ((logging.CRITICAL, 5), (logging.ERROR, 4), (logging.WARNING, 3),
           (logging.INFO, 2), (logging.DEBUG, 1))


def foxglove_level(levelno: int) -> int:
    """The foxglove.LogLevel of a stdlib level number."""
    for threshold, level in _LEVELS:
        if levelno >= threshold:
            return level
    return 0


class RecordLogHandler(logging.Handler):
    """A logging handler that publishes each log line as a record (never blocks)."""

    def __init__(self, publish: Callable[[Record], None], now_ns: Callable[[], int],
                 level: int = logging.INFO) -> None:
        super().__init__(level)
        self._publish = publish
        self._now_ns = now_ns

    def emit(self, record: logging.LogRecord) -> None:
        """Turn one stdlib log record into a ``/gateway/log`` record."""
        try:
            t = self._now_ns()
            self._publish(Record(TOPIC, t, {
                "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000},
                "level": foxglove_level(record.levelno),
                "message": record.getMessage(),
                "name": record.name,
                "file": record.pathname,
                "line": record.lineno or 0,
            }, t))
        except Exception:
            self.handleError(record)
