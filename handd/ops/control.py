"""The control socket: newline-delimited JSON over a Unix socket, for `handctl` and scripts.

One request per line, one reply line per request::

    -> {"op": "override", "pose": [1, 0, 0, 1, 1], "id": 7}
    <- {"ok": true, "id": 7, "state": "override", "pose": [1.0, 0.0, 0.0, 1.0, 1.0]}
    -> {"op": "override", "pose": "seven"}
    <- {"ok": false, "error": "refused", "message": "..."}

Ops: ``status``, ``watch``, ``override`` (``pose``: a word from the pose table or five numbers in [0, 1]),
``release``, ``arm``, ``disarm``, ``stop`` (latching), ``clear_fault``, ``thermal``, ``history`` (``n``),
``ping``, ``enroll`` (``action``: ``status`` (default), ``start`` with optional ``words``, ``takes`` and
``free_speech_s``, ``cancel``, ``reset``), ``owner_only`` (``on``: true or false). ``watch`` turns the
connection into a stream: a ``{"event": "status", "status": {...}}`` snapshot, then every record the
daemon emits, a fresh snapshot every ``watch_status_interval_s``, and ``{"event": "watch_dropped",
"dropped": N}`` when a slow reader made the daemon drop N records; it ends when the client leaves. Lines
the client sends after ``watch`` are read and ignored.

The emergency stop always gets through (DESIGN.md): the client limit (``max_clients``) is applied after a
connection's first request is read, and a first request in `PRIORITY_OPS` (``stop``, ``status``, ``ping``)
is answered even beyond the limit (that one request, then the connection is closed). Connections that
have sent nothing yet hold no slot; at most ``max_waiting`` of them are kept, and one more closes the
oldest, so idle sockets cannot fill the server either. Watchers are never evicted: a technician's view
stays up, and the stop does not need their slots.

Safety: nothing reaches the hand unless it parsed (`parse_request`, pure) into a known op with valid
arguments. Malformed input gets an error reply and a ``control_bad_request`` record, a line longer than
``max_line_bytes`` gets ``line_too_long`` and the connection is closed (never buffered unbounded), a client
that leaves mid-line is recorded and nothing is executed. A peer whose credentials (SO_PEERCRED, plus its
supplementary groups from SO_PEERGROUPS) are not allowed gets ``permission_denied`` and is closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import re
import socket
import stat
import struct
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from handd.errors import ConfigError, ControlError, HanddError
from handd.settings import setting

Record = dict[str, Any]
Emit = Callable[[Record], None]

OPS = (
    "status",
    "watch",
    "override",
    "release",
    "arm",
    "disarm",
    "stop",
    "clear_fault",
    "thermal",
    "history",
    "ping",
    "enroll",
    "owner_only",
)
HAND_OPS = frozenset(
    {
        "override",
        "release",
        "arm",
        "disarm",
        "stop",
        "clear_fault",
        "thermal",
        "history",
        "enroll",
        "owner_only",
    }
)
ENROLL_ACTIONS = ("status", "start", "cancel", "reset")
ENROLL_TAKES = (3, 20)
"""Takes per word a guided enrollment may ask for (the issue's floor: at least 3)."""
ENROLL_MAX_WORDS = 16
ENROLL_MAX_FREE_SPEECH_S = 60.0
PRIORITY_OPS = frozenset({"stop", "status", "ping"})
"""Answered whatever the client limit: the emergency stop, and the requests that show it took effect."""
ERROR_CODES = (
    "line_too_long",
    "not_utf8",
    "bad_json",
    "not_an_object",
    "missing_op",
    "unknown_op",
    "bad_args",
    "permission_denied",
    "too_many_clients",
    "internal_error",
)
POSE_LENGTH = 5
HISTORY_MAX = 100
WORD_PATTERN = re.compile(r"[a-z][a-z0-9_-]{0,31}")
ID_MAX_CHARS = 64
MAX_SOCKET_PATH_BYTES = 107  # sun_path is 108 bytes with the terminating NUL
SOCKET_PROBE_S = 2.0  # how long a start-up waits for a daemon already on the socket to take a connection

# Linux <asm-generic/socket.h>; Python's socket module does not name it.
SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)
_UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


