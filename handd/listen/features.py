"""Features: one 1 s window of 16 kHz audio -> a 2D array the classifier reads.

Two kinds, both used identically by training and inference; the model sidecar says which one a model uses
and `check_params` refuses a sidecar whose parameters differ from what this code computes.

- ``spectrogram``: the paper's feature exactly, ``log(scipy.signal.spectrogram(x, fs=16000) + 1e-10)`` with
  scipy's defaults (nperseg 256, noverlap 32, Tukey 0.25 window): 129 x 71, x in int16 units.
- ``logmel``: log mel energies, 25 ms Hann frames every 10 ms, 512-point FFT, 40 bands 20-7600 Hz:
  40 x 98. Cheaper for the network and more robust to band-limited microphones. With ``floor_percentile``
  above 0, each band is taken relative to its own noise floor in the window: minus its ``floor_percentile``
  percentile over the 98 frames (the k-th quietest frame, k = round(p / 100 * 97)), but never minus less than
  ``floor_min`` (about -75 dBFS of white noise), so the network sees each band's level above the window's
  background: a stationary noise or a microphone's colouring looks the same at any level.
- ``whisper``: Whisper's log-mel spectrogram exactly (``whisper.audio.log_mel_spectrogram``): 25 ms periodic
  Hann frames every 10 ms, centred (reflect padding, the last frame dropped), 400-point FFT power, 80 Slaney
  mel bands 0-8000 Hz (librosa's filters, computed here), ``log10`` floored at 1e-10, everything below the
  window's maximum minus 8 raised to it, then ``(x + 4) / 4``; audio in [-1, 1]. 1.5 s gives 80 x 150, the
  input of the pretrained Whisper tiny.en encoder (`handd.learn.encoder`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from math import gcd
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from handd.errors import ModelError

SAMPLE_RATE = 16000
WINDOW_SAMPLES = SAMPLE_RATE  # one second
INT16_SCALE = 32768.0

FloatArray = npt.NDArray[np.float32]
FeatureKind = Literal["spectrogram", "logmel", "whisper"]
FEATURE_KINDS: tuple[str, ...] = ("spectrogram", "logmel", "whisper")


@dataclass(frozen=True)
class FeatureParams:
    """Everything that decides a feature's numbers; stored in the model sidecar."""

    kind: FeatureKind = "spectrogram"
    sample_rate: int = SAMPLE_RATE
    """Hz, after resampling."""
    window_samples: int = WINDOW_SAMPLES
    """Samples per classified window (1 s; the Whisper encoder's window is 1.5 s): the trigger cuts windows
    of this length for the model."""
    log_offset: float = 1e-10
    """Added before the log (the paper's 1e-10)."""
    # spectrogram (scipy defaults)
    nperseg: int = 256
    noverlap: int = 32
    # logmel
    frame_samples: int = 400
    hop_samples: int = 160
    n_fft: int = 512
    n_mels: int = 40
    f_min_hz: float = 20.0
    f_max_hz: float = 7600.0
    floor_percentile: float = 0.0
    """logmel only: subtract each band's noise floor, this percentile over the window's frames (0 = off)."""
    floor_min: float = -12.0
    """logmel only: the floor subtracted is at least this (log units of the feature)."""

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the feature: frequency x time."""
        if self.kind == "spectrogram":
            step = self.nperseg - self.noverlap
            return (self.nperseg // 2 + 1, (self.window_samples - self.noverlap) // step)
        if self.kind == "whisper":
            return (self.n_mels, self.window_samples // self.hop_samples)
        return (self.n_mels, 1 + (self.window_samples - self.frame_samples) // self.hop_samples)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "sidecar") -> FeatureParams:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ModelError(source, f"feature parameters {sorted(unknown)} are not known to this handd")
        params = cls(**data)
        if params.kind not in FEATURE_KINDS:
            raise ModelError(source, f"feature kind {params.kind!r} is not one of {', '.join(FEATURE_KINDS)}")
        if params.kind == "whisper":
            differs = {
                key: value
                for key, value in params.to_dict().items()
                if key != "window_samples" and value != getattr(WHISPER, key)
            }
            if differs:
                raise ModelError(
                    source, f"feature whisper is Whisper's own log-mel: {differs} differ from {WHISPER}"
                )
        if params.window_samples <= 0 or params.window_samples % params.hop_samples:
            raise ModelError(
                source,
                f"feature window_samples {params.window_samples} is not a positive whole number of hops",
            )
        if params.noverlap >= params.nperseg:  # the spectrogram would step by 0 or backwards
            raise ModelError(
                source, f"feature noverlap {params.noverlap} is not below nperseg {params.nperseg}"
            )
        if not params.f_min_hz < params.f_max_hz <= params.sample_rate / 2:  # else empty or NaN mel filters
            raise ModelError(
                source,
                f"feature f_min_hz {params.f_min_hz} .. f_max_hz {params.f_max_hz} is not a band below "
                f"Nyquist ({params.sample_rate / 2:g} Hz)",
            )
        if not 0.0 <= params.floor_percentile < 100.0:
            raise ModelError(source, f"feature floor_percentile {params.floor_percentile} is not in [0, 100)")
        if params.floor_percentile > 0 and params.kind != "logmel":
            raise ModelError(source, f"feature floor_percentile applies to logmel only, not {params.kind}")
        return params


PAPER = FeatureParams(kind="spectrogram")
LOGMEL = FeatureParams(kind="logmel")
LOGMEL_FLOOR = FeatureParams(kind="logmel", floor_percentile=20.0)
WHISPER = FeatureParams(
    kind="whisper",
    window_samples=SAMPLE_RATE * 3 // 2,
    log_offset=1e-10,
    frame_samples=400,
    hop_samples=160,
    n_fft=400,
    n_mels=80,
    f_min_hz=0.0,
    f_max_hz=8000.0,
)
"""Whisper's log-mel of a 1.5 s window (80 x 150): the input of the Whisper tiny.en encoder."""
WHISPER_DYNAMIC_RANGE = 8.0
"""Whisper's floor: log10 energies more than this below the window's maximum are raised to it."""


