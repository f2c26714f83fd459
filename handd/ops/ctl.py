"""handctl: see and override what the hand does, through handd's control socket.

  handctl status [--json]      state, pose, channels (volts, codes, temperature), last words, counters
  handctl watch                a live view on a terminal; JSON lines (one record each) otherwise
  handctl override POSE        hold a pose: a word from the pose table (three) or five numbers
                               thumb,index,middle,ring,little in 0..1 (1,0,0,1,1); voice is ignored
  handctl release              end the override (relaxes)
  handctl arm | disarm         number words move the hand | are ignored; arm also ends an emergency stop
  handctl stop                 emergency stop: relax every finger and latch until `handctl arm`
  handctl clear-fault | thermal | history | ping
  handctl enroll               guided enrollment through the daemon's microphone: say each word when asked
                               (--words, --takes, --free-speech), then talk freely for a few seconds
  handctl enroll --status | --reset   the enrollment in use | delete it (the general model alone)
  handctl owner-only on|off    accept commands only in the enrolled wearer's voice

The socket is --socket, else $HANDD_SOCKET, else /run/handd/control.sock. Using it needs membership in the
group handd (or root).

exit codes:
  0  done
  1  the daemon refused the request; its reason is printed
  2  usage error (unknown command, a malformed POSE, an option out of range)
  3  the daemon is not reachable: no socket (or the path is not one), nobody listening, no reply, or it
     went away
  4  permission denied: the socket's file mode, or the daemon's check of who you are
  5  the daemon's reply is not the control protocol
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import re
import shutil
import socket
import stat
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any, TextIO

from handd.errors import ControlError
from handd.ops.control import (
    ENROLL_MAX_FREE_SPEECH_S,
    ENROLL_MAX_WORDS,
    ENROLL_TAKES,
    HISTORY_MAX,
    WORD_PATTERN,
    parse_pose,
)
from handd.vocabulary import FINGERS

DEFAULT_SOCKET = "/run/handd/control.sock"
EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3
EXIT_PERMISSION = 4
EXIT_PROTOCOL = 5
PERMISSION_HINT = "join the group handd (sudo usermod -aG handd $USER, then log in again) or use sudo"
REDRAW_EVERY_S = 0.1
NEGATIVE_POSE = re.compile(r"-[0-9.][0-9.,eE+-]*")
MAX_REPLY_BYTES = 1 << 20
"""A reply or record line longer than this is not the protocol (a status is a few kB): never buffered on."""
WIDTH = 110
"""Columns of the human-readable output when it does not go to a terminal."""
MIN_WIDTH = 40


class CtlError(Exception):
    """Why handctl gives up, with the exit code that says so."""

    def __init__(self, exit_code: int, message: str) -> None:
        self.exit_code = exit_code
        super().__init__(message)


# ----------------------------------------------------------------------------------------------- talking


class Connection:
    """One connection to the control socket: NDJSON requests out, replies and records in."""

    def __init__(self, path: str, timeout_s: float) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        try:
            self.sock.connect(path)
        except OSError as error:
            self.sock.close()
            raise connect_error(path, error) from None
        self._buffer = b""

    def send(self, request: dict[str, Any]) -> None:
        # A refused peer may be answered and closed on before its request is out: read the answer anyway.
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            self.sock.sendall(json.dumps(request).encode() + b"\n")

    def receive(self) -> dict[str, Any] | None:
        """The next JSON line; None on a timeout (the socket's); CtlError when the daemon went away."""
        while b"\n" not in self._buffer:
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                return None
            except OSError as error:
                raise CtlError(EXIT_UNREACHABLE, f"lost the connection to handd: {error.strerror}") from None
            if not chunk:
                raise CtlError(EXIT_UNREACHABLE, "handd closed the connection")
            self._buffer += chunk
            if b"\n" not in self._buffer and len(self._buffer) > MAX_REPLY_BYTES:
                raise CtlError(
                    EXIT_PROTOCOL,
                    f"handd sent more than {MAX_REPLY_BYTES} bytes without a line end: {self._buffer[:40]!r}",
                )
        line, self._buffer = self._buffer.split(b"\n", 1)
        try:
            reply = json.loads(line)
        except (ValueError, RecursionError):  # RecursionError: arrays nested thousands deep
            raise CtlError(EXIT_PROTOCOL, f"handd sent something that is not JSON: {line[:80]!r}") from None
        if not isinstance(reply, dict):
            raise CtlError(EXIT_PROTOCOL, f"handd sent {type(reply).__name__}, not an object")
        return reply

    def ask(self, request: dict[str, Any]) -> dict[str, Any]:
        """Send one request; its reply when ok, CtlError with the daemon's reason when refused."""
        self.send(request)
        reply = self.receive()
        if reply is None:
            raise CtlError(EXIT_UNREACHABLE, f"no reply from handd on {self.path}")
        return check_reply(reply, str(request.get("op", "")))

    def close(self) -> None:
        self.sock.close()


def connect_error(path: str, error: OSError) -> CtlError:
    """A connect() failure as a person reads it, and the exit code for scripts."""
    if error.errno in (errno.EACCES, errno.EPERM):
        return CtlError(EXIT_PERMISSION, f"permission denied on {path}: {PERMISSION_HINT}")
    if error.errno == errno.ENOENT:
        return CtlError(
            EXIT_UNREACHABLE, f"no control socket at {path}: is handd running? (systemctl status handd)"
        )
    if error.errno in (errno.ECONNREFUSED, errno.ENOTSOCK):
        kind = _file_kind(path)
        if kind != "socket":
            return CtlError(EXIT_UNREACHABLE, f"{path} is {kind}, not handd's control socket: check --socket")
        return CtlError(EXIT_UNREACHABLE, f"nobody is listening on {path}: handd is not running")
    if isinstance(error, TimeoutError):
        return CtlError(EXIT_UNREACHABLE, f"handd did not accept the connection on {path}")
    return CtlError(EXIT_UNREACHABLE, f"cannot connect to {path}: {error.strerror or error}")


def _file_kind(path: str) -> str:
    """What is at ``path``, for a message: ``socket``, ``a regular file``, ``a directory``, ..."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return "socket"  # gone since the connect, or not ours to see: say no more than connect() did
    if stat.S_ISSOCK(mode):
        return "socket"
    if stat.S_ISDIR(mode):
        return "a directory"
    return "a regular file" if stat.S_ISREG(mode) else "a special file"


def check_reply(reply: dict[str, Any], op: str = "the request") -> dict[str, Any]:
    """The reply when ok; else CtlError, one line naming the request and the daemon's reason."""
    ok = reply.get("ok")
    if ok is True:
        return reply
    if ok is not False:
        raise CtlError(EXIT_PROTOCOL, f"handd's reply has no ok field: {json.dumps(reply)[:120]}")
    code = str(reply.get("error", "error"))
    message = _reason(op, reply.get("message") or code.replace("_", " "))
    command = op.replace("_", "-")
    if code == "permission_denied":
        raise CtlError(EXIT_PERMISSION, f"handd refused: {message}: {PERMISSION_HINT}")
    if code == "internal_error":
        raise CtlError(EXIT_REFUSED, f"handd failed on {command}: {message} (journalctl -u handd has more)")
    # The protocol's error code stays in the line for scripts (`too_many_clients`, `bad_args`), except the
    # plain `refused`, which the words already say.
    because = "" if code == "refused" else f" ({code})"
    raise CtlError(EXIT_REFUSED, f"handd refused {command}{because}: {message}")


def _reason(op: str, message: Any) -> str:
    """The daemon's reason without the op it repeats (``override refused: stopped``: ``stopped``)."""
    text = message if isinstance(message, str) else _compact(message, 100)
    for prefix in (f"{op} refused: ", f"{op}: "):
        if op and text.startswith(prefix) and len(text) > len(prefix):
            return text[len(prefix) :]
    return text or "no reason given"


def parse_pose_arg(text: str) -> str | list[float]:
    """POSE on the command line: a word (``three``) or five comma-separated numbers (``1,0,0,1,1``)."""
    text = text.strip()
    if "," not in text and not text[:1].isdigit():
        value: Any = text
    else:
        try:
            value = [float(part) for part in text.split(",")]
        except ValueError:
            raise CtlError(EXIT_USAGE, f"POSE {text!r}: numbers must look like 1,0,0,0.5,1") from None
    try:
        pose = parse_pose(value)
    except ControlError as error:
        raise CtlError(EXIT_USAGE, f"POSE {text!r}: {error}") from None
    return pose if isinstance(pose, str) else list(pose)


# ----------------------------------------------------------------------------------------------- display


def _bar(fraction: float, width: int, unicode: bool) -> str:
    fraction = min(max(fraction, 0.0), 1.0) if math.isfinite(fraction) else 0.0
    full = round(fraction * width)
    on, off = ("█", "·") if unicode else ("#", ".")
    return on * full + off * (width - full)


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _first(mapping: dict[str, Any], *keys: str) -> Any:
    for key in keys:
        if key in mapping:
            return mapping[key]
    return None


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    days, seconds = divmod(seconds, 86400)
    hours, seconds = divmod(seconds, 3600)
    minutes, seconds = divmod(seconds, 60)
    if days:
        return f"{days}d {hours:02d}h {minutes:02d}m"
    if hours:
        return f"{hours}h {minutes:02d}m {seconds:02d}s"
    return f"{minutes}m {seconds:02d}s" if minutes else f"{seconds}s"


def _compact(value: Any, limit: int = 100) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str, separators=(",", ":"))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _word(entry: Any) -> str:
    if not isinstance(entry, dict):
        return _compact(entry, 30)
    word = str(entry.get("word", "?"))
    confidence = _number(entry.get("confidence"))
    return f"{word} {confidence:.0%}" if confidence is not None else word


