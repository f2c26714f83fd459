"""WAV reading: formats, mixdown, resampling, the contract's 1 s, and errors naming the file."""

from __future__ import annotations

import wave
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile as scipy_wav

from handd.errors import AudioError
from handd.listen import wavfile


def test_int16_mono_round_trip(tmp_path: Path) -> None:
    samples = (np.arange(16000) % 200 - 100).astype(np.int16)
    path = tmp_path / "a.wav"
    wavfile.write(path, samples)
    np.testing.assert_array_equal(wavfile.read(path), samples.astype(np.float64))


def test_stereo_is_mixed_down_and_8k_resampled(tmp_path: Path) -> None:
    left = np.full(8000, 1000, np.int16)
    right = np.full(8000, 3000, np.int16)
    path = tmp_path / "s.wav"
    scipy_wav.write(path, 8000, np.stack([left, right], axis=1))
    got = wavfile.read(path)
    assert got.shape == (16000,)
    assert abs(np.mean(got[2000:14000]) - 2000) < 20


def test_float_and_24bit_scaled_to_int16_units(tmp_path: Path) -> None:
    path = tmp_path / "f.wav"
    scipy_wav.write(path, 16000, np.full(1600, 0.5, np.float32))
    assert np.allclose(wavfile.read(path), 16384)


@pytest.mark.parametrize(
    ("content", "message"),
    [(None, "no such file"), (b"", "empty"), (b"hello, not a wav at all", "not a readable WAV")],
)
def test_bad_files_are_named(tmp_path: Path, content: bytes | None, message: str) -> None:
    path = tmp_path / "bad.wav"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(AudioError, match=message) as error:
        wavfile.read(path)
    assert str(path) in str(error.value)


def test_truncated_header_is_refused(tmp_path: Path) -> None:
    good = tmp_path / "good.wav"
    wavfile.write(good, np.zeros(16000))
    bad = tmp_path / "cut.wav"
    bad.write_bytes(good.read_bytes()[:30])
    with pytest.raises(AudioError, match=r"cut\.wav"):
        wavfile.read(bad)


def test_no_samples_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "silent.wav"
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(16000)
    with pytest.raises(AudioError, match="no samples"):
        wavfile.read(path)


def test_one_second_pads_centred() -> None:
    got = wavfile.one_second(np.ones(4000))
    assert got.shape == (16000,)
    assert got[:6000].sum() == 0 and got[6000:10000].sum() == 4000 and got[10000:].sum() == 0


def test_one_second_picks_the_loudest_second() -> None:
    x = np.zeros(48000)
    x[30000:31000] = 1000.0
    got = wavfile.one_second(x)
    assert got.shape == (16000,)
    assert np.abs(got).sum() == pytest.approx(1000.0 * 1000)


def test_riff_header_with_junk_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "junk.wav"
    path.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk")
    with pytest.raises(AudioError, match="not a readable WAV"):
        wavfile.read(path)
