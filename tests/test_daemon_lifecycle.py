"""Issue 13, items 5 and 8: fatal errors reach stderr in one line with the real exit code; one daemon per
DAC board (a bus lock taken before the first DAC write; a second daemon writes nothing)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import smbus2
import structlog
from daemon_helpers import HANDD, MODEL, env, records
from live_helpers import Daemon, dac_codes, error_lines, live_config, quiet_wav, remove, short_dir

from handd import daemon
from handd.config import Config, load_config
from handd.daemon import AudioClock, Pipeline, bus_lock_path
from handd.errors import BusLockError
from handd.hand.buslock import BusLock, lock_name, lock_path
from handd.hand.ltc2605 import FakeLTC2605, I2CBus
from handd.listen.capture import AudioSource
from handd.logs import Emitter
from handd.ops.control import socket_lock_path
from handd.ops.notify import Notifier

pytestmark = pytest.mark.slow  # each test starts one to three daemons (a model load each)


@pytest.fixture
def folder() -> Iterator[Path]:
    path = short_dir()
    yield path
    remove(path)


def _run(config: Path, sock: Path, timeout_s: float = 90) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*HANDD, "run", "--config", str(config), "--socket", str(sock)],
        capture_output=True, text=True, timeout=timeout_s, env=env(),
    )  # fmt: skip


def test_a_corrupt_model_is_one_stderr_line_and_the_stopped_record_has_exit_code_2(folder: Path) -> None:
    model = folder / "kws.tflite"
    model.write_bytes(b"TFL3 this is not a flatbuffer" * 10)
    (folder / "kws.json").write_text(MODEL.with_suffix(".json").read_text())
    result = _run(live_config(folder, model={"path": str(model)}), folder / "c.sock")
    assert result.returncode == 2
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and lines[0].startswith("handd: ") and str(model) in lines[0], result.stderr
    stopped = [r for r in records(result.stdout) if r["event"] == "stopped"]
    assert [r["exit_code"] for r in stopped] == [2]


def test_a_missing_model_is_one_stderr_line(folder: Path) -> None:
    result = _run(live_config(folder, model={"path": str(folder / "none.tflite")}), folder / "c.sock")
    assert result.returncode == 2
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and "none.tflite" in lines[0] and "no such model file" in lines[0]


def test_a_config_error_is_one_stderr_line(folder: Path) -> None:
    config = folder / "bad.yaml"
    config.write_text("audio:\n  sorce: wav\n")
    result = _run(config, folder / "c.sock")
    assert result.returncode == 2
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and lines[0].startswith("handd: audio.sorce: unknown key"), result.stderr


def test_a_socket_in_use_is_one_line_and_the_second_daemon_never_touches_its_board(folder: Path) -> None:
    first = Daemon(live_config(folder), folder / "c.sock")
    try:
        first.wait_ready()
        other = short_dir()
        try:  # its own bus lock: only the socket is shared
            config = live_config(other, hardware={"driver": "simulated", "lock_dir": str(other)})
            second = _run(config, folder / "c.sock")
        finally:
            remove(other)
        assert second.returncode == 1
        lines = error_lines(second.stderr)
        assert len(lines) == 1 and "another daemon is listening on" in lines[0], second.stderr
        assert not [r for r in records(second.stdout) if r["event"] == "dac"]
        assert first.process.poll() is None
    finally:
        assert first.stop() == 0


def test_two_daemons_on_one_board_the_second_exits_with_one_line_and_writes_nothing(folder: Path) -> None:
    first = Daemon(live_config(folder), folder / "a.sock")
    try:
        first.wait_ready()
        second = _run(live_config(folder), folder / "b.sock")  # another socket, the same board
        assert second.returncode == 1
        lines = error_lines(second.stderr)
        assert len(lines) == 1, second.stderr
        assert "simulated-i2c-1-0x41.lock" in lines[0] and f"pid {first.process.pid}" in lines[0]
        assert not [r for r in records(second.stdout) if r["event"] == "dac"]
        assert first.process.poll() is None
    finally:
        assert first.stop() == 0
    recs = first.out.records()
    assert any(r["event"] == "bus_locked" for r in recs)
    final = dac_codes(recs)
    assert len(final) == 8 and set(final.values()) == {0}
    # The lock died with its holder: the next daemon starts.
    third = Daemon(live_config(folder), folder / "b.sock")
    try:
        third.wait_ready()
    finally:
        assert third.stop() == 0


def test_the_lock_is_taken_before_the_first_dac_write(folder: Path) -> None:
    daemon = Daemon(live_config(folder), folder / "a.sock")
    try:
        daemon.wait_ready()
    finally:
        daemon.stop()
    events = [r["event"] for r in daemon.out.records()]
    assert events.index("bus_locked") < events.index("dac")


def test_bus_lock_paths() -> None:
    assert lock_path("", False, 7, 0x41, Path("/tmp/x/c.sock")) == Path("/run/handd/i2c-7-0x41.lock")
    assert lock_path("", True, 1, 0x41, Path("/tmp/x/c.sock")) == Path("/tmp/x/simulated-i2c-1-0x41.lock")
    assert lock_path("/var/lock", False, 1, 0x42, None) == Path("/var/lock/i2c-1-0x42.lock")


def test_bus_lock_excludes_a_second_holder_and_names_the_first(folder: Path) -> None:
    path = folder / "i2c-1-0x41.lock"
    first = BusLock.acquire(path)
    try:
        code = (
            "import sys; from pathlib import Path; from handd.hand.buslock import BusLock\n"
            "from handd.errors import BusLockError\n"
            f"try:\n    BusLock.acquire(Path({str(path)!r}), wait_s=0.2)\n"
            "except BusLockError as e:\n    print(e.held, e.holder_pid); sys.exit(3)\n"
        )
        result = subprocess.run(
            [*HANDD[:1], "-c", code], capture_output=True, text=True, timeout=30, env=env()
        )
        assert result.returncode == 3 and result.stdout.split() == ["True", str(os.getpid())]
    finally:
        first.release()
    again = BusLock.acquire(path)  # released: free again
    again.release()


def test_a_lock_file_is_the_daemons_alone(folder: Path) -> None:
    # A flock needs only a descriptor: a lock file the daemon's group could open would let any member hold
    # the lock and keep the daemon from starting.
    lock = BusLock.acquire(folder / "i2c-1-0x41.lock")
    lock.release()
    assert oct(lock.path.stat().st_mode & 0o777) == "0o600"


def test_an_unusable_lock_folder_is_a_clear_error(folder: Path) -> None:
    blocker = folder / "file"
    blocker.write_text("")
    with pytest.raises(BusLockError) as caught:
        BusLock.acquire(blocker / "i2c-1-0x41.lock")
    assert not caught.value.held and "hardware.lock_dir" in str(caught.value)


def test_relax_leaves_a_board_another_daemon_drives_alone(folder: Path) -> None:
    config = live_config(folder, control={"socket_path": str(folder / "a.sock")})
    daemon = Daemon(config, folder / "a.sock")
    try:
        daemon.wait_ready()
        result = subprocess.run(
            [*HANDD, "relax", "--config", str(config)], capture_output=True, text=True, timeout=60, env=env()
        )
    finally:
        daemon.stop()
    assert result.returncode == 1
    assert len(error_lines(result.stderr)) == 1 and "one daemon per board" in result.stderr
    assert not [r for r in records(result.stdout) if r.get("event") == "relaxed"]
    alone = subprocess.run(
        [*HANDD, "relax", "--config", str(config)], capture_output=True, text=True, timeout=60, env=env()
    )
    assert alone.returncode == 0, alone.stderr
    assert records(alone.stdout)[-1]["event"] == "relaxed"


class _BrokenSource:
    """An audio source with a bug: it raises after a few chunks."""

    dropped = 0

    async def frames(self) -> AsyncIterator[np.ndarray]:
        for _ in range(3):
            yield np.zeros(1600, dtype=np.int16)
            await asyncio.sleep(0)
        raise RuntimeError("the capture thread fell over")

    def close(self) -> None:
        pass


def test_an_unhandled_error_is_one_line_and_the_stopped_record_has_exit_code_1(folder: Path) -> None:
    config = load_config(live_config(folder))
    seen: list[dict[str, object]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = FakeLTC2605(clock=clock.now, emit=emit)
    pipeline = Pipeline(config, _BrokenSource(), bus, emit, Notifier.disabled(), None, clock=clock)
    assert asyncio.run(pipeline.run()) == 1
    assert pipeline.failure == "internal error: RuntimeError: the capture thread fell over"
    crash = next(r for r in seen if r["event"] == "crash")
    assert crash["error"] == "RuntimeError" and crash["traceback"]
    assert seen[-1]["event"] == "stopped" and seen[-1]["exit_code"] == 1
    assert bus.outputs == [0] * 8


def _run_live(folder: Path, source: object) -> tuple[int, list[dict[str, object]], FakeLTC2605]:
    """The pipeline in live operation (guards on the wall clock) on ``source``: exit code, records, board."""
    config = load_config(live_config(folder))
    assert config.audio.stall_s == 2.0
    seen: list[dict[str, object]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = FakeLTC2605(clock=clock.now, emit=emit)
    pipeline = Pipeline(config, source, bus, emit, Notifier.disabled(), None, clock=clock)  # type: ignore[arg-type]
    return asyncio.run(pipeline.run()), seen, bus


class _ShortSource:
    """A second of silence in ten chunks, then the end of the recording."""

    dropped = 0

    async def frames(self) -> AsyncIterator[np.ndarray]:
        for _ in range(10):
            yield np.zeros(1600, dtype=np.int16)
            await asyncio.sleep(0.1)

    def close(self) -> None:
        pass


def test_a_slow_capture_warm_up_is_not_an_audio_stall(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The resampler's first import takes 21 s in the emulated arm64 root (2 s here): the daemon takes it
    before the stall clock starts, so a slow board does not fault at every start-up."""
    monkeypatch.setattr("handd.listen.capture.warm_up", lambda: time.sleep(3.0))  # longer than stall_s, 2 s
    started = time.monotonic()
    exit_code, seen, _ = _run_live(folder, _ShortSource())
    assert exit_code == 0
    assert time.monotonic() - started >= 3.0  # the warm-up ran (stall_s is 2 s)
    events = [r["event"] for r in seen]
    assert "audio_stall" not in events and "fault" not in events, events