@dataclass(frozen=True)
class ControlSettings:
    """The control socket: where it is, who may use it, and the bounds that keep garbage harmless."""

    socket_path: str = setting("/run/handd/control.sock", "Unix socket path (systemd's RuntimeDirectory)")
    allowed_uids: tuple[int, ...] = setting((), "user ids allowed besides root and handd's own user")
    allowed_gids: tuple[int, ...] = setting(
        (), "group ids allowed besides handd's own group (a peer's primary or supplementary group)"
    )
    socket_mode: int = setting(0o660, "file mode of the socket (YAML 0660 is octal)", min=0, max=0o777)
    max_line_bytes: int = setting(
        4096, "longest request line in bytes; longer closes the connection", min=64, max=1 << 20
    )
    max_clients: int = setting(
        8,
        "connections served at once (watchers included); stop, status and ping are answered beyond it",
        min=1,
        max=256,
    )
    max_waiting: int = setting(
        8,
        "connections that have not sent a request yet; one more closes the oldest of them",
        min=1,
        max=256,
    )
    watch_queue: int = setting(
        256,
        "records buffered per watcher (the daemon's Broadcast size); then the oldest are dropped",
        min=1,
        max=100_000,
    )
    watch_status_interval_s: float = setting(
        1.0, "seconds between status snapshots to watchers (0: none)", min=0.0, max=3600.0
    )
    idle_timeout_s: float = setting(
        300.0, "seconds a connection may wait between requests", min=0.1, max=86_400.0
    )
    write_timeout_s: float = setting(
        10.0, "seconds a reply may wait for a client that does not read", min=0.1, max=3600.0
    )

    def check(self, key_path: str) -> None:
        if self.socket_mode & 0o007:
            raise ConfigError(
                f"{key_path}.socket_mode" if key_path else "socket_mode",
                f"{oct(self.socket_mode)} opens the socket to others; use at most 0o770",
                self.socket_mode,
            )
        for name in ("allowed_uids", "allowed_gids"):
            for value in getattr(self, name):
                if value < 0:
                    raise ConfigError(
                        f"{key_path}.{name}" if key_path else name, f"{value} is not an id", value
                    )


@dataclass(frozen=True)
class Request:
    """A request that parsed: a known op, its validated arguments, and the client's optional id."""

    op: str
    args: dict[str, Any]
    id: str | int | None = None


class RecordSource(Protocol):
    """What `HandControl.subscribe` yields: the records for one watcher, in order."""

    async def get(self) -> Record: ...


