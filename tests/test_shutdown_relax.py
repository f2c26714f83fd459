"""The shutdown relax (`Pipeline.run`'s last steps) is best effort and reported: whatever fails in it, the run
returns its exit code, the control socket is closed, the `stopped` record is the last, and the failure is
one line (`Pipeline.failure`, which `handd run` and `handd replay` print), never a traceback.

Each case holds a pose (a fist, through the control socket), breaks something at 2 s of audio and lets the
recording end at 2.5 s, which shuts the daemon down as SIGTERM does.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from control_helpers import Client
from live_helpers import live_config, remove, short_dir

from handd.config import load_config
from handd.daemon import AudioClock, Pipeline
from handd.hand.ltc2605 import FakeLTC2605
from handd.logs import Emitter
from handd.ops.notify import Notifier

pytestmark = pytest.mark.slow  # a model load per case

CHUNK = 1600  # 0.1 s
HOLD_AT, BREAK_AT, END_AT = 5, 20, 25  # chunks: the fist, the failure, the end of the recording


class _OSErrorBus(FakeLTC2605):
    """A bus that breaks the `I2CBus` contract once ``broken``: a bare OSError instead of an I2CError."""

    broken = False

    def write_block(self, address: int, command: int, data: bytes) -> None:
        if self.broken:
            raise OSError(5, "Input/output error")
        super().write_block(address, command, data)


class _FistThenBreak:
    """Silence; a fist (override ``zero``) at 0.5 s, ``breaks()`` at 2 s, the recording's end at 2.5 s."""

    dropped = 0

    def __init__(self, sock: Path, breaks: Callable[[], None], board: FakeLTC2605) -> None:
        self.sock = sock
        self.breaks = breaks
        self.board = board
        self.held: list[int] = []
        """The board's outputs when it broke."""

    async def frames(self) -> AsyncIterator[np.ndarray]:
        for i in range(END_AT):
            if i == HOLD_AT:
                reply = await asyncio.to_thread(_ask, self.sock, {"op": "override", "pose": "zero"})
                assert reply["ok"] and reply["state"] == "override", reply
            if i == BREAK_AT:
                self.held = list(self.board.outputs)
                self.breaks()
            yield np.zeros(CHUNK, dtype=np.int16)
            await asyncio.sleep(0)

    def close(self) -> None:
        pass


def _ask(sock: Path, request: dict[str, Any]) -> dict[str, Any]:
    client = Client(str(sock))
    try:
        return client.ask(request)
    finally:
        client.close()


@pytest.fixture
def folder() -> Iterator[Path]:
    path = short_dir("hr")
    yield path
    remove(path)


def _shutdown_with(
    folder: Path, case: str
) -> tuple[int, Pipeline, list[dict[str, Any]], FakeLTC2605, _FistThenBreak, Path]:
    config = load_config(live_config(folder))
    seen: list[dict[str, Any]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = (_OSErrorBus if case == "bus raises" else FakeLTC2605)(clock=clock.now, emit=emit)
    failing_record = {"on": False}

    def record_fails(record: dict[str, Any]) -> None:
        if failing_record["on"] and record.get("event") == "gesture" and record.get("word") == "shutdown":
            raise RuntimeError("the shutdown gesture record could not be handed on")

    emit.add_listener(record_fails)

    def breaks() -> None:
        if case == "board stops answering":
            bus.kill()  # and never comes back: the shutdown relax cannot reach the board
        elif case == "bus raises":
            assert isinstance(bus, _OSErrorBus)
            bus.broken = True
        else:  # the audio fails under the fist, and so does the shutdown's own relax record
            failing_record["on"] = True
            raise RuntimeError("the capture thread fell over")

    sock = folder / "c.sock"
    source = _FistThenBreak(sock, breaks, bus)
    pipeline = Pipeline(
        config, source, bus, emit, Notifier.disabled(), sock, flush_each_chunk=True, clock=clock, live=False
    )
    exit_code = asyncio.run(pipeline.run())  # returns: nothing escapes the shutdown
    return exit_code, pipeline, seen, bus, source, sock


def _events(seen: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [r for r in seen if r.get("event") == name]


def _shut_down_in_order(exit_code: int, pipeline: Pipeline, seen: list[dict[str, Any]], sock: Path) -> None:
    """What every case shares: exit 1, one line, the socket closed, `stopped` last with the same code."""
    assert exit_code == 1
    assert pipeline.failure is not None and "\n" not in pipeline.failure
    assert not sock.exists()  # the control socket was still closed after the failed step
    assert seen[-1]["event"] == "stopped" and seen[-1]["exit_code"] == 1


def test_a_board_that_stops_answering_before_the_shutdown_relax_is_one_line_and_exit_1(folder: Path) -> None:
    exit_code, pipeline, seen, bus, source, sock = _shutdown_with(folder, "board stops answering")
    assert any(source.held[:5]), source.held  # the fist was on the board when it stopped answering
    _shut_down_in_order(exit_code, pipeline, seen, sock)
    [failed] = _events(seen, "relax_failed")
    assert failed["error"] == "i2c_error" and failed["address"] == 0x41
    assert failed["message"] == pipeline.failure and failed["consecutive_failures"] >= 1
    assert "0x41" in str(pipeline.failure) and "may still be driven" in str(pipeline.failure)
    assert not _events(seen, "crash")  # a dead bus is a fault the actuator handles, not a crash
    assert _events(seen, "actuator_closed")[-1]["relaxed"] is False
    # A dead part keeps driving its last codes (docs/RELIABILITY.md, "A dead I2C bus"): the record says so.
    assert any(bus.outputs[:5])


def test_a_bus_that_raises_something_else_is_one_crash_and_the_shutdown_goes_on(
    folder: Path,
) -> None:
    exit_code, pipeline, seen, _bus, _source, sock = _shutdown_with(folder, "bus raises")
    _shut_down_in_order(exit_code, pipeline, seen, sock)
    [crash] = _events(seen, "crash")  # once, though both the actuator task and the shutdown saw it
    assert crash["error"] == "OSError" and crash["traceback"]
    assert pipeline.failure is not None and pipeline.failure.startswith("internal error: OSError")
    assert "may still be driven" in pipeline.failure
    [failed] = _events(seen, "relax_failed")
    assert failed["error"] == "OSError" and failed["address"] == 0x41


def test_a_shutdown_relax_record_that_fails_still_lets_the_board_relax(folder: Path) -> None:
    exit_code, pipeline, seen, bus, source, sock = _shutdown_with(folder, "relax record fails")
    assert any(source.held[:5]), source.held
    _shut_down_in_order(exit_code, pipeline, seen, sock)
    crashes = [r["message"] for r in _events(seen, "crash")]
    assert crashes == ["the capture thread fell over", "the shutdown gesture record could not be handed on"]
    assert pipeline.failure == "internal error: RuntimeError: the capture thread fell over"
    assert not _events(seen, "relax_failed")
    assert bus.outputs == [0] * 8  # every channel relaxed all the same
