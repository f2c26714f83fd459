"""`handd selftest`: the model runtime, the microphone and the I2C node, checked where handd will run.

What cannot be checked off the device is whether the unit's sandbox lets the real stack run on it:
``MemoryDenyWriteExecute=yes`` (a runtime that generated code would fail its mmap) and
``SystemCallFilter=@system-service`` on aarch64 (a refused call fails with EPERM). The installer writes
``handd-selftest.service``, the daemon's unit with this command in place of ``handd run`` (`handd.ops.unit`),
so ``sudo systemctl start handd-selftest`` runs these checks under exactly that sandbox:

- model: load the configured model (sidecar checks included) and invoke it on a second of audio;
- audio: open the configured capture device as the daemon would and read a second of it (the level says
  whether the microphone hears anything); a WAV source reads its recording instead. The open and the read
  have separate budgets (`OPEN_TIMEOUT_S`, `READ_TIMEOUT_S`): the capture stack's one-time start-up is not
  counted as a silent microphone, and a device that fails to open fails the check at once;
- i2c: the configured /dev/i2c-N exists, this user may open it, and it opens (nothing is written: the hand
  does not move), and the unit allows that node.

One line per check on stdout (``selftest: model: ok ...``); exit status 0 when every check passed.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.metadata
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handd.config import DEFAULT_CONFIG, Config, load_config
from handd.errors import HanddError

Check = tuple[str, bool, str]


def check_model(config: Config) -> Check:
    from handd.listen import runtime
    from handd.listen.classifier import Classifier

    try:
        model = Classifier.load(config.model.path, config.model.threads, config.model.xnnpack)
        t = np.arange(16000) / 16000.0
        tone = (3000 * np.sin(2 * math.pi * 440 * t)).astype(np.int16)
        model.classify(np.zeros(16000, dtype=np.int16))  # the first call sets the delegate up
        started = time.perf_counter()
        prediction = model.classify(tone)
        elapsed_ms = (time.perf_counter() - started) * 1000
    except HanddError as error:
        return "model", False, str(error)
    module = runtime.interpreter_module().__name__.split(".")[0]
    distribution = {"ai_edge_litert": "ai-edge-litert", "tflite_runtime": "tflite-runtime"}.get(
        module, module
    )
    try:
        version = importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        version = "?"
    return (
        "model",
        True,
        f"{Path(config.model.path).name} on {distribution} {version}, xnnpack {config.model.xnnpack}: "
        f"one inference in {elapsed_ms:.1f} ms (a 440 Hz tone -> {prediction.label})",
    )


OPEN_TIMEOUT_S = 60.0
"""How long the audio check waits for the capture device to open: PortAudio's start and device scan. The
capture stack's one-time import of scipy.signal (the resampler's filter: 2.1 s natively on x86-64, 21 s in
the emulated arm64 root of `make test-aarch64`, 130 s there at a tenth of a core) is taken before, with
`capture.warm_up`, as the daemon does. A device that fails to open fails the check at once; this bounds only
an open that neither succeeds nor fails."""

READ_TIMEOUT_S = 10.0
"""How long the audio check waits, once the device is open, for its second of audio: a live device delivers
it in one second, so this leaves a loaded machine nine seconds of slack."""


@dataclass(frozen=True)
class _AudioRead:
    samples: int
    level_dbfs: float
    device: str
    problem: str | None  # why no audio came, when it did not
    open_s: float | None  # from the start to the device's capture_open (None: a WAV source, or no open)
    read_s: float  # from the open (or the start) to the last sample read


async def _read_audio(
    config: Config, seconds: float, open_timeout_s: float, read_timeout_s: float
) -> _AudioRead:
    from handd.listen.capture import PyAudioSource, WavSource, warm_up

    await asyncio.to_thread(warm_up)  # as the daemon does before its stall clock: not the device's open

    records: list[dict[str, object]] = []
    settled = asyncio.Event()  # the device opened, or an attempt to open it failed

    def emit(record: dict[str, object]) -> None:
        records.append(record)
        if record.get("event") in ("capture_open", "capture_retry"):
            settled.set()

    if config.audio.source == "wav":
        source: PyAudioSource | WavSource = WavSource(
            Path(config.audio.wav_path), realtime=False, chunk_samples=config.audio.capture.chunk_samples
        )
        device = config.audio.wav_path
    else:
        source = PyAudioSource(config.audio.capture, emit=emit)
        device = str(config.audio.capture.device)
    chunks: list[np.ndarray] = []
    wanted = int(seconds * 16000)
    started = time.monotonic()
    opened_at: float | None = None
    problem: str | None = None

    async def collect() -> None:
        async for chunk in source.frames():
            chunks.append(chunk)
            if sum(c.shape[0] for c in chunks) >= wanted:
                return

    reading = asyncio.create_task(collect(), name="selftest-audio")
    try:
        if isinstance(source, PyAudioSource):
            # The open gets its own budget: its one-time start-up cost is not a silent microphone.
            opening = asyncio.create_task(settled.wait(), name="selftest-audio-open")
            await asyncio.wait(
                {reading, opening}, timeout=open_timeout_s, return_when=asyncio.FIRST_COMPLETED
            )
            opening.cancel()
            opens = [r for r in records if r.get("event") == "capture_open"]
            if opens:
                opened_at = time.monotonic()
                device = f"{opens[0].get('device')} ({opens[0].get('rate_hz')} Hz)"
            elif source.last_error:
                problem = source.last_error  # the first attempt failed: the daemon would retry, we report
            elif not reading.done():
                problem = f"{device} did not open within {open_timeout_s:g} s"
        if problem is None:
            read_started = opened_at if opened_at is not None else started
            remaining = read_timeout_s - (time.monotonic() - read_started)
            await asyncio.wait({reading}, timeout=max(0.0, remaining))
            if reading.done():
                reading.result()  # a capture error surfaces as such
            elif sum(c.shape[0] for c in chunks) < wanted:
                problem = f"{sum(c.shape[0] for c in chunks)} samples in {read_timeout_s:g} s from {device}"
    finally:
        source.close()
        reading.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await reading
    finished = time.monotonic()
    samples = np.concatenate(chunks)[:wanted] if chunks else np.zeros(0, dtype=np.int16)
    rms = float(np.sqrt(np.mean(samples.astype(np.float64) ** 2))) if samples.size else 0.0
    level = 20 * math.log10(rms / 32768) if rms > 0 else -math.inf
    return _AudioRead(
        samples=int(samples.size),
        level_dbfs=level,
        device=device,
        problem=problem if samples.size < wanted else None,
        open_s=None if opened_at is None else opened_at - started,
        read_s=finished - (opened_at if opened_at is not None else started),
    )


def check_audio(
    config: Config,
    seconds: float = 1.0,
    open_timeout_s: float = OPEN_TIMEOUT_S,
    read_timeout_s: float = READ_TIMEOUT_S,
) -> Check:
    try:
        read = asyncio.run(_read_audio(config, seconds, open_timeout_s, read_timeout_s))
    except HanddError as error:
        return "audio", False, str(error)
    if read.problem is not None:
        return "audio", False, f"no audio: {read.problem}"
    heard = (
        f"level {read.level_dbfs:.0f} dBFS"
        if math.isfinite(read.level_dbfs)
        else "all zeros (muted? the wrong input?)"
    )
    opened = f"opened in {read.open_s:.1f} s, " if read.open_s is not None else ""
    return (
        "audio",
        True,
        f"{read.device}: {opened}{read.samples / 16000:.1f} s read in {read.read_s:.1f} s, {heard}",
    )


def check_i2c(config: Config, unit_problem: Callable[[Config], str | None]) -> Check:
    if config.hardware.driver != "ltc2605":
        return "i2c", True, f"hardware.driver is {config.hardware.driver}: no I2C bus to check"
    from handd.hand import i2c_node
    from handd.hand.ltc2605 import SMBusI2C

    path = i2c_node.node_path(config.actuator.i2c_bus)
    problem = unit_problem(config) or i2c_node.access_problem(path)
    if problem:
        return "i2c", False, problem
    try:
        SMBusI2C(config.actuator.i2c_bus, config.actuator.address).close()
    except HanddError as error:
        return "i2c", False, str(error)
    return (
        "i2c",
        True,
        f"{i2c_node.describe(path)} opens; the LTC2605 is expected at 0x{config.actuator.address:02x}",
    )


def main(config_path: Path | None, only: list[str] | None = None) -> int:
    from handd.daemon import unit_problem

    try:
        config = load_config(config_path or DEFAULT_CONFIG)
    except HanddError as error:
        print(f"selftest: config: FAILED {error}", flush=True)
        return 2
    checks: dict[str, Callable[[], Check]] = {
        "model": lambda: check_model(config),
        "audio": lambda: check_audio(config),
        "i2c": lambda: check_i2c(config, unit_problem),
    }
    failed = 0
    for name, run in checks.items():
        if only and name not in only:
            continue
        what, ok, detail = run()
        failed += not ok
        print(f"selftest: {what}: {'ok' if ok else 'FAILED'} {detail}", flush=True)
    print(f"selftest: {'all passed' if not failed else f'{failed} failed'}", flush=True)
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main(None))
