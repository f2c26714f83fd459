"""Issue 13 against the real daemon (`handd run` in a subprocess, simulated LTC2605): the emergency stop
cannot be locked out (item 1)."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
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
