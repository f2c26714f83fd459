"""Shared by the control-socket tests: a fake hand, the server on its own loop in a thread, a client.

The live server runs on its own event loop in a thread (`ServerThread`), the clients are plain blocking
sockets in the test thread, as `handctl` is. `FakeHand` records every request that reaches it, so the
garbage tests can assert that nothing but valid requests ever touched the hand.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from handd.errors import ControlError
from handd.ops.control import ControlServer, ControlSettings
from handd.pubsub import Broadcast, Subscription

POSES = {
    "zero": [1.0, 1.0, 1.0, 1.0, 1.0],
    "one": [1.0, 0.0, 1.0, 1.0, 1.0],
    "two": [1.0, 0.0, 0.0, 1.0, 1.0],
    "three": [1.0, 0.0, 0.0, 0.0, 1.0],
    "four": [1.0, 0.0, 0.0, 0.0, 0.0],
    "five": [0.0, 0.0, 0.0, 0.0, 0.0],
}
FINGERS = ("thumb", "index", "middle", "ring", "little")


class FakeHand:
    """A `HandControl` with the daemon's safety rules in miniature; every request is recorded."""

    def __init__(self) -> None:
        self.state = "disarmed"
        self.pose = [0.0] * 5
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.status_calls = 0
        self.broadcast = Broadcast(size=64)
        self.fail_with: BaseException | None = None
        self.extra_status: dict[str, Any] = {}

    def status(self) -> dict[str, Any]:
        self.status_calls += 1
        return {
            "state": self.state,
            "pose": list(self.pose),
            "last_command": {"word": "two", "confidence": 0.93, "audio_t": 12.3},
            "history": [{"word": "on", "confidence": 0.97, "audio_t": 10.1}],
            "channels": [
                {
                    "name": "ABCDE"[i],
                    "finger": f,
                    "code": int(p * 65535),
                    "volts": 12.0 * p,
                    "temp_c": 25.0 + 10 * p,
                    "cutback": False,
                }
                for i, (f, p) in enumerate(zip(FINGERS, self.pose, strict=True))
            ],
            "counters": {"utterances": 3, "overruns": 0, "i2c_errors": 0},
            "uptime_s": 12.0,
            "model": "kws",
            **self.extra_status,
        }

    def request(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        self.requests.append((op, args))
        if self.fail_with is not None:
            raise self.fail_with
        if op == "stop":
            self.state, self.pose = "stopped", [0.0] * 5
        elif op == "arm":
            self.state = "armed"
        elif op == "disarm":
            if self.state == "stopped":
                raise ControlError("refused", "stopped: only arm resumes")
            self.state = "disarmed"
        elif op == "release":
            if self.state != "override":
                raise ControlError("refused", f"no override to release (state {self.state})")
            self.state, self.pose = "armed", [0.0] * 5
        elif op == "override":
            if self.state == "stopped":
                raise ControlError("refused", "emergency stop is latched: arm first")
            pose = args["pose"]
            if isinstance(pose, str):
                if pose not in POSES:
                    raise ControlError("refused", f"{pose!r} is not in the pose table")
                pose = POSES[pose]
            self.state, self.pose = "override", [float(p) for p in pose]
        elif op == "thermal":
            return {"channels": self.status()["channels"]}
        elif op == "history":
            return {"history": self.status()["history"][-args["n"] :]}
        return {"state": self.state, "pose": list(self.pose)}

    def subscribe(self) -> contextlib.AbstractAsyncContextManager[Subscription]:
        return self.broadcast.subscribe()


class ServerThread:
    """A ControlServer on an event loop in a background thread."""

    def __init__(self, settings: ControlSettings, hand: FakeHand) -> None:
        self.settings = settings
        self.hand = hand
        self.records: list[dict[str, Any]] = []
        self.internal_errors: list[BaseException] = []
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="control-test-loop", daemon=True)
        self.thread.start()
        self.server = ControlServer(
            settings, hand, self.records.append, on_internal_error=self.internal_errors.append
        )
        try:
            self.run(self.server.start())
        except BaseException:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(timeout=5)
            self.loop.close()
            raise

    @property
    def path(self) -> str:
        return self.settings.socket_path

    def run(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=10)

    def stop(self) -> None:
        self.run(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        self.loop.close()

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in list(self.records) if r.get("event") == name]


class Client:
    """A blocking NDJSON client, like handctl."""

    def __init__(self, path: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(5.0)
        self.sock.connect(path)
        self.file = self.sock.makefile("rb")

    def send(self, request: dict[str, Any] | bytes) -> None:
        data = request if isinstance(request, bytes) else json.dumps(request).encode() + b"\n"
        self.sock.sendall(data)

    def recv(self) -> dict[str, Any] | None:
        line = self.file.readline()
        if not line:
            return None
        reply = json.loads(line)
        assert isinstance(reply, dict)
        return reply

    def ask(self, request: dict[str, Any] | bytes) -> dict[str, Any]:
        self.send(request)
        reply = self.recv()
        assert reply is not None, "the server closed the connection"
        return reply

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def wait_for(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll until ``condition`` holds (the server acts on its own thread); no timing is asserted."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()
