"""Issue 13 against the real daemon (`handd run` in a subprocess, simulated LTC2605): the emergency stop
cannot be locked out (item 1); a full or broken log destination never stops the relax (item 7); a control
flood does not drown the safety records (item 9); a stalled microphone does not freeze the guards and
faults the hand until audio returns (item 2)."""

from __future__ import annotations

import json
import os
import select
import socket
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest
from live_helpers import Daemon, dac_codes, handctl, live_config, remove, short_dir, status, wait_until

pytestmark = pytest.mark.slow  # each test starts a daemon (a model load)

FINGER_CHANNELS = "ABCDE"


@pytest.fixture
def folder() -> Iterator[Path]:
    path = short_dir()
    yield path
    remove(path)


def _connect(path: Path) -> socket.socket:
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.settimeout(10)
    client.connect(str(path))
    return client


def test_stop_gets_through_a_full_house_of_watchers_and_idle_sockets(folder: Path) -> None:
    daemon = Daemon(live_config(folder), folder / "c.sock")
    held: list[socket.socket] = []
    try:
        daemon.wait_ready()
        assert handctl(daemon.sock, "override", "zero").returncode == 0
        assert wait_until(lambda: all(dac_codes(daemon.out.records()).get(c, 0) > 0 for c in FINGER_CHANNELS))
        for _ in range(8):  # max_clients watchers that never read what they are sent
            watcher = _connect(daemon.sock)
            watcher.sendall(b'{"op": "watch"}\n')
            assert json.loads(watcher.makefile("rb").readline())["ok"]
            held.append(watcher)
        held.extend(_connect(daemon.sock) for _ in range(16))  # and idle sockets, twice max_waiting
        refused = handctl(daemon.sock, "override", "two")
        assert refused.returncode == 1 and "too_many_clients" in refused.stderr  # the house is full
        stopped_at = len(daemon.out.lines)
        stop = handctl(daemon.sock, "stop")
        assert stop.returncode == 0, stop.stderr
        state = handctl(daemon.sock, "status", "--json")
        assert state.returncode == 0, state.stderr
        assert json.loads(state.stdout)["state"] == "stopped"

        def relaxed() -> bool:
            return all(dac_codes(daemon.out.records()).get(c) == 0 for c in FINGER_CHANNELS)

        assert wait_until(relaxed), dac_codes(daemon.out.records())
        after = [json.loads(line) for line in daemon.out.lines[stopped_at:]]
        assert {r["channel"] for r in after if r["event"] == "dac" and r["code"] == 0} >= set(FINGER_CHANNELS)
        assert status(daemon.sock)["pose"] == [0.0] * 5
    finally:
        for client in held:
            client.close()
        daemon.stop()


# ------------------------------------------------------------------------- item 7: a broken log destination


def _board(record: Path) -> dict[str, int]:
    """The simulated board's outputs from its record file (the daemon's stdout is unusable here)."""
    codes: dict[str, int] = {}
    if record.exists():
        for line in record.read_text().splitlines():
            entry = json.loads(line)
            codes[entry["channel"]] = entry["code"]
    return codes


def _driven(record: Path) -> bool:
    return all(_board(record).get(c, 0) > 0 for c in FINGER_CHANNELS)


def _hardware(folder: Path) -> dict[str, str]:
    return {"driver": "simulated", "simulated_record": str(folder / "board.jsonl")}


def test_a_full_stdout_never_stops_the_relax(folder: Path) -> None:
    record = folder / "board.jsonl"
    with open("/dev/full", "w") as full:
        daemon = Daemon(live_config(folder, hardware=_hardware(folder)), folder / "c.sock", stdout=full)
        try:
            daemon.wait_ready()
            assert handctl(daemon.sock, "override", "zero").returncode == 0
            assert wait_until(lambda: _driven(record)), _board(record)
            counters = status(daemon.sock)["counters"]
            assert counters["log_errors"] > 0
        finally:
            code = daemon.stop()
    final = _board(record)
    assert len(final) == 8 and set(final.values()) == {0}, final
    assert code == 0, daemon.err.text()
    stderr = daemon.err.text()
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("handd: ")]
    assert len(lines) == 1 and "log records could not be written" in lines[0], stderr


