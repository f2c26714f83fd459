"""Capture: audio into the pipeline as int16 mono 16 kHz chunks.

Two sources behind one `AudioSource` protocol:

- `PyAudioSource`: a microphone through PyAudio (PortAudio, ALSA on Linux). PortAudio's callback thread
  mixes each block down to mono, resamples it to 16 kHz (`StreamResampler`, stateful, so chunk edges are
  seamless), cuts it into ``chunk_samples`` chunks and hands them to the event loop with
  ``loop.call_soon_threadsafe`` into a bounded queue. When the queue is full the **oldest** chunk is
  dropped and counted in ``dropped`` (the newest audio is what the user is saying now). A device that
  cannot be opened, or stops delivering audio for ``stall_timeout_s``, is closed and opened again with
  exponential backoff; every attempt is reported through ``emit`` (``capture_retry``), never raised.
- `WavSource`: a recording (any rate, resampled), optionally looped and paced in real time; the final
  partial chunk of a pass is yielded too.
- `StallingSource`: fault injection, another source that stops delivering audio for a while (the daemon's
  stall guard is tested with it).

pyaudio is imported only when a `PyAudioSource` opens, so the rest of handd runs without it.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import threading
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from math import gcd
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

from handd.errors import CaptureError, ConfigError
from handd.listen import wavfile
from handd.listen.features import SAMPLE_RATE
from handd.settings import setting

Int16Array = npt.NDArray[np.int16]
Float64Array = npt.NDArray[np.float64]
Emit = Callable[[dict[str, Any]], None]
T = TypeVar("T")


def _no_emit(record: dict[str, Any]) -> None:
    del record


@runtime_checkable
class AudioSource(Protocol):
    """Where the pipeline's audio comes from: int16 mono 16 kHz chunks, in order."""

    @property
    def dropped(self) -> int:
        """Chunks lost because the consumer fell behind (overruns)."""
        ...

    def frames(self) -> AsyncIterator[Int16Array]:
        """The chunks, until the source ends or is closed."""
        ...

    def close(self) -> None:
        """Stop: `frames` ends soon after. Safe to call more than once, from the event loop."""
        ...


@dataclass(frozen=True)
class CaptureSettings:
    """The microphone and how its audio reaches the pipeline."""

    device: str | int = setting(
        "USB",
        "input device: a case-insensitive part of its name (the first capture device whose name contains it; "
        "an exact name wins), a device index, or 'default' (ALSA's default: in a system service usually "
        "the SoC's own audio, not the USB microphone); `handd devices` lists them",
    )
    device_rate_hz: int = setting(
        0, "rate to open the device at, Hz (0 = the device's default); resampled to 16 kHz", min=0, max=384000
    )
    channels: int = setting(
        0, "channels to open (0 = mono if the device offers it, else stereo)", min=0, max=2
    )
    chunk_samples: int = setting(
        1600, "samples per chunk handed to the pipeline, at 16 kHz", min=16, max=16000
    )
    queue_chunks: int = setting(
        50, "chunks the queue holds before the oldest is dropped (50 x 1600 = 5 s)", min=2, max=10000
    )
    retry_initial_s: float = setting(0.5, "first wait before reopening a failed device, seconds", min=0.001)
    retry_max_s: float = setting(10.0, "longest wait between reopening attempts, seconds", min=0.001)
    stall_timeout_s: float = setting(
        2.0, "wall-clock seconds without audio after which the device is reopened", min=0.05
    )
    close_timeout_s: float = setting(
        2.0, "how long closing a stuck stream may take before it is abandoned, seconds", min=0.01
    )

    def check(self, key_path: str) -> None:
        prefix = f"{key_path}." if key_path else ""
        if self.retry_max_s < self.retry_initial_s:
            raise ConfigError(
                f"{prefix}retry_max_s",
                f"{self.retry_max_s} is below retry_initial_s {self.retry_initial_s}",
                self.retry_max_s,
            )
        if isinstance(self.device, int) and self.device < 0:
            raise ConfigError(f"{prefix}device", f"device index {self.device} is negative", self.device)


# ----------------------------------------------------------------------------------------------------------
# Streaming resampler


