"""End to end: `handd run --config etc/demo.yaml --socket TMP` driven with `handctl` (issue 4, "Done when").

status, override, release, stop (latched: a later override is refused), arm, garbage on the socket; then
SIGTERM: exit 0 within 2 s with every channel relaxed (the last `dac` record of each channel is code 0).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parent.parent
# HANDD_TEST_DEMO_CONFIG: another config of the same kind (wav source, simulated hand), e.g. while the
# shipped model or the demo recording is not there yet.
DEMO = Path(os.environ.get("HANDD_TEST_DEMO_CONFIG", REPO / "etc" / "demo.yaml"))
START_TIMEOUT_S = 60.0
STOP_DEADLINE_S = 2.0


def _demo_inputs() -> list[Path]:
    config = yaml.safe_load(DEMO.read_text())
    base = DEMO.resolve().parent
    return [base / config["model"]["path"], base / config["audio"]["wav_path"]]


def _skip_reason() -> str | None:
    if not DEMO.is_file():
        return f"{DEMO} does not exist"
    missing = [str(p) for p in _demo_inputs() if not p.is_file()]
    return f"the demo needs {', '.join(missing)}" if missing else None


pytestmark = [pytest.mark.slow, pytest.mark.skipif(_skip_reason() is not None, reason=str(_skip_reason()))]


def handctl(path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(path), *args],
        capture_output=True,
        text=True,
        timeout=30,
    )


def status(path: Path) -> dict[str, Any]:
    result = handctl(path, "status", "--json")
    assert result.returncode == 0, result.stderr
    reply = json.loads(result.stdout)
    assert isinstance(reply, dict)
    return reply


class Output:
    """Drains a pipe in a thread, so a chatty daemon never blocks on a full pipe."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._drain, args=(stream,), daemon=True)
        self._thread.start()

    def _drain(self, stream: Any) -> None:
        for line in stream:
            self.lines.append(line)

    def text(self, timeout_s: float = 10.0) -> str:
        self._thread.join(timeout=timeout_s)
        return "".join(self.lines)


