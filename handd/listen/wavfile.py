"""Reading WAV files as mono 16 kHz speech, with errors that name the file."""

from __future__ import annotations

import warnings
import wave
from pathlib import Path

import numpy as np
import numpy.typing as npt

from handd.errors import AudioError
from handd.listen.features import SAMPLE_RATE, WINDOW_SAMPLES, resample

Float64Array = npt.NDArray[np.float64]


def read(path: str | Path, target_rate: int = SAMPLE_RATE) -> Float64Array:
    """Samples of ``path`` in int16 units, mixed down to mono and resampled to ``target_rate``."""
    samples, rate = read_native(path)
    return resample(samples, rate, target_rate)


def read_native(path: str | Path) -> tuple[Float64Array, int]:
    """Samples of ``path`` in int16 units, mono, at the file's own rate."""
    name = str(path)
    p = Path(path)
    if not p.exists():
        raise AudioError(name, "no such file")
    if not p.is_file():
        raise AudioError(name, "not a regular file")
    if p.stat().st_size == 0:
        raise AudioError(name, "file is empty")
    from scipy.io import wavfile

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", wavfile.WavFileWarning)  # extra RIFF chunks (LIST, fact) are fine
            rate, data = wavfile.read(p)
    except Exception as error:  # scipy's parser raises many kinds on bad RIFF data (even UnboundLocalError)
        raise AudioError(name, f"not a readable WAV file ({error})") from error
    if rate <= 0:
        raise AudioError(name, f"sample rate {rate} is not positive")
    if data.size == 0:
        raise AudioError(name, "WAV file holds no samples")
    return _to_int16_units(data, name), int(rate)


def _to_int16_units(data: npt.NDArray[np.generic], name: str) -> Float64Array:
    if data.dtype == np.int16:
        x = data.astype(np.float64)
    elif data.dtype == np.int32:
        x = data.astype(np.float64) / 65536.0
    elif data.dtype == np.uint8:
        x = (data.astype(np.float64) - 128.0) * 256.0
    elif np.issubdtype(data.dtype, np.floating):
        x = data.astype(np.float64) * 32768.0
    else:
        raise AudioError(name, f"sample format {data.dtype} is not supported")
    if x.ndim == 2:
        x = x.mean(axis=1)
    if not np.all(np.isfinite(x)):
        raise AudioError(name, "WAV holds NaN or infinite samples")
    return x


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