SHOWN = {"state", "pose", "last_command", "history", "channels", "counters", "uptime_s", "model", "audio_t"}


def format_status(status: dict[str, Any], unicode: bool = True, width: int = WIDTH) -> str:
    """The status object for a person. Every key is shown; the known ones laid out, the rest as
    ``key value`` pairs wrapped at ``width`` columns."""
    lines = []
    head = [f"handd: {status.get('state', '?')}"]
    if status.get("model"):
        head.append(f"model {status['model']}")
    uptime = _number(status.get("uptime_s"))
    if uptime is not None:
        head.append(f"up {_duration(uptime)}")
    audio_t = _number(status.get("audio_t"))
    if audio_t is not None:
        head.append(f"stream {audio_t:.1f} s")
    lines.append("   ".join(head))

    pose = status.get("pose")
    if isinstance(pose, list | tuple) and pose:
        for i, value in enumerate(pose):
            name = FINGERS[i] if i < len(FINGERS) else f"finger {i}"
            number = _number(value)
            label = "pose" if i == 0 else ""
            if number is None:
                lines.append(f"{label:<9}{name:<7} {_compact(value, 20)}")
            else:
                lines.append(f"{label:<9}{name:<7} {_bar(number, 10, unicode)} {number:4.0%}")
    elif "pose" in status:
        lines.append(f"{'pose':<9}{_compact(pose)}")

    last = status.get("last_command")
    if isinstance(last, dict):
        at = _number(last.get("audio_t"))
        lines.append(f"{'last':<9}{_word(last)}" + (f" at {at:.1f} s" if at is not None else ""))
    elif "last_command" in status:
        lines.append(f"{'last':<9}{'-' if last is None else _compact(last)}")

    history = status.get("history")
    if isinstance(history, list) and history:
        heard = [_word(entry) for entry in history[-8:]]
        while len(heard) > 1 and 9 + len(", ".join(heard)) + len("  (newest last)") > width:
            heard.pop(0)  # the oldest go first: the line fits, and no word is cut
        lines.append(f"{'heard':<9}" + ", ".join(heard) + "  (newest last)")

    channels = status.get("channels")
    if isinstance(channels, list) and channels:
        lines.append(f"{'channel':<9}{'finger':<8}{'code':>6}{'volts':>9}  temperature")
        for channel in channels:
            lines.append(_format_channel(channel, unicode))

    for key, value in status.items():
        if key == "counters" or key not in SHOWN:
            lines.extend(_labelled(key, value, width))
    return "\n".join(lines)