class _NeverOpensSource(_ShortSource):
    """A microphone whose open hangs for 3 s (a USB device that does not answer), then delivers."""

    async def frames(self) -> AsyncIterator[np.ndarray]:
        await asyncio.sleep(3.0)
        async for chunk in super().frames():
            yield chunk


def test_a_microphone_that_does_not_open_is_an_audio_fault_until_it_delivers(folder: Path) -> None:
    """Issue 16 item 7: no audio at all is reported as a fault on the wall clock, not a silent wait."""
    exit_code, seen, bus = _run_live(folder, _NeverOpensSource())
    assert exit_code == 0
    events = [r["event"] for r in seen]
    assert "audio_stall" in events and "fault" in events, events
    fault = next(r for r in seen if r["event"] == "fault")
    assert str(fault["why"]).startswith("audio stall: no audio for"), fault
    resumed = next(r for r in seen if r["event"] == "audio_resumed")
    assert resumed["fault_cleared"] is True and resumed["state"] == "disarmed"
    assert events.index("audio_stall") < events.index("audio_resumed")
    assert bus.outputs == [0] * 8


# -- start-up cleanup: a step that fails releases what the earlier ones opened, in reverse order ------------


def _locked(path: Path) -> bool:
    """Whether another holder has ``path``'s flock now (taking it for an instant to see)."""
    try:
        BusLock.acquire(path).release()
    except BusLockError as error:
        assert error.held, error
        return True
    return False


