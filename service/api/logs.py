"""JSON log lines on stderr: one object per record (`ts`, `level`, `logger`, `message`, the record's
`fields`, and the traceback if any), so log collectors need no parsing rules. uvicorn's own
messages use the same formatter (`server.LOG_CONFIG`)."""

from __future__ import annotations

import logging
import sys
import traceback

import orjson

log = logging.getLogger("service.api")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {"ts": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
                 "message": record.getMessage()}
        entry.update(getattr(record, "fields", {}))
        if record.exc_info:
            entry["traceback"] = "".join(traceback.format_exception(*record.exc_info))
        # orjson: a request's line costs a third of json.dumps' (one per request on the hot path);
        # UTF-8 out, non-string keys and unknown types as strings, as before.
        return orjson.dumps(entry, default=str, option=orjson.OPT_NON_STR_KEYS).decode()


def configure_logging() -> None:
    """The API's and the jobs' loggers write JSON to stderr (once, however many apps a process builds)."""
    for logger in (log, logging.getLogger("service.jobs")):
        if not any(getattr(h, "_bodies_json", False) for h in logger.handlers):
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(JsonFormatter())
            handler._bodies_json = True  # type: ignore[attr-defined]
            logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    log.propagate = False  # the jobs' records still reach the root (tests' caplog), which has no handler to repeat them


__all__ = ["log", "JsonFormatter", "configure_logging"]