UNITS = (("_dbfs", "dBFS"), ("_ms", "ms"), ("_hz", "Hz"), ("_s", "s"), ("_c", "°C"), ("_v", "V"))
"""Key suffixes that name a unit (STYLE.md: units live in names): shown after the value, not in the label."""


def _plain(value: Any, limit: int = 40) -> str:
    """A value as words: ``None`` as ``-``, booleans as yes/no, a list of numbers space-separated (of
    strings, ``; ``-separated), anything else as compact JSON."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list) and all(
        item is None or isinstance(item, str | int | float | bool) for item in value
    ):
        separator = "; " if any(isinstance(item, str) for item in value) else " "
        return _compact(separator.join(_plain(item, limit) for item in value) or "none", limit)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return _compact(value, limit)


def _named(key: Any, value: Any, limit: int = 40) -> tuple[str, str]:
    """A key as words and its value, the key's unit suffix moved after the value (``stall_s`` 2.0:
    ``stall``, ``2.0 s``)."""
    name = str(key)
    for suffix, unit in UNITS:
        if name.endswith(suffix) and len(name) > len(suffix) and _number(value) is not None:
            return name.removesuffix(suffix).replace("_", " "), f"{_plain(value, limit)} {unit}"
    return name.replace("_", " "), _plain(value, limit)


def _labelled(label: str, value: Any, width: int = WIDTH) -> list[str]:
    """``label`` (underscores as spaces) and a value, a space apart however long the label; a mapping as
    ``key value`` pairs wrapped under the value, a pair never split across lines; ``None`` as ``-``."""
    if not isinstance(value, dict):
        name, text = _named(label, value, 100)
        return [f"{name:<8} {text}"]
    head = f"{label.replace('_', ' '):<8} "
    # a value may take a whole line (a device's name, the candidates, an error): cut only beyond that
    room = max(width - len(head) - 1, 40)
    parts = [" ".join(_named(key, item, room - len(str(key)))) for key, item in value.items()] or ["-"]
    lines: list[str] = []
    for i, part in enumerate(parts):
        piece = part + ("," if i < len(parts) - 1 else "")
        if lines and len(lines[-1]) + 1 + len(piece) <= width - len(head):
            lines[-1] += " " + piece
        else:
            lines.append(piece)
    return [f"{head if i == 0 else '':<{len(head)}}{line}" for i, line in enumerate(lines)]


def _format_channel(channel: Any, unicode: bool) -> str:
    if not isinstance(channel, dict):
        return f"{'':<9}{_compact(channel)}"
    name = str(_first(channel, "name", "channel") or "?")
    finger = str(channel.get("finger") or "-")
    code = _first(channel, "code")
    volts = _number(_first(channel, "volts", "out_v"))
    temp = _number(_first(channel, "temp_c", "temperature_c"))
    limit = _number(_first(channel, "limit_c", "temp_limit_c")) or 80.0
    ambient = _number(channel.get("ambient_c")) or 25.0
    code_text = str(code) if isinstance(code, int) else "-"
    volts_text = f"{volts:.2f} V" if volts is not None else "-"
    text = f"{name:<9}{finger:<8}{code_text:>6}{volts_text:>9}  "
    if temp is not None:
        span = max(limit - ambient, 1.0)
        text += f"{temp:5.1f} °C {_bar((temp - ambient) / span, 8, unicode)} limit {limit:.0f} °C"
    else:
        text += "-"
    flags = [flag.replace("cutback", "cut back") for flag in ("cutback", "cooldown") if channel.get(flag)]
    return text + (f"  {', '.join(flags)}" if flags else "")


def _event_line(record: dict[str, Any]) -> str:
    event = str(record.get("event"))
    if event == "utterance":
        heard = f"heard {record.get('label', '?')}"
        confidence = _number(record.get("confidence"))
        if confidence is not None:
            heard += f" {confidence:.0%}"
        if record.get("word"):
            return f"{heard} -> {record['word']}"
        return heard + (f", rejected ({record['rejected']})" if record.get("rejected") else "")
    if event == "command":
        return f"command {_word(record)}" + (f" ({record['state']})" if record.get("state") else "")
    if event == "gesture":
        pose = record.get("pose")
        shown = _plain(pose) if isinstance(pose, list) else "?"
        return f"gesture {record.get('word', '?')}: pose {shown}" + (
            f" ({record['state']})" if record.get("state") else ""
        )
    if event == "control":
        return f"handctl {str(record.get('op', '?')).replace('_', '-')}: now {record.get('state', '?')}"
    if event == "refused":
        op = str(record.get("op", "?"))
        return f"refused {op.replace('_', '-')}: {_reason(op, record.get('reason'))}"
    details = [
        " ".join(_named(k, v, 30)) for k, v in record.items() if k not in ("event", "audio_t", "ts", "level")
    ]
    return _compact(" ".join([event.replace("_", " "), ", ".join(details)]).rstrip(), 100)


QUIET_IN_VIEW = ("control_request", "control_watch")
"""Records the live view's recent list leaves out: who asked, once per request; what the request did is
there already (``control``, ``refused``, ``gesture``), and `handctl watch --json` has every record."""


class LiveView:
    """What `handctl watch` shows on a terminal: the last status snapshot, updated by each record."""

    def __init__(self, unicode: bool = True, width: int = WIDTH) -> None:
        self.status: dict[str, Any] = {}
        self.events: list[str] = []
        self.dropped = 0
        self.unicode = unicode
        self.width = width
        self.volts_per_code: dict[str, float] = {}

    def update(self, record: dict[str, Any]) -> None:
        event = record.get("event")
        if event == "status" and isinstance(record.get("status"), dict):
            self.status = dict(record["status"])
            for channel in self._channels():
                self._learn_scale(channel)
            return
        if event == "command":
            entry = {k: record[k] for k in ("word", "confidence", "audio_t") if k in record}
            self.status["last_command"] = entry
            history = self.status.get("history")
            self.status["history"] = [*(history if isinstance(history, list) else []), entry][-10:]
        elif event == "gesture" and isinstance(record.get("pose"), list):
            self.status["pose"] = record["pose"]
        elif event == "dac":
            self._update_channel(record)
        elif event == "watch_dropped":
            self.dropped = int(_number(record.get("dropped_total")) or self.dropped + 1)
        if isinstance(record.get("state"), str) and event in (
            "gesture",
            "state",
            "control",
            "fault",
            "refused",
        ):
            self.status["state"] = record["state"]
        if event not in ("dac", "status", "watch_dropped", *QUIET_IN_VIEW):
            at = _number(record.get("audio_t"))
            self.events.append((f"{at:8.1f} " if at is not None else " " * 9) + _event_line(record))
            self.events = self.events[-6:]

    def _channels(self) -> list[dict[str, Any]]:
        channels = self.status.get("channels")
        return [c for c in channels if isinstance(c, dict)] if isinstance(channels, list) else []

    def _learn_scale(self, channel: dict[str, Any]) -> None:
        """Volts per DAC code of a channel (its full scale / 65535), from a row that has both."""
        code, volts = channel.get("code"), _number(_first(channel, "volts", "out_v"))
        if isinstance(code, int) and not isinstance(code, bool) and code > 0 and volts is not None:
            self.volts_per_code[str(_first(channel, "name", "channel"))] = volts / code

    def _update_channel(self, record: dict[str, Any]) -> None:
        """A latched DAC code: the channel's code, its volts (from the scale seen, else ``-`` until the next
        snapshot: a code beside another code's volts reads as a contradiction) and the actuator's codes."""
        name, code = record.get("channel"), record.get("code")
        if not isinstance(code, int) or isinstance(code, bool):
            return
        actuator = self.status.get("actuator")
        codes = actuator.get("codes") if isinstance(actuator, dict) else None
        if isinstance(codes, list) and isinstance(name, str) and len(name) == 1:
            index = ord(name) - ord("A")
            if 0 <= index < len(codes):
                codes[index] = code
        for channel in self._channels():
            if _first(channel, "name", "channel") == name:
                self._learn_scale(channel)
                channel["code"] = code
                scale = self.volts_per_code.get(str(name))
                volts = 0.0 if code == 0 else round(code * scale, 3) if scale is not None else None
                channel["out_v" if "out_v" in channel and "volts" not in channel else "volts"] = volts

    def render(self) -> str:
        """The frame, every line cut to the terminal's width: a line the terminal wrapped would push the
        frame down at each redraw."""
        text = format_status(self.status, self.unicode, self.width) if self.status else "waiting for handd..."
        if self.events:
            text += "\nrecent\n" + "\n".join(f"  {line}" for line in self.events)
        if self.dropped:
            text += f"\n({self.dropped} records dropped: this terminal did not keep up)"
        text += "\n\nCtrl-C to leave"
        return "\n".join(line[: self.width] for line in text.split("\n"))


def _width(out: TextIO) -> int:
    """Columns to lay the output out in: the terminal's (COLUMNS, else its size), WIDTH when not on one."""
    if not out.isatty():
        return WIDTH
    return max(shutil.get_terminal_size((WIDTH, 24)).columns, MIN_WIDTH)


