"""End to end: the real daemon in a subprocess (replay and run), asserting on the decoded DAC writes.

The demo recording (demo/demo.wav, real Speech Commands speakers the model never trained on; see
demo/SOURCES.md) says: three (ignored: disarmed), on, three, five, dog (not a command), two, zero, off,
four (ignored: disarmed), on, one, off.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import struct
import subprocess
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import DEMO_WAV, HANDD, MODEL, codes_at, env, last_codes, records, replay, write_config

from handd.config import load_config
from handd.daemon import AudioClock, Pipeline
from handd.hand.ltc2605 import FakeLTC2605
from handd.listen import wavfile
from handd.logs import Emitter
from handd.ops.notify import Notifier

FULL = round(9.0 / 12.0 * 65535)  # the default channel: v_max 9 V of a 12 V full scale
CHANNELS = "ABCDE"
SAID = ["three", "on", "three", "five", "two", "zero", "off", "four", "on", "one", "off"]
POSES = {"three": [1, 0, 0, 0, 1], "five": [0, 0, 0, 0, 0], "two": [1, 0, 0, 1, 1], "zero": [1, 1, 1, 1, 1],
         "one": [1, 0, 1, 1, 1]}  # fmt: skip


@pytest.fixture(scope="module")
def demo_records(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, object]]:
    result = replay(DEMO_WAV, write_config(tmp_path_factory.mktemp("demo")))
    assert result.returncode == 0, result.stderr
    return records(result.stdout)


def test_replay_hears_the_commands_and_ignores_the_rest(demo_records: list[dict[str, object]]) -> None:
    commands = [r["word"] for r in demo_records if r["event"] == "command"]
    assert commands == SAID
    rejected = [r for r in demo_records if r["event"] == "utterance" and r["word"] is None]
    assert len(rejected) == 1  # "dog"


def test_utterance_records_say_when_the_daemon_could_know(demo_records: list[dict[str, object]]) -> None:
    # The window is complete at audio_t, but the daemon sees it only with the end of its capture chunk
    # (1600 samples, 0.1 s); the latency counts from the trigger's speech end to that, plus the compute.
    utterances = [r for r in demo_records if r["event"] == "utterance"]
    assert utterances
    for r in utterances:
        heard, decided = float(r["chunk_end_t"]), float(r["audio_t"])  # type: ignore[arg-type]
        assert decided <= heard < decided + 0.1 + 1e-6
        assert round(heard * 16000) % 1600 == 0, "a chunk boundary"
        assert 0.0 < float(r["compute_cpu_ms"]) <= float(r["compute_ms"]) + 5.0  # type: ignore[arg-type]
        expected = heard - float(r["speech_end_t"]) + float(r["compute_ms"]) / 1000  # type: ignore[arg-type]
        assert float(r["latency_s"]) == pytest.approx(expected, abs=2e-3)  # type: ignore[arg-type]
        assert "scores" not in r, "the full scores only when asked for (handd eval stream)"


def test_replay_applies_poses_only_while_armed(demo_records: list[dict[str, object]]) -> None:
    voice = [
        (r["word"], r["pose"]) for r in demo_records if r["event"] == "gesture" and r["word"] != "shutdown"
    ]
    relaxed = [0.0] * 5
    assert voice == [
        ("three", POSES["three"]), ("five", POSES["five"]), ("two", POSES["two"]), ("zero", POSES["zero"]),
        ("off", relaxed), ("one", POSES["one"]), ("off", relaxed),
    ]  # fmt: skip


def test_replay_dac_codes_follow_the_poses(demo_records: list[dict[str, object]]) -> None:
    gestures = [r for r in demo_records if r["event"] == "gesture" and r["word"] in POSES]
    for gesture in gestures:
        settled = codes_at(demo_records, float(gesture["audio_t"]) + 1.0)  # type: ignore[arg-type]
        expected = {c: FULL * int(p) for c, p in zip(CHANNELS, gesture["pose"], strict=True)}  # type: ignore[call-overload]
        assert {c: settled[c] for c in CHANNELS} == expected, gesture["word"]
    first_three = next(r for r in demo_records if r["event"] == "command")
    assert all(code == 0 for code in codes_at(demo_records, float(first_three["audio_t"]) + 1.0).values())


def test_replay_ends_with_every_channel_relaxed(demo_records: list[dict[str, object]]) -> None:
    final = last_codes(demo_records)
    assert sorted(final) == list("ABCDEFGH")
    assert set(final.values()) == {0}
    assert demo_records[-1]["event"] == "stopped" and demo_records[-1]["exit_code"] == 0


def test_replay_starts_by_relaxing_every_channel(demo_records: list[dict[str, object]]) -> None:
    ready = next(i for i, r in enumerate(demo_records) if r["event"] == "ready")
    before = [r for r in demo_records[:ready] if r["event"] == "dac"]
    assert {(r["channel"], r["code"]) for r in before} == {(c, 0) for c in "ABCDEFGH"}


def test_decisions_do_not_depend_on_the_chunk_size(
    tmp_path: Path, demo_records: list[dict[str, object]]
) -> None:
    config = write_config(tmp_path, audio={"capture": {"chunk_samples": 333}})
    result = replay(DEMO_WAV, config)
    assert result.returncode == 0, result.stderr

    def decisions(recs: list[dict[str, object]]) -> list[tuple[object, ...]]:
        return [(r["event"], r["word"], r["audio_t"]) for r in recs if r["event"] in ("command", "gesture")
                and r["word"] != "shutdown"]  # fmt: skip

    assert decisions(records(result.stdout)) == decisions(demo_records)


@pytest.mark.parametrize(
    ("yaml_text", "words"),
    [
        ("actuator:\n  address: 300\n", "actuator.address: 300 is above the maximum"),
        ("controller:\n  channels:\n    - {name: A, finger: thumb, v_full_scale: 12, v_max: 40}\n", "v_max"),
        ("gestures:\n  poses:\n    three: [1, 0, 2, 0, 1]\n", "gestures.poses.three[2]"),
        ("trigger: {margin_db: 9\n", "malformed YAML at line"),
        ("audio:\n  sorce: wav\n", "audio.sorce: unknown key"),
    ],
)
def test_config_errors_name_the_key_and_nothing_moves(tmp_path: Path, yaml_text: str, words: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    result = subprocess.run(
        [*HANDD, "run", "--config", str(path)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert words in result.stderr
    assert not [r for r in records(result.stdout) if r.get("event") == "dac" and r["code"] != 0]


def test_a_corrupt_model_is_refused_after_the_hand_is_relaxed(tmp_path: Path) -> None:
    model = tmp_path / "kws.tflite"
    model.write_bytes(b"TFL3 this is not a flatbuffer" * 10)
    sidecar = json.loads(MODEL.with_suffix(".json").read_text())
    (tmp_path / "kws.json").write_text(json.dumps(sidecar))
    config = write_config(tmp_path, model={"path": str(model)})
    sock = tmp_path / "c.sock"  # its own socket and bus lock, not /run/handd's
    result = subprocess.run(
        [*HANDD, "run", "--config", str(config), "--socket", str(sock)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2
    recs = records(result.stdout)
    errors = [r for r in recs if r["event"] == "model_error"]
    assert errors and str(model) in errors[0]["message"]
    assert set(last_codes(recs).values()) == {0} and len(last_codes(recs)) == 8


@pytest.mark.parametrize("content", [None, b"", b"RIFF\x00\x00\x00\x00WAVEjunk"])
def test_replay_of_a_bad_wav_names_it(tmp_path: Path, content: bytes | None) -> None:
    wav = tmp_path / "bad.wav"
    if content is not None:
        wav.write_bytes(content)
    result = replay(wav)
    assert result.returncode == 2
    assert str(wav) in result.stderr


@pytest.mark.parametrize("kind", ["directory", "fifo", "1 Hz"])
def test_replay_of_a_hostile_wav_says_what_it_is_in_one_line(tmp_path: Path, kind: str) -> None:
    wav = tmp_path / "hostile.wav"
    if kind == "directory":
        wav.mkdir()
        words = "is a directory, not a regular file"
    elif kind == "fifo":
        os.mkfifo(wav)
        words = "is a FIFO (named pipe), not a regular file"
    else:  # 32 KB of samples under a header claiming 1 Hz: resampled, that was 6 GB
        fields = (b"RIFF", 36 + 32_000, b"WAVE", b"fmt ", 16, 1, 1, 1, 2, 2, 16, b"data", 32_000)
        header = struct.pack("<4sI4s4sIHHIIHH4sI", *fields)
        wav.write_bytes(header + bytes(32_000))
        words = "sample rate 1 Hz is outside 4-192 kHz"
    result = replay(wav, timeout_s=60)
    assert result.returncode == 2
    assert result.stderr == f"handd replay: {wav}: {words}\n"
    assert "dac" not in result.stdout  # refused before the simulated board is touched


def _run_until(
    config: Path, predicate: object, timeout_s: float = 60, **extra_env: str
) -> subprocess.Popen[str]:
    process = subprocess.Popen(
        [*HANDD, "run", "--config", str(config), "--socket", str(config.parent / "control.sock")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(**extra_env),
    )  # fmt: skip
    return process


def test_sigterm_mid_gesture_relaxes_every_channel(tmp_path: Path) -> None:
    config = write_config(tmp_path, audio={"loop": True}, gestures={"start_state": "armed"})
    process = _run_until(config, None)
    assert process.stdout is not None
    seen = []
    deadline = time.monotonic() + 60
    for line in process.stdout:
        record = json.loads(line)
        seen.append(record)
        if record["event"] == "dac" and record["code"] > 0:
            break
        assert time.monotonic() < deadline, "no finger ever moved"
    process.send_signal(signal.SIGTERM)
    out, _ = process.communicate(timeout=30)
    assert process.returncode == 0
    recs = seen + records(out)
    assert any(r["event"] == "signal" and r["signal"] == "SIGTERM" for r in recs)
    final = last_codes(recs)
    assert len(final) == 8 and set(final.values()) == {0}


def test_systemd_notify_ready_watchdog_status_stopping(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(path)
    listener.settimeout(30)
    config = write_config(tmp_path, audio={"loop": True, "realtime": True})
    process = _run_until(config, None, NOTIFY_SOCKET=path, WATCHDOG_USEC="2000000")
    messages: list[str] = []
    try:
        while not any("WATCHDOG=1" in m for m in messages):
            messages.append(listener.recv(4096).decode())
    finally:
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=30)
    listener.settimeout(2)
    while True:
        try:
            messages.append(listener.recv(4096).decode())
        except TimeoutError:
            break
    listener.close()
    assert process.returncode == 0, err
    assert messages[0].startswith("READY=1")
    assert any(m.startswith("STATUS=state disarmed") for m in messages)
    assert any("STOPPING=1" in m for m in messages)
    recs = records(out)
    ready = next(i for i, r in enumerate(recs) if r["event"] == "ready")
    assert {r["channel"] for r in recs[:ready] if r["event"] == "dac" and r["code"] == 0} == set("ABCDEFGH")


class _KillingSource:
    """The demo recording, with the fake board's bus dying at 12 s and coming back at 20 s."""

    def __init__(self, bus: FakeLTC2605, clock: AudioClock) -> None:
        self.samples = wavfile.read(DEMO_WAV).astype(np.int16)
        self.bus = bus
        self.clock = clock
        self.dropped = 0

    async def frames(self) -> AsyncIterator[np.ndarray]:
        for start in range(0, len(self.samples), 1600):
            t = self.clock.now()
            if 12.0 <= t < 12.1:
                self.bus.kill()
            if 20.0 <= t < 20.1:
                self.bus.revive()
            yield self.samples[start : start + 1600]
            await asyncio.sleep(0)

    def close(self) -> None:
        pass


