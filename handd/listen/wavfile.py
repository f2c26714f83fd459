"""Reading WAV files as mono 16 kHz speech, in blocks, with errors that name the file.

`WavReader` parses the RIFF header itself (PCM 8/16/24/32-bit, IEEE float 32/64-bit, WAVE_FORMAT_EXTENSIBLE of
either) and reads the samples block by block, so a recording of any length streams in constant memory and
every error is said in handd's words. Everything is checked when the file is opened, before a caller acts on
it: a regular, non-empty file, a RIFF/WAVE header, a supported format, a sample rate within 4-192 kHz (a
header claiming 1 Hz would otherwise make the resampler upsample 16000x), at least one sample, and, for float
files, no NaN or infinite sample anywhere (one pass over the data, block by block).
`read` is the whole file at once, resampled to 16 kHz, for clips.
"""

from __future__ import annotations

import stat
import struct
import wave
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from handd.errors import AudioError
from handd.listen.features import SAMPLE_RATE, WINDOW_SAMPLES, resample

Float64Array = npt.NDArray[np.float64]

MIN_RATE_HZ = 4_000
MAX_RATE_HZ = 192_000
MAX_CHANNELS = 64
BLOCK_FRAMES = 65_536
"""Frames per block when reading (4 s at 16 kHz: about 0.5 MB of float64 per block)."""

_PCM, _FLOAT, _EXTENSIBLE = 0x0001, 0x0003, 0xFFFE
_UNBOUNDED = 0xFFFFFFFF  # a data size streaming writers leave when they never come back to fill it in


def read(path: str | Path, target_rate: int = SAMPLE_RATE) -> Float64Array:
    """Samples of ``path`` in int16 units, mixed down to mono and resampled to ``target_rate``."""
    samples, rate = read_native(path)
    return resample(samples, rate, target_rate)


def read_native(path: str | Path) -> tuple[Float64Array, int]:
    """Samples of ``path`` in int16 units, mono, at the file's own rate."""
    with WavReader(path) as reader:
        blocks = list(reader.blocks())
        return (blocks[0] if len(blocks) == 1 else np.concatenate(blocks)), reader.rate


