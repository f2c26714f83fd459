"""WAV reading: formats, mixdown, resampling, the contract's 1 s, and errors naming the file."""

from __future__ import annotations

import asyncio
import os
import struct
import tracemalloc
import wave
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile as scipy_wav

from handd.errors import AudioError
from handd.listen import wavfile
from handd.listen.capture import WavSource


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


# ------------------------------------------------------------------------------------------ hostile files


def _header(rate: int, channels: int = 1, bits: int = 16, tag: int = 1, data_bytes: int = 0) -> bytes:
    block = channels * bits // 8
    fmt = struct.pack("<HHIIHH", tag, channels, rate, rate * block, block, bits)
    return (
        b"RIFF"
        + struct.pack("<I", 36 + data_bytes)
        + b"WAVE"
        + b"fmt "
        + struct.pack("<I", 16)
        + fmt
        + b"data"
        + struct.pack("<I", data_bytes)
    )


@pytest.mark.parametrize("rate", [0, 1, 3999, 192_001, 1_000_000])
def test_a_rate_outside_4_to_192_khz_is_refused_naming_file_and_rate(tmp_path: Path, rate: int) -> None:
    path = tmp_path / "rate.wav"
    path.write_bytes(_header(rate, data_bytes=32_000) + bytes(32_000))
    with pytest.raises(AudioError) as error:
        wavfile.read(path)
    assert str(error.value) == f"{path}: sample rate {rate} Hz is outside 4-192 kHz"
    with pytest.raises(AudioError, match="outside 4-192 kHz"):
        WavSource(path)


@pytest.mark.parametrize("rate", [4000, 192_000])
def test_the_rate_bounds_themselves_are_read(tmp_path: Path, rate: int) -> None:
    path = tmp_path / "edge.wav"
    path.write_bytes(_header(rate, data_bytes=2 * rate) + bytes(2 * rate))
    assert wavfile.read(path).shape == (16000,)


def test_a_directory_and_a_fifo_are_named_for_what_they_are(tmp_path: Path) -> None:
    folder = tmp_path / "clips.wav"
    folder.mkdir()
    with pytest.raises(AudioError, match=r"clips\.wav: is a directory, not a regular file"):
        wavfile.read(folder)
    fifo = tmp_path / "pipe.wav"
    os.mkfifo(fifo)
    with pytest.raises(AudioError, match=r"pipe\.wav: is a FIFO \(named pipe\), not a regular file"):
        wavfile.read(fifo)  # never opened: that would block


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"RIFF\x24\x00\x00\x00WAVEfmt \x10\x00\x00\x00\x01\x00", "truncated fmt chunk"),
        (b"RIFF\x24\x00\x00\x00WAVEdata\x04\x00\x00\x00\x00\x00\x00\x00", "data chunk before the fmt chunk"),
        (b"RIFF\x04\x00\x00\x00WAVE", "no fmt chunk"),
        (b"RIFX\x04\x00\x00\x00WAVE", "RIFX is not supported"),
        (_header(16000, tag=0x55, data_bytes=4) + bytes(4), "sample format 0x0055 is not supported"),
        (_header(16000, bits=12 * 8, data_bytes=12) + bytes(12), "PCM 96-bit"),
        (_header(16000, channels=0, data_bytes=4) + bytes(4), "0 channels"),
    ],
)
def test_header_errors_are_said_in_handds_words(tmp_path: Path, content: bytes, words: str) -> None:
    path = tmp_path / "bad.wav"
    path.write_bytes(content)
    with pytest.raises(AudioError) as error:
        wavfile.read(path)
    assert words in str(error.value) and str(path) in str(error.value)
    assert "local variable" not in str(error.value)


def test_scipy_wording_never_leaks(tmp_path: Path) -> None:
    # scipy 1.17 answered this header (RIFF/WAVE and no chunk at all) with "cannot access local variable
    # 'fs' where it is not associated with a value".
    path = tmp_path / "nofmt.wav"
    path.write_bytes(b"RIFF\x04\x00\x00\x00WAVE")
    with pytest.raises(AudioError) as error:
        wavfile.read(path)
    assert "local variable" not in str(error.value) and "fmt" in str(error.value)


def test_a_recording_cut_short_keeps_what_it_has(tmp_path: Path) -> None:
    path = tmp_path / "cut.wav"
    samples = (np.arange(1000) - 500).astype("<i2")
    path.write_bytes(_header(16000, data_bytes=2_000_000) + samples.tobytes())  # the header claims more
    np.testing.assert_array_equal(wavfile.read(path), samples.astype(np.float64))


def test_nan_anywhere_in_a_float_file_is_refused_at_open(tmp_path: Path) -> None:
    x = np.zeros(300_000, np.float32)
    x[250_000] = np.nan  # in the fourth block, not the first
    path = tmp_path / "nan.wav"
    scipy_wav.write(path, 16000, x)
    with pytest.raises(AudioError, match="NaN or infinite samples \\(first at frame 250000\\)"):
        WavSource(path)