class HandControl(Protocol):
    """What the daemon gives the control server. All calls happen on the event loop thread."""

    def status(self) -> dict[str, Any]:
        """The status object (`handctl status --json`)."""
        ...

    def request(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        """Carry out ``op`` (one of `HAND_OPS`) with validated ``args``; raise `ControlError` to refuse."""
        ...

    def subscribe(self) -> contextlib.AbstractAsyncContextManager[RecordSource]:
        """A record stream for one watcher, for as long as the context is open (see `Broadcast`)."""
        ...


# ----------------------------------------------------------------------------------------------- parsing


def parse_request(line: bytes, max_line_bytes: int = 4096) -> Request:
    """One request line -> `Request`; raises `ControlError` with a stable code for anything else."""
    if len(line) > max_line_bytes:
        raise ControlError("line_too_long", f"request is {len(line)} bytes, the limit is {max_line_bytes}")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ControlError("not_utf8", f"request is not UTF-8 (byte {error.start})") from None
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except (ValueError, RecursionError) as error:
        raise ControlError("bad_json", f"request is not JSON: {_short(str(error))}") from None
    if not isinstance(data, dict):
        raise ControlError("not_an_object", f"request must be a JSON object, got {_json_type(data)}")
    request_id = _parse_id(data.pop("id", None))
    if "op" not in data:
        raise ControlError("missing_op", f"request has no 'op'; ops: {', '.join(OPS)}")
    op = data.pop("op")
    if not isinstance(op, str) or op not in OPS:
        raise ControlError("unknown_op", f"unknown op {_short(repr(op))}; ops: {', '.join(OPS)}")
    try:
        args = _parse_args(op, data)
    except (ArithmeticError, TypeError, ValueError, RecursionError) as error:
        # A backstop: `number` and `parse_pose` refuse every value they cannot use, but a reply (never a
        # traceback and a dropped connection) must be what any argument the checks missed gets.
        raise ControlError("bad_args", f"{op}: arguments cannot be used ({type(error).__name__})") from None
    return Request(op, args, request_id)


def parse_pose(value: Any) -> str | tuple[float, ...]:
    """A pose argument: a word (checked against the pose table by the hand) or five numbers in [0, 1]."""
    if isinstance(value, str):
        if not WORD_PATTERN.fullmatch(value):
            raise ControlError("bad_args", f"pose word {_short(repr(value))} is not a lowercase word")
        return value
    if not isinstance(value, list):
        raise ControlError(
            "bad_args", f"pose must be a word or a list of {POSE_LENGTH} numbers, got {_json_type(value)}"
        )
    if len(value) != POSE_LENGTH:
        raise ControlError(
            "bad_args", f"pose must have {POSE_LENGTH} numbers (thumb..little), got {len(value)}"
        )
    return tuple(float(number(item, f"pose[{i}]", 0.0, 1.0)) for i, item in enumerate(value))


def number(value: Any, where: str, low: float, high: float, *, whole: bool = False) -> int | float:
    """The one check every numeric control value goes through; `ControlError` ``bad_args`` otherwise.

    A JSON number (not a boolean, string, array or object), finite, within [low, high] (and an integer when
    ``whole``). The range is checked before any conversion: Python compares a 310-digit integer with a float
    exactly, where ``float()`` of it would raise OverflowError.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ControlError("bad_args", f"{where} must be a number, got {_json_type(value)}")
    if isinstance(value, float) and (not math.isfinite(value) or (whole and not value.is_integer())):
        kind = "a whole number" if whole and math.isfinite(value) else "finite"
        raise ControlError("bad_args", f"{where} = {_short(repr(value))} must be {kind}")
    if whole and not isinstance(value, int):
        raise ControlError("bad_args", f"{where} must be a whole number, got {_short(repr(value))}")
    if not low <= value <= high:
        shown = (
            _short(repr(value)) if not isinstance(value, int) or value.bit_length() < 64 else "a huge number"
        )
        raise ControlError("bad_args", f"{where} = {shown} is outside [{low:g}, {high:g}]")
    return value


def _parse_args(op: str, data: dict[str, Any]) -> dict[str, Any]:
    allowed = {
        "override": {"pose"},
        "history": {"n"},
        "enroll": {"action", "words", "takes", "free_speech_s"},
        "owner_only": {"on"},
    }.get(op, set())
    unknown = sorted(str(k) for k in data if k not in allowed)
    if unknown:
        what = ", ".join(sorted(allowed)) or "none"
        raise ControlError("bad_args", f"{op}: unknown argument {_short(unknown[0])!r}; allowed: {what}")
    if op == "override":
        if "pose" not in data:
            raise ControlError("bad_args", "override needs 'pose': a word or five numbers in [0, 1]")
        return {"pose": parse_pose(data["pose"])}
    if op == "history":
        return {"n": int(number(data.get("n", 10), "history: n", 1, HISTORY_MAX, whole=True))}
    if op == "enroll":
        return _parse_enroll(data)
    if op == "owner_only":
        if not isinstance(data.get("on"), bool):
            raise ControlError("bad_args", "owner_only needs 'on': true or false")
        return {"on": data["on"]}
    return {}


def _parse_enroll(data: dict[str, Any]) -> dict[str, Any]:
    action = data.get("action", "status")
    if action not in ENROLL_ACTIONS:
        raise ControlError("bad_args", f"enroll: action must be one of {', '.join(ENROLL_ACTIONS)}")
    args: dict[str, Any] = {"action": action}
    if action != "start":
        extra = sorted(k for k in data if k != "action")
        if extra:
            raise ControlError("bad_args", f"enroll {action}: takes no {extra[0]!r}")
        return args
    if "words" in data:
        words = data["words"]
        if (
            not isinstance(words, list)
            or not 1 <= len(words) <= ENROLL_MAX_WORDS
            or not all(isinstance(w, str) and WORD_PATTERN.fullmatch(w) for w in words)
        ):
            raise ControlError(
                "bad_args", f"enroll: words must be a list of 1..{ENROLL_MAX_WORDS} lowercase words"
            )
        args["words"] = tuple(dict.fromkeys(words))
    if "takes" in data:
        low, high = ENROLL_TAKES
        args["takes"] = int(number(data["takes"], "enroll: takes", low, high, whole=True))
    if "free_speech_s" in data:
        seconds = number(data["free_speech_s"], "enroll: free_speech_s", 0.0, ENROLL_MAX_FREE_SPEECH_S)
        args["free_speech_s"] = float(seconds)
    return args


def _parse_id(value: Any) -> str | int | None:
    if value is None:
        return None
    if isinstance(value, str):
        if len(value) > ID_MAX_CHARS:
            raise ControlError("bad_args", f"id must be a string of at most {ID_MAX_CHARS} characters")
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return int(number(value, "id", -(2**53) + 1, 2**53 - 1, whole=True))
    raise ControlError(
        "bad_args",
        f"id must be a string of at most {ID_MAX_CHARS} characters or an integer, got {_json_type(value)}",
    )


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _json_type(value: Any) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    return names.get(type(value), "a number")


def _short(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def encode(obj: Any) -> bytes:
    """One JSON line; numpy scalars and arrays, tuples and other strays become plain JSON."""
    return (json.dumps(obj, default=_json_default, separators=(",", ":"), allow_nan=False) + "\n").encode()


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite(item) for item in value]
    return value


def _json_default(value: Any) -> Any:
    for method in ("tolist", "item"):  # numpy arrays and scalars
        convert = getattr(value, method, None)
        if callable(convert):
            return convert()
    if isinstance(value, set | frozenset | deque):
        return list(value)
    return str(value)


# ----------------------------------------------------------------------------------------------- peers


@dataclass(frozen=True)
class Peer:
    """Who is on the other end of a connection, as the kernel says (SO_PEERCRED, SO_PEERGROUPS)."""

    pid: int
    uid: int
    gid: int
    groups: tuple[int, ...] = ()

    def record(self) -> Record:
        return {"peer_pid": self.pid, "peer_uid": self.uid, "peer_gid": self.gid}


def peer_of(sock: Any) -> Peer:
    """The credentials of ``sock``'s peer; groups from SO_PEERGROUPS where the kernel has it (Linux 4.13+)."""
    pid, uid, gid = _UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))
    groups: tuple[int, ...] = ()
    for size in (4 * 64, 4 * 65536):
        try:
            raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, size)
        except OSError:
            continue  # ERANGE: more groups than fit; ENOPROTOOPT: an old kernel -> primary gid only
        groups = struct.unpack(f"{len(raw) // 4}I", raw[: len(raw) // 4 * 4])
        break
    return Peer(pid, uid, gid, tuple(groups))


def peer_allowed(peer: Peer, settings: ControlSettings, own_uid: int, own_gid: int) -> bool:
    """Root, handd's own user and group, and the configured uids and gids; nobody else."""
    if peer.uid in (0, own_uid) or peer.uid in settings.allowed_uids:
        return True
    gids = {peer.gid, *peer.groups}
    return own_gid in gids or bool(gids & set(settings.allowed_gids))


# ----------------------------------------------------------------------------------------------- server


def socket_lock_path(path: Path) -> Path:
    """The lock file that makes ``path`` one daemon's: ``<socket>.lock`` in the same directory.

    The daemon holds an exclusive `flock` on it from before `check_socket_free` until it exits
    (`handd.daemon.claim_socket`), which makes the check, the bind and the rename one step between daemons.
    Beside the socket, so it lives in the socket's directory (systemd's ``RuntimeDirectory``) with its
    permissions, and two daemons on one socket always meet on the same lock. A path that names no file
    (``--socket ""`` is ``.``) or a directory is a `ControlError` here, the first step that needs the name.
    """
    if path.name in ("", ".", ".."):
        raise ControlError(
            "socket_error",
            f"the socket path {str(path)!r} names no file: give one, e.g. /run/handd/control.sock",
        )
    if path.is_dir():  # refused before the lock beside it is made (it would be left there)
        raise ControlError(
            "socket_error",
            f"{path} is a directory, not a socket path: give a file in it, e.g. {path}/control.sock",
        )
    return path.with_name(f"{path.name}.lock")


def check_socket_free(path: Path) -> bool:
    """Raise `ControlError` (``socket_in_use``) if a daemon listens on ``path``, or (``socket_error``) if
    ``path`` is something other than a socket. True: nothing is there; False: a stale socket file is.

    The daemon calls it holding `socket_lock_path` and before it touches the bus, so a second daemon on the
    same socket writes nothing. The lock alone is not enough: a daemon of an older version listens without
    it, and this probe is what refuses its socket.
    """
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return True
    except OSError as error:
        raise ControlError("socket_error", f"cannot inspect {path}: {error.strerror}") from error
    if not stat.S_ISSOCK(info.st_mode):
        raise ControlError("socket_error", f"{path} exists and is not a socket; not removing it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(SOCKET_PROBE_S)
        probe.connect(str(path))
    except (ConnectionRefusedError, FileNotFoundError):
        return False  # nobody listens (or the file just went): the kernel's own answer, never a guess
    except OSError as error:
        # A full backlog or a daemon too busy to take the connection in time is still a daemon: taking
        # its socket over would leave it running with nobody able to reach it, `handctl stop` included.
        if isinstance(error, BlockingIOError):
            reason = "busy: its queue of connections is full"
        elif isinstance(error, TimeoutError):
            reason = f"not answering within {SOCKET_PROBE_S:g} s"
        else:
            reason = error.strerror or str(error)
        raise ControlError(
            "socket_in_use", f"another daemon holds {path} ({reason}); not taking its socket over"
        ) from error
    finally:
        probe.close()
    raise ControlError("socket_in_use", f"another daemon is listening on {path}")


class _Closed(Exception):
    """The connection is over (the client left, or the server closed it after an error)."""


class ControlServer:
    """The asyncio Unix-socket server; one handler task per connection.

    ``hand`` is the daemon's `HandControl`; ``emit`` receives the server's records (``control_listening``,
    ``control_refused``, ``control_bad_request``, ``control_request``, ``control_incomplete``,
    ``control_busy``, ``control_idle``, ``control_watch``, ``control_internal_error``).
    ``on_internal_error`` is called with any exception the hand raises that is not a `HanddError` (a bug):
    the client gets ``internal_error`` and the daemon decides (fault, or shut down).
    """

    def __init__(
        self,
        settings: ControlSettings,
        hand: HandControl,
        emit: Emit,
        *,
        on_internal_error: Callable[[BaseException], None] | None = None,
    ) -> None:
        self.settings = settings
        self.hand = hand
        self.emit = emit
        self.on_internal_error = on_internal_error
        self.path = Path(settings.socket_path)
        self._server: asyncio.AbstractServer | None = None
        self._inode: tuple[int, int] | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._waiting: deque[asyncio.StreamWriter] = deque()  # connected, no request yet; oldest first
        self._uid = os.getuid()
        self._gid = os.getgid()
        self.connections = 0

    async def start(self) -> None:
        """Listen on ``settings.socket_path`` with ``socket_mode``; refuses a path another daemon holds.

        The daemon starts it under the path's lock (`socket_lock_path`, taken by `handd.daemon.claim_socket`
        and held until it exits); without it, two servers started at the same instant on a free path would
        both bind, and the later rename would leave the other listening where nobody can reach it."""
        sock = self._bind()
        self._server = await asyncio.start_unix_server(
            self._handle, sock=sock, limit=self.settings.max_line_bytes + 1
        )
        self.emit(
            {"event": "control_listening", "path": str(self.path), "mode": oct(self.settings.socket_mode)}
        )

    def _bind(self) -> socket.socket:
        path = self.path
        if len(os.fsencode(path)) > MAX_SOCKET_PATH_BYTES:
            raise ControlError("socket_error", f"{path} is longer than {MAX_SOCKET_PATH_BYTES} bytes")
        # Bind under a temporary name, set the mode, then rename: the socket is never reachable with the
        # umask's mode, whatever the umask is.
        staging = path.with_name(f".{path.name}.{os.getpid()}")
        try:
            path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
            self._remove_stale(path)
            with contextlib.suppress(FileNotFoundError):
                staging.unlink()
        except OSError as error:
            raise ControlError("socket_error", f"cannot prepare {path}: {error.strerror}") from error
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(staging))
            os.chmod(staging, self.settings.socket_mode)
            # Listen before the rename: at `path` the socket is never one that refuses connections,
            # which another daemon's `check_socket_free` would take for a dead daemon's file.
            sock.listen(16)
            os.rename(staging, path)
            info = os.stat(path)
            self._inode = (info.st_dev, info.st_ino)
            sock.setblocking(False)
        except OSError as error:
            sock.close()
            with contextlib.suppress(OSError):
                staging.unlink()
            raise ControlError("socket_error", f"cannot listen on {path}: {error.strerror}") from error
        return sock

    @staticmethod
    def _remove_stale(path: Path) -> None:
        if not check_socket_free(path):
            path.unlink(missing_ok=True)  # nobody listens: left behind by a daemon that died

    async def close(self) -> None:
        """Stop listening, end every connection, remove the socket file if it is still ours."""
        if self._server is not None:
            self._server.close()
        # Closing the transports ends each handler the way a client leaving does (no cancellation noise);
        # a handler still running after that is cancelled.
        for writer in tuple(self._writers):
            writer.close()
        if self._handlers:
            await asyncio.wait(tuple(self._handlers), timeout=1.0)
        for task in tuple(self._handlers):
            task.cancel()
        if self._server is not None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._server.wait_closed(), timeout=1.0)
            self._server = None
        with contextlib.suppress(OSError):
            info = os.stat(self.path)
            if (info.st_dev, info.st_ino) == self._inode:
                self.path.unlink()
        self._inode = None

    # -- one connection

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        self._writers.add(writer)
        try:
            try:
                peer = peer_of(writer.get_extra_info("socket"))
            except OSError:
                return  # the client has gone before it could be identified
            if not peer_allowed(peer, self.settings, self._uid, self._gid):
                self.emit({"event": "control_refused", **peer.record(), "reason": "peer not allowed"})
                await self._reply_error(writer, None, "permission_denied", "this user may not control handd")
                return
            first = await self._first_line(reader, writer, peer)
            if self.connections >= self.settings.max_clients:
                await self._over_the_limit(writer, peer, first)
                return
            self.connections += 1
            try:
                await self._serve(reader, writer, peer, first)
            finally:
                self.connections -= 1
        except _Closed:
            pass
        except ConnectionError:
            pass  # the client went away; nothing was half-done to the hand
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), timeout=1.0)
            if task is not None:
                self._handlers.discard(task)
            self._writers.discard(writer)

    async def _first_line(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: Peer
    ) -> bytes:
        """The connection's first non-blank line; meanwhile it waits among the ``max_waiting`` newest."""
        self._waiting.append(writer)
        while len(self._waiting) > self.settings.max_waiting:
            oldest = self._waiting.popleft()
            self.emit({"event": "control_evicted", "reason": "no request yet", "waiting": len(self._waiting)})
            with contextlib.suppress(Exception):
                oldest.write(
                    encode(
                        {
                            "ok": False,
                            "error": "too_many_clients",
                            "message": "closed: connected without a request while others were waiting",
                        }
                    )
                )
            oldest.close()  # its handler sees the end of the stream and leaves
        try:
            while True:
                line = (await self._read_line(reader, writer, peer)).removesuffix(b"\n")
                if line.strip():
                    return line
        finally:
            with contextlib.suppress(ValueError):
                self._waiting.remove(writer)

    async def _over_the_limit(self, writer: asyncio.StreamWriter, peer: Peer, line: bytes) -> None:
        """Every slot is taken: a priority request is answered (once), anything else is turned away."""
        try:
            request: Request | None = parse_request(line, self.settings.max_line_bytes)
        except ControlError:
            request = None
        served = request is not None and request.op in PRIORITY_OPS
        self.emit(
            {
                "event": "control_busy",
                **peer.record(),
                "clients": self.connections,
                "op": request.op if request is not None else None,
                "served": served,
            }
        )
        if request is not None and served:
            await self._send(writer, self._answer(request, peer))
            return
        await self._reply_error(
            writer,
            request.id if request is not None else None,
            "too_many_clients",
            f"{self.connections} clients connected already (stop, status and ping still get through)",
        )

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: Peer, first: bytes
    ) -> None:
        pending: bytes | None = first
        while True:
            if pending is not None:
                line, pending = pending, None
            else:
                line = (await self._read_line(reader, writer, peer)).removesuffix(b"\n")
            if not line.strip():
                continue
            try:
                request = parse_request(line, self.settings.max_line_bytes)
            except ControlError as error:
                self.emit(
                    {
                        "event": "control_bad_request",
                        **peer.record(),
                        "error": error.code,
                        "message": str(error),
                    }
                )
                await self._reply_error(writer, None, error.code, str(error))
                if error.code == "line_too_long":
                    raise _Closed from None
                continue
            if request.op == "watch":
                try:
                    await self._watch(reader, writer, peer, request)
                except (_Closed, ConnectionError):
                    raise
                except Exception as error:  # a bug in the hand's subscribe: answer, record, report
                    self._internal_error(error, peer, "watch")
                    message = f"{type(error).__name__}: {error}"
                    await self._reply_error(writer, request.id, "internal_error", message)
                return
            await self._send(writer, self._answer(request, peer))

    async def _read_line(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: Peer
    ) -> bytes:
        try:
            return await asyncio.wait_for(reader.readuntil(b"\n"), timeout=self.settings.idle_timeout_s)
        except asyncio.IncompleteReadError as error:
            if error.partial.strip():
                self.emit({"event": "control_incomplete", **peer.record(), "bytes": len(error.partial)})
            raise _Closed from None
        except asyncio.LimitOverrunError:
            limit = self.settings.max_line_bytes
            self.emit(
                {"event": "control_bad_request", **peer.record(), "error": "line_too_long", "limit": limit}
            )
            await self._reply_error(writer, None, "line_too_long", f"request line longer than {limit} bytes")
            raise _Closed from None
        except TimeoutError:
            self.emit({"event": "control_idle", **peer.record(), "timeout_s": self.settings.idle_timeout_s})
            raise _Closed from None

    def _answer(self, request: Request, peer: Peer) -> Record:
        reply: Record = {"ok": True}
        if request.id is not None:
            reply["id"] = request.id
        try:
            if request.op == "ping":
                reply["pong"] = True
            elif request.op == "status":
                reply["status"] = self.hand.status()
            else:
                result = self.hand.request(request.op, dict(request.args))
                reply = {**result, **reply}
                self.emit(
                    {
                        "event": "control_request",
                        **peer.record(),
                        "op": request.op,
                        **_loggable(request),
                        "ok": True,
                    }
                )
        except HanddError as error:
            self.emit(
                {
                    "event": "control_request",
                    **peer.record(),
                    "op": request.op,
                    **_loggable(request),
                    "ok": False,
                    "error": error.code,
                    "message": str(error),
                }
            )
            return {**error.context(), "ok": False, **({"id": request.id} if request.id is not None else {})}
        except Exception as error:  # a bug in the hand: answer, record, and let the daemon decide
            self._internal_error(error, peer, request.op)
            return {"ok": False, "error": "internal_error", "message": f"{type(error).__name__}: {error}"}
        return reply

    def _internal_error(self, error: Exception, peer: Peer, op: str) -> None:
        self.emit(
            {
                "event": "control_internal_error",
                **peer.record(),
                "op": op,
                "error": type(error).__name__,
                "message": str(error),
                "traceback": traceback.format_exception(error)[-3:],
            }
        )
        if self.on_internal_error is not None:
            self.on_internal_error(error)

    async def _watch(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: Peer, request: Request
    ) -> None:
        interval = self.settings.watch_status_interval_s or None
        self.emit({"event": "control_watch", **peer.record(), "watching": True})
        leave = asyncio.create_task(_until_eof(reader), name="control-watch-eof")
        get: asyncio.Task[Record] | None = None
        try:
            async with self.hand.subscribe() as source:
                await self._send(
                    writer, {"ok": True, **({"id": request.id} if request.id is not None else {})}
                )
                await self._send(writer, self._snapshot(peer))
                while True:
                    if get is None:
                        get = asyncio.create_task(source.get(), name="control-watch-get")
                    done, _ = await asyncio.wait(
                        {get, leave}, timeout=interval, return_when=asyncio.FIRST_COMPLETED
                    )
                    if leave in done:
                        return
                    if get in done:
                        record, get = get.result(), None
                        await self._send(writer, record)
                    else:
                        await self._send(writer, self._snapshot(peer))
        finally:
            for task in (get, leave):
                if task is not None:
                    task.cancel()
            self.emit({"event": "control_watch", **peer.record(), "watching": False})

    def _snapshot(self, peer: Peer) -> Record:
        try:
            return {"event": "status", "status": self.hand.status()}
        except Exception as error:
            self._internal_error(error, peer, "watch")
            raise _Closed from error

    async def _reply_error(
        self, writer: asyncio.StreamWriter, request_id: Any, code: str, message: str
    ) -> None:
        reply: Record = {"ok": False, "error": code, "message": message}
        if request_id is not None:
            reply["id"] = request_id
        await self._send(writer, reply)

    async def _send(self, writer: asyncio.StreamWriter, obj: Record) -> None:
        try:
            data = encode(obj)
        except ValueError:  # NaN or infinity in a record: null instead, still one valid line
            data = encode(_finite(json.loads(json.dumps(obj, default=_json_default))))
        writer.write(data)
        try:
            await asyncio.wait_for(writer.drain(), timeout=self.settings.write_timeout_s)
        except TimeoutError:
            raise _Closed from None


def _loggable(request: Request) -> Record:
    return {key: list(value) if isinstance(value, tuple) else value for key, value in request.args.items()}


async def _until_eof(reader: asyncio.StreamReader) -> None:
    """Read and discard until the client closes its end: how a watch notices the client has left."""
    with contextlib.suppress(ConnectionError):
        while await reader.read(4096):
            pass


__all__ = [
    "ENROLL_ACTIONS",
    "ERROR_CODES",
    "HAND_OPS",
    "OPS",
    "PRIORITY_OPS",
    "ControlServer",
    "ControlSettings",
    "HandControl",
    "Peer",
    "RecordSource",
    "Request",
    "check_socket_free",
    "encode",
    "number",
    "parse_pose",
    "parse_request",
    "peer_allowed",
    "peer_of",
    "socket_lock_path",
]