class _Recorder:
    """What `handd run`'s start-up opened and closed, and which locks were held at each close."""

    def __init__(self, locks: dict[str, Path]) -> None:
        self.locks = locks
        self.opened: list[str] = []
        self.closes: list[tuple[str, dict[str, bool]]] = []
        self.bus: FakeLTC2605 | None = None

    def closed(self, what: str) -> None:
        self.closes.append((what, {name: _locked(path) for name, path in self.locks.items()}))


class _RecordingSource:
    """The configured source (`daemon.open_source`), its closes recorded."""

    def __init__(self, inner: AudioSource, recorder: _Recorder) -> None:
        self.inner = inner
        self.recorder = recorder

    @property
    def dropped(self) -> int:
        return self.inner.dropped

    def frames(self) -> AsyncIterator[np.ndarray]:
        return self.inner.frames()

    def close(self) -> None:
        self.recorder.closed("source")
        self.inner.close()


class _RecordingBus:
    """The configured (simulated) bus (`daemon.open_bus`), its closes recorded."""

    blocking = False

    def __init__(self, inner: FakeLTC2605, recorder: _Recorder) -> None:
        self.inner = inner
        self.recorder = recorder

    def write_block(self, address: int, command: int, data: bytes) -> None:
        self.inner.write_block(address, command, data)

    def close(self) -> None:
        self.recorder.closed("bus")
        self.inner.close()