@pytest.mark.parametrize(
    ("dtype", "channels", "rate"),
    [
        (np.int16, 1, 16000),
        (np.int16, 2, 44100),
        (np.uint8, 1, 8000),
        (np.int32, 1, 48000),
        (np.float32, 2, 22050),
        (np.float64, 1, 16000),
    ],
)
def test_samples_are_the_ones_scipy_reads(tmp_path: Path, dtype: type, channels: int, rate: int) -> None:
    rng = np.random.default_rng(channels * rate)
    if np.issubdtype(dtype, np.floating):
        data = rng.uniform(-1, 1, (5000, channels)).astype(dtype)
    else:
        info = np.iinfo(dtype)
        data = rng.integers(info.min, info.max, (5000, channels), endpoint=True).astype(dtype)
    path = tmp_path / "x.wav"
    scipy_wav.write(path, rate, data if channels > 1 else data[:, 0])
    got, got_rate = wavfile.read_native(path)
    _, reference = scipy_wav.read(path)
    ref = reference.astype(np.float64)
    ref = {np.uint8: (ref - 128.0) * 256.0, np.int32: ref / 65536.0}.get(dtype, ref)
    if np.issubdtype(dtype, np.floating):
        ref = ref * 32768.0
    ref = ref.mean(axis=1) if ref.ndim == 2 else ref
    assert got_rate == rate
    np.testing.assert_array_equal(got, ref)


def test_24_bit_and_extensible_read_like_scipy(tmp_path: Path) -> None:
    values = [1, -1, 8_388_607, -8_388_608, 256, 0]
    raw = b"".join(v.to_bytes(3, "little", signed=True) for v in values)
    plain = tmp_path / "p24.wav"
    with wave.open(str(plain), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(3)
        out.setframerate(16000)
        out.writeframes(raw)
    _, reference = scipy_wav.read(plain)
    np.testing.assert_array_equal(wavfile.read_native(plain)[0], reference / 65536.0)
    # The same samples as WAVE_FORMAT_EXTENSIBLE (sub-format PCM).
    fmt = struct.pack("<HHIIHH", 0xFFFE, 1, 16000, 48000, 3, 24) + struct.pack("<HHI", 22, 24, 4)
    fmt += struct.pack("<H", 1) + bytes(14)
    ext = tmp_path / "e24.wav"
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(raw)) + raw
    ext.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)
    np.testing.assert_array_equal(wavfile.read_native(ext)[0], reference / 65536.0)


# ------------------------------------------------------------------------------------------ streaming


def _chunks(source: WavSource) -> list[np.ndarray]:
    async def collect() -> list[np.ndarray]:
        return [chunk async for chunk in source.frames()]

    return asyncio.run(collect())


@pytest.mark.parametrize("rate", [16000, 8000, 22050, 44100, 48000])
@pytest.mark.parametrize("chunk_samples", [1600, 1000])
def test_streamed_chunks_equal_resampling_the_whole_file(
    tmp_path: Path, rate: int, chunk_samples: int
) -> None:
    rng = np.random.default_rng(rate)
    seconds = 3.3
    t = np.arange(int(rate * seconds)) / rate
    x = 8000 * np.sin(2 * np.pi * 300 * t) * (t % 1 < 0.4) + rng.normal(0, 300, t.shape[0])
    path = tmp_path / "s.wav"
    wavfile.write(path, x, rate)
    whole = np.clip(np.round(wavfile.read(path)), -32768, 32767).astype(np.int16)  # what replay used before
    source = WavSource(path, chunk_samples=chunk_samples)
    chunks = _chunks(source)
    assert source.samples_per_pass == whole.shape[0]
    assert all(c.shape[0] == chunk_samples for c in chunks[:-1]) and 0 < chunks[-1].shape[0] <= chunk_samples
    streamed = np.concatenate(chunks)
    np.testing.assert_array_equal(streamed, whole)  # bit for bit: the same sums of the same products


def test_a_looped_source_repeats_the_same_chunks(tmp_path: Path) -> None:
    path = tmp_path / "l.wav"
    wavfile.write(path, np.arange(4000) % 300, 8000)
    source = WavSource(path, loop=True, chunk_samples=1600)

    async def take(n: int) -> list[np.ndarray]:
        out = []
        async for chunk in source.frames():
            out.append(chunk)
            if len(out) == n:
                source.close()
        return out

    chunks = asyncio.run(take(10))
    per_pass = -(-source.samples_per_pass // 1600)
    assert len(chunks) == 10
    for i in range(per_pass, 10):
        np.testing.assert_array_equal(chunks[i], chunks[i - per_pass])


def _peak_bytes_streaming(path: Path, minutes: int) -> int:
    block = (np.sin(np.arange(44100) / 7.0) * 9000).astype("<i2").tobytes()
    with wave.open(str(path), "wb") as out:  # at 44.1 kHz, written a second at a time
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(44100)
        for _ in range(minutes * 60):
            out.writeframes(block)

    async def drain() -> int:
        source = WavSource(path, chunk_samples=1600)
        count = 0
        async for chunk in source.frames():
            count += chunk.shape[0]
        return count

    tracemalloc.start()
    try:
        count = asyncio.run(drain())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == minutes * 60 * 16000
    return peak


def test_replay_memory_does_not_grow_with_the_file(tmp_path: Path) -> None:
    short = _peak_bytes_streaming(tmp_path / "short.wav", 1)
    long = _peak_bytes_streaming(tmp_path / "long.wav", 6)
    # Reading the whole 6-minute file as before held 6 x 60 x 16000 x 8 bytes = 46 MB of float64 alone.
    assert long < 10_000_000, f"peak {long / 1e6:.1f} MB"
    assert long < short * 1.2 + 500_000, f"1 min: {short / 1e6:.1f} MB, 6 min: {long / 1e6:.1f} MB"
