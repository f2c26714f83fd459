"""Evaluation numbers on hand-made predictions, the report files, and `handd eval clips` on fixtures."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from handd.learn import evaluate
from handd.listen import wavfile
from handd.listen.classifier import DEFAULT_MODEL, LABELS

FIXTURES = Path(__file__).parent / "data"
U = LABELS.index("unknown")


def _probs(rows: list[tuple[int, float]]) -> np.ndarray:
    """One row per (top label, its probability); the rest of the mass spread evenly."""
    out = np.zeros((len(rows), len(LABELS)), np.float32)
    for i, (label, p) in enumerate(rows):
        out[i] = (1 - p) / (len(LABELS) - 1)
        out[i, label] = p
    return out


def test_recall_balanced_accuracy_and_unknown_accepted() -> None:
    y = np.array([0, 0, 1, 1, U, U, U, U])
    probs = _probs([(0, 0.9), (1, 0.6), (1, 0.9), (1, 0.95), (U, 0.9), (U, 0.8), (6, 0.6), (2, 0.9)])
    m = evaluate.metrics(y, probs)
    assert m["per_class_recall"] == {"zero": 0.5, "one": 1.0, "unknown": 0.5}
    assert m["balanced_accuracy"] == pytest.approx((0.5 + 1.0 + 0.5) / 3)
    assert m["accuracy"] == pytest.approx(5 / 8)
    assert m["unknown_accepted"] == pytest.approx(2 / 4)
    at_07 = m["at_threshold"]["0.7"]
    assert at_07["unknown_accepted"] == pytest.approx(1 / 4), "the 0.6 'on' is no longer accepted"
    assert at_07["per_class_recall"]["zero"] == 0.5  # the 0.6 'one' became unknown: still wrong for zero
    assert at_07["per_class_recall"]["unknown"] == 0.75


def test_decide_turns_unsure_commands_into_unknown() -> None:
    probs = _probs([(3, 0.4), (3, 0.8), (U, 0.3)])
    assert list(evaluate.decide(probs)) == [3, 3, U]
    assert list(evaluate.decide(probs, 0.5)) == [U, 3, U]


def test_confusion_counts_rows_as_truth() -> None:
    matrix = evaluate.confusion(np.array([0, 0, 1]), np.array([0, 1, 1]))
    assert matrix[0, 0] == 1 and matrix[0, 1] == 1 and matrix[1, 1] == 1 and matrix.sum() == 3


def test_report_writes_markdown_confusion_and_curves(tmp_path: Path) -> None:
    y = np.array([0, 1, U, U])
    probs = _probs([(0, 0.9), (2, 0.9), (U, 0.9), (7, 0.9)])
    report = evaluate.Report(
        "demo",
        history={
            "loss": [1.0, 0.5],
            "accuracy": [0.5, 0.8],
            "val_loss": [1.1, 0.7],
            "val_accuracy": [0.4, 0.7],
        },
    )
    report.add("test", "int8", y, probs, ["a", "a", "b", "b"])
    text = report.write(tmp_path)
    assert (tmp_path / "summary.md").read_text() == text
    assert (tmp_path / "confusion_test_int8.png").stat().st_size > 1000
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert "| test | int8 | 4 | 50.0 % | 50.0 % | 50.0 % |" in text
    assert "| test | int8 | b | 2 | 50.0 % |" in text


needs_model = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="models/kws.tflite not trained yet")


@needs_model
def test_eval_clips_on_a_labelled_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "clips"
    for wav in FIXTURES.glob("*.wav"):
        label = wav.name.split("_")[0]
        if label not in LABELS:
            continue
        (folder / label).mkdir(parents=True, exist_ok=True)
        shutil.copy(wav, folder / label / wav.name)
    out = tmp_path / "report"
    assert evaluate.main_clips(folder, [DEFAULT_MODEL], "all", out) == 0
    text = capsys.readouterr().out
    assert "kws.tflite (int8)" in text and "balanced acc" in text
    assert (out / "summary.md").is_file()
    assert any(out.glob("confusion_all_*.png"))


@needs_model
def test_eval_clips_noisy_adds_rows_over_the_background(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "clips"
    for wav in FIXTURES.glob("*.wav"):
        label = wav.name.split("_")[0]
        if label in LABELS:
            (folder / label).mkdir(parents=True, exist_ok=True)
            shutil.copy(wav, folder / label / wav.name)
    # Without background recordings there is nothing to mix: a clear refusal, not clean rows called noisy.
    assert evaluate.main_clips(folder, [DEFAULT_MODEL], "all", tmp_path / "a", noisy=True) == 2
    assert "_background_noise_" in capsys.readouterr().err
    (folder / "_background_noise_").mkdir()
    rng = np.random.default_rng(0)
    wavfile.write(folder / "_background_noise_" / "hiss.wav", rng.standard_normal(5 * 16000) * 2000)
    assert evaluate.main_clips(folder, [DEFAULT_MODEL], "all", tmp_path / "b", noisy=True) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "| kws.tflite (int8) |" in line]
    clean = next(r for r in rows if r.startswith("| all | kws.tflite (int8) | "))
    noisy = next(r for r in rows if r.startswith("| all noisy | kws.tflite (int8) | "))
    assert clean.split("|")[3] == noisy.split("|")[3], "the same clips, scored twice"
    assert (tmp_path / "b" / "confusion_all_noisy_kws_tflite__int8.png").is_file()


def test_eval_clips_refuses_a_folder_without_clips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert evaluate.main_clips(tmp_path, [DEFAULT_MODEL], "all", tmp_path / "out") == 2
    assert str(tmp_path) in capsys.readouterr().err
