"""sd_notify against a real AF_UNIX datagram socket, as systemd's manager would receive it."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from handd.ops.notify import Notifier


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()


def received(sock: socket.socket) -> list[str]:
    return sock.recv(4096).decode().split("\n")


def test_ready_status_watchdog_stopping_arrive_as_datagrams(listener: tuple[str, socket.socket]) -> None:
    path, sock = listener
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5000000"}, pid=os.getpid())
    assert notifier.enabled
    assert notifier.ready("state disarmed")
    assert received(sock) == ["READY=1", "STATUS=state disarmed"]
    assert notifier.watchdog()
    assert received(sock) == ["WATCHDOG=1"]
    assert notifier.status("state armed;\nlast two")  # a newline would start a new KEY=VALUE field
    assert received(sock) == ["STATUS=state armed; last two"]
    assert notifier.stopping()
    assert received(sock) == ["STOPPING=1"]
    assert notifier.sent == 4 and notifier.failures == 0
    notifier.close()


def test_abstract_socket_name() -> None:
    name = f"handd-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        notifier = Notifier.from_env({"NOTIFY_SOCKET": "@" + name})
        assert notifier.ready()
        assert received(sock) == ["READY=1"]
    finally:
        sock.close()


def test_watchdog_interval_from_environment() -> None:
    pid = 4242
    assert (
        Notifier.from_env({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "5000000"}, pid).watchdog_interval_s()
        == 5.0
    )
    mine = {"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "2500000", "WATCHDOG_PID": str(pid)}
    assert Notifier.from_env(mine, pid).watchdog_interval_s() == 2.5
    theirs = {**mine, "WATCHDOG_PID": str(pid + 1)}
    assert Notifier.from_env(theirs, pid).watchdog_interval_s() is None
    for bad in ("", "0", "-1", "five"):
        assert Notifier.from_env({"WATCHDOG_USEC": bad}, pid).watchdog_interval_s() is None


def test_no_watchdog_ping_without_watchdog(listener: tuple[str, socket.socket]) -> None:
    path, sock = listener
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert notifier.watchdog() is False
    assert notifier.status("x")
    assert received(sock) == ["STATUS=x"]


def test_outside_systemd_everything_is_a_no_op() -> None:
    for env in ({}, {"NOTIFY_SOCKET": ""}, {"NOTIFY_SOCKET": "vsock:2:1234"}):
        notifier = Notifier.from_env(env)
        assert not notifier.enabled
        assert not notifier.ready() and not notifier.watchdog() and not notifier.stopping()
        assert notifier.sent == 0
    assert not Notifier.disabled().status("x")


def test_a_vanished_socket_is_counted_and_reported_once(tmp_path: Path) -> None:
    records: list[dict[str, Any]] = []
    notifier = Notifier(str(tmp_path / "gone"), watchdog_usec=1_000_000, emit=records.append)
    assert notifier.ready() is False
    assert notifier.watchdog() is False
    assert notifier.failures == 2
    assert [r["event"] for r in records] == ["notify_error"]
    assert records[0]["socket"] == str(tmp_path / "gone")
