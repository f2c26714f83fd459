"""LTC2605: 16-bit octal I2C DAC. Framing, the `I2CBus` protocol, the smbus2 bus, and a protocol-level fake.

Datasheet (LTC2605/LTC2615/LTC2625, "Write Word Protocol", Figure 2 and Table 1): after the 7-bit address
the master sends three bytes, ``[C3..C0 A3..A0] [D15..D8] [D7..D0]``: a 4-bit command, a 4-bit DAC address
(0x0-0x7 = DAC A-H, 0xF = all), then the code MSB first. Commands:

    0x0 write input register n         0x3 write to and update (power up) n
    0x1 update (power up) DAC n        0x4 power down n (output high impedance, pulled to ground by 90k)
    0x2 write input n, update all      0xF no operation

An update copies the input register into the DAC register (the output) and powers the channel up; power-down
leaves both registers as they were. The part answers its pin-strapped address (0x41 with CA0-CA2 floating)
and the global address 0x73. An SMBus word write sends its word little-endian, which puts the LSB first:
wrong for this part, so only raw I2C writes of the three bytes are used.
"""

from __future__ import annotations

import contextlib
import errno as errno_codes
import json
import os
import random
import threading
from collections.abc import Callable
from types import TracebackType
from typing import Any, Protocol

from handd.errors import I2CError
from handd.hand import i2c_node

DEFAULT_ADDRESS = 0x41
GLOBAL_ADDRESS = 0x73
# Datasheet Table 2 (Slave Address Map): CA2, CA1, CA0 each tied to GND, FLOAT or VCC select one of 27
# addresses, A6-A4 = 1..7 with A3-A2 = 0 and A1-A0 = 0..3, except 0x73, the global address all parts answer.
DEVICE_ADDRESSES: frozenset[int] = frozenset(
    high << 4 | low for high in range(1, 8) for low in range(4) if high << 4 | low != GLOBAL_ADDRESS
)
CHANNELS = "ABCDEFGH"
ALL = 0xF
CODE_MAX = 0xFFFF

WRITE_INPUT = 0x0
UPDATE = 0x1
WRITE_INPUT_UPDATE_ALL = 0x2
WRITE_UPDATE = 0x3
POWER_DOWN = 0x4
NO_OP = 0xF
COMMANDS = frozenset({WRITE_INPUT, UPDATE, WRITE_INPUT_UPDATE_ALL, WRITE_UPDATE, POWER_DOWN, NO_OP})

EREMOTEIO = errno_codes.EREMOTEIO  # 121: what Linux i2c adapters return for a missing ACK

Emit = Callable[[dict[str, Any]], None]


def frame(command: int, channel: int, code: int = 0) -> bytes:
    """The three bytes of one LTC2605 input word: ``[command << 4 | channel, code >> 8, code & 0xFF]``."""
    if command not in COMMANDS:
        raise ValueError(f"LTC2605 command 0x{command:x} is not one of {sorted(COMMANDS)}")
    if not (0 <= channel < len(CHANNELS) or channel == ALL):
        raise ValueError(f"LTC2605 channel {channel} is not 0..7 (A..H) or 0xF (all)")
    if not 0 <= code <= CODE_MAX:
        raise ValueError(f"LTC2605 code {code} is not 0..65535")
    return bytes((command << 4 | channel, code >> 8, code & 0xFF))


def decode(data: bytes) -> tuple[int, int, int]:
    """(command, channel, code) of a three-byte input word."""
    if len(data) != 3:
        raise ValueError(f"an LTC2605 input word is 3 bytes, got {len(data)}")
    return data[0] >> 4, data[0] & 0xF, data[1] << 8 | data[2]


class I2CBus(Protocol):
    """An I2C master.

    A bus may also have ``blocking = False`` (the fake does): its writes return at once, so the actuator calls
    them on the event loop instead of in a thread. Without the attribute a bus counts as blocking.
    """

    def write_block(self, address: int, command: int, data: bytes) -> None:
        """One I2C write transaction of ``[command, *data]`` to the 7-bit ``address``; I2CError on failure."""
        ...

    def close(self) -> None: ...


