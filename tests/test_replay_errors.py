"""`handd replay` ends every error with one stderr line naming what was wrong and a record on stdout, never
a traceback, and the simulated board is never written because of it (`daemon.main_replay`)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import HANDD, env, records, replay, write_config

from handd.listen import wavfile


def _lines(stderr: str) -> list[str]:
    """What a person sees on stderr, minus TFLite's own start-up chatter."""
    return [line for line in stderr.splitlines() if line.strip() and "TensorFlow Lite" not in line]


def _quiet(folder: Path) -> Path:
    path = folder / "quiet.wav"
    wavfile.write(path, np.zeros(16000, dtype=np.int16))
    return path


def test_a_config_that_is_not_text_is_one_line_naming_it_and_a_config_error(tmp_path: Path) -> None:
    config = tmp_path / "handd.yaml"
    config.write_bytes(b"\xff\xfe\x00 not a YAML text file")
    result = replay(_quiet(tmp_path), config)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert _lines(result.stderr) == [
        f"handd replay: cannot read config file {config}: not UTF-8 text (byte 0)"
    ]
    assert [r["event"] for r in records(result.stdout)] == ["config_error"]


def test_an_unusable_board_record_path_is_one_line_and_the_board_is_never_written(tmp_path: Path) -> None:
    config = write_config(tmp_path, hardware={"simulated_record": "board\x00.jsonl"})
    result = replay(_quiet(tmp_path), config)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    [line] = _lines(result.stderr)
    assert line.startswith("handd replay: i2c open at 0x41: ") and "board\\x00.jsonl" in line, line
    assert [r["event"] for r in records(result.stdout)] == ["crash"]  # nothing opened, nothing written


def test_a_bad_recording_is_one_line_exit_2_and_an_audio_error_record(tmp_path: Path) -> None:
    wav = tmp_path / "garbage.wav"
    wav.write_bytes(b"RIFF" + bytes(range(200)))
    result = replay(wav, write_config(tmp_path))
    assert result.returncode == 2
    assert _lines(result.stderr) == [f"handd replay: {wav}: not a readable WAV file (no RIFF/WAVE header)"]
    [record] = records(result.stdout)
    assert record["event"] == "audio_error" and record["file"] == str(wav)


@pytest.mark.slow
def test_a_replay_whose_records_cannot_be_written_says_so_in_one_line(tmp_path: Path) -> None:
    wav = _quiet(tmp_path)
    with open("/dev/full", "w") as full:
        result = subprocess.run(
            [*HANDD, "replay", str(wav), "--config", str(write_config(tmp_path, wav=wav))],
            stdout=full, stderr=subprocess.PIPE, text=True, timeout=120, env=env(),
        )  # fmt: skip
    assert result.returncode == 0, result.stderr  # the replay itself went through: the hand relaxed
    [line] = _lines(result.stderr)
    assert line.startswith("handd replay: ") and "log records could not be written" in line
    assert "No space left on device" in line