def to_int16_units(audio: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
    """Samples as float64 in int16 units (the paper's scale, what scipy reads from a 16-bit WAV).

    Every stage of handd carries audio this way (int16 arrays, or float arrays already in int16 units);
    float audio in [-1, 1] must be multiplied by `INT16_SCALE` first.
    """
    return np.asarray(audio, dtype=np.float64)


def resample(audio: npt.NDArray[Any], rate: int, target: int = SAMPLE_RATE) -> npt.NDArray[np.float64]:
    """Polyphase resampling to ``target`` Hz (no-op at the target rate)."""
    samples = np.asarray(audio, dtype=np.float64)
    if rate == target:
        return samples
    from scipy.signal import resample_poly

    common = gcd(int(rate), int(target))
    return np.asarray(resample_poly(samples, target // common, int(rate) // common), dtype=np.float64)


def compute(audio: npt.NDArray[Any], params: FeatureParams = PAPER, rate: int = SAMPLE_RATE) -> FloatArray:
    """The feature of one window: int16 audio (or float in int16 units) at any ``rate``, resampled, 1 s.

    A window that is not exactly ``window_samples`` long after resampling is zero-padded or cut at the end:
    callers that care which second is used choose it first (see `handd.listen.wavfile.one_second`).
    """
    x = to_int16_units(np.asarray(audio))
    if x.ndim != 1:
        raise ValueError(f"feature input must be mono (1-D), got shape {x.shape}")
    x = resample(x, rate, params.sample_rate)
    n = params.window_samples
    if x.shape[0] != n:
        x = np.pad(x[:n], (0, max(0, n - x.shape[0])))
    if params.kind == "spectrogram":
        return _spectrogram(x, params)
    if params.kind == "whisper":
        return _whisper(x, params)
    return _logmel(x, params)


def _spectrogram(x: npt.NDArray[np.float64], params: FeatureParams) -> FloatArray:
    from scipy.signal import spectrogram

    _, _, sxx = spectrogram(x, fs=params.sample_rate, nperseg=params.nperseg, noverlap=params.noverlap)
    return np.asarray(np.log(sxx + params.log_offset), dtype=np.float32)


def _logmel(x: npt.NDArray[np.float64], params: FeatureParams) -> FloatArray:
    # float32 throughout (about half the time of float64; the log differs by < 1e-6): framing, FFT, mel.
    from scipy.fft import rfft

    window, mel_scaled = _logmel_tables(params)
    frames = np.lib.stride_tricks.sliding_window_view(x.astype(np.float32), params.frame_samples)
    spectrum = rfft(frames[:: params.hop_samples] * window, n=params.n_fft, axis=1)
    power = spectrum.real**2 + spectrum.imag**2
    energies: FloatArray = np.asarray(power @ mel_scaled, dtype=np.float32)
    logged: FloatArray = np.log(energies.T + np.float32(params.log_offset)).astype(np.float32)
    if params.floor_percentile > 0:
        k = round(params.floor_percentile / 100 * (logged.shape[1] - 1))
        floor = np.partition(logged, k, axis=1)[:, k : k + 1]
        logged = logged - np.maximum(floor, np.float32(params.floor_min))
    return logged


@lru_cache(maxsize=4)
def _logmel_tables(params: FeatureParams) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The Hann window and the transposed mel matrix, the latter scaled back from int16 units so the log
    sits near zero for speech (keeps int8 quantization well used)."""
    window = np.hanning(params.frame_samples + 1)[:-1].astype(np.float32)
    mel_scaled = mel_filterbank(params).T / INT16_SCALE**2
    return window, np.ascontiguousarray(mel_scaled, dtype=np.float32)


def _whisper(x: npt.NDArray[np.float64], params: FeatureParams) -> FloatArray:
    # float32 throughout: within 6e-6 of a float64 run of whisper's own steps (tests/test_features.py).
    window, mel_t = _whisper_tables(params)
    half = params.n_fft // 2
    padded = np.pad((x / INT16_SCALE).astype(np.float32), (half, half), mode="reflect")
    frames = np.lib.stride_tricks.sliding_window_view(padded, params.n_fft)[:: params.hop_samples][:-1]
    spectrum = np.fft.rfft(frames * window, axis=1)
    power = spectrum.real * spectrum.real + spectrum.imag * spectrum.imag
    energies = np.asarray(power, dtype=np.float32) @ mel_t
    logged = np.log10(np.maximum(energies, np.float32(params.log_offset)))
    logged = np.maximum(logged, logged.max() - np.float32(WHISPER_DYNAMIC_RANGE))
    return np.ascontiguousarray(((logged + np.float32(4.0)) / np.float32(4.0)).T, dtype=np.float32)


@lru_cache(maxsize=4)
def _whisper_tables(params: FeatureParams) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The periodic Hann window (torch.hann_window) and the transposed Slaney mel matrix."""
    n = params.n_fft
    window = (0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)).astype(np.float32)
    filters = slaney_mel_filterbank(params.sample_rate, n, params.n_mels, params.f_min_hz, params.f_max_hz)
    return window, np.ascontiguousarray(filters.T, dtype=np.float32)


def slaney_mel_filterbank(
    rate: int, n_fft: int, n_mels: int, f_min_hz: float, f_max_hz: float
) -> npt.NDArray[np.float32]:
    """librosa.filters.mel(sr=rate, n_fft=n_fft, n_mels=n_mels) (Slaney scale and area norm), float32, as
    Whisper stores it in its ``mel_filters.npz``: (n_mels, n_fft // 2 + 1)."""
    f_sp = 200.0 / 3.0  # linear part: 3 mels per 200 Hz
    min_log_hz = 1000.0  # log part from here
    min_log_mel = min_log_hz / f_sp
    log_step = np.log(6.4) / 27.0

    def hz_to_mel(hz: float) -> float:
        return hz / f_sp if hz < min_log_hz else min_log_mel + float(np.log(hz / min_log_hz)) / log_step

    def mel_to_hz(mel: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        linear = f_sp * mel
        logarithmic = min_log_hz * np.exp(log_step * (mel - min_log_mel))
        return np.where(mel >= min_log_mel, logarithmic, linear)

    bins = np.linspace(0.0, rate / 2.0, 1 + n_fft // 2)
    edges = mel_to_hz(np.linspace(hz_to_mel(f_min_hz), hz_to_mel(f_max_hz), n_mels + 2))
    widths = np.diff(edges)
    ramps = edges[:, None] - bins[None, :]
    rising = -ramps[:-2] / widths[:-1, None]
    falling = ramps[2:] / widths[1:, None]
    weights = np.maximum(0.0, np.minimum(rising, falling))
    weights *= (2.0 / (edges[2 : n_mels + 2] - edges[:n_mels]))[:, None]
    return weights.astype(np.float32)


def mel_filterbank(params: FeatureParams) -> npt.NDArray[np.float64]:
    """HTK-style triangular mel filters, (n_mels, n_fft // 2 + 1)."""

    def hz_to_mel(hz: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return 2595.0 * np.log10(1.0 + hz / 700.0)

    def mel_to_hz(mel: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return 700.0 * (10.0 ** (mel / 2595.0) - 1.0)

    edges_mel = np.linspace(
        hz_to_mel(np.array(params.f_min_hz)), hz_to_mel(np.array(params.f_max_hz)), params.n_mels + 2
    )
    edges = mel_to_hz(edges_mel)
    bins = np.fft.rfftfreq(params.n_fft, d=1.0 / params.sample_rate)
    lower, centre, upper = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    rising = (bins[None, :] - lower) / (centre - lower)
    falling = (upper - bins[None, :]) / (upper - centre)
    return np.maximum(0.0, np.minimum(rising, falling))


def check_params(params: FeatureParams, expected_shape: tuple[int, ...], source: str) -> None:
    """Refuse a model whose input shape is not what these parameters compute."""
    rows, cols = params.shape
    if tuple(d for d in expected_shape if d != 1) != (rows, cols):
        raise ModelError(
            source,
            f"model input {tuple(expected_shape)} does not match the {params.kind} feature {rows}x{cols}",
        )
