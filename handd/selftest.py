"""`handd selftest`: the model runtime, the microphone and the I2C node, checked where handd will run.

What cannot be checked off the device is whether the unit's sandbox lets the real stack run on it:
``MemoryDenyWriteExecute=yes`` (a runtime that generated code would fail its mmap) and
``SystemCallFilter=@system-service`` on aarch64 (a refused call fails with EPERM). The installer writes
``handd-selftest.service``, the daemon's unit with this command in place of ``handd run`` (`handd.ops.unit`),
so ``sudo systemctl start handd-selftest`` runs these checks under exactly that sandbox:

- model: load the configured model (sidecar checks included) and invoke it on a second of audio;
- audio: open the configured capture device as the daemon would and read a second of it (the level says
  whether the microphone hears anything); a WAV source reads its recording instead;
- i2c: the configured /dev/i2c-N exists, this user may open it, and it opens (nothing is written: the hand
  does not move), and the unit allows that node.

One line per check on stdout (``selftest: model: ok ...``); exit status 0 when every check passed.
"""

from __future__ import annotations

import asyncio
import importlib.metadata
import math
import sys
import time
from collections.abc import Callable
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


async def _read_audio(config: Config, seconds: float, timeout_s: float) -> tuple[int, float, str]:
    from handd.listen.capture import PyAudioSource, WavSource

    records: list[dict[str, object]] = []
    if config.audio.source == "wav":
        source: PyAudioSource | WavSource = WavSource(
            Path(config.audio.wav_path), realtime=False, chunk_samples=config.audio.capture.chunk_samples
        )
        device = config.audio.wav_path
    else:
        source = PyAudioSource(config.audio.capture, emit=records.append)
        device = str(config.audio.capture.device)
    chunks: list[np.ndarray] = []
    wanted = int(seconds * 16000)

    async def collect() -> None:
        async for chunk in source.frames():
            chunks.append(chunk)
            if sum(c.shape[0] for c in chunks) >= wanted:
                return

    try:
        await asyncio.wait_for(collect(), timeout_s)
    except TimeoutError:
        pass
    finally:
        source.close()
    if isinstance(source, PyAudioSource):
        opened = [r for r in records if r.get("event") == "capture_open"]
        if opened:
            device = f"{opened[-1].get('device')} ({opened[-1].get('rate_hz')} Hz)"
        elif source.last_error:
            device = source.last_error
    samples = np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int16)
    rms = float(np.sqrt(np.mean(samples.astype(np.float64) ** 2))) if samples.size else 0.0
    level = 20 * math.log10(rms / 32768) if rms > 0 else -math.inf
    return int(samples.size), level, device


def check_audio(config: Config, seconds: float = 1.0, timeout_s: float = 20.0) -> Check:
    try:
        got, level, device = asyncio.run(_read_audio(config, seconds, timeout_s))
    except HanddError as error:
        return "audio", False, str(error)
    if got < int(seconds * 16000):
        return "audio", False, f"no audio: {got} samples in {timeout_s:.0f} s from {device}"
    heard = f"level {level:.0f} dBFS" if math.isfinite(level) else "all zeros (muted? the wrong input?)"
    return "audio", True, f"{device}: {got / 16000:.1f} s read, {heard}"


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
