"""Structured records: structlog configured once, and the `Emitter` every stage reports through.

Records are dicts with a stable ``event`` name. On a TTY they are rendered for a person; otherwise (systemd,
`handd replay`, pipes) each is one JSON object per line on stdout, which journald keeps.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any, TextIO

import structlog

Record = dict[str, Any]
Listener = Callable[[Record], None]


def configure(json_output: bool | None = None, stream: TextIO | None = None) -> None:
    """Configure structlog once: JSON lines when not on a TTY (or when asked), console otherwise."""
    out = stream or sys.stdout
    use_json = (not out.isatty()) if json_output is None else json_output
    renderer: Any = (
        structlog.processors.JSONRenderer(serializer=_dumps)
        if use_json
        else structlog.dev.ConsoleRenderer(colors=out.isatty())
    )
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True, key="ts"),
            renderer,
        ],
        logger_factory=structlog.PrintLoggerFactory(out),
        cache_logger_on_first_use=False,
    )


def _dumps(obj: Any, **kwargs: Any) -> str:
    kwargs.setdefault("default", str)  # numpy scalars, paths
    return json.dumps(obj, **kwargs)


_WARNINGS = {"i2c_error", "fault", "thermal_cutback", "ontime_limit", "overrun", "capture_retry", "refused"}
_ERRORS = {"crash", "config_error", "model_error"}


class Emitter:
    """The one sink every stage reports through: logs each record and hands it to listeners (watchers)."""

    def __init__(self, log: bool = True) -> None:
        self._log = structlog.get_logger("handd")
        self._logging = log
        self._listeners: list[Listener] = []

    def __call__(self, record: Record) -> None:
        fields = dict(record)
        event = str(fields.pop("event", "record"))
        if not self._logging:
            pass
        elif event in _ERRORS:
            self._log.error(event, **fields)
        elif event in _WARNINGS:
            self._log.warning(event, **fields)
        else:
            self._log.info(event, **fields)
        for listener in tuple(self._listeners):
            listener({"event": event, **fields})

    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)