def test_a_dead_i2c_bus_faults_the_hand_without_a_crash(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path))
    seen: list[dict[str, object]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = FakeLTC2605(clock=clock.now, emit=emit)
    source = _KillingSource(bus, clock)
    pipeline = Pipeline(
        config, source, bus, emit, Notifier.disabled(), None, flush_each_chunk=True, clock=clock, live=False
    )
    assert asyncio.run(pipeline.run()) == 0
    events = [r["event"] for r in seen]
    assert "i2c_fault" in events and "fault" in events and "i2c_recovered" in events
    fault_t = next(float(r["audio_t"]) for r in seen if r["event"] == "fault")  # type: ignore[arg-type]
    # After the fault no voice command moves the hand: no gesture other than relaxing.
    later = [r for r in seen if r["event"] == "gesture" and float(r["audio_t"]) > fault_t]  # type: ignore[arg-type]
    assert all(not any(r["pose"]) for r in later)  # type: ignore[call-overload]
    assert bus.outputs == [0] * 8


def test_a_board_that_does_not_answer_at_start_holds_the_hand_in_fault(tmp_path: Path) -> None:
    config = load_config(write_config(tmp_path, gestures={"start_state": "armed"}))
    seen: list[dict[str, object]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = FakeLTC2605(clock=clock.now, emit=emit)
    bus.kill()
    source = _KillingSource(bus, clock)  # revives the bus at 20 s
    pipeline = Pipeline(
        config, source, bus, emit, Notifier.disabled(), None, flush_each_chunk=True, clock=clock, live=False
    )
    assert asyncio.run(pipeline.run()) == 0
    events = [r["event"] for r in seen]
    assert events.index("i2c_fault") < events.index("fault") < events.index("ready")
    # The demo's words after start (on, three, five, two ...) never move a finger: the hand stays in fault.
    assert not [r for r in seen if r["event"] == "gesture" and any(r["pose"])]  # type: ignore[call-overload]
    assert bus.outputs == [0] * 8


def test_run_with_a_corrupt_recording_names_it_and_never_touches_the_bus(tmp_path: Path) -> None:
    wav = tmp_path / "broken.wav"
    wav.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk")
    config = write_config(tmp_path, wav=wav)
    result = subprocess.run(
        [*HANDD, "run", "--config", str(config)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2  # bad input, as `handd replay` of the same file (docs/ARCHITECTURE.md)
    assert [line for line in result.stderr.splitlines() if line.strip()] == [
        f"handd: {wav}: not a readable WAV file (no fmt chunk before the end)"
    ]
    recs = records(result.stdout)
    assert [r["file"] for r in recs if r.get("event") == "audio_error"] == [str(wav)]
    assert not [r for r in recs if r.get("event") == "dac"]
