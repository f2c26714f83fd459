"""logs: a record that cannot be written is counted, never raised (issue 13 item 7); routine per-request
records are limited and summarised, safety records never (item 9)."""

from __future__ import annotations

import io
from typing import Any

import pytest

from handd import logs
from handd.logs import Emitter, RecordLimiter, routine_key


class _Broken(io.StringIO):
    def __init__(self, error: OSError) -> None:
        super().__init__()
        self.error = error

    def write(self, text: str) -> int:
        raise self.error

    def isatty(self) -> bool:
        return False


@pytest.mark.parametrize(
    "error", [OSError(28, "No space left on device"), BrokenPipeError(32, "Broken pipe")]
)
def test_a_record_that_cannot_be_written_is_counted_and_still_reaches_listeners(error: OSError) -> None:
    logs.configure(json_output=True, stream=_Broken(error))
    try:
        seen: list[dict[str, Any]] = []
        emit = Emitter()
        emit.add_listener(seen.append)
        emit({"event": "fault", "why": "test"})
        emit({"event": "dac", "channel": "A", "code": 0})
        assert emit.log_errors == 2 and emit.last_log_error is not None
        assert [r["event"] for r in seen] == ["fault", "dac"]
    finally:
        logs.configure(json_output=True)


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_routine_records_pass_a_burst_per_key_then_are_counted_into_one_summary() -> None:
    clock = _Clock()
    limiter = RecordLimiter(interval_s=10.0, burst=3, total=100, clock=clock)
    request = {"peer_uid": 0, "peer_pid": 7, "op": "thermal", "ok": True}
    admitted = [limiter.admit("control_request", request) for _ in range(1000)]
    assert admitted.count(True) == 3
    other_op = [limiter.admit("control_request", {**request, "op": "history"}) for _ in range(5)]
    assert other_op.count(True) == 3  # per op
    assert limiter.due() == []  # the window is not over
    clock.t = 10.0
    (summary,) = limiter.due()
    assert summary["event"] == "records_suppressed" and summary["suppressed"] == 997 + 2
    assert summary["kinds"][0] == {
        "event": "control_request", "peer_uid": 0, "op": "thermal", "passed": 3, "suppressed": 997
    }  # fmt: skip
    assert limiter.admit("control_request", request)  # a new window, a new allowance
    clock.t = 20.0
    assert limiter.due() == []  # nothing suppressed in that window: no summary


def test_the_total_caps_routine_records_over_all_keys() -> None:
    limiter = RecordLimiter(interval_s=10.0, burst=5, total=20, clock=_Clock())
    passed = sum(limiter.admit("control_request", {"peer_uid": uid, "op": "thermal"}) for uid in range(100))
    assert passed == 20


@pytest.mark.parametrize(
    ("event", "fields"),
    [
        ("fault", {"why": "audio stall"}),
        ("ontime_limit", {"channel": "A"}),
        ("thermal_cutback", {"channel": "A"}),
        ("control_request", {"peer_uid": 0, "op": "stop"}),
        ("control", {"op": "stop"}),
        ("control", {"op": "clear_fault"}),
        ("gesture", {"word": "stop"}),
        ("gesture", {"word": "fault"}),
        ("gesture", {"word": "three"}),  # voice
        ("gesture", {"word": "shutdown"}),
        ("command", {"word": "three"}),
        ("dac", {"channel": "A", "code": 0}),
        ("i2c_fault", {}),
        ("stopped", {"exit_code": 0}),
    ],
)
def test_safety_and_contract_records_are_never_limited(event: str, fields: dict[str, Any]) -> None:
    assert routine_key(event, fields) is None
    limiter = RecordLimiter(interval_s=10.0, burst=1, total=1, clock=_Clock())
    limiter.admit("control_request", {"peer_uid": 0, "op": "thermal"})  # uses up the total
    assert all(limiter.admit(event, fields) for _ in range(1000))


def test_the_emitter_writes_admitted_records_and_the_summary_when_due() -> None:
    clock = _Clock()
    seen: list[dict[str, Any]] = []
    emit = Emitter(log=False, limiter=RecordLimiter(interval_s=1.0, burst=2, total=10, clock=clock))
    emit.add_listener(seen.append)
    for _ in range(50):
        emit({"event": "control", "op": "override", "state": "override"})
        emit({"event": "gesture", "word": "override", "pose": [1, 0, 0, 0, 0]})
    emit({"event": "ontime_limit", "channel": "A"})
    emit.flush_summaries()
    assert [r["event"] for r in seen] == ["control", "gesture", "control", "gesture", "ontime_limit"]
    clock.t = 1.0
    emit.flush_summaries()
    assert seen[-1]["event"] == "records_suppressed" and seen[-1]["suppressed"] == 96
    assert emit.limiter is not None and emit.limiter.suppressed_total == 96