@pytest.fixture
def structlog_kept() -> Iterator[None]:
    """structlog's configuration as it was after the test (the commands run here configure it)."""
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


@pytest.fixture
def recorded(
    monkeypatch: pytest.MonkeyPatch, structlog_kept: None
) -> Iterator[Callable[[dict[str, Path]], _Recorder]]:
    """`daemon._run`'s source and bus wrapped to record their closes (the daemon's own start-up code, in
    this process)."""
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)

    def recorder(locks: dict[str, Path]) -> _Recorder:
        record = _Recorder(locks)
        real_source, real_bus = daemon.open_source, daemon.open_bus

        def open_source(config: Config, emit: Emitter) -> AudioSource:
            source = real_source(config, emit)
            record.opened.append("source")
            return _RecordingSource(source, record)

        def open_bus(config: Config, clock: Callable[[], float], emit: Emitter) -> I2CBus:
            bus = real_bus(config, clock, emit)
            assert isinstance(bus, FakeLTC2605)
            record.opened.append("bus")
            record.bus = bus
            return _RecordingBus(bus, record)

        monkeypatch.setattr(daemon, "open_source", open_source)
        monkeypatch.setattr(daemon, "open_bus", open_bus)
        return record

    yield recorder


def _long_socket(folder: Path) -> Path:
    """A socket path past sun_path's 107 bytes: the lock beside it opens, the bind refuses it."""
    deep = folder / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True)
    return deep / "c.sock"


# step: (what fails, the config's sections, the socket (in the folder), the exit code, what was opened)
START_UP_FAILURES = {
    "socket in use": ({}, "c.sock", 1, []),
    "bad recording": ({"audio": {"wav_path": "/nonexistent/quiet.wav"}}, "c.sock", 2, []),  # bad input
    "bus lock held": ({}, "c.sock", 1, ["source"]),
    "bus will not open": (
        {"hardware": {"simulated_record": "/nonexistent/board.jsonl"}},
        "c.sock",
        1,
        ["source"],
    ),
    "model will not load": ({"model": {"path": "/nonexistent/kws.tflite"}}, "c.sock", 2, ["source", "bus"]),
    "socket will not listen": ({}, "long", 1, ["source", "bus"]),
}


