"""`handd classify` ends every error with one stderr line, as `handd replay` does (test_replay_errors.py):
an error nothing in it expected is ``internal error: Type: message (while <step>)``, exit 1, never a
traceback; the errors it knows keep their own line and exit code."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_helpers import MODEL

from handd import cli
from handd.errors import ModelError
from handd.listen import wavfile
from handd.listen.classifier import Classifier

pytestmark = pytest.mark.skipif(not MODEL.is_file(), reason="the shipped model is not here")


def _lines(stderr: str) -> list[str]:
    """What a person sees on stderr, minus TFLite's own start-up chatter."""
    return [line for line in stderr.splitlines() if line.strip() and "TensorFlow Lite" not in line]


def _quiet(folder: Path, name: str) -> Path:
    path = folder / name
    wavfile.write(path, np.zeros(16000, dtype=np.int16))
    return path


def test_an_unexpected_error_in_a_clip_is_one_line_naming_it_and_exit_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    first, second = _quiet(tmp_path, "first.wav"), _quiet(tmp_path, "second.wav")
    classify = Classifier.classify
    calls: list[Any] = []

    def fails_on_the_second(self: Classifier, samples: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(samples)
        if len(calls) > 1:
            raise RuntimeError("tensor 7\nnot allocated")
        return classify(self, samples, *args, **kwargs)

    monkeypatch.setattr(Classifier, "classify", fails_on_the_second)
    status = cli.main(["classify", str(first), str(second), "--model", str(MODEL)])
    out, err = capsys.readouterr()
    assert status == 1
    assert _lines(err) == [
        f"handd classify: internal error: RuntimeError: tensor 7 not allocated (while classifying {second})"
    ]
    assert [line.startswith(f'{{"file": "{first}"') for line in out.splitlines()] == [True]


def test_an_unexpected_error_loading_the_model_is_one_line_and_exit_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    def load(*args: Any, **kwargs: Any) -> Classifier:
        raise KeyError("labels")

    monkeypatch.setattr(Classifier, "load", load)
    status = cli.main(["classify", str(_quiet(tmp_path, "quiet.wav")), "--model", str(MODEL)])
    out, err = capsys.readouterr()
    assert (status, out) == (1, "")
    assert _lines(err) == [
        f"handd classify: internal error: KeyError: 'labels' (while loading the model {MODEL})"
    ]


def test_a_model_error_keeps_its_own_line_and_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    def load(*args: Any, **kwargs: Any) -> Classifier:
        raise ModelError(str(MODEL), "sha256 0123456789ab... does not match the sidecar's")

    monkeypatch.setattr(Classifier, "load", load)
    status = cli.main(["classify", str(_quiet(tmp_path, "quiet.wav")), "--model", str(MODEL)])
    out, err = capsys.readouterr()
    assert (status, out) == (2, "")
    assert _lines(err) == [f"handd classify: {MODEL}: sha256 0123456789ab... does not match the sidecar's"]


def test_an_unreadable_clip_is_named_and_the_others_are_still_classified(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    garbage = tmp_path / "garbage.wav"
    garbage.write_bytes(b"RIFF" + bytes(range(200)))
    quiet = _quiet(tmp_path, "quiet.wav")
    status = cli.main(["classify", str(garbage), str(quiet), "--model", str(MODEL)])
    out, err = capsys.readouterr()
    assert status == 1
    assert _lines(err) == [f"handd classify: {garbage}: not a readable WAV file (no RIFF/WAVE header)"]
    assert len(out.splitlines()) == 1 and str(quiet) in out
