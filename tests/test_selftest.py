"""`handd devices` and `handd selftest` through the real PortAudio/ALSA stack (ALSA file PCMs, no sound card).

The .asoundrc under a test HOME defines two capture devices, one of them with "usb" in its name, the way a
Jetson lists its SoC audio and the USB microphone; the default `audio.capture.device` ("USB") must pick the
second one.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from test_capture import FakeBackend, _blocks

from handd.config import Config, load_config
from handd.listen.capture import CaptureSettings, PyAudioSource
from handd.listen.classifier import DEFAULT_MODEL
from handd.selftest import check_audio

REPO = Path(__file__).resolve().parent.parent

ASOUNDRC = """\
pcm.tegra_hda_test {{
    type file
    slave.pcm "null"
    file "/dev/null"
    infile "{zero}"
    format "raw"
    hint {{ show on description "onboard audio (stands in for the SoC's)" }}
}}
pcm.usb_mic_test {{
    type file
    slave.pcm "null"
    file "/dev/null"
    infile "{zero}"
    format "raw"
    hint {{ show on description "USB microphone stand-in" }}
}}
"""


def _handd(
    tmp_path: Path, *args: str, config: str = "", asoundrc: str = ASOUNDRC
) -> subprocess.CompletedProcess[str]:
    pytest.importorskip("pyaudio", reason="pyaudio (PortAudio bindings) is not installed")
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    (home / ".asoundrc").write_text(asoundrc.format(zero="/dev/zero"))
    config_file = tmp_path / "handd.yaml"
    config_file.write_text(config or "hardware: {driver: simulated}\n")
    env = {k: v for k, v in os.environ.items() if k not in ("ALSA_CONFIG_PATH", "ALSA_PCM_NAME", "AUDIODEV")}
    env.update(HOME=str(home), PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "handd.cli", *args, "--config", str(config_file)],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )  # fmt: skip


def test_devices_lists_the_capture_devices_and_marks_the_usb_one(tmp_path: Path) -> None:
    result = _handd(tmp_path, "devices", "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    devices = [json.loads(line) for line in result.stdout.splitlines()]
    names = [d["name"] for d in devices]
    assert "usb_mic_test" in names and "tegra_hda_test" in names
    (chosen,) = [d for d in devices if d["chosen"]]
    assert chosen["name"] == "usb_mic_test"
    text = _handd(tmp_path, "devices")
    assert "audio.capture.device 'USB'" in text.stdout and "* " in text.stdout
    _assert_no_portaudio_noise(result.stderr + text.stderr)


def _assert_no_portaudio_noise(stderr: str) -> None:
    # PortAudio's JACK probe and ALSA's plugin probes print to fd 2 from C on every start (issue 16, item 7):
    # handd starts PortAudio with that fd on /dev/null (capture.start_portaudio).
    noisy = [line for line in stderr.splitlines() if "jack" in line.lower() or line.startswith("ALSA lib")]
    assert not noisy, noisy


def test_devices_fails_when_nothing_matches(tmp_path: Path) -> None:
    config = "audio: {capture: {device: Blue Yeti}}\nhardware: {driver: simulated}\n"
    result = _handd(tmp_path, "devices", config=config)
    assert result.returncode == 1
    assert "matches none of these capture devices" in result.stdout and "usb_mic_test" in result.stdout


def test_devices_says_when_there_is_no_capture_device_at_all(tmp_path: Path) -> None:
    result = _handd(tmp_path, "devices", asoundrc="")
    if any(line.startswith("*") or line[:5].strip().isdigit() for line in result.stdout.splitlines()):
        pytest.skip("this machine's ALSA lists capture devices of its own")
    assert result.returncode == 1
    assert result.stdout.startswith("no capture device found"), result.stdout
    assert "matches none of these" not in result.stdout


def test_selftest_runs_the_model_and_reads_the_microphone(tmp_path: Path) -> None:
    result = _handd(tmp_path, "selftest")
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    shipped = DEFAULT_MODEL.name  # the default model (whisper.tflite) unless the config names another
    assert any(line.startswith(f"selftest: model: ok {shipped} on ") for line in lines), lines
    assert any(line.startswith("selftest: audio: ok usb_mic_test") for line in lines), lines
    assert "selftest: all passed" in lines
    _assert_no_portaudio_noise(result.stderr)


def test_selftest_reports_no_audio_and_a_missing_bus(tmp_path: Path) -> None:
    config = "audio: {capture: {device: Blue Yeti}}\nactuator: {i2c_bus: 250}\n"
    result = _handd(tmp_path, "selftest", "--only", "audio", "--only", "i2c", config=config)
    assert result.returncode == 1
    assert (
        "selftest: audio: FAILED no audio" in result.stdout
        and "no input device has that name" in result.stdout
    )
    assert "selftest: i2c: FAILED /dev/i2c-250 does not exist" in result.stdout
    assert "selftest: 2 failed" in result.stdout


# -- the audio check's two budgets, against test_capture's fake PortAudio ------------------------------------


@pytest.fixture
def fake_pyaudio(monkeypatch: pytest.MonkeyPatch) -> Callable[[list[list[bytes] | str]], FakeBackend]:
    """Installs a `FakeBackend` as the pyaudio module the capture stack imports."""

    def install(sessions: list[list[bytes] | str]) -> FakeBackend:
        backend = FakeBackend(sessions)
        monkeypatch.setitem(sys.modules, "pyaudio", backend)
        return backend

    return install


def _capture_config(tmp_path: Path) -> Config:
    path = tmp_path / "handd.yaml"
    path.write_text("audio: {capture: {device: USB, device_rate_hz: 16000}}\nhardware: {driver: simulated}\n")
    return load_config(path)


def test_a_slow_open_is_not_counted_as_silence(tmp_path: Path, fake_pyaudio: Any) -> None:
    """Under emulation the first open (PortAudio's start, scipy.signal's import) took 21-130 s; the second of
    audio after it came in a second. The read budget starts at the open."""
    backend = fake_pyaudio([_blocks(range(10))])
    backend.open_gate = threading.Event()
    threading.Timer(0.6, backend.open_gate.set).start()
    name, ok, detail = check_audio(_capture_config(tmp_path), open_timeout_s=10, read_timeout_s=0.4)
    assert (name, ok) == ("audio", True), detail
    opened_s = float(detail.split("opened in ")[1].split(" s")[0])
    assert opened_s >= 0.5 and "1.0 s read in" in detail and detail.startswith("USB PnP Sound Device")


def test_an_open_that_never_settles_fails_after_its_own_budget(tmp_path: Path, fake_pyaudio: Any) -> None:
    backend = fake_pyaudio([_blocks(range(10))])
    backend.open_gate = threading.Event()
    try:
        started = time.monotonic()
        _name, ok, detail = check_audio(_capture_config(tmp_path), open_timeout_s=0.3, read_timeout_s=5)
        assert time.monotonic() - started < 5  # the open budget, not the read budget after it
        assert not ok and detail == "no audio: USB did not open within 0.3 s"
    finally:
        backend.open_gate.set()  # the abandoned open returns, and is closed in the background


def test_a_failed_open_fails_at_once_with_its_reason(tmp_path: Path, fake_pyaudio: Any) -> None:
    fake_pyaudio(["Device unavailable"] * 100)
    started = time.monotonic()
    _name, ok, detail = check_audio(_capture_config(tmp_path), open_timeout_s=30, read_timeout_s=30)
    assert time.monotonic() - started < 10  # well inside its 30 s: not retried until a budget runs out
    assert (
        not ok
        and detail.startswith("no audio: audio device 'USB': cannot open")
        and "Device unavailable" in detail
    )


def test_an_open_device_that_stays_silent_fails_after_the_read_budget(
    tmp_path: Path, fake_pyaudio: Any
) -> None:
    fake_pyaudio([_blocks(range(3))])  # 0.3 s, then nothing
    _name, ok, detail = check_audio(_capture_config(tmp_path), open_timeout_s=10, read_timeout_s=0.5)
    assert (
        not ok
        and detail == "no audio: 4800 samples in 0.5 s from USB PnP Sound Device: Audio (hw:1,0) (16000 Hz)"
    )


def test_the_capture_status_lists_the_candidates_and_the_last_error(fake_pyaudio: Any) -> None:
    """What `handctl status` shows under `audio` (the daemon's status takes `PyAudioSource.status`): the
    device wanted, the one open (None: deaf), the capture devices PortAudio listed and why the open failed."""
    fake_pyaudio([])
    source = PyAudioSource(CaptureSettings(device="Blue Yeti", retry_initial_s=0.01, retry_max_s=0.01))

    async def two_attempts() -> None:
        async def close_after_a_retry() -> None:
            while source.retries < 2:
                await asyncio.sleep(0.01)
            source.close()

        async with asyncio.TaskGroup() as group:
            group.create_task(close_after_a_retry(), name="closer")
            group.create_task(_drain(source), name="drain")

    asyncio.run(two_attempts())
    status = source.status()
    assert status["wanted"] == "Blue Yeti" and status["device"] is None and status["retries"] >= 2
    assert status["candidates"] == [
        "0: 'HDA Intel PCH: ALC3246 Analog (hw:0,0)'",
        "2: 'USB PnP Sound Device: Audio (hw:1,0)'",
    ]
    assert "no input device has that name" in str(status["last_error"])


async def _drain(source: PyAudioSource) -> None:
    async for _ in source.frames():
        pass