class SMBusI2C:
    """/dev/i2c-N through smbus2; raw I2C writes (``i2c_rdwr``), never SMBus word writes."""

    blocking = True

    def __init__(self, bus_number: int, address: int = DEFAULT_ADDRESS) -> None:
        import smbus2  # imported here: only the real hardware path needs it

        self.bus_number = bus_number
        self.address = address
        """The LTC2605 this bus is opened for: named in errors (the open itself addresses no device)."""
        self.path = i2c_node.node_path(bus_number)
        self._i2c_msg = smbus2.i2c_msg
        try:
            self._bus: Any = smbus2.SMBus(bus_number)
        except OSError as error:
            raise I2CError("open", address, error.errno, self._open_failure(error)) from error

    def _open_failure(self, error: OSError) -> str:
        reason = f"cannot open {self.path}: {error.strerror or error}"
        if error.errno == errno_codes.ENOENT:
            return f"{reason}; {i2c_node.missing_hint(self.path)}"
        if error.errno == errno_codes.EACCES:
            problem = i2c_node.access_problem(self.path)
            return f"{reason}; {problem}" if problem else reason
        if error.errno == errno_codes.EPERM:  # the device cgroup (systemd's DeviceAllow=) refuses the node
            return (
                f"{reason}; the unit does not allow it: DeviceAllow= must name {self.path} (the installer's "
                "drop-in /etc/systemd/system/handd.service.d/i2c-bus.conf; sudo make install)"
            )
        return reason

    def write_block(self, address: int, command: int, data: bytes) -> None:
        message = self._i2c_msg.write(address, bytes((command, *data)))
        try:
            self._bus.i2c_rdwr(message)
        except OSError as error:
            raise I2CError(
                "write", address, error.errno, f"/dev/i2c-{self.bus_number}: {error.strerror or error}"
            ) from error

    def close(self) -> None:
        self._bus.close()

    def __enter__(self) -> SMBusI2C:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class FakeLTC2605:
    """A bus with one LTC2605 on it, at the protocol level: it decodes every frame and keeps the registers.

    A transfer that a real part would not acknowledge (another address, not exactly three bytes, and, stricter
    than the part, a reserved command or DAC address) raises `I2CError` with errno 121, as a NACK does.
    Every value that reaches a DAC output is reported as ``{"event": "dac", "channel": "A".."H",
    "code": c, "audio_t": clock()}``: each channel a command names (or all, for 0xF), plus channels an
    update-all changes. Power-down reports code 0 with ``"power_down": True`` (the pin is pulled to ground).

    Fault injection: `fail_next(n)` fails the next n writes; ``fail_probability`` fails writes at random
    (seeded); `kill()` makes the part stop answering until `revive()`. A failed write changes nothing.

    ``record_path``: each ``dac`` record is also appended to this file as a JSON line, written at once
    (O_APPEND, unbuffered), so that a test can see the board's outputs when the daemon's stdout is
    unusable (``> /dev/full``, a closed pipe). A failed append is counted in ``record_errors``.
    """

    blocking = False  # in memory: the actuator calls it on the loop, which keeps replay deterministic

    def __init__(
        self,
        address: int = DEFAULT_ADDRESS,
        clock: Callable[[], float] = lambda: 0.0,
        emit: Emit | None = None,
        *,
        fail_probability: float = 0.0,
        seed: int = 0,
        record_path: str | None = None,
    ) -> None:
        self.address = address
        self.clock = clock
        self._emit: Emit = emit or (lambda record: None)
        self._record_fd: int | None = None
        self.record_errors = 0
        if record_path:
            try:
                self._record_fd = os.open(record_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC)
            except (OSError, ValueError) as error:  # ValueError: a NUL byte in the path
                raise I2CError(
                    "open",
                    address,
                    getattr(error, "errno", None),
                    f"cannot open the simulated board's record {record_path!r}",
                ) from error
        self.fail_probability = fail_probability
        self._random = random.Random(seed)
        self._fail_next = 0
        self._fail_errno = EREMOTEIO
        self._dead = False
        self._closed = False
        self._lock = threading.Lock()
        self.input_codes = [0] * len(CHANNELS)
        self.dac_codes = [0] * len(CHANNELS)  # power-on reset: zero scale
        self.powered = [True] * len(CHANNELS)
        self.frames: list[bytes] = []
        """Every three-byte word the part accepted, in order."""
        self.failed_writes = 0

    @property
    def outputs(self) -> list[int]:
        """What each output is driving: the DAC register, or 0 while powered down."""
        return [code if on else 0 for code, on in zip(self.dac_codes, self.powered, strict=True)]

    @property
    def dead(self) -> bool:
        return self._dead

    def fail_next(self, count: int, errno: int = EREMOTEIO) -> None:
        """The next ``count`` writes fail with ``errno``."""
        self._fail_next = count
        self._fail_errno = errno

    def kill(self) -> None:
        """The part stops acknowledging (unplugged, brown-out) until `revive`."""
        self._dead = True

    def revive(self) -> None:
        """The part answers again, with its registers as they were (it kept power)."""
        self._dead = False

    def write_block(self, address: int, command: int, data: bytes) -> None:
        with self._lock:
            word = bytes((command, *data))
            self._check(address, word)
            cmd, channel, code = decode(word)
            self.frames.append(word)
            self._execute(cmd, channel, code)

    def close(self) -> None:
        self._closed = True
        if self._record_fd is not None:
            fd, self._record_fd = self._record_fd, None
            with contextlib.suppress(OSError):
                os.close(fd)

    def emit(self, record: dict[str, Any]) -> None:
        """A ``dac`` record: to the record file first (it does not depend on the log), then the emitter."""
        if self._record_fd is not None:
            try:
                os.write(self._record_fd, (json.dumps(record) + "\n").encode())
            except OSError:
                self.record_errors += 1
        self._emit(record)

    def _nack(self, address: int, message: str, errno: int = EREMOTEIO) -> None:
        self.failed_writes += 1
        raise I2CError("write", address, errno, message)

    def _check(self, address: int, word: bytes) -> None:
        if self._closed:
            self._nack(address, "bus closed", errno_codes.EBADF)
        if address not in (self.address, GLOBAL_ADDRESS):
            self._nack(address, "no device answers (NACK)")
        if self._dead:
            self._nack(address, "device does not answer (NACK)")
        if self._fail_next > 0:
            self._fail_next -= 1
            self._nack(address, "injected failure", self._fail_errno)
        if self.fail_probability > 0.0 and self._random.random() < self.fail_probability:
            self._nack(address, "injected random failure", self._fail_errno)
        if len(word) != 3:
            self._nack(address, f"an input word is 3 bytes, got {len(word)} (NACK)")
        cmd, channel = word[0] >> 4, word[0] & 0xF
        if cmd not in COMMANDS:
            self._nack(address, f"reserved command 0x{cmd:x} (NACK)")
        if cmd != NO_OP and not (channel < len(CHANNELS) or channel == ALL):
            self._nack(address, f"reserved DAC address 0x{channel:x} (NACK)")

    def _execute(self, cmd: int, channel: int, code: int) -> None:
        named = range(len(CHANNELS)) if channel == ALL else (channel,)
        if cmd in (WRITE_INPUT, WRITE_INPUT_UPDATE_ALL, WRITE_UPDATE):
            for n in named:
                self.input_codes[n] = code
        if cmd in (UPDATE, WRITE_UPDATE):
            self._latch(named, named)
        elif cmd == WRITE_INPUT_UPDATE_ALL:
            self._latch(range(len(CHANNELS)), named)
        elif cmd == POWER_DOWN:
            for n in named:
                if self.powered[n]:
                    self.powered[n] = False
                    self.emit(
                        {
                            "event": "dac",
                            "channel": CHANNELS[n],
                            "code": 0,
                            "audio_t": self.clock(),
                            "power_down": True,
                        }
                    )

    def _latch(self, channels: range | tuple[int, ...], named: range | tuple[int, ...]) -> None:
        for n in channels:
            before = self.outputs[n]
            self.dac_codes[n] = self.input_codes[n]
            self.powered[n] = True
            if n in named or self.outputs[n] != before:
                self.emit(
                    {
                        "event": "dac",
                        "channel": CHANNELS[n],
                        "code": self.dac_codes[n],
                        "audio_t": self.clock(),
                    }
                )
