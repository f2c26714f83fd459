"""Structured records: structlog configured once, and the `Emitter` every stage reports through.

Records are dicts with a stable ``event`` name. On a TTY they are rendered for a person; otherwise (systemd,
`handd replay`, pipes) each is one JSON object per line on stdout, which journald keeps.

Logging never stops the hand: a record that cannot be written (a full disk, ``> /dev/full``, a reader that
closed the pipe) is counted in `Emitter.log_errors` (``handctl status`` shows it) and dropped, and the
caller carries on. The daemon reports the count on stderr once the hand is relaxed.

Floods: routine per-request records (`ROUTINE`: the control socket's and the hand's records of each
request) pass through a `RecordLimiter`, so that a client hammering the socket cannot push the daemon past
journald's rate limit (by default 10,000 messages per 30 s per service, after which journald drops
*everything*, `fault` and `ontime_limit` included). Safety records are never limited.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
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


_WARNINGS = {
    "i2c_error",
    "fault",
    "thermal_cutback",
    "ontime_limit",
    "overrun",
    "capture_retry",
    "refused",
    "records_suppressed",
}
_ERRORS = {"crash", "config_error", "model_error", "audio_error", "relax_failed"}


# event -> the fields that say who and what (one allowance per key); ``stop`` is never routine.
ROUTINE: Mapping[str, tuple[str, ...]] = {
    "control_request": ("peer_uid", "op"),
    "control_bad_request": ("peer_uid", "error"),
    "control_busy": ("peer_uid",),
    "control_idle": ("peer_uid",),
    "control_incomplete": ("peer_uid",),
    "control_watch": ("peer_uid",),
    "control_refused": ("peer_uid",),
    "control_evicted": (),
    "control": ("op",),
    "refused": ("op",),
    "gesture": ("word",),
}
_ROUTINE_GESTURES = frozenset({"override", "release"})  # poses a control request applied
_NEVER_ROUTINE_OPS = frozenset({"stop", "clear_fault"})


def routine_key(event: str, fields: Mapping[str, Any]) -> tuple[Any, ...] | None:
    """The limiter key of a routine record, or None for a record that always goes out."""
    names = ROUTINE.get(event)
    if names is None:
        return None
    if event == "gesture" and fields.get("word") not in _ROUTINE_GESTURES:
        return None  # voice, off, stop, fault, shutdown: never limited
    if fields.get("op") in _NEVER_ROUTINE_OPS:
        return None
    return (event, *(fields.get(name) for name in names))


@dataclass
class _Allowance:
    passed: int = 0
    suppressed: int = 0
    fields: dict[str, Any] = field(default_factory=dict)


class RecordLimiter:
    """Routine records: ``burst`` per key and ``total`` over all keys per ``interval_s`` window go out in
    full; the rest are counted, and `due` returns one ``records_suppressed`` summary per window that had
    any (counts per key, at most ``MAX_KEYS`` of them listed). Pure: the clock is injected.
    """

    MAX_KEYS = 32

    def __init__(
        self,
        interval_s: float = 10.0,
        burst: int = 20,
        total: int = 100,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.interval_s = interval_s
        self.burst = burst
        self.total = total
        self._clock = clock
        self._window_start = clock()
        self._passed = 0
        self._allowances: dict[tuple[Any, ...], _Allowance] = {}
        self.suppressed_total = 0

    def admit(self, event: str, fields: Mapping[str, Any]) -> bool:
        """True: write this record. False: counted for the window's summary."""
        key = routine_key(event, fields)
        if key is None:
            return True
        allowance = self._allowances.get(key)
        if allowance is None:
            names = ROUTINE[event]
            allowance = _Allowance(fields={"event": event, **{n: fields.get(n) for n in names}})
            self._allowances[key] = allowance
        if allowance.passed < self.burst and self._passed < self.total:
            allowance.passed += 1
            self._passed += 1
            return True
        allowance.suppressed += 1
        self.suppressed_total += 1
        return False

    def due(self, now: float | None = None, force: bool = False) -> list[Record]:
        """The summary of the window that has just ended (if it suppressed anything); starts the next.
        ``force``: end the window now (at shutdown)."""
        now = self._clock() if now is None else now
        if now - self._window_start < self.interval_s and not force:
            return []
        window_s = now - self._window_start
        counted = sorted(
            (a for a in self._allowances.values() if a.suppressed),
            key=lambda a: a.suppressed,
            reverse=True,
        )
        self._window_start = now
        self._passed = 0
        self._allowances = {}
        if not counted:
            return []
        listed = [
            {**a.fields, "passed": a.passed, "suppressed": a.suppressed} for a in counted[: self.MAX_KEYS]
        ]
        return [
            {
                "event": "records_suppressed",
                "window_s": round(window_s, 3),
                "suppressed": sum(a.suppressed for a in counted),
                "kinds": listed,
                "unlisted_kinds": max(0, len(counted) - self.MAX_KEYS),
                "suppressed_total": self.suppressed_total,
            }
        ]


class Emitter:
    """The one sink every stage reports through: logs each record and hands it to listeners (watchers).

    A record that cannot be written is counted (`log_errors`, `last_log_error`), never raised: see the
    module docstring. With a `RecordLimiter`, routine records beyond its allowance go neither to the log
    nor to the listeners; `flush_summaries` emits the summaries that are due.
    """

    def __init__(self, log: bool = True, limiter: RecordLimiter | None = None) -> None:
        self._log = structlog.get_logger("handd")
        self._logging = log
        self._listeners: list[Listener] = []
        self.limiter = limiter
        self.log_errors = 0
        """Records that could not be written to the log (stdout)."""
        self.last_log_error: str | None = None
        self.emitted = 0
        """Records written (or handed on, without logging)."""

    def __call__(self, record: Record) -> None:
        fields = dict(record)
        event = str(fields.pop("event", "record"))
        if self.limiter is not None and not self.limiter.admit(event, fields):
            return
        self._write(event, fields)

    def _write(self, event: str, fields: Record) -> None:
        self.emitted += 1
        if self._logging:
            try:
                if event in _ERRORS:
                    self._log.error(event, **fields)
                elif event in _WARNINGS:
                    self._log.warning(event, **fields)
                else:
                    self._log.info(event, **fields)
            except (OSError, ValueError) as error:  # ENOSPC, EPIPE, a closed stdout: counted, not fatal
                self.log_errors += 1
                self.last_log_error = f"{type(error).__name__}: {error}"
        for listener in tuple(self._listeners):
            listener({"event": event, **fields})

    def flush_summaries(self, now: float | None = None, force: bool = False) -> None:
        """Emit the limiter's summaries that are due (the daemon calls this every second); ``force``: the
        current window's too (at shutdown)."""
        if self.limiter is not None:
            for summary in self.limiter.due(now, force):
                fields = dict(summary)
                self._write(str(fields.pop("event")), fields)

    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)


def quiet_broken_stdout() -> None:
    """Point a broken stdout at /dev/null, so that the interpreter's final flush of what is still buffered
    does not end the process with "Exception ignored" and exit status 120 after a clean shutdown."""
    try:
        sys.stdout.flush()
        return
    except (OSError, ValueError):
        pass
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, sys.stdout.fileno())
        os.close(null)
    except (OSError, ValueError):
        return