def _unicode_ok(stream: TextIO) -> bool:
    return (getattr(stream, "encoding", "") or "").lower().replace("-", "") in ("utf8", "utf_8")


# ----------------------------------------------------------------------------------------------- commands


def _cmd_status(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    status = connection.ask({"op": "status"}).get("status")
    if not isinstance(status, dict):
        raise CtlError(EXIT_PROTOCOL, "handd's status reply has no status object")
    if args.json:
        print(json.dumps(status, separators=(",", ":")), file=out)
    else:
        print(format_status(status, _unicode_ok(out), _width(out)), file=out)
    return EXIT_OK


def _cmd_watch(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    connection.ask({"op": "watch"})
    live = out.isatty() and not args.json
    records = _records(connection)
    if not live:
        for record in records:
            if record is not None:
                print(json.dumps(record, separators=(",", ":")), file=out, flush=True)
        return EXIT_OK
    view = LiveView(_unicode_ok(out), _width(out))
    connection.sock.settimeout(REDRAW_EVERY_S)
    out.write("\x1b[?25l")  # hide the cursor while redrawing
    try:
        drawn_at, dirty = 0.0, True
        for record in records:
            if record is not None:
                view.update(record)
                dirty = True
            now = time.monotonic()
            if dirty and now - drawn_at >= REDRAW_EVERY_S:
                # home, then each line cleared to its end, then the rest of the screen cleared
                frame = view.render().replace("\n", "\x1b[K\n")
                out.write(f"\x1b[H{frame}\x1b[K\x1b[J")
                out.flush()
                drawn_at, dirty = now, False
    finally:
        out.write("\x1b[?25h\n")
        out.flush()
    return EXIT_OK


def _records(connection: Connection) -> Iterator[dict[str, Any] | None]:
    """Records until the daemon goes away (CtlError); None when a read timed out (time to redraw)."""
    while True:
        yield connection.receive()


def _cmd_override(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    pose = parse_pose_arg(args.pose)
    return _report(connection.ask({"op": "override", "pose": pose}), "override", out)


def _simple(op: str) -> Any:
    def command(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
        return _report(connection.ask({"op": op}), op, out)

    return command


def _report(reply: dict[str, Any], op: str, out: TextIO) -> int:
    state = reply.get("state")
    pose = reply.get("pose")
    text = f"{op}: ok"
    if state is not None:
        text += f", state {state}"
    if isinstance(pose, list):
        text += ", pose " + " ".join(
            f"{FINGERS[i] if i < len(FINGERS) else i}={_compact(p, 6)}" for i, p in enumerate(pose)
        )
    if op == "stop":
        text += " (latched: `handctl arm` resumes)"
    print(text, file=out)
    return EXIT_OK


def _cmd_thermal(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    reply = connection.ask({"op": "thermal"})
    channels = reply.get("channels")
    if not isinstance(channels, list):
        raise CtlError(EXIT_PROTOCOL, "handd's thermal reply has no channels list")
    if args.json:
        print(json.dumps({k: v for k, v in reply.items() if k != "ok"}, separators=(",", ":")), file=out)
    else:
        print(format_status({"channels": channels}, _unicode_ok(out)).split("\n", 1)[-1], file=out)
    return EXIT_OK


def _cmd_history(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    reply = connection.ask({"op": "history", "n": args.n})
    history = reply.get("history")
    if not isinstance(history, list):
        raise CtlError(EXIT_PROTOCOL, "handd's history reply has no history list")
    history = history[-args.n :]  # the daemon may send more than asked (handd 0.1 sent all it kept)
    if args.json:
        print(json.dumps(history, separators=(",", ":")), file=out)
        return EXIT_OK
    if not history:
        print("(nothing heard yet)", file=out)
    for entry in history:
        at = _number(entry.get("audio_t")) if isinstance(entry, dict) else None
        print((f"{at:9.1f} s  " if at is not None else "") + _word(entry), file=out)
    return EXIT_OK


def _cmd_ping(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    connection.ask({"op": "ping"})
    print("pong", file=out)
    return EXIT_OK


def _cmd_owner_only(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    reply = connection.ask({"op": "owner_only", "on": args.state == "on"})
    print(f"owner-only: {'on' if reply.get('owner_only') else 'off'}", file=out)
    return EXIT_OK


def _cmd_enroll(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    if args.status:
        reply = connection.ask({"op": "enroll", "action": "status"})
        enrollment = reply.get("enrollment")
        if not isinstance(enrollment, dict):
            raise CtlError(EXIT_PROTOCOL, "handd's enroll status reply has no enrollment object")
        if args.json:
            print(json.dumps(enrollment, separators=(",", ":")), file=out)
        else:
            print(format_enrollment(enrollment), file=out)
        return EXIT_OK
    if args.reset:
        reply = connection.ask({"op": "enroll", "action": "reset"})
        print("enrollment removed" if reply.get("removed") else "there was no enrollment", file=out)
        return EXIT_OK
    return guided_enrollment(connection, args, out)


def format_enrollment(enrollment: dict[str, Any]) -> str:
    """``handctl enroll --status`` for a person: one ``label value`` line each, the values in one column."""
    if not enrollment.get("active"):
        text = "no enrollment: the general model alone"
        if enrollment.get("problem"):
            text += f" ({enrollment['problem']})"
        return text + f"\n{'owner-only':<13}{_plain(enrollment.get('owner_only', 'off'), 100)}"
    encoder = enrollment.get("voice_encoder")
    voice = f"profile ({encoder})" if enrollment.get("voice_profile") else "no profile"
    rows = [
        ("takes", _takes(enrollment.get("words"))),
        ("voice", voice),
        ("owner-only", _plain(enrollment.get("owner_only", "off"), 100)),
        *(
            [("other voices", _plain(enrollment["other_voice"], 100))]
            if enrollment.get("other_voice")
            else []
        ),
        ("file", _plain(enrollment.get("file"), 200)),
    ]
    head = (
        f"enrollment active for model {enrollment.get('model', '?')}, made {enrollment.get('created', '?')}"
    )
    return "\n".join([head, *(f"{label:<13}{value}" for label, value in rows)])


def _takes(words: Any) -> str:
    """``{"one": 3, "two": 5}`` as ``one 3, two 5``."""
    if not isinstance(words, dict):
        return _plain(words, 100)
    return ", ".join(f"{word} {_plain(n)}" for word, n in words.items()) or "none"


def guided_enrollment(connection: Connection, args: argparse.Namespace, out: TextIO) -> int:
    """Start a guided enrollment and follow it: prompts, the level meter, each take's verdict."""
    watch = Connection(connection.path, connection.sock.gettimeout() or 5.0)
    try:
        watch.ask({"op": "watch"})  # subscribed before the start, so no prompt is missed
        request: dict[str, Any] = {"op": "enroll", "action": "start"}
        if args.words:
            request["words"] = args.words
        if args.takes is not None:
            request["takes"] = args.takes
        if args.free_speech is not None:
            request["free_speech_s"] = args.free_speech
        connection.ask(request)
        print("enrolling: the hand stays relaxed and disarmed until this ends (Ctrl-C cancels)", file=out)
        watch.sock.settimeout(args.enroll_timeout)
        try:
            return _follow_enrollment(watch, out)
        except KeyboardInterrupt:
            with contextlib.suppress(CtlError):
                connection.ask({"op": "enroll", "action": "cancel"})
            print("\nenrollment cancelled: the previous enrollment stays in use", file=out)
            return EXIT_REFUSED
    finally:
        watch.close()


REASONS = {
    "clipped": "clipped: speak a little further from the microphone",
    "too_quiet": "too quiet: speak up or come closer",
    "cut_off": "cut off: say the word on its own, with a short pause around it",
    "other_word": "that sounded like another word",
}


def _follow_enrollment(watch: Connection, out: TextIO) -> int:
    live = out.isatty()
    while True:
        record = watch.receive()
        if record is None:
            raise CtlError(EXIT_UNREACHABLE, "handd stopped sending enrollment progress")
        event = record.get("event")
        if event == "enroll_level":
            if live:
                level = _number(record.get("level_dbfs")) or -90.0
                bar = _bar((level + 60.0) / 60.0, 30, _unicode_ok(out))
                out.write(f"\r  level {bar} {level:6.1f} dBFS")
                out.flush()
            continue
        if live:
            out.write("\r" + " " * 60 + "\r")
        if event == "enroll_prompt":
            if record.get("word"):
                print(
                    f'say "{record["word"]}"  (take {record.get("take")} of {record.get("takes")})', file=out
                )
            else:
                print(
                    f"now talk freely for {_number(record.get('free_speech_s')) or 0:g} seconds "
                    "(anything but the command words)",
                    file=out,
                )
        elif event == "enroll_take":
            heard = f"heard {_plain(record.get('heard'))} {(_number(record.get('confidence')) or 0.0):.0%}"
            peak = _number(record.get("level_dbfs"))
            loudness = f"peak {peak:.1f} dBFS" if peak is not None else "peak -"
            if record.get("accepted"):
                print(f"  ok ({heard}, {loudness})", file=out)
            else:
                reason = str(record.get("reason") or "not accepted")
                print(f"  again: {REASONS.get(reason, reason)} ({heard}, {loudness})", file=out)
        elif event == "enroll_skipped":
            print(f"  {record.get('word')}: too few good takes; it keeps the general model", file=out)
        elif event == "enroll_free_speech":
            seconds, needed = _number(record.get("seconds")), _number(record.get("needed"))
            if seconds is not None and needed is not None:
                print(f"  free speech {seconds:.1f} of {needed:g} s", file=out)
        elif event == "enroll_done":
            text = f"enrollment saved to {record.get('file')}: takes {_takes(record.get('words'))}"
            skipped = record.get("skipped")
            if isinstance(skipped, list) and skipped:
                text += f"; {', '.join(map(str, skipped))} kept the general model"
            print(text, file=out)
            return EXIT_OK
        elif event in ("enroll_failed", "enroll_cancelled"):
            why = record.get("message") or ("cancelled" if event == "enroll_cancelled" else "no reason given")
            print(f"enrollment {event.removeprefix('enroll_')}: {why}", file=out)
            return EXIT_REFUSED
        elif event == "stopped":
            raise CtlError(EXIT_UNREACHABLE, "handd stopped during the enrollment")


def _bounded(kind: type, low: float, high: float, what: str) -> Any:
    """An argparse type: a number of ``kind`` in [low, high] (a usage error, exit 2, names the range)."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"{text} is outside {low:g}..{high:g}")
        return value

    return parse


def _enroll_words(text: str) -> list[str]:
    """``--words one,two``: 1..16 lowercase words, as the control protocol takes them."""
    words = [word.strip() for word in text.split(",") if word.strip()]
    bad = [word for word in words if not WORD_PATTERN.fullmatch(word)]
    if bad:
        raise argparse.ArgumentTypeError(f"{bad[0]!r} is not a lowercase word")
    if not 1 <= len(words) <= ENROLL_MAX_WORDS:
        raise argparse.ArgumentTypeError(f"give 1..{ENROLL_MAX_WORDS} words, comma-separated")
    return words


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="handctl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--socket", default=None, help=f"control socket (default $HANDD_SOCKET, else {DEFAULT_SOCKET})"
    )
    parser.add_argument(
        "--timeout",
        type=_bounded(float, 0.001, 86400.0, "a number of seconds"),
        default=5.0,
        help="seconds to wait for a reply (default 5)",
    )
    sub = parser.add_subparsers(metavar="COMMAND")

    status = sub.add_parser("status", help="state, pose, channels, last words, counters")
    status.add_argument("--json", action="store_true", help="the daemon's status object as one JSON line")
    status.set_defaults(func=_cmd_status)
    watch = sub.add_parser("watch", help="live view (JSON lines when not on a terminal)")
    watch.add_argument("--json", action="store_true", help="JSON lines even on a terminal")
    watch.set_defaults(func=_cmd_watch)
    override = sub.add_parser("override", help="hold a pose: a word (three) or five numbers (1,0,0,1,1)")
    override.add_argument("pose", metavar="POSE")
    override.set_defaults(func=_cmd_override)
    for name, op, text in (
        ("release", "release", "end the override"),
        ("arm", "arm", "number words move the hand; ends an emergency stop"),
        ("disarm", "disarm", "number words are ignored"),
        ("stop", "stop", "emergency stop: relax and latch until arm"),
        ("clear-fault", "clear_fault", "after a hardware fault: back to disarmed"),
    ):
        sub.add_parser(name, help=text).set_defaults(func=_simple(op))
    thermal = sub.add_parser("thermal", help="per-channel temperature estimates")
    thermal.add_argument("--json", action="store_true")
    thermal.set_defaults(func=_cmd_thermal)
    history = sub.add_parser("history", help="the last words heard")
    history.add_argument(
        "-n",
        type=_bounded(int, 1, HISTORY_MAX, "a whole number"),
        default=10,
        help="how many (1..100, default 10)",
    )
    history.add_argument("--json", action="store_true")
    history.set_defaults(func=_cmd_history)
    sub.add_parser("ping", help="is handd there?").set_defaults(func=_cmd_ping)
    enroll = sub.add_parser("enroll", help="guided enrollment; --status, --reset")
    which = enroll.add_mutually_exclusive_group()
    which.add_argument("--status", action="store_true", help="the enrollment in use")
    which.add_argument("--reset", action="store_true", help="delete the enrollment")
    enroll.add_argument("--json", action="store_true", help="--status as one JSON line")
    enroll.add_argument(
        "--words",
        type=_enroll_words,
        default=None,
        help="comma-separated words to enroll (default: all)",
    )
    enroll.add_argument(
        "--takes",
        type=_bounded(int, *ENROLL_TAKES, "a whole number"),
        default=None,
        help="takes per word (3..20, default 5)",
    )
    enroll.add_argument(
        "--free-speech",
        type=_bounded(float, 0.0, ENROLL_MAX_FREE_SPEECH_S, "a number of seconds"),
        default=None,
        help="seconds of free speech (0..60)",
    )
    enroll.add_argument(
        "--enroll-timeout",
        type=_bounded(float, 0.001, 86400.0, "a number of seconds"),
        default=120.0,
        help="seconds without progress before giving up (default 120)",
    )
    enroll.set_defaults(func=_cmd_enroll)
    owner = sub.add_parser("owner-only", help="accept commands only in the enrolled wearer's voice")
    owner.add_argument("state", choices=("on", "off"))
    owner.set_defaults(func=_cmd_owner_only)
    return parser


def _pose_not_an_option(argv: Sequence[str]) -> list[str]:
    """``override -1,0,0,0,0`` as a POSE (out of range, said so), not as an unknown option: argparse
    takes a word starting with ``-`` for an option unless it is one plain negative number."""
    words = list(argv)
    for i, word in enumerate(words[:-1]):
        if word == "override" and (i == 0 or words[i - 1] not in ("--socket", "--timeout")):
            if NEGATIVE_POSE.fullmatch(words[i + 1]):
                words.insert(i + 1, "--")
            break
    return words


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(_pose_not_an_option(sys.argv[1:] if argv is None else argv))
    stream = out or sys.stdout
    if not hasattr(args, "func"):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    path = args.socket or os.environ.get("HANDD_SOCKET") or DEFAULT_SOCKET
    try:
        if args.func is _cmd_override:
            parse_pose_arg(args.pose)  # a usage error needs no daemon
        connection = Connection(path, args.timeout)
        try:
            return int(args.func(connection, args, stream))
        finally:
            connection.close()
    except CtlError as error:
        print(f"handctl: {error}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt:
        return EXIT_OK if args.func is _cmd_watch else 130
    except BrokenPipeError:  # `handctl watch | head`
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - so the interpreter's final flush is quiet
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