class _PipeReader:
    """Reads the daemon's stdout pipe until told to go away, then closes the read end (in its own thread:
    no fd is closed under a blocked read). A pipe may be as small as one page when the user's pipe quota
    is used up, so it must be drained until then."""

    def __init__(self, read_end: int) -> None:
        self.read_end = read_end
        self.data = b""
        self.leave = threading.Event()
        self.gone = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self.leave.is_set():
                ready, _, _ = select.select([self.read_end], [], [], 0.05)
                if ready:
                    chunk = os.read(self.read_end, 1 << 16)
                    if not chunk:
                        break
                    self.data += chunk
        finally:
            os.close(self.read_end)
            self.gone.set()

    def close(self) -> None:
        self.leave.set()
        assert self.gone.wait(10)


def test_a_log_pipe_closed_mid_run_never_stops_the_relax(folder: Path) -> None:
    record = folder / "board.jsonl"
    read_end, write_end = os.pipe()
    daemon = Daemon(live_config(folder, hardware=_hardware(folder)), folder / "c.sock", stdout=write_end)
    os.close(write_end)
    reader = _PipeReader(read_end)
    try:
        daemon.wait_ready()
        assert handctl(daemon.sock, "override", "zero").returncode == 0
        assert wait_until(lambda: _driven(record)), _board(record)
        reader.close()  # the reader goes away mid-run
        assert b'"event": "ready"' in reader.data  # the log worked until then
        assert handctl(daemon.sock, "override", "two").returncode == 0  # records now hit a broken pipe
        assert wait_until(lambda: status(daemon.sock)["counters"]["log_errors"] > 0)
        # the hand still follows requests (the actuator ramps: wait for it to arrive)
        assert wait_until(lambda: _board(record).get("B") == 0 and _board(record).get("A", 0) > 0), _board(
            record
        )
    finally:
        code = daemon.stop()
        reader.close()
    final = _board(record)
    assert len(final) == 8 and set(final.values()) == {0}, final
    assert code == 0, daemon.err.text()
    assert "Traceback" not in daemon.err.text()


# ------------------------------------------------------------- item 9: floods never drown safety records

FLOOD_S = 3.0


def _flood(path: Path, seconds: float) -> int:
    """One client, requests pipelined 50 at a time for ``seconds``: overrides that keep thumb and index driven
    (each one a control_request, a gesture and a control record before the fix). Returns the replies."""
    client = _connect(path)
    reader = client.makefile("rb")
    batch = b"".join(
        json.dumps({"op": "override", "pose": [1, 1, 1, 0, i % 2]}).encode() + b"\n" for i in range(50)
    )
    replies = 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        client.sendall(batch)
        for _ in range(50):
            assert json.loads(reader.readline())["ok"]
            replies += 1
    client.close()
    return replies


def test_a_control_flood_does_not_drown_the_safety_records(folder: Path) -> None:
    channels = [
        {"name": "A", "finger": "thumb", "max_on_s": 1.0, "cooldown_s": 30.0},
        {"name": "B", "finger": "index", "limit_c": 40.0, "cutback_margin_c": 5.0, "time_constant_s": 1.0},
        {"name": "C", "finger": "middle"},
        {"name": "D", "finger": "ring"},
        {"name": "E", "finger": "little"},
    ]
    config = live_config(
        folder,
        controller={"channels": channels},
        log={"format": "json", "routine_interval_s": 1.0, "routine_burst": 20, "routine_total": 100},
    )
    daemon = Daemon(config, folder / "c.sock")
    try:
        daemon.wait_ready()
        before = len(daemon.out.lines)
        started = time.monotonic()
        requests = _flood(daemon.sock, FLOOD_S)
        took = time.monotonic() - started
        assert handctl(daemon.sock, "stop").returncode == 0
        assert wait_until(lambda: any(r["event"] == "records_suppressed" for r in daemon.out.records()))
    finally:
        daemon.stop()
    during = [json.loads(line) for line in daemon.out.lines[before:]]
    events = [r["event"] for r in during]
    print(f"flood: {requests} requests in {took:.1f} s ({requests / took:.0f}/s), {len(during)} records")
    assert requests > 500  # a real flood, even on a loaded machine
    assert "ontime_limit" in events and "thermal_cutback" in events
    assert any(r["event"] == "gesture" and r["word"] == "stop" for r in during)
    assert any(r["event"] == "control_request" and r["op"] == "stop" for r in during)
    routine = [r for r in during if r["event"] in ("control_request", "control", "gesture", "refused")]
    windows = took + 2.0  # the windows the flood and the stop spanned, with a margin
    assert len(routine) <= 100 * windows, len(routine)
    suppressed = sum(r["suppressed"] for r in during if r["event"] == "records_suppressed")
    assert suppressed + len(routine) >= 3 * requests  # every request is accounted for
    assert len(during) < requests / 2