class WavReader:
    """An open WAV file: its format (checked at open, see the module docstring) and its samples in blocks.

    ``rate`` (Hz), ``channels``, ``frames`` (samples per channel). `blocks` yields float64 mono in int16 units
    at the file's own rate, from the start each time it is called.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.name = str(path)
        _check_regular_file(self.path, self.name)
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        except OSError as error:
            raise AudioError(self.name, f"cannot open: {error.strerror or error}") from error
        try:
            self._parse_header()
            if self.is_float:
                for _ in self.blocks():  # NaN anywhere is refused now, not hours into a replay
                    pass
        except BaseException:
            self._file.close()
            raise

    # the header
    def _parse_header(self) -> None:
        f, name = self._file, self.name
        size = self.path.stat().st_size
        riff = f.read(12)
        if len(riff) < 12 or riff[8:12] != b"WAVE" or riff[:4] not in (b"RIFF", b"RIFX", b"RF64"):
            raise AudioError(name, "not a readable WAV file (no RIFF/WAVE header)")
        if riff[:4] != b"RIFF":
            kind = "big-endian RIFX" if riff[:4] == b"RIFX" else "RF64 (over 4 GB)"
            raise AudioError(name, f"not a readable WAV file ({kind} is not supported; convert it to RIFF)")
        fmt: bytes | None = None
        while True:
            header = f.read(8)
            if len(header) < 8:
                missing = "fmt" if fmt is None else "data"
                raise AudioError(name, f"not a readable WAV file (no {missing} chunk before the end)")
            chunk_id, chunk_size = header[:4], struct.unpack("<I", header[4:])[0]
            if chunk_id == b"fmt ":
                fmt = f.read(chunk_size)
                if len(fmt) < min(chunk_size, 16) or chunk_size < 16:
                    raise AudioError(name, "not a readable WAV file (truncated fmt chunk)")
                if chunk_size % 2:
                    f.seek(1, 1)
            elif chunk_id == b"data":
                if fmt is None:
                    raise AudioError(name, "not a readable WAV file (data chunk before the fmt chunk)")
                self._data_start = f.tell()
                available = size - self._data_start
                declared = available if chunk_size == _UNBOUNDED else chunk_size
                self._data_bytes: int = int(
                    max(0, min(declared, available))
                )  # a recording cut short keeps what it has
                break
            else:
                f.seek(chunk_size + chunk_size % 2, 1)  # LIST, fact, cue, ...: not needed
        self._parse_fmt(fmt)

    def _parse_fmt(self, fmt: bytes) -> None:
        name = self.name
        tag, channels, rate, _byte_rate, block_align, bits = struct.unpack("<HHIIHH", fmt[:16])
        if tag == _EXTENSIBLE:
            if len(fmt) < 40:
                raise AudioError(name, "not a readable WAV file (truncated WAVE_FORMAT_EXTENSIBLE header)")
            tag = struct.unpack("<H", fmt[24:26])[0]  # the sub-format GUID starts with the format tag
        if tag not in (_PCM, _FLOAT):
            raise AudioError(name, f"sample format 0x{tag:04x} is not supported (PCM or IEEE float only)")
        if not 1 <= channels <= MAX_CHANNELS:
            raise AudioError(name, f"{channels} channels is not a usable channel count (1-{MAX_CHANNELS})")
        if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
            raise AudioError(
                name, f"sample rate {rate} Hz is outside {MIN_RATE_HZ // 1000}-{MAX_RATE_HZ // 1000} kHz"
            )
        width = block_align // channels if block_align % channels == 0 else 0
        supported = {_PCM: (1, 2, 3, 4), _FLOAT: (4, 8)}[tag]
        if width not in supported or bits > 8 * width or bits == 0:
            kind = "PCM" if tag == _PCM else "float"
            raise AudioError(
                name, f"sample format {kind} {bits}-bit in {block_align}-byte frames is not supported"
            )
        self.rate = int(rate)
        self.channels = int(channels)
        self.is_float = tag == _FLOAT
        self._width = width
        self._block_align = int(block_align)
        self.frames: int = int(self._data_bytes // block_align)
        if self.frames == 0:
            raise AudioError(name, "WAV file holds no samples")

    # the samples
    def blocks(self, frames_per_block: int = BLOCK_FRAMES) -> Iterator[Float64Array]:
        """Mono float64 blocks in int16 units at ``rate``; every block but the last has the requested size."""
        if frames_per_block <= 0:
            raise ValueError(f"frames_per_block must be positive, got {frames_per_block}")
        done = 0
        while done < self.frames:
            count = min(frames_per_block, self.frames - done)
            self._file.seek(self._data_start + done * self._block_align)
            raw = self._file.read(count * self._block_align)
            if len(raw) < count * self._block_align:
                raise AudioError(
                    self.name, f"file ended early (frame {done + len(raw) // self._block_align})"
                )
            yield self._convert(raw, done)
            done += count

    def _convert(self, raw: bytes, first_frame: int) -> Float64Array:
        width = self._width
        if self.is_float:
            x = np.frombuffer(raw, dtype="<f4" if width == 4 else "<f8").astype(np.float64) * 32768.0
        elif width == 1:
            x = (np.frombuffer(raw, dtype=np.uint8).astype(np.float64) - 128.0) * 256.0
        elif width == 2:
            x = np.frombuffer(raw, dtype="<i2").astype(np.float64)
        elif width == 3:
            b = np.frombuffer(raw, dtype=np.uint8).reshape(-1, 3).astype(np.int32)
            x = ((b[:, 0] | b[:, 1] << 8 | b[:, 2] << 16) << 8).astype(np.float64) / 65536.0  # sign via << 8
        else:
            x = np.frombuffer(raw, dtype="<i4").astype(np.float64) / 65536.0
        if self.channels > 1:
            x = x.reshape(-1, self.channels).mean(axis=1)
        if self.is_float and not np.all(np.isfinite(x)):
            bad = first_frame + int(np.argmin(np.isfinite(x)))
            raise AudioError(self.name, f"WAV holds NaN or infinite samples (first at frame {bad})")
        return np.asarray(x, dtype=np.float64)

    @property
    def duration_s(self) -> float:
        return float(self.frames / self.rate)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> WavReader:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _check_regular_file(p: Path, name: str) -> None:
    try:
        info = p.stat()
    except FileNotFoundError:
        raise AudioError(name, "no such file") from None
    except OSError as error:
        raise AudioError(name, f"cannot open: {error.strerror or error}") from error
    if not stat.S_ISREG(info.st_mode):
        # Never opened: opening a FIFO would block until something writes to it.
        raise AudioError(name, f"is {_file_kind(info.st_mode)}, not a regular file")
    if info.st_size == 0:
        raise AudioError(name, "file is empty")


def _file_kind(mode: int) -> str:
    kinds = (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    )
    return next((what for test, what in kinds if test(mode)), "not a file")


def write(path: str | Path, samples: npt.NDArray[np.generic], rate: int = SAMPLE_RATE) -> None:
    """Write int16 mono (samples in int16 units or int16 already)."""
    clipped = np.clip(np.round(np.asarray(samples, dtype=np.float64)), -32768, 32767).astype("<i2")
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(rate)
        out.writeframes(clipped.tobytes())


def one_second(samples: Float64Array, window: int = WINDOW_SAMPLES) -> Float64Array:
    """The contract's 1 s: a short clip zero-padded (centred), a long one cut to its loudest second."""
    n = samples.shape[0]
    if n <= window:
        before = (window - n) // 2
        return np.pad(samples, (before, window - n - before))
    energy = np.concatenate(([0.0], np.cumsum(samples * samples)))
    hop = SAMPLE_RATE // 100
    starts = np.arange(0, n - window + 1, hop)
    if starts[-1] != n - window:
        starts = np.append(starts, n - window)
    best = int(starts[np.argmax(energy[starts + window] - energy[starts])])
    return samples[best : best + window]
