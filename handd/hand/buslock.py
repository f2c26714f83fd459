"""One daemon per DAC board: an exclusive `flock` on a lock file per I2C bus + address.

Two daemons driving one LTC2605 would fight over every channel (and the second's start-up relax would drop
the first one's grip). The daemon takes the lock before its first DAC write and holds it (an open file
descriptor) until it exits; the kernel releases it however the process ends, SIGKILL included, so a stale
lock file never blocks a restart. The holder writes its pid into the file, which the refusal names.

The lock file is ``i2c-<bus>-0x<address>.lock`` in the runtime directory (``/run/handd``, systemd's
``RuntimeDirectory``; `lock_path` says how the simulated board's is placed).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import time
from pathlib import Path

from handd.errors import BusLockError

RUNTIME_DIR = Path("/run/handd")


def lock_name(bus: int, address: int) -> str:
    return f"i2c-{bus}-0x{address:02x}.lock"


def lock_path(lock_dir: str, simulated: bool, bus: int, address: int, socket_path: Path | None) -> Path:
    """Where the lock of (``bus``, ``address``) lives.

    ``lock_dir`` set: there. Otherwise the real board's lock is under `RUNTIME_DIR` whatever the control
    socket is (two daemons with different sockets must still meet on the same lock); the simulated board,
    which exists only inside its daemon, is locked beside that daemon's control socket, so daemons with
    their own runtime directories (tests, demos) do not exclude each other, and two sharing one do.
    """
    name = lock_name(bus, address)
    if lock_dir:
        return Path(lock_dir) / name
    if simulated:
        base = socket_path.parent if socket_path is not None else RUNTIME_DIR
        return base / f"simulated-{name}"
    return RUNTIME_DIR / name


class BusLock:
    """An exclusive flock held on ``path``; `acquire` raises `BusLockError` when another process holds it."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, path: Path, wait_s: float = 0.0) -> BusLock:
        """Take the lock, waiting up to ``wait_s`` for a holder to let go (never blocks longer)."""
        try:
            path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
            # 0600: a flock needs only a descriptor, so a file the daemon's group could open would let any
            # member hold the lock and keep the daemon from starting again.
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
        except OSError as error:
            raise BusLockError(
                str(path), f"cannot open the bus lock: {error.strerror} (hardware.lock_dir)", held=False
            ) from error
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as error:
                if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN) or time.monotonic() >= deadline:
                    holder = _holder(fd)
                    os.close(fd)
                    if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                        who = f"another handd (pid {holder})" if holder else "another process"
                        raise BusLockError(
                            str(path), f"{who} is driving this DAC board; one daemon per board", True, holder
                        ) from None
                    raise BusLockError(str(path), f"cannot lock: {error.strerror}", held=False) from error
                time.sleep(0.05)
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(path, fd)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Let go (closing the descriptor drops the flock). The file stays: removing it would race a
        daemon that has just opened it."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _holder(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