@pytest.mark.parametrize("step", list(START_UP_FAILURES))
def test_a_failed_start_up_step_releases_what_was_opened_in_reverse_order(
    step: str,
    folder: Path,
    recorded: Callable[[dict[str, Path]], _Recorder],
    capsys: pytest.CaptureFixture[str],
) -> None:
    sections, sock_name, exit_code, opened = START_UP_FAILURES[step]
    sock = _long_socket(folder) if sock_name == "long" else folder / sock_name
    config = live_config(folder, **sections)
    record = recorded({"socket": socket_lock_path(sock), "bus": bus_lock_path(load_config(config), sock)})
    holder = None
    if step == "socket in use":
        holder = daemon.claim_socket(sock)  # another daemon, starting up on the same socket
    elif step == "bus lock held":
        holder = BusLock.acquire(record.locks["bus"])  # another daemon on the same board
    seen: list[dict[str, object]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    try:
        assert daemon._run(config, sock, emit) == exit_code
    finally:
        if holder is not None:
            holder.release()
    assert len(error_lines(capsys.readouterr().err)) == 1
    assert record.opened == opened
    closed = [what for what, _ in record.closes]
    assert set(closed) == set(opened), record.closes  # everything opened was closed (the pipeline's own
    # closes and the start-up's come both when the pipeline ran: each is idempotent)
    for what, held in record.closes:
        assert held["socket"], (what, held)  # the socket's lock is the last to go
        if what == "bus":
            assert held["bus"], held  # the board's lock outlives the bus
    if opened == ["source"] and step != "bus lock held":
        assert not record.closes[-1][1]["bus"]  # reverse order: the bus lock (taken after) went first
    assert not _locked(record.locks["socket"]) and not _locked(record.locks["bus"])  # both free again
    if record.bus is not None:
        assert record.bus.outputs == [0] * 8 and record.bus.frames  # the board was written: relaxed
    events = [r["event"] for r in seen]
    assert "dac" not in events or events.index("bus_locked") < events.index("dac")


def test_a_replay_whose_board_will_not_open_closes_its_recording_and_says_why_in_one_line(
    folder: Path, recorded: Callable[[dict[str, Path]], _Recorder], capsys: pytest.CaptureFixture[str]
) -> None:
    config = live_config(folder, hardware={"driver": "simulated", "simulated_record": "/nonexistent/b.jsonl"})
    record = recorded({})
    assert daemon.main_replay(quiet_wav(folder), config) == 1
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("handd replay: ") and "/nonexistent/b.jsonl" in lines[0]
    assert record.opened == ["source"] and [what for what, _ in record.closes] == ["source"]


class _RecordingSMBus:
    """Stands in for smbus2.SMBus (the library's class, not handd's code): records the raw messages."""

    instances: ClassVar[list[_RecordingSMBus]] = []

    def __init__(self, bus: int) -> None:
        self.bus = bus
        self.messages: list[tuple[int, bytes]] = []
        self.closed = False
        _RecordingSMBus.instances.append(self)

    def i2c_rdwr(self, *messages: Any) -> None:
        self.messages += [(m.addr, bytes(m)) for m in messages]

    def close(self) -> None:
        self.closed = True


@pytest.mark.parametrize("case", ["killed daemon's lock", "a live daemon's lock", "no lock"])
def test_relax_with_a_config_broken_since_start_relaxes_the_board_the_daemon_locked(
    case: str,
    folder: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    structlog_kept: None,
) -> None:
    """ExecStopPost after a SIGKILL, with /etc/handd/handd.yaml edited (and broken) while the daemon drove
    the hand: the config names no board, the bus lock the daemon left in the runtime directory does."""
    monkeypatch.setattr(smbus2, "SMBus", _RecordingSMBus)
    monkeypatch.setattr(_RecordingSMBus, "instances", [])
    runtime = folder / "run"
    runtime.mkdir()
    (runtime / "simulated-i2c-1-0x41.lock").touch()  # a simulated board's: nothing to relax
    (runtime / "i2c-1-0x73.lock").touch()  # the global address is never a board's
    held = None
    if case != "no lock":
        BusLock.acquire(runtime / lock_name(7, 0x41)).release()  # the killed daemon's, left in place
    if case == "a live daemon's lock":
        held = BusLock.acquire(runtime / lock_name(7, 0x41))  # another daemon drives it: left alone
    config = folder / "handd.yaml"
    config.write_text("actuator:\n  adress: 0x41\n")
    try:
        code = daemon.main_relax(config, runtime)
    finally:
        if held is not None:
            held.release()
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "actuator.adress" in lines[0], lines
    written = [(bus.bus, message) for bus in _RecordingSMBus.instances for message in bus.messages]
    if case == "killed daemon's lock":
        assert code == 0
        assert written == [(7, (0x41, bytes([0x3F, 0x00, 0x00])))]  # write-and-update all channels to 0
        assert all(bus.closed for bus in _RecordingSMBus.instances)
        assert "relaxed the boards the daemon locked instead: /dev/i2c-7 0x41" in lines[0]
    elif case == "a live daemon's lock":
        assert code == 1 and written == [] and "one daemon per board" in lines[0]
    else:
        assert code == 2 and written == [] and f"no board's bus lock in {runtime}" in lines[0]
