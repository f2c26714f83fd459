"""Capture: the streaming resampler, WavSource, PyAudioSource's queue/retry logic (fake PortAudio) and the
real PyAudio -> PortAudio -> ALSA path through ALSA's `file` plugin in a subprocess."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.signal import resample_poly

from handd.errors import AudioError, CaptureError, ConfigError
from handd.listen import wavfile
from handd.listen.capture import (
    AudioSource,
    CaptureSettings,
    PyAudioSource,
    Rechunker,
    StreamResampler,
    WavSource,
    find_device,
    mix_to_mono,
)
from handd.settings import build

ROOT = Path(__file__).resolve().parent.parent
CHILD = ROOT / "tests" / "alsa" / "capture_child.py"


# -- resampling -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [48000, 44100, 22050, 8000])
def test_stream_resampler_matches_resample_poly_on_the_whole_signal(rate: int) -> None:
    rng = np.random.default_rng(rate)
    x = rng.standard_normal(rate) * 3000
    r = StreamResampler(rate)
    y = np.concatenate([r.process(x[i : i + 997]) for i in range(0, x.shape[0], 997)])
    reference = resample_poly(x, r.up, r.down)
    assert reference.shape[0] - 20 <= y.shape[0] <= reference.shape[0]  # only the filter's lag is missing
    np.testing.assert_allclose(y, reference[: y.shape[0]], atol=1e-8)


@pytest.mark.parametrize("rate", [4000, 8000, 11025, 22050, 44100, 48000, 96000, 192000])
def test_stream_resampler_with_finish_is_resample_poly_bit_for_bit(rate: int) -> None:
    x = np.random.default_rng(rate).standard_normal(rate + 123) * 3000
    r = StreamResampler(rate)
    sizes = [1, 997, 7, rate // 3]
    out, i, k = [], 0, 0
    while i < x.shape[0]:
        out.append(r.process(x[i : i + sizes[k % len(sizes)]]))
        i, k = i + sizes[k % len(sizes)], k + 1
    out.append(r.finish())
    np.testing.assert_array_equal(np.concatenate(out), resample_poly(x, r.up, r.down))


@pytest.mark.parametrize("rate", [48000, 44100])
def test_stream_resampler_is_chunk_invariant(rate: int) -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal(rate // 2) * 3000

    def run(sizes: list[int]) -> np.ndarray:
        r = StreamResampler(rate)
        out, i, k = [], 0, 0
        while i < x.shape[0]:
            n = sizes[k % len(sizes)]
            out.append(r.process(x[i : i + n]))
            i, k = i + n, k + 1
        return np.concatenate(out)

    one_block = run([x.shape[0]])
    for sizes in ([1], [7, 4800, 13], [441], [4410, 1]):
        assert np.array_equal(run(sizes), one_block), sizes


def test_stream_resampler_has_no_click_at_block_edges() -> None:
    # A pure tone resampled block by block stays a pure tone: the error against the ideal tone is tiny
    # everywhere, including at every block boundary.
    rate = 48000
    t = np.arange(rate) / rate
    r = StreamResampler(rate)
    y = np.concatenate(
        [r.process(10000 * np.sin(2 * np.pi * 440 * t[i : i + 4800])) for i in range(0, rate, 4800)]
    )
    ideal = 10000 * np.sin(2 * np.pi * 440 * np.arange(y.shape[0]) / 16000)
    assert np.max(np.abs(y[200:] - ideal[200:])) < 15.0  # -56 dB, after the start-up transient


def test_16k_is_passed_through() -> None:
    r = StreamResampler(16000)
    x = np.arange(10.0)
    assert np.array_equal(r.process(x), x)


def test_rechunker_keeps_leftovers_and_rounds_to_int16() -> None:
    c = Rechunker(4)
    assert c.push(np.array([1.4, 2.6, 3.0])) == []
    out = c.push(np.array([4.0, 5.0, 6.0, 7.0, 8.0, 40000.0]))
    assert [o.tolist() for o in out] == [[1, 3, 3, 4], [5, 6, 7, 8]]
    assert out[0].dtype == np.int16
    assert c.push(np.array([1.0, 2.0, -40000.0]))[0].tolist() == [32767, 1, 2, -32768]


def test_stereo_is_mixed_down_to_the_mean() -> None:
    interleaved = np.array([100, 300, -50, 50, 7, 8], dtype=np.int16)
    assert mix_to_mono(interleaved, 2).tolist() == [200.0, 0.0, 7.5]
    assert mix_to_mono(interleaved, 1).tolist() == interleaved.tolist()


# -- settings ---------------------------------------------------------------------------------------------


def test_capture_settings_build_and_refuse_bad_values() -> None:
    s = build(CaptureSettings, {"device": 3, "device_rate_hz": 48000}, "capture")
    assert s.device == 3 and s.device_rate_hz == 48000
    assert build(CaptureSettings, {"device": "USB"}, "capture").device == "USB"
    with pytest.raises(ConfigError, match=r"capture\.retry_max_s"):
        build(CaptureSettings, {"retry_initial_s": 5.0, "retry_max_s": 1.0}, "capture")
    with pytest.raises(ConfigError, match=r"capture\.chunk_samples"):
        build(CaptureSettings, {"chunk_samples": 0}, "capture")


# -- WavSource --------------------------------------------------------------------------------------------


async def _collect(source: AudioSource, limit: int | None = None) -> list[np.ndarray]:
    chunks = []
    async for chunk in source.frames():
        chunks.append(chunk)
        if limit is not None and len(chunks) >= limit:
            source.close()
    return chunks


def test_wav_source_yields_every_sample_with_the_partial_chunk_last(tmp_path: Path) -> None:
    samples = (np.arange(4100) % 200 - 100).astype(np.int16)
    wavfile.write(tmp_path / "a.wav", samples)
    source = WavSource(tmp_path / "a.wav", chunk_samples=1000)
    assert isinstance(source, AudioSource)
    chunks = asyncio.run(_collect(source))
    assert [c.shape[0] for c in chunks] == [1000, 1000, 1000, 1000, 100]
    assert all(c.dtype == np.int16 for c in chunks)
    assert np.array_equal(np.concatenate(chunks), samples)
    assert source.dropped == 0


def test_wav_source_resamples_any_rate(tmp_path: Path) -> None:
    t = np.arange(48000) / 48000
    wavfile.write(tmp_path / "48k.wav", 8000 * np.sin(2 * np.pi * 300 * t), rate=48000)
    chunks = asyncio.run(_collect(WavSource(tmp_path / "48k.wav")))
    got = np.concatenate(chunks)
    assert got.shape[0] == 16000
    ideal = 8000 * np.sin(2 * np.pi * 300 * np.arange(16000) / 16000)
    assert np.max(np.abs(got[500:-500] - ideal[500:-500])) < 20


def test_wav_source_loops_until_closed(tmp_path: Path) -> None:
    samples = np.arange(2500, dtype=np.int16)
    wavfile.write(tmp_path / "a.wav", samples)
    chunks = asyncio.run(_collect(WavSource(tmp_path / "a.wav", loop=True, chunk_samples=1000), limit=7))
    assert len(chunks) == 7
    assert [c.shape[0] for c in chunks] == [1000, 1000, 500, 1000, 1000, 500, 1000]
    assert np.array_equal(np.concatenate(chunks[3:6]), samples)


def test_wav_source_realtime_is_paced_on_the_loop_clock(tmp_path: Path) -> None:
    # Judged on a virtual clock, so the test does not depend on machine speed.
    wavfile.write(tmp_path / "a.wav", np.zeros(8000, dtype=np.int16))

    class VirtualClockLoop(asyncio.SelectorEventLoop):
        def __init__(self) -> None:
            super().__init__()
            self.now = 0.0

        def time(self) -> float:
            return self.now

        def call_at(self, when: float, callback: Any, *args: Any, context: Any = None) -> Any:
            self.now = max(self.now, when)  # jump the clock to the next timer
            return super().call_at(when, callback, *args, context=context)

    loop = VirtualClockLoop()
    arrivals: list[float] = []

    async def main() -> None:
        async for _ in WavSource(tmp_path / "a.wav", realtime=True, chunk_samples=1600).frames():
            arrivals.append(loop.time())

    try:
        loop.run_until_complete(main())
    finally:
        loop.close()
    assert arrivals == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])


def test_wav_source_refuses_a_bad_file_at_construction(tmp_path: Path) -> None:
    with pytest.raises(AudioError, match="no such file"):
        WavSource(tmp_path / "missing.wav")
    (tmp_path / "junk.wav").write_bytes(b"not a wav at all")
    with pytest.raises(AudioError, match=r"junk\.wav"):
        WavSource(tmp_path / "junk.wav")


# -- PyAudioSource against a fake PortAudio (queue, drops, retries, stalls) ----------------------------------


class FakeStream:
    def __init__(self, backend: FakeBackend, callback: Any, blocks: list[bytes], frames: int) -> None:
        self.backend, self.callback, self.blocks, self.frames = backend, callback, blocks, frames
        self.closed = False
        self._thread: threading.Thread | None = None

    def deliver_now(self) -> None:
        for block in self.blocks:
            self.callback(block, self.frames, {}, 0)

    def deliver_in_thread(self) -> None:
        def run() -> None:
            for block in self.blocks:
                if self.closed or self.callback(block, self.frames, {}, 0)[1] != FakeBackend.paContinue:
                    return
            # then nothing more: the device went silent (unplugged without an error)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop_stream(self) -> None:
        self.closed = True
        if self._thread is not None:
            self._thread.join()

    def close(self) -> None:
        self.backend.closed_streams += 1


class FakeBackend:
    """Enough of the pyaudio module for PyAudioSource: devices, open with a callback, failures on demand."""

    paInt16 = 8
    paContinue = 0
    paAbort = 2
    paInputOverflow = 2

    def __init__(self, sessions: list[list[bytes] | str], synchronous: bool = False) -> None:
        # Each open takes the next session: a string is an error message, a list the blocks it delivers.
        self.sessions = list(sessions)
        self.synchronous = synchronous
        self.opens: list[dict[str, Any]] = []
        self.closed_streams = 0
        self.terminated = 0
        self.open_gate: threading.Event | None = None  # when set, open blocks until the event is set
        self.opening = threading.Event()

    def PyAudio(self) -> FakeBackend:  # pyaudio's spelling
        return self

    def terminate(self) -> None:
        self.terminated += 1

    def get_device_count(self) -> int:
        return 3

    def get_device_info_by_index(self, i: int) -> dict[str, Any]:
        infos = [
            {"index": 0, "name": "HDA Intel PCH: ALC3246 Analog (hw:0,0)", "maxInputChannels": 2},
            {"index": 1, "name": "HDMI 0", "maxInputChannels": 0},
            {"index": 2, "name": "USB PnP Sound Device: Audio (hw:1,0)", "maxInputChannels": 1},
        ]
        return {**infos[i], "defaultSampleRate": 48000.0}

    def get_default_input_device_info(self) -> dict[str, Any]:
        return self.get_device_info_by_index(0)

    def is_format_supported(self, rate: float, **kwargs: Any) -> bool:
        return True

    def open(self, **kwargs: Any) -> FakeStream:
        self.opens.append(kwargs)
        self.opening.set()
        if self.open_gate is not None:
            self.open_gate.wait()
        session = self.sessions.pop(0) if self.sessions else []
        if isinstance(session, str):
            raise OSError(-9996, session)
        stream = FakeStream(self, kwargs["stream_callback"], session, kwargs["frames_per_buffer"])
        if self.synchronous:
            stream.deliver_now()  # before open returns: every block is queued before anyone consumes
        else:
            stream.deliver_in_thread()
        return stream


def _blocks(values: range, samples: int = 1600) -> list[bytes]:
    return [np.full(samples, v, dtype="<i2").tobytes() for v in values]


def _settings(**kw: Any) -> CaptureSettings:
    base: dict[str, Any] = {
        "device": "USB",
        "device_rate_hz": 16000,
        "chunk_samples": 1600,
        "queue_chunks": 50,
        "retry_initial_s": 0.01,
        "retry_max_s": 0.04,
        "stall_timeout_s": 0.2,
    }
    return CaptureSettings(**{**base, **kw})


def test_full_queue_drops_the_oldest_and_counts() -> None:
    backend = FakeBackend([_blocks(range(1, 21))], synchronous=True)
    records: list[dict[str, Any]] = []
    source = PyAudioSource(_settings(queue_chunks=5), emit=records.append, backend=backend)
    chunks = asyncio.run(_collect(source, limit=5))
    assert [int(c[0]) for c in chunks] == [16, 17, 18, 19, 20]  # the newest survive
    assert source.dropped == 15
    overruns = [r for r in records if r["event"] == "overrun"]
    assert len(overruns) == 1 and overruns[0]["policy"] == "drop_oldest"


def test_device_by_name_and_stream_parameters() -> None:
    backend = FakeBackend([_blocks(range(1, 4), samples=4800)], synchronous=True)
    source = PyAudioSource(_settings(device_rate_hz=0, queue_chunks=10), backend=backend)
    chunks = asyncio.run(_collect(source, limit=2))
    opened = backend.opens[0]
    assert opened["input_device_index"] == 2  # "USB" matched by part of the name
    assert opened["rate"] == 48000  # the device's default rate, resampled
    assert opened["frames_per_buffer"] == 4800  # one callback per 16 kHz chunk
    assert opened["channels"] == 1
    assert all(c.shape[0] == 1600 for c in chunks)
    assert backend.terminated >= 1  # closing released PortAudio


def test_open_failures_are_retried_with_exponential_backoff_then_audio_flows() -> None:
    backend = FakeBackend(["Device unavailable"] * 4 + [_blocks(range(1, 4))])
    records: list[dict[str, Any]] = []
    source = PyAudioSource(_settings(), emit=records.append, backend=backend)
    chunks = asyncio.run(_collect(source, limit=3))
    assert [int(c[0]) for c in chunks] == [1, 2, 3]
    retries = [r for r in records if r["event"] == "capture_retry"]
    assert [r["attempt"] for r in retries] == [1, 2, 3, 4]
    assert [r["retry_in_s"] for r in retries] == [0.01, 0.02, 0.04, 0.04]  # doubling, capped at retry_max_s
    assert all("Device unavailable" in r["reason"] for r in retries)
    assert records[-1]["event"] == "capture_open"
    assert backend.terminated == 5  # every failed attempt released PortAudio


def test_a_device_that_goes_silent_is_reopened() -> None:
    backend = FakeBackend([_blocks(range(1, 3)), "Device unavailable", _blocks(range(10, 13))])
    records: list[dict[str, Any]] = []
    source = PyAudioSource(_settings(), emit=records.append, backend=backend)
    chunks = asyncio.run(_collect(source, limit=5))
    assert [int(c[0]) for c in chunks] == [1, 2, 10, 11, 12]
    events = [r["event"] for r in records]
    assert events == ["capture_open", "capture_lost", "capture_retry", "capture_open"]
    assert "no audio" in records[1]["reason"]
    assert backend.closed_streams >= 1


def test_a_missing_device_names_the_inputs() -> None:
    backend = FakeBackend([])
    with pytest.raises(CaptureError, match=r"'Blue Yeti'.*USB PnP Sound Device"):
        find_device(backend, "Blue Yeti")
    with pytest.raises(CaptureError, match="no input device with that index"):
        find_device(backend, 1)  # HDMI has no input channels
    assert find_device(backend, 0)[0] == 0
    assert find_device(backend, "default")[0] == 0
    assert find_device(backend, "usb pnp sound device: audio (hw:1,0)")[0] == 2


def test_close_during_backoff_ends_frames() -> None:
    backend = FakeBackend(["Device unavailable"] * 1000)
    records: list[dict[str, Any]] = []
    source = PyAudioSource(
        _settings(retry_initial_s=0.05, retry_max_s=0.05), emit=records.append, backend=backend
    )

    async def main() -> list[np.ndarray]:
        async def close_after_retries() -> None:
            while len(records) < 2:
                await asyncio.sleep(0.01)
            source.close()

        async with asyncio.TaskGroup() as group:
            group.create_task(close_after_retries(), name="closer")
            collected = group.create_task(_collect(source), name="collect")
        return collected.result()

    assert asyncio.run(main()) == []
    assert all(r["event"] == "capture_retry" for r in records)


def test_cancelled_while_opening_closes_the_stream_once_it_opens() -> None:
    backend = FakeBackend([_blocks(range(1, 3))])
    backend.open_gate = threading.Event()
    closed = threading.Event()
    original_terminate = backend.terminate

    def terminate() -> None:
        original_terminate()
        closed.set()

    backend.terminate = terminate  # type: ignore[method-assign]
    source = PyAudioSource(_settings(), backend=backend)

    async def main() -> None:
        task = asyncio.create_task(_collect(source), name="collect")
        await asyncio.to_thread(backend.opening.wait, 10.0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        backend.open_gate.set()  # PortAudio finishes opening for nobody
        assert await asyncio.to_thread(closed.wait, 10.0), "the late stream was never closed"

    asyncio.run(main())
    assert backend.closed_streams == 1


# -- the real thing: PyAudio -> PortAudio -> ALSA file plugin ----------------------------------------------

ASOUNDRC = """\
# A capture device that reads raw s16le frames from a FIFO ({fifo}); playback goes to /dev/null.
pcm.handd_test {{
    type file
    slave.pcm "null"
    file "/dev/null"
    infile "{fifo}"
    format "raw"
}}
"""


def write_asoundrc(home: Path, fifo: Path) -> None:
    (home / ".asoundrc").write_text(ASOUNDRC.format(fifo=fifo))


def _capture_through_alsa(
    tmp_path: Path, payload: np.ndarray, expect: int, *extra: str
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    pytest.importorskip("pyaudio", reason="pyaudio (PortAudio bindings) is not installed")
    home = tmp_path / "home"
    home.mkdir()
    fifo = tmp_path / "mic.fifo"
    write_asoundrc(home, fifo)
    (tmp_path / "payload.raw").write_bytes(payload.astype("<i2").tobytes())
    env = {k: v for k, v in os.environ.items() if k not in ("ALSA_CONFIG_PATH", "ALSA_PCM_NAME", "AUDIODEV")}
    env["HOME"] = str(home)
    env["JACK_NO_START_SERVER"] = "1"
    out = tmp_path / "out.npz"
    cmd = [sys.executable, str(CHILD), str(tmp_path / "payload.raw"), str(out), "--fifo", str(fifo)]
    result = subprocess.run(
        [*cmd, "--expect", str(expect), *extra], env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-3000:]
    data = np.load(out)
    return data["samples"], json.loads(str(data["records"]))


def _offset(captured: np.ndarray, reference: np.ndarray) -> int:
    """Where ``reference`` starts in ``captured`` (allowing leading zeros or a lag), by cross-correlation."""
    probe = reference[:4000].astype(np.float64)
    scores = np.correlate(captured[:8000].astype(np.float64), probe, mode="valid")
    return int(np.argmax(scores))


def _noise(shape: tuple[int, ...], seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal(shape) * 3000).astype(np.int16)


def test_alsa_file_device_16k_mono_is_captured_sample_exact(tmp_path: Path) -> None:
    payload = _noise((40000,), seed=1)
    captured, records = _capture_through_alsa(tmp_path, payload, 32000, "--rate", "16000", "--channels", "1")
    offset = _offset(captured, payload)
    assert offset < 1600
    n = min(32000 - offset, 30000)
    assert np.array_equal(captured[offset : offset + n], payload[:n])
    assert records[0]["event"] == "capture_open" and records[0]["device"] == "handd_test"


def test_alsa_file_device_48k_stereo_is_mixed_down_and_resampled(tmp_path: Path) -> None:
    payload = _noise((120000, 2), seed=2)  # 2.5 s at 48 kHz, left and right independent
    captured, records = _capture_through_alsa(
        tmp_path, payload.reshape(-1), 32000, "--rate", "48000", "--channels", "2"
    )
    reference = np.clip(np.round(resample_poly(payload.astype(np.float64).mean(axis=1), 1, 3)), -32768, 32767)
    offset = _offset(captured, reference)
    assert offset < 1600
    n = min(32000 - offset, 30000)
    assert np.max(np.abs(captured[offset : offset + n] - reference[:n])) <= 1.0
    assert records[0]["rate_hz"] == 48000 and records[0]["channels"] == 2


def test_alsa_device_default_rate_and_auto_channels(tmp_path: Path) -> None:
    # device_rate_hz 0 takes the device's default (ALSA's null device says 44.1 kHz); channels 0 picks mono.
    payload = _noise((110250,), seed=3)
    captured, records = _capture_through_alsa(tmp_path, payload, 32000, "--rate", "0", "--channels", "0")
    assert records[0]["rate_hz"] == 44100 and records[0]["channels"] == 1
    reference = np.clip(np.round(resample_poly(payload.astype(np.float64), 160, 441)), -32768, 32767)
    offset = _offset(captured, reference)
    assert offset < 1600
    n = min(32000 - offset, 30000)
    assert np.max(np.abs(captured[offset : offset + n] - reference[:n])) <= 1.0


def test_alsa_device_that_appears_late_is_retried_then_captured(tmp_path: Path) -> None:
    payload = _noise((40000,), seed=4)
    captured, records = _capture_through_alsa(tmp_path, payload, 32000, "--late", "3", "--device", "handd")
    retries = [r for r in records if r["event"] == "capture_retry"]
    assert len(retries) >= 3
    assert "no input device" in retries[0]["reason"]
    assert [r["retry_in_s"] for r in retries[:3]] == [0.05, 0.1, 0.2]
    assert records[-1]["event"] == "capture_open"
    offset = _offset(captured, payload)
    n = min(32000 - offset, 30000)
    assert np.array_equal(captured[offset : offset + n], payload[:n])
