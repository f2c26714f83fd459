"""Evaluation numbers on hand-made predictions, the report files, and `handd eval clips` on fixtures."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from clip_helpers import labelled_folder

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
    report.add("test", "int8", y, probs, ["a", "a", "b", "b"], ["p", "p", "q", "r"])
    text = report.write(tmp_path)
    assert (tmp_path / "summary.md").read_text() == text
    assert (tmp_path / "confusion_test_int8.png").stat().st_size > 1000
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert "| test | int8 | 4 | 50.0 % | 50.0 % | 50.0 % |" in text
    assert "| test | int8 | b | 2 | 2 | 50.0 % (" in text, "source b: its two speakers' unknown clips"


# -- speaker-balanced figures ------------------------------------------------------------------------------


def _people_case() -> tuple[np.ndarray, np.ndarray, list[str]]:
    """zero: A says it 10 times (all right), B once (wrong); unknown: A twice (one accepted), C twice."""
    y = np.array([0] * 11 + [U] * 4)
    predicted = np.array([0] * 10 + [U] + [U, 3] + [U, U])
    speakers = ["A"] * 10 + ["B"] + ["A", "A", "C", "C"]
    return y, predicted, speakers


def test_speaker_balanced_counts_each_speaker_once_within_a_class() -> None:
    y, predicted, speakers = _people_case()
    score = evaluate.speaker_balanced(y, predicted, speakers)
    assert score.per_class_recall == {"zero": 0.5, "unknown": 0.75}, "A's ten takes weigh as B's one"
    assert score.per_class_speakers == {"zero": 2, "unknown": 2}
    assert score.balanced_accuracy == pytest.approx((0.5 + 0.75) / 2)
    assert score.unknown_accepted == pytest.approx(0.25)
    assert score.clip_balanced_accuracy == pytest.approx((10 / 11 + 3 / 4) / 2)
    assert (score.clips, score.speakers) == (15, 3)
    weights = evaluate.speaker_weights(y, speakers)
    assert weights.sum() == pytest.approx(1.0)
    assert float(weights @ (predicted == y)) == pytest.approx(score.balanced_accuracy)
    assert weights[0] == pytest.approx(1 / (10 * 2 * 2)) and weights[10] == pytest.approx(1 / (1 * 2 * 2))


def test_speaker_balanced_intervals_hold_the_figure_and_are_seeded() -> None:
    y, predicted, speakers = _people_case()
    score = evaluate.speaker_balanced(y, predicted, speakers)
    low, high = score.balanced_accuracy_ci95
    assert 0.0 <= low <= score.balanced_accuracy <= high <= 1.0 and high - low > 0.1, "3 people: wide"
    low, high = score.unknown_accepted_ci95
    assert 0.0 <= low <= score.unknown_accepted <= high <= 1.0
    assert evaluate.speaker_balanced(y, predicted, speakers) == score


def test_one_speaker_gets_the_jeffreys_interval_of_their_clips() -> None:
    from scipy.stats import beta

    y = np.zeros(50, np.int64)
    predicted = np.array([0] * 45 + [1] * 5)
    score = evaluate.speaker_balanced(y, predicted, ["solo"] * 50)
    low, high = beta.ppf([0.025, 0.975], 45.5, 5.5)
    assert score.balanced_accuracy == pytest.approx(0.9)
    assert score.balanced_accuracy_ci95[0] == pytest.approx(low)  # the clips' bootstrap is narrower here
    assert high <= score.balanced_accuracy_ci95[1] <= high + 0.03
    perfect = evaluate.speaker_balanced(y, y, ["solo"] * 50)
    assert perfect.balanced_accuracy == 1.0 and 0.94 < perfect.balanced_accuracy_ci95[0] < 0.999


def test_more_speakers_narrow_the_interval_and_it_covers_the_truth() -> None:
    rng = np.random.default_rng(3)

    def sample(people: int) -> tuple[np.ndarray, np.ndarray, list[str], float]:
        recall = rng.beta(8, 2, size=people)  # each person's own recall; the population mean is 0.8
        y = np.zeros(people * 20, np.int64)
        right = rng.random(people * 20) < np.repeat(recall, 20)
        return y, np.where(right, 0, U), [f"s{i}" for i in np.repeat(np.arange(people), 20)], 0.8

    widths = {}
    for people in (5, 80):
        y, predicted, speakers, _ = sample(people)
        low, high = evaluate.speaker_balanced(y, predicted, speakers, replicates=500).balanced_accuracy_ci95
        widths[people] = high - low
    assert widths[80] < widths[5] / 2
    covered = 0
    for _ in range(100):
        y, predicted, speakers, truth = sample(30)
        low, high = evaluate.speaker_balanced(y, predicted, speakers, replicates=400).balanced_accuracy_ci95
        covered += low <= truth <= high
    assert covered >= 88, f"the 95 % interval held the population mean {covered} times in 100"


def test_people_scores_each_source_and_the_speech_commands_group() -> None:
    y = np.array([0, 0, 0, 0, 1, 1, U, U])
    predicted = np.array([0, 0, 0, 1, 1, 1, U, 2])
    sources = ["fsdd", "fsdd", "fsdd", "sc2test", "sc2gap", "sc2test", "sc2test", "sc2gap"]
    speakers = ["theo", "theo", "theo", "ab12", "ab12", "cd34", "cd34", "ef56"]
    report = evaluate.people(y, predicted, speakers, sources)
    rows = {row.group: row for row in report.by_source}
    assert list(rows) == ["fsdd", "sc2gap", "sc2test", "speech commands"]
    assert report.overall.per_class_recall["zero"] == pytest.approx(0.5), "theo 3/3, ab12 0/1"
    group = rows["speech commands"]
    assert group.speakers == 3, "ab12 is one person in sc2test and sc2gap"
    assert group.per_class_recall == {"zero": 0.0, "one": 1.0, "unknown": 0.5}
    assert rows["fsdd"].balanced_accuracy == 1.0 and rows["fsdd"].unknown_accepted == 0.0
    assert "| speech commands | 5 | 3 |" in report.markdown()
    only_one = evaluate.people(y[:4], predicted[:4], speakers[:4], ["fsdd"] * 3 + ["sc2test"])
    assert [row.group for row in only_one.by_source] == ["fsdd", "sc2test"], (
        "a group of one source is that source"
    )


def test_speaker_balanced_refuses_mismatched_inputs() -> None:
    with pytest.raises(ValueError, match="speakers"):
        evaluate.speaker_balanced(np.array([0, 1]), np.array([0, 1]), ["a"])
    with pytest.raises(ValueError, match="no clips"):
        evaluate.speaker_balanced(np.array([], np.int64), np.array([], np.int64), [])


KWS = DEFAULT_MODEL.parent / "kws.tflite"


needs_model = pytest.mark.skipif(not KWS.is_file(), reason="models/kws.tflite not trained yet")


@needs_model
def test_eval_clips_on_a_labelled_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = labelled_folder(tmp_path / "clips")
    out = tmp_path / "report"
    assert evaluate.main_clips(folder, [KWS], "all", out) == 0
    text = capsys.readouterr().out
    assert "kws.tflite (int8)" in text and "balanced acc" in text
    assert (out / "summary.md").is_file()
    assert any(out.glob("confusion_all_*.png"))


@needs_model
def test_eval_clips_noisy_adds_rows_over_the_background(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = labelled_folder(tmp_path / "clips")
    # Without background recordings there is nothing to mix: a clear refusal, not clean rows called noisy.
    assert evaluate.main_clips(folder, [KWS], "all", tmp_path / "a", noisy=True) == 2
    assert "_background_noise_" in capsys.readouterr().err
    (folder / "_background_noise_").mkdir()
    rng = np.random.default_rng(0)
    wavfile.write(folder / "_background_noise_" / "hiss.wav", rng.standard_normal(5 * 16000) * 2000)
    assert evaluate.main_clips(folder, [KWS], "all", tmp_path / "b", noisy=True) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "| kws.tflite (int8) |" in line]
    clean = next(r for r in rows if r.startswith("| all | kws.tflite (int8) | "))
    noisy = next(r for r in rows if r.startswith("| all noisy | kws.tflite (int8) | "))
    assert clean.split("|")[3] == noisy.split("|")[3], "the same clips, scored twice"
    assert (tmp_path / "b" / "confusion_all_noisy_kws_tflite__int8.png").is_file()


def test_report_scores_at_the_thresholds_it_is_given(tmp_path: Path) -> None:
    # A "two" at 0.8 is a command at 0.7 and unknown at 0.85: the extra column must tell them apart.
    y = np.array([2, 2, U, U], np.int64)
    probs = _probs([(2, 0.8), (2, 0.9), (U, 0.9), (3, 0.8)])
    report = evaluate.Report("t", thresholds=evaluate.report_thresholds([0.85, 0.7]))
    assert report.thresholds == (0.5, 0.7, 0.85)
    result = report.add("test", "m", y, probs, ["s"] * 4, ["a", "b", "a", "b"])
    at = result.metrics["at_threshold"]
    assert at["0.7"]["per_class_recall"]["two"] == 1.0 and at["0.7"]["unknown_accepted"] == 0.5
    assert at["0.85"]["per_class_recall"]["two"] == 0.5 and at["0.85"]["unknown_accepted"] == 0.0
    assert result.people["@0.85"].overall.unknown_accepted == 0.0
    text = report.markdown()
    assert "bal acc @0.85 | unk accepted @0.85" in text
    assert text.count("@0.7 |") == text.count("@0.85 |"), "a column pair in every table"
    with pytest.raises(ValueError, match="outside 0-1"):
        evaluate.report_thresholds([1.5])


@needs_model
def test_eval_clips_adds_the_configs_threshold(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from handd import cli

    folder = labelled_folder(tmp_path / "clips")
    config = tmp_path / "handd.yaml"
    config.write_text("decision:\n  threshold: 0.85\n")
    out = str(tmp_path / "out")
    base = ["eval", "clips", str(folder), "--model", str(KWS), "--out", out]
    assert cli.main([*base, "--config", str(config), "--threshold", "0.6"]) == 0
    text = capsys.readouterr().out
    assert "bal acc @0.85" in text and "bal acc @0.6 " in text and "bal acc @0.7" in text
    config.write_text("decision: [threshold\n")
    assert cli.main([*base, "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "malformed YAML" in err[0] and err[0].startswith("handd eval clips: ")
    with pytest.raises(SystemExit) as usage:
        cli.main([*base, "--threshold", "1.5"])
    assert usage.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--threshold: 1.5 is outside 0-1" in err[0]


def test_eval_clips_refuses_a_folder_without_clips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert evaluate.main_clips(tmp_path, [KWS], "all", tmp_path / "out") == 2
    assert str(tmp_path) in capsys.readouterr().err


@needs_model
def test_eval_clips_names_its_folder_by_a_relative_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = labelled_folder(tmp_path / "clips")
    assert evaluate.main_clips(folder, [KWS], "all", tmp_path / "out") == 0
    text = (tmp_path / "out" / "summary.md").read_text()
    assert f"# Evaluation: {folder.name} (all split)" in text and str(tmp_path) not in text
    assert "unk acc " not in text and "unk accepted top" in text


@needs_model
def test_eval_clips_says_in_its_report_which_clips_it_left_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = labelled_folder(tmp_path / "clips")
    shutil.copy(FIXTURES / "not_a_wav.wav", folder / "two" / "two_bad_0.wav")
    assert evaluate.main_clips(folder, [KWS], "all", tmp_path / "out") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handd eval clips: skipped ") and "two_bad_0.wav" in err[0]
    text = (tmp_path / "out" / "summary.md").read_text()
    assert "Left out: 1 clip(s) that are not readable WAV files (two/two_bad_0.wav)." in text