@pytest.fixture
def daemon() -> Iterator[tuple[subprocess.Popen[str], Path, Output, Output]]:
    directory = Path(tempfile.mkdtemp(prefix="hd", dir="/tmp"))  # short: Unix socket paths <= 108 bytes
    path = directory / "control.sock"
    process = subprocess.Popen(
        [sys.executable, "-m", "handd.cli", "run", "--config", str(DEMO), "--socket", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out, err = Output(process.stdout), Output(process.stderr)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while handctl(path, "ping").returncode != 0:
            if process.poll() is not None:
                pytest.fail(f"handd exited with {process.returncode} before listening:\n{err.text()[-3000:]}")
            assert time.monotonic() < deadline, "handd did not open its control socket in time"
            time.sleep(0.2)
        yield process, path, out, err
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        shutil.rmtree(directory, ignore_errors=True)


def _raw(path: Path, data: bytes) -> list[dict[str, Any]]:
    """Send raw bytes on the control socket; every reply line until the server closes or goes quiet."""
    replies = []
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(2.0)
        sock.connect(str(path))
        try:
            sock.sendall(data)
            sock.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass
        buffer = b""
        try:
            while chunk := sock.recv(65536):
                buffer += chunk
        except (TimeoutError, ConnectionResetError):
            pass
    for line in buffer.splitlines():
        replies.append(json.loads(line))
    return replies


def test_handctl_drives_the_daemon_then_sigterm_relaxes_everything(
    daemon: tuple[subprocess.Popen[str], Path, Output, Output],
) -> None:
    process, path, out_pipe, err_pipe = daemon
    first = status(path)
    assert first["state"] in ("armed", "disarmed", "override", "stopped", "fault")
    assert {"pose", "last_command", "channels"} <= set(first)

    human = handctl(path, "status")
    assert human.returncode == 0 and "thumb" in human.stdout

    assert handctl(path, "override", "1,0,0,1,1").returncode == 0
    held = status(path)
    assert held["state"] == "override" and held["pose"] == [1.0, 0.0, 0.0, 1.0, 1.0]
    assert handctl(path, "override", "three").returncode == 0
    assert status(path)["pose"] == [1.0, 0.0, 0.0, 0.0, 1.0]

    assert handctl(path, "release").returncode == 0
    assert status(path)["state"] != "override"

    assert handctl(path, "stop").returncode == 0
    stopped = status(path)
    assert stopped["state"] == "stopped" and stopped["pose"] == [0.0] * 5
    refused = handctl(path, "override", "two")
    assert refused.returncode == 1 and refused.stderr.startswith("handctl: handd refused")
    assert status(path)["state"] == "stopped"  # still latched

    assert handctl(path, "arm").returncode == 0
    armed = status(path)
    assert armed["state"] == "armed"

    # garbage: every line answered with an error, nothing changes, the daemon carries on
    junk = (
        b"not json\n\xff\xfe\n[]\n{}\n" + b'{"op": "launch"}\n{"op": "override", "pose": [1, 0, 0, 1, 9]}\n'
    )
    replies = _raw(path, junk)
    assert [r["ok"] for r in replies] == [False] * 6
    assert [r["error"] for r in replies] == [
        "bad_json", "not_utf8", "not_an_object", "missing_op", "unknown_op", "bad_args"
    ]  # fmt: skip
    too_long = _raw(path, b'{"op": "stop", "pad": "' + b"x" * 1_000_000)
    assert [r["error"] for r in too_long] == ["line_too_long"]
    _raw(path, b'{"op": "stop"')  # leaves mid-request: nothing is executed
    after = status(path)
    assert after["state"] == "armed"
    # The looped demo recording goes on while armed: a word the daemon acted on since arming may move the
    # hand (the encoder model hears most of them; its window may have ended just before the arm while it was
    # still being classified, and be acted on before `armed` was read); the junk above may not, and it
    # records no command. No command moves the hand while it is stopped, so a command recorded since the
    # stop is the only thing that may have moved it.
    last = after.get("last_command")
    heard_since = last is not None and last != stopped.get("last_command")
    assert after["pose"] == [0.0] * 5 or heard_since, (after, armed, stopped)

    sent = time.monotonic()
    process.send_signal(signal.SIGTERM)
    process.wait(timeout=30)
    took = time.monotonic() - sent
    out = out_pipe.text()
    assert process.returncode == 0, err_pipe.text()[-3000:]
    assert took <= STOP_DEADLINE_S, f"handd took {took:.2f} s to stop"

    last_code: dict[str, int] = {}
    for line in out.splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and record.get("event") == "dac":
            last_code[record["channel"]] = record["code"]
    assert {"A", "B", "C", "D", "E"} <= set(last_code), sorted(last_code)
    assert all(code == 0 for code in last_code.values()), last_code
    assert not path.exists()  # the socket is removed on the way out


def test_watch_streams_the_daemons_records(
    daemon: tuple[subprocess.Popen[str], Path, Output, Output],
) -> None:
    _, path, _, _ = daemon
    watcher = subprocess.Popen(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(path), "watch"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert watcher.stdout is not None and watcher.stderr is not None
        first = json.loads(watcher.stdout.readline() or "null")
        if not isinstance(first, dict):
            pytest.fail(f"handctl watch printed nothing: {watcher.stderr.read()}")
        assert first.get("event") == "status"
        assert handctl(path, "override", "four").returncode == 0
        seen = []
        for _ in range(200):  # records until the override's gesture arrives (snapshots come every second)
            record = json.loads(watcher.stdout.readline())
            seen.append(record.get("event"))
            if record.get("event") == "gesture" and record.get("word") == "override":
                assert record["pose"] == [1.0, 0.0, 0.0, 0.0, 0.0]
                break
        else:
            pytest.fail(f"no gesture record among {seen}")
    finally:
        watcher.kill()
        watcher.communicate()