# ------------------------------------------------------------- item 2: a stalled microphone (live daemon)

STALL_AFTER_S = 1.0  # audio before the injected stall
STALL_S = 5.0  # the daemon's stall guard
STALL_FOR_S = 8.0  # the injected stall
MAX_ON_S = 2.5  # thumb (A): fires during the stall, on wall time
MARGIN_S = 1.0  # scheduling on a loaded 2-core machine (the guard ticks every 50 ms)


def _ts(record: dict[str, object]) -> float:
    return datetime.fromisoformat(str(record["ts"]).replace("Z", "+00:00")).timestamp()


def test_a_stalled_microphone_does_not_freeze_the_guards_and_faults_until_audio_returns(folder: Path) -> None:
    channels = [
        {"name": "A", "finger": "thumb", "max_on_s": MAX_ON_S, "cooldown_s": 60.0},
        {"name": "B", "finger": "index"},
        {"name": "C", "finger": "middle"},
        {"name": "D", "finger": "ring"},
        {"name": "E", "finger": "little"},
    ]
    audio = {
        "source": "stalling",
        "stall_after_s": STALL_AFTER_S,
        "stall_for_s": STALL_FOR_S,
        "stall_s": STALL_S,
    }
    daemon = Daemon(live_config(folder, audio=audio, controller={"channels": channels}), folder / "c.sock")
    samples: list[tuple[float, float, str]] = []  # (audio_t, index finger °C, state) while it runs
    try:
        daemon.wait_ready()
        assert handctl(daemon.sock, "override", "zero").returncode == 0

        def sample() -> bool:
            now = status(daemon.sock)
            samples.append((now["audio_t"], now["channels"][1]["temperature_c"], now["state"]))
            return any(r["event"] == "audio_stall_over" for r in daemon.out.records())

        assert wait_until(sample, timeout_s=STALL_AFTER_S + STALL_FOR_S + 30, every_s=0.25)
        assert wait_until(lambda: not status(daemon.sock)["audio"]["stalled"], timeout_s=MARGIN_S + 1)
        final = status(daemon.sock)
    finally:
        daemon.stop()
    recs = daemon.out.records()
    by_event = {r["event"]: r for r in reversed(recs)}  # the first of each
    injected = by_event["audio_stall_injected"]
    frozen_t = injected["audio_t"]

    # The on-time limit fired on wall time while no audio came (the stream clock stood still).
    assert "ontime_limit" in by_event, "no on-time limit while the microphone was silent"
    ontime, fault = by_event["ontime_limit"], by_event["fault"]
    assert ontime["channel"] == "A" and ontime["audio_t"] == frozen_t, ontime
    assert abs(ontime["on_s"] - MAX_ON_S) < 0.2 and _ts(ontime) < _ts(fault)
    # The thermal estimate moved while the stream clock stood still.
    during = [(t, c) for t, c, state in samples if t == frozen_t and state == "override"]
    assert len(during) >= 2 and during[-1][1] > during[0][1] + 0.5, samples
    # The stall fault relaxed the hand within stall_s (+ margin) of the last audio.
    assert fault["why"].startswith("audio stall") and fault["audio_t"] == frozen_t
    assert STALL_S - 0.1 <= _ts(fault) - _ts(injected) <= STALL_S + MARGIN_S
    after_fault = recs[recs.index(fault) :]
    assert dac_codes(after_fault) and set(dac_codes(after_fault).values()) == {0}
    assert not [r for r in after_fault if r["event"] == "dac" and r["code"] != 0]  # nothing moved again
    assert any(state == "fault" for _, _, state in samples)
    # Audio came back: the stall fault cleared itself, to disarmed (re-arming is the wearer's), relaxed.
    resumed = by_event["audio_resumed"]
    assert resumed["fault_cleared"] and resumed["state"] == "disarmed"
    assert final["state"] == "disarmed" and final["pose"] == [0.0] * 5 and not final["audio"]["stalled"]
