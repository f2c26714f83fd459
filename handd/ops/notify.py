"""sd_notify without dependencies: READY, WATCHDOG, STATUS and STOPPING to systemd over $NOTIFY_SOCKET.

systemd gives a ``Type=notify`` service ``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace),
and with ``WatchdogSec=`` also ``WATCHDOG_USEC`` (the timeout) and ``WATCHDOG_PID`` (whose watchdog it
is). Each message is one datagram of ``KEY=VALUE`` lines (sd_notify(3)). Outside systemd every call is a
no-op that returns False, so the daemon calls them unconditionally.

A failed send is never fatal (systemd restarting, a full socket buffer): it returns False, is counted in
``failures`` and, with ``emit``, produces one ``notify_error`` record.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Mapping
from typing import Any

Emit = Callable[[dict[str, Any]], None]


class Notifier:
    """Talks to systemd's notification socket; every method is a no-op when there is none."""

    def __init__(
        self,
        address: str | None,
        watchdog_usec: int | None = None,
        emit: Emit | None = None,
    ) -> None:
        self.address = address
        self._watchdog_usec = watchdog_usec
        self._emit = emit
        self._sock: socket.socket | None = None
        self.failures = 0
        self.sent = 0

    @classmethod
    def from_env(
        cls,
        environ: Mapping[str, str] | None = None,
        pid: int | None = None,
        emit: Emit | None = None,
    ) -> Notifier:
        """From NOTIFY_SOCKET, WATCHDOG_USEC and WATCHDOG_PID (the watchdog only if it is for ``pid``)."""
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET") or None
        if address is not None and not address.startswith(("/", "@")):
            address = None  # vsock: and other transports are not used for a local daemon
        return cls(address, _watchdog_usec(env, os.getpid() if pid is None else pid), emit)

    @classmethod
    def disabled(cls) -> Notifier:
        """A notifier that never sends (``handd replay``, tests)."""
        return cls(None)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def watchdog_interval_s(self) -> float | None:
        """The watchdog timeout systemd enforces, in seconds; ping at least twice per interval. None: off."""
        return None if self._watchdog_usec is None else self._watchdog_usec / 1_000_000

    def ready(self, status: str | None = None) -> bool:
        """Start-up is complete (the hand is relaxed, the model loaded, the socket listening)."""
        return self.send("READY=1", *([f"STATUS={_one_line(status)}"] if status is not None else []))

    def watchdog(self) -> bool:
        """The keep-alive ping; systemd kills and restarts handd when it stops within WatchdogSec."""
        if self._watchdog_usec is None:
            return False
        return self.send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """A one-line status that `systemctl status handd` shows."""
        return self.send(f"STATUS={_one_line(text)}")

    def stopping(self) -> bool:
        """Shutdown has begun."""
        return self.send("STOPPING=1")

    def send(self, *fields: str) -> bool:
        """One datagram of ``KEY=VALUE`` lines; True when it was sent."""
        if self.address is None or not fields:
            return False
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        message = "\n".join(fields).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(message, target)
        except OSError as error:
            self.failures += 1
            if self._emit is not None and self.failures == 1:
                self._emit(
                    {
                        "event": "notify_error",
                        "socket": self.address,
                        "errno": error.errno,
                        "message": str(error),
                    }
                )
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _watchdog_usec(env: Mapping[str, str], pid: int) -> int | None:
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    watchdog_pid = env.get("WATCHDOG_PID")
    if watchdog_pid:
        try:
            if int(watchdog_pid) != pid:
                return None  # the watchdog is some other process's (we were started by it)
        except ValueError:
            return None
    return usec


def _one_line(text: str) -> str:
    return " ".join(text.split())
