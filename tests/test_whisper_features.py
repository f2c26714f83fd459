"""The Whisper log-mel front end (`features.WHISPER`) against Whisper's own steps and filters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handd.errors import ModelError
from handd.listen import features, wavfile
from handd.listen.features import FeatureParams

DATA = Path(__file__).parent / "data"


def _whisper_reference(audio: np.ndarray, filters: np.ndarray) -> np.ndarray:
    """whisper.audio.log_mel_spectrogram step by step in float64 (torch.stft: centred, reflect padding,
    periodic Hann window; the last frame dropped)."""
    n_fft, hop = 400, 160
    x = np.pad(np.asarray(audio, np.float64), (n_fft // 2, n_fft // 2), mode="reflect")
    window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n_fft) / n_fft)
    frames = np.stack([x[i * hop : i * hop + n_fft] for i in range(1 + (x.size - n_fft) // hop)])
    magnitudes = np.abs(np.fft.rfft(frames * window, axis=1).T[:, :-1]) ** 2
    log_spec = np.log10(np.maximum(filters.astype(np.float64) @ magnitudes, 1e-10))
    log_spec = np.maximum(log_spec, log_spec.max() - 8.0)
    return (log_spec + 4.0) / 4.0


def test_filterbank_is_whispers() -> None:
    theirs = np.load(DATA / "whisper_mel_filters.npz")["mel_80"]
    ours = features.slaney_mel_filterbank(16000, 400, 80, 0.0, 8000.0)
    assert ours.shape == theirs.shape == (80, 201)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    "name", ["one_sc2test_0.wav", "five_fsdd_2.wav", "unknown_felix_3.wav", "off_sc2test_1.wav"]
)
def test_logmel_matches_whisper(name: str) -> None:
    filters = np.load(DATA / "whisper_mel_filters.npz")["mel_80"]
    window = wavfile.one_second(wavfile.read(DATA / name), features.WHISPER.window_samples)
    ours = features.compute(window, features.WHISPER)
    theirs = _whisper_reference(window / 32768.0, filters)
    assert ours.shape == theirs.shape == (80, 150) == features.WHISPER.shape
    assert ours.dtype == np.float32
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=2e-5)


def test_silence_is_whispers_floor() -> None:
    ours = features.compute(np.zeros(24000), features.WHISPER)
    np.testing.assert_allclose(ours, (-10.0 + 4.0) / 4.0, atol=1e-5)


@pytest.mark.parametrize(
    "change",
    [{"n_mels": 40}, {"hop_samples": 200}, {"f_max_hz": 7600.0}, {"n_fft": 512}, {"window_samples": 24001}],
)
def test_a_sidecar_that_is_not_whispers_log_mel_is_refused(change: dict[str, object]) -> None:
    with pytest.raises(ModelError):
        FeatureParams.from_dict({**features.WHISPER.to_dict(), **change})


def test_other_window_lengths_are_whispers_log_mel_too() -> None:
    params = FeatureParams.from_dict({**features.WHISPER.to_dict(), "window_samples": 16000})
    assert params.shape == (80, 100)
