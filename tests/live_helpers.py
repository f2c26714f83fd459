"""The real daemon (`handd run`) in a subprocess, on a quiet looped recording, driven through its socket.

The recording is silence, paced in real time: the recognizer never fires, so the daemon costs little CPU and
only what the test does through the control socket moves the (simulated) hand. Each daemon gets its own
short folder under /tmp (Unix socket paths are limited to 108 bytes) for its socket, bus lock and config.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from daemon_helpers import HANDD, MODEL, env

from handd.listen import wavfile

START_TIMEOUT_S = 90.0  # model load on a loaded 2-core CI machine


def quiet_wav(folder: Path, seconds: float = 2.0) -> Path:
    path = folder / "quiet.wav"
    if not path.exists():
        wavfile.write(path, np.zeros(int(16000 * seconds), dtype=np.int16))
    return path


def live_config(folder: Path, **sections: dict[str, Any]) -> Path:
    """A `handd run` config: the quiet recording looped in real time, the simulated hand, JSON logs."""
    config: dict[str, Any] = {
        "audio": {"source": "wav", "wav_path": str(quiet_wav(folder)), "loop": True, "realtime": True},
        "model": {"path": str(MODEL)},
        "hardware": {"driver": "simulated"},
        "log": {"format": "json"},
    }
    for name, values in sections.items():
        config.setdefault(name, {}).update(values)
    path = folder / "handd.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def short_dir(prefix: str = "hs") -> Path:
    path = Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))
    path.chmod(0o755)
    return path


class Lines:
    """Drains a pipe in a thread (a chatty daemon never blocks on a full pipe); records parsed on demand."""

    def __init__(self, stream: IO[str] | None) -> None:
        self.lines: list[str] = []
        self._thread: threading.Thread | None = None
        if stream is not None:
            self._thread = threading.Thread(target=self._drain, args=(stream,), daemon=True)
            self._thread.start()

    def _drain(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.append(line)

    def join(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def records(self) -> list[dict[str, Any]]:
        out = []
        for line in list(self.lines):
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                out.append(record)
        return out

    def text(self) -> str:
        return "".join(self.lines)


class Daemon:
    """`handd run --config CONFIG --socket SOCKET` with its output drained; `stop()` sends SIGTERM."""

    def __init__(
        self, config: Path, sock: Path, stdout: IO[Any] | int | None = subprocess.PIPE, **extra_env: str
    ) -> None:
        self.config = config
        self.sock = sock
        self.process = subprocess.Popen(
            [*HANDD, "run", "--config", str(config), "--socket", str(sock)],
            stdout=stdout,
            stderr=subprocess.PIPE,
            text=True,
            env=env(**extra_env),
        )
        self.out = Lines(self.process.stdout if stdout == subprocess.PIPE else None)
        self.err = Lines(self.process.stderr)

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            if self.process.poll() is not None:
                self.err.join()
                raise AssertionError(
                    f"handd exited with {self.process.returncode}: {self.err.text()[-2000:]}"
                )
            try:
                if ask(self.sock, {"op": "ping"}).get("ok"):
                    return
            except OSError:
                pass
            assert time.monotonic() < deadline, "handd did not open its control socket in time"
            time.sleep(0.1)

    def stop(self, timeout_s: float = 20.0) -> int:
        if self.process.poll() is None:
            self.process.terminate()
        try:
            code = self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        self.out.join()
        self.err.join()
        return code

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def ask(sock: Path, request: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
    """One request on a fresh connection, as `handctl` does; the reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as client:
        client.settimeout(timeout_s)
        client.connect(str(sock))
        client.sendall(json.dumps(request).encode() + b"\n")
        buffer = b""
        while b"\n" not in buffer:
            chunk = client.recv(65536)
            if not chunk:
                break
            buffer += chunk
    reply = json.loads(buffer.split(b"\n", 1)[0] or b"{}")
    assert isinstance(reply, dict)
    return reply


def status(sock: Path) -> dict[str, Any]:
    reply = ask(sock, {"op": "status"})
    assert reply.get("ok"), reply
    result = reply["status"]
    assert isinstance(result, dict)
    return result


def handctl(sock: Path, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(sock), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=env(),
    )


def error_lines(stderr: str) -> list[str]:
    """stderr without the TFLite runtime's informational lines (``INFO: Created ... delegate``)."""
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith("INFO: ")]


def dac_codes(records: list[dict[str, Any]]) -> dict[str, int]:
    """Each channel's last latched code, decoded by the simulated LTC2605 (`dac` records)."""
    codes: dict[str, int] = {}
    for record in records:
        if record.get("event") == "dac":
            codes[record["channel"]] = record["code"]
    return codes


def wait_until(condition: Any, timeout_s: float = 20.0, every_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(every_s)
    return bool(condition())


def remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
