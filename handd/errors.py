"""One error hierarchy for handd.

    HanddError                      root: every error handd raises on purpose
    +-- ConfigError                 bad YAML or a value out of range (key_path, value, allowed)
    +-- AudioError                  a WAV that is missing, empty, corrupt or not audio (path)
    +-- ModelError                  a model or sidecar that is missing, corrupt or disagrees (path)
    +-- EnrollmentError             an enrollment that is corrupt, of another format or another model (path)
    +-- DeviceError                 hardware trouble
    |   +-- CaptureError            the microphone vanished or cannot be opened (device)
    |   +-- I2CError                a failed I2C transfer (errno, address, step)
    |   +-- BusLockError            another daemon holds the DAC board's bus lock (path, holder pid)
    +-- ControlError                a control request refused or malformed (code)
    +-- TrainingError               bad training data or settings (path)

Every error carries ``code``, a stable short string that logs and the control socket use.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any


class HanddError(Exception):
    """Root of every error handd raises on purpose."""

    code = "handd_error"

    def context(self) -> dict[str, Any]:
        """What a log record or a control reply shows beside the message."""
        return {"error": self.code, "message": str(self)}


class ConfigError(HanddError):
    """A configuration file that cannot be used; names the key path, the value and what is allowed."""

    code = "config_error"

    def __init__(self, key_path: str, message: str, value: Any = None) -> None:
        self.key_path = key_path
        self.message = message
        self.value = value
        super().__init__(f"{key_path}: {message}" if key_path else message)

    def context(self) -> dict[str, Any]:
        return {**super().context(), "key_path": self.key_path}


class AudioError(HanddError):
    """An audio file that cannot be read as speech."""

    code = "audio_error"

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}")

    def context(self) -> dict[str, Any]:
        return {**super().context(), "file": self.path}


class ModelError(HanddError):
    """A model file or sidecar that is missing, corrupt, or disagrees with the other or with the code."""

    code = "model_error"

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}")

    def context(self) -> dict[str, Any]:
        return {**super().context(), "file": self.path}


class EnrollmentError(HanddError):
    """An enrollment file that cannot be used: missing, corrupt, another format, made for another model."""

    code = "enrollment_error"

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}")

    def context(self) -> dict[str, Any]:
        return {**super().context(), "file": self.path}


class DeviceError(HanddError):
    """Hardware trouble: the microphone or the I2C bus."""

    code = "device_error"


class CaptureError(DeviceError):
    """The capture device cannot be opened or went away."""

    code = "capture_error"

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        super().__init__(f"audio device {device!r}: {message}")


class I2CError(DeviceError):
    """A failed I2C transfer; carries errno, the 7-bit address and the step that failed."""

    code = "i2c_error"

    def __init__(self, step: str, address: int, errno: int | None, message: str) -> None:
        self.step = step
        self.address = address
        self.errno = errno
        super().__init__(f"i2c {step} at 0x{address:02x}: {message}" + (f" (errno {errno})" if errno else ""))

    def context(self) -> dict[str, Any]:
        return {**super().context(), "step": self.step, "address": self.address, "errno": self.errno}


class BusLockError(DeviceError):
    """The exclusive lock on one I2C bus + address is held by another process, or cannot be taken."""

    code = "bus_locked"

    def __init__(self, path: str, message: str, held: bool, holder_pid: int | None = None) -> None:
        self.path = path
        self.held = held
        """True: another process holds the lock; False: the lock file could not be opened or locked."""
        self.holder_pid = holder_pid
        super().__init__(f"{path}: {message}")

    def context(self) -> dict[str, Any]:
        return {**super().context(), "lock": self.path, "held": self.held, "holder_pid": self.holder_pid}


class ControlError(HanddError):
    """A control-socket request that is malformed or refused; ``code`` is sent back to the client."""

    code = "control_error"

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


class TrainingError(HanddError):
    """Training data or settings that cannot be used."""

    code = "training_error"


def internal_error(error: BaseException) -> str:
    """What an error nothing expected (a bug) says on stderr: ``internal error: Type: message``, then the
    step `noting_step` noted, if any."""
    return " ".join([f"internal error: {type(error).__name__}: {error}", *getattr(error, "__notes__", ())])


@contextlib.contextmanager
def noting_step(step: str) -> Iterator[None]:
    """An error the step did not expect (not a `HanddError`) says which step, and so which file, it came
    from (`BaseException.add_note`): the one line `handd replay` and `handd classify` print for it names
    the file to look at."""
    try:
        yield
    except Exception as error:
        if not isinstance(error, HanddError):
            error.add_note(f"(while {step})")
        raise