def warm_up() -> None:
    """Import what a resampling microphone's first open needs (scipy.signal, for the filter: 2 s here, 21 s
    in the emulated arm64 root), so the daemon pays for it at start-up, before its audio-stall clock runs,
    not inside the first open, where a slow board would report a stall that is not one."""
    import scipy.signal  # noqa: F401


class StreamResampler:
    """Polyphase rational resampling, block by block, equal to `scipy.signal.resample_poly` on the whole.

    Same filter as resample_poly (Kaiser-windowed FIR, beta 5, ``10 * max(up, down)`` taps each side) and the
    same alignment: output ``m`` is ``sum_k h[k] * xu[m * down + half_len - k]`` over the zero-stuffed input
    ``xu``. Input before the stream start counts as zeros; an output is produced once all the input it
    needs has arrived, so the stream lags by ``half_len / up`` input samples (0.6 ms for 48 kHz).
    Each block is filtered with `scipy.signal.upfirdn` (what resample_poly itself calls) over the input
    history it needs, starting at an input index whose zero-stuffed position lines up with the output
    phase, so every output is the same sum of the same products as on the whole signal: any chunking
    gives the same output, and `finish` gives the tail resample_poly has.
    """

    def __init__(self, rate_in: int, rate_out: int = SAMPLE_RATE) -> None:
        if rate_in <= 0 or rate_out <= 0:
            raise ValueError(f"rates must be positive, got {rate_in} -> {rate_out}")
        common = gcd(rate_in, rate_out)
        self.up = rate_out // common
        self.down = rate_in // common
        self.passthrough = self.up == self.down
        self._half_len = 0
        self._h: Float64Array = np.ones(1)
        if not self.passthrough:
            from scipy.signal import firwin

            max_rate = max(self.up, self.down)
            self._half_len = 10 * max_rate
            self._h = firwin(2 * self._half_len + 1, 1.0 / max_rate, window=("kaiser", 5.0)) * self.up
        # A segment must start at an input index s with s * up = half_len (mod down), so that upfirdn's
        # output grid (every down-th zero-stuffed position from the segment start) hits ours.
        self._phase_start = (self._half_len * pow(self.up, -1, self.down)) % self.down if self.down > 1 else 0
        self._history: Float64Array = np.zeros(0)
        self._history_start = 0  # absolute input index of _history[0]
        self._inputs = 0  # input samples received
        self._outputs = 0  # output samples produced

    def process(self, block: npt.NDArray[Any]) -> Float64Array:
        """Resample the next ``block`` of input; returns every output sample now computable."""
        x = np.asarray(block, dtype=np.float64)
        self._inputs += x.shape[0]
        if self.passthrough:
            self._outputs += x.shape[0]
            return x.copy()
        buffer = np.concatenate((self._history, x)) if self._history.shape[0] else x
        # Output m needs input up to index (m * down + half_len) // up.
        last_output = (self._inputs * self.up - 1 - self._half_len) // self.down
        count = last_output + 1 - self._outputs
        if count <= 0:
            self._keep(buffer)
            return np.zeros(0)
        from scipy.signal import upfirdn

        t0 = self._outputs * self.down + self._half_len
        start = self._segment_start(self._outputs)
        if start < self._history_start:  # only before the stream start: those inputs are zeros
            buffer = np.concatenate((np.zeros(self._history_start - start), buffer))
            self._history_start = start
        segment = buffer[start - self._history_start :]
        first = (t0 - start * self.up) // self.down
        y = upfirdn(self._h, segment, self.up, self.down)[first : first + count]
        self._outputs += count
        self._keep(buffer)
        return np.asarray(y, dtype=np.float64)

    def finish(self) -> Float64Array:
        """The outputs still owed at the end of the stream, as if zeros followed it (what resample_poly does):
        after `finish` the stream has produced ``ceil(inputs * up / down)`` samples in all."""
        total = -(-self._inputs * self.up // self.down)
        if self.passthrough or self._outputs >= total:
            return np.zeros(0)
        tail = self.process(np.zeros(self._half_len // self.up + 2))
        return tail[: max(0, tail.shape[0] - (self._outputs - total))]

    def _segment_start(self, output: int) -> int:
        # The earliest input output `output` uses is (t - len(h) + 1) / up; step back to the aligned index.
        need = (output * self.down + self._half_len - (self._h.shape[0] - 1)) // self.up
        return int(need - (need - self._phase_start) % self.down)

    def _keep(self, buffer: Float64Array) -> None:
        # Keep the input the next output still needs, from its aligned segment start.
        keep_from = min(self._segment_start(self._outputs), self._inputs)
        cut = keep_from - self._history_start
        if cut > 0:
            self._history = buffer[cut:].copy()
            self._history_start = keep_from
        else:
            self._history = buffer


class Rechunker:
    """Cuts a stream of variable-size blocks into fixed-size chunks, keeping the leftover for next time."""

    def __init__(self, chunk_samples: int) -> None:
        self.chunk_samples = chunk_samples
        self._pending: list[Float64Array] = []
        self._pending_len = 0

    def push(self, block: Float64Array) -> list[Int16Array]:
        if block.shape[0]:
            self._pending.append(block)
            self._pending_len += block.shape[0]
        n = self.chunk_samples
        if self._pending_len < n:
            return []
        joined = np.concatenate(self._pending)
        full = (joined.shape[0] // n) * n
        rest = joined[full:]
        self._pending = [rest] if rest.shape[0] else []
        self._pending_len = rest.shape[0]
        return [_to_int16(joined[i : i + n]) for i in range(0, full, n)]

    def rest(self) -> list[Int16Array]:
        """The leftover shorter than a chunk (the end of a stream), if any; the rechunker is empty after."""
        if not self._pending_len:
            return []
        joined = np.concatenate(self._pending)
        self._pending, self._pending_len = [], 0
        return [_to_int16(joined)]


def _to_int16(samples: Float64Array) -> Int16Array:
    return np.clip(np.round(samples), -32768, 32767).astype(np.int16)


def mix_to_mono(interleaved: Int16Array, channels: int) -> Float64Array:
    """Interleaved int16 frames -> mono float64 (int16 units), the mean of the channels."""
    if channels == 1:
        return interleaved.astype(np.float64)
    usable = (interleaved.shape[0] // channels) * channels
    return np.asarray(interleaved[:usable].reshape(-1, channels).mean(axis=1), dtype=np.float64)


# ----------------------------------------------------------------------------------------------------------
# WAV files


class WavSource:
    """A recording as an `AudioSource`, streamed from the file a block at a time.

    The file is opened and fully checked at construction (errors name it; see `wavfile.WavReader`); the
    samples are read, mixed down and resampled block by block (`StreamResampler`, stateful, so the chunks
    are the ones resampling the whole file would give), so memory does not grow with the recording's length.
    """

    def __init__(
        self,
        path: str | Path,
        loop: bool = False,
        realtime: bool = False,
        chunk_samples: int = 1600,
    ) -> None:
        if chunk_samples <= 0:
            raise ValueError(f"chunk_samples must be positive, got {chunk_samples}")
        self.path = Path(path)
        self._reader = wavfile.WavReader(path)
        self.rate = self._reader.rate
        self.loop = loop
        self.realtime = realtime
        self.chunk_samples = chunk_samples
        self._closed = False

    @property
    def dropped(self) -> int:
        return 0

    @property
    def samples_per_pass(self) -> int:
        """Samples at 16 kHz one pass over the file yields (what resampling the whole file gives)."""
        return -(-self._reader.frames * SAMPLE_RATE // self.rate)

    @property
    def duration_s(self) -> float:
        return float(self.samples_per_pass / SAMPLE_RATE)

    def close(self) -> None:
        self._closed = True
        self._reader.close()

    def _one_pass(self) -> Iterator[Int16Array]:
        # Blocks of a quarter second: the file reads are small enough to stay on the event loop (page cache,
        # well under a millisecond each), which keeps a replay deterministic, and the resampler's work
        # arrays stay a few MB whatever the rate.
        resampler = StreamResampler(self.rate, SAMPLE_RATE)
        rechunker = Rechunker(self.chunk_samples)
        for block in self._reader.blocks(max(self.rate // 4, 1)):
            yield from rechunker.push(resampler.process(block))
        yield from rechunker.push(resampler.finish())
        yield from rechunker.rest()

    async def frames(self) -> AsyncIterator[Int16Array]:
        loop = asyncio.get_running_loop()
        started = loop.time()
        yielded = 0
        while not self._closed:
            for chunk in self._one_pass():
                if self._closed:
                    return
                if self.realtime:
                    # Pace on the stream clock (no drift): a chunk is due when its last sample was "heard".
                    delay = started + (yielded + chunk.shape[0]) / SAMPLE_RATE - loop.time()
                    await asyncio.sleep(max(0.0, delay))
                else:
                    await asyncio.sleep(0)  # let the rest of the pipeline run between chunks
                if self._closed:
                    return
                yielded += chunk.shape[0]
                yield chunk
                if self._closed:  # closed while the consumer had the chunk: read no further
                    return
            if not self.loop:
                return


class StallingSource:
    """Fault injection (``audio.source: stalling``): another source's audio that stops for a while.

    It passes ``inner``'s chunks on until ``stall_after_s`` of audio have gone through, then yields nothing
    for ``stall_for_s`` wall-clock seconds (0: until closed), as a USB microphone that is unplugged, or a
    PyAudio stream being reopened, does; then it goes on with ``inner``. Records ``audio_stall_injected``
    and ``audio_stall_over`` mark the stall (their ``ts`` is the wall time).
    """

    def __init__(
        self, inner: AudioSource, stall_after_s: float, stall_for_s: float, emit: Emit | None = None
    ) -> None:
        self.inner = inner
        self.stall_after_s = stall_after_s
        self.stall_for_s = stall_for_s
        self.emit = emit or _no_emit
        self._closed = asyncio.Event()

    @property
    def dropped(self) -> int:
        return self.inner.dropped

    def close(self) -> None:
        self._closed.set()
        self.inner.close()

    async def frames(self) -> AsyncIterator[Int16Array]:
        yielded = 0
        stalled = False
        async for chunk in self.inner.frames():
            yield chunk
            yielded += chunk.shape[0]
            if stalled or yielded < self.stall_after_s * SAMPLE_RATE:
                continue
            stalled = True
            audio_t = round(yielded / SAMPLE_RATE, 3)
            self.emit({"event": "audio_stall_injected", "for_s": self.stall_for_s, "audio_t": audio_t})
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.stall_for_s or None):
                    await self._closed.wait()
            if self._closed.is_set():
                return
            self.emit({"event": "audio_stall_over", "audio_t": audio_t})


# ----------------------------------------------------------------------------------------------------------
# PyAudio


class _StreamGone(Exception):
    """The open stream stopped delivering audio (internal: triggers a reopen)."""


class _Opened:
    """One open PyAudio instance and stream, with the per-stream conversion state."""

    def __init__(self, audio: Any, stream: Any, device_name: str, rate: int, channels: int) -> None:
        self.audio = audio
        self.stream = stream
        self.device_name = device_name
        self.rate = rate
        self.channels = channels


class PyAudioSource:
    """A microphone through PyAudio; see the module docstring for threading, drops and retries.

    ``backend`` is the pyaudio module or an object with the same interface (tests pass a fake one);
    by default pyaudio is imported when the device is first opened.
    """

    def __init__(
        self, settings: CaptureSettings | None = None, emit: Emit | None = None, backend: Any = None
    ):
        self.settings = settings or CaptureSettings()
        self.emit = emit or _no_emit
        self._backend = backend
        self._dropped = 0
        self.device_overflows = 0
        """Blocks PortAudio itself flagged as overflowed (the device buffer overran before the callback)."""
        self.retries = 0
        self.candidates: list[str] = []
        """The capture devices PortAudio listed at the last open (``2: 'USB PnP Sound Device: ...'``)."""
        self.device_name: str | None = None
        """The device open now, None while there is none."""
        self.last_error: str | None = None
        self._closed = False
        self._queue: asyncio.Queue[tuple[int, Int16Array]] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._generation = 0
        self._yielded_samples = 0
        self._in_overrun = False
        self._wake = asyncio.Event()

    @property
    def dropped(self) -> int:
        return self._dropped

    def status(self) -> dict[str, Any]:
        """For `handctl status`: the device wanted, the one open (None: no audio), the candidates seen."""
        return {
            "device": self.device_name,
            "wanted": self.settings.device,
            "candidates": list(self.candidates),
            "retries": self.retries,
            "last_error": self.last_error,
        }

    def close(self) -> None:
        self._closed = True
        self._wake.set()

    async def frames(self) -> AsyncIterator[Int16Array]:
        s = self.settings
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue(maxsize=s.queue_chunks)
        delay = s.retry_initial_s
        attempt = 0
        while not self._closed:
            try:
                # If we are cancelled while PortAudio is still opening, the stream is closed once it opens.
                opened = await _in_daemon_thread(
                    self._open, None, "handd-capture-open", on_abandoned=_close_in_background
                )
            except CaptureError as error:
                attempt += 1
                self.retries += 1
                self.last_error = str(error)
                self.emit(
                    {
                        "event": "capture_retry",
                        "device": str(s.device),
                        "attempt": attempt,
                        "retry_in_s": delay,
                        "reason": str(error),
                        "audio_t": self._audio_t(),
                    }
                )
                await self._sleep_unless_closed(delay)
                delay = min(delay * 2.0, s.retry_max_s)
                continue
            attempt = 0
            delay = s.retry_initial_s
            self.device_name = opened.device_name
            self.emit(
                {
                    "event": "capture_open",
                    "device": opened.device_name,
                    "rate_hz": opened.rate,
                    "channels": opened.channels,
                    "audio_t": self._audio_t(),
                }
            )
            try:
                async for chunk in self._chunks_of(opened):
                    yield chunk
            except _StreamGone as gone:
                self.emit(
                    {
                        "event": "capture_lost",
                        "device": opened.device_name,
                        "reason": str(gone),
                        "audio_t": self._audio_t(),
                    }
                )
            finally:
                self.device_name = None
                await self._close_opened(opened)

    async def _chunks_of(self, opened: _Opened) -> AsyncIterator[Int16Array]:
        assert self._queue is not None
        generation = self._generation
        while not self._closed:
            get = asyncio.ensure_future(self._queue.get())
            wake = asyncio.ensure_future(self._wake.wait())
            try:
                done, _ = await asyncio.wait(
                    {get, wake}, timeout=self.settings.stall_timeout_s, return_when=asyncio.FIRST_COMPLETED
                )
            finally:
                wake.cancel()
                if not get.done():
                    get.cancel()
            if get not in done:
                if self._closed:
                    return
                raise _StreamGone(f"no audio for {self.settings.stall_timeout_s} s")
            chunk_generation, chunk = get.result()
            if chunk_generation != generation:
                continue  # a late block from a stream already closed
            if self._in_overrun and self._queue.qsize() < self._queue.maxsize // 2:
                self._in_overrun = False  # caught up: the next drop starts a new overrun record
            self._yielded_samples += chunk.shape[0]
            yield chunk

    async def _sleep_unless_closed(self, seconds: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._wake.wait(), timeout=seconds)

    def _audio_t(self) -> float:
        return self._yielded_samples / SAMPLE_RATE

    # -- the callback thread side ------------------------------------------------------------------------

    def _enqueue(self, generation: int, chunk: Int16Array) -> None:
        """On the event loop: put a chunk, dropping the oldest when the queue is full."""
        queue = self._queue
        if queue is None or generation != self._generation:
            return
        if queue.full():
            queue.get_nowait()
            self._dropped += 1
            if not self._in_overrun:
                self._in_overrun = True
                self.emit(
                    {
                        "event": "overrun",
                        "stage": "capture",
                        "dropped": self._dropped,
                        "policy": "drop_oldest",
                        "audio_t": self._audio_t(),
                    }
                )
        queue.put_nowait((generation, chunk))

    def _make_callback(self, generation: int, channels: int, rate: int) -> Callable[..., Any]:
        loop = self._loop
        assert loop is not None
        resampler = StreamResampler(rate, SAMPLE_RATE)
        rechunker = Rechunker(self.settings.chunk_samples)
        backend = self._backend
        continue_flag = backend.paContinue
        abort_flag = backend.paAbort
        overflow_flag = getattr(backend, "paInputOverflow", 0x2)

        def callback(
            in_data: bytes | None, frame_count: int, time_info: Any, status: int
        ) -> tuple[None, int]:
            del frame_count, time_info
            if self._closed or generation != self._generation:
                return (None, abort_flag)
            if status & overflow_flag:
                self.device_overflows += 1
            if not in_data:
                return (None, continue_flag)
            mono = mix_to_mono(np.frombuffer(in_data, dtype="<i2"), channels)
            for chunk in rechunker.push(resampler.process(mono)):
                try:
                    loop.call_soon_threadsafe(self._enqueue, generation, chunk)
                except RuntimeError:  # the loop is closed: we are shutting down
                    return (None, abort_flag)
            return (None, continue_flag)

        return callback

    # -- opening and closing (in worker threads: PortAudio calls block) -----------------------------------

    def _open(self) -> _Opened:
        s = self.settings
        if self._backend is None:
            try:
                import pyaudio
            except ImportError as error:
                raise CaptureError(str(s.device), f"pyaudio is not installed ({error})") from error
            self._backend = pyaudio
        backend = self._backend
        try:
            audio = start_portaudio(backend)
        except Exception as error:  # PortAudio initialisation failed: report it and retry later
            raise CaptureError(str(s.device), f"PortAudio failed to start: {error}") from error
        try:
            self.candidates = [describe_input(i, info) for i, info in input_devices(audio)]
            index, info = find_device(audio, s.device)
            rate = s.device_rate_hz or round(float(info.get("defaultSampleRate", SAMPLE_RATE)))
            channels = self._choose_channels(audio, index, info, rate)
            self._generation += 1
            generation = self._generation
            frames_per_buffer = max(1, round(s.chunk_samples * rate / SAMPLE_RATE))
            stream = audio.open(
                format=backend.paInt16,
                channels=channels,
                rate=rate,
                input=True,
                input_device_index=index,
                frames_per_buffer=frames_per_buffer,
                stream_callback=self._make_callback(generation, channels, rate),
            )
        except CaptureError:
            audio.terminate()
            raise
        except Exception as error:  # PortAudio reports a vanished or busy device as OSError/IOError
            audio.terminate()
            raise CaptureError(str(s.device), f"cannot open the input stream: {error}") from error
        return _Opened(audio, stream, str(info.get("name", index)), rate, channels)

    def _choose_channels(self, audio: Any, index: int, info: dict[str, Any], rate: int) -> int:
        wanted = self.settings.channels
        if wanted:
            return wanted
        max_channels = int(info.get("maxInputChannels", 1))
        for channels in (1, 2):
            if channels > max_channels:
                break
            try:
                if audio.is_format_supported(
                    rate, input_device=index, input_channels=channels, input_format=self._backend.paInt16
                ):
                    return channels
            except ValueError:  # pyaudio raises ValueError for an unsupported format
                continue
        return min(2, max(1, max_channels))

    async def _close_opened(self, opened: _Opened) -> None:
        self._generation += 1  # late callbacks of this stream abort themselves and are not queued
        try:
            await _in_daemon_thread(
                lambda: _close_blocking(opened), self.settings.close_timeout_s, "handd-capture-close"
            )
        except TimeoutError:
            self.emit(
                {
                    "event": "capture_close_abandoned",
                    "device": opened.device_name,
                    "timeout_s": self.settings.close_timeout_s,
                    "audio_t": self._audio_t(),
                }
            )
        except Exception as error:  # a stream that fails to close is already gone; the reopen goes on
            self.emit(
                {
                    "event": "capture_close_failed",
                    "device": opened.device_name,
                    "reason": str(error),
                    "audio_t": self._audio_t(),
                }
            )


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """File descriptor 2 to /dev/null for the duration: PortAudio's start-up probes of JACK (and ALSA's of
    its plugins) print to the process's stderr, from C, on every (re)open; a service's journal gets nothing
    from them. Other threads' stderr in that moment is lost too: handd's own records go to stdout."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
        finally:
            os.close(null)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def start_portaudio(backend: Any) -> Any:
    """``backend.PyAudio()`` (PortAudio's initialisation and device scan) without JACK's noise.

    JACK_NO_START_SERVER stops libjack from trying to start a JACK server for a daemon that has none.
    """
    os.environ.setdefault("JACK_NO_START_SERVER", "1")
    with _quiet_stderr():
        return backend.PyAudio()


def input_devices(audio: Any) -> list[tuple[int, dict[str, Any]]]:
    """(index, info) of every device with input channels, in PortAudio's order."""
    infos = [audio.get_device_info_by_index(i) for i in range(audio.get_device_count())]
    return [(i, info) for i, info in enumerate(infos) if int(info.get("maxInputChannels", 0)) > 0]


def describe_input(index: int, info: dict[str, Any]) -> str:
    return f"{index}: {info.get('name')!r}"


def list_inputs(device: str | int, backend: Any = None) -> list[dict[str, Any]]:
    """`handd devices`: every capture device, and whether ``device`` (the config's choice) picks it."""
    if backend is None:
        import pyaudio

        backend = pyaudio
    audio = start_portaudio(backend)
    try:
        try:
            chosen: int | None = find_device(audio, device)[0]
        except CaptureError:
            chosen = None
        return [
            {
                "index": i,
                "name": str(info.get("name", "")),
                "channels": int(info.get("maxInputChannels", 0)),
                "rate_hz": round(float(info.get("defaultSampleRate", 0))),
                "chosen": i == chosen,
            }
            for i, info in input_devices(audio)
        ]
    finally:
        audio.terminate()


def find_device(audio: Any, device: str | int) -> tuple[int, dict[str, Any]]:
    """(index, info) of the input device ``device`` names; `CaptureError` listing the inputs if none fits."""
    inputs = input_devices(audio)
    available = ", ".join(describe_input(i, info) for i, info in inputs) or "none"
    if isinstance(device, int):
        for i, info in inputs:
            if i == device:
                return i, info
        raise CaptureError(str(device), f"no input device with that index (inputs: {available})")
    if device == "default":
        try:
            info = audio.get_default_input_device_info()
        except OSError as error:
            raise CaptureError(device, f"no default input device (inputs: {available})") from error
        return int(info["index"]), info
    wanted = device.casefold()
    for i, info in inputs:
        if str(info.get("name", "")).casefold() == wanted:
            return i, info
    for i, info in inputs:
        if wanted in str(info.get("name", "")).casefold():
            return i, info
    raise CaptureError(device, f"no input device has that name (inputs: {available})")


def _close_blocking(opened: _Opened) -> None:
    try:
        opened.stream.stop_stream()
        opened.stream.close()
    finally:
        opened.audio.terminate()


def _close_in_background(opened: _Opened) -> None:
    threading.Thread(target=_close_blocking, args=(opened,), name="handd-capture-close", daemon=True).start()


async def _in_daemon_thread(
    fn: Callable[[], T],
    timeout_s: float | None,
    name: str,
    on_abandoned: Callable[[T], None] | None = None,
) -> T:
    """Run blocking ``fn`` in a daemon thread (one stuck in PortAudio must not hold up interpreter exit).

    When the caller stops waiting (cancelled, or ``timeout_s`` passed) before ``fn`` returns,
    ``on_abandoned`` gets the late result in that thread, so that a device opened for nobody is closed.
    """
    loop = asyncio.get_running_loop()
    future: asyncio.Future[T] = loop.create_future()
    lock = threading.Lock()
    state = {"abandoned": False, "delivered": False}

    def settle(result: T | None, error: BaseException | None) -> None:
        if future.done():  # given up after the result was on its way: nobody will use it
            if error is None and on_abandoned is not None:
                on_abandoned(result)  # type: ignore[arg-type]
            return
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)  # type: ignore[arg-type]

    def run() -> None:
        try:
            result: T | None = fn()
            error: BaseException | None = None
        except BaseException as caught:  # handed to the awaiting coroutine, which decides
            result, error = None, caught
        with lock:
            abandoned = state["abandoned"]
            state["delivered"] = not abandoned
        if not abandoned:
            try:
                loop.call_soon_threadsafe(settle, result, error)
                return
            except RuntimeError:  # the loop closed while we were blocked
                pass
        if error is None and on_abandoned is not None:
            on_abandoned(result)  # type: ignore[arg-type]

    threading.Thread(target=run, name=name, daemon=True).start()
    try:
        if timeout_s is None:
            return await future
        return await asyncio.wait_for(asyncio.shield(future), timeout=timeout_s)
    except (asyncio.CancelledError, TimeoutError):
        with lock:
            state["abandoned"] = not state["delivered"]
        raise
