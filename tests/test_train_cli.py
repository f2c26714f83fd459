"""`handd train` and `handd eval clips` as the engineer who retrains the model meets them: a bad option,
folder or output gives one stderr line and the right exit code before any long work; progress is a bar with
an ETA on a terminal and quiet elsewhere; sidecars name data by relative paths. No training here (the runs
that train are in test_train.py)."""

from __future__ import annotations

import errno
import io
import re
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from clip_helpers import labelled_folder

from handd import cli
from handd.errors import TrainingError
from handd.learn import data, evaluate, train
from handd.learn.augment import AugmentSettings

FIXTURES = Path(__file__).parent / "data"
KWS = Path(__file__).resolve().parents[1] / "models" / "kws.tflite"


def _never(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError("refused input must not reach the long work")


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize(
    ("option", "said"),
    [
        (["--epochs", "0"], "argument --epochs: 0 is below 1"),
        (["--epochs", "-2"], "argument --epochs: -2 is below 1"),
        (["--seed", "-1"], "argument --seed: -1 is below 0"),
        (["--max-minutes", "0"], "argument --max-minutes: 0 is not a time above 0 minutes"),
        (["--max-minutes", "nan"], "argument --max-minutes: nan is not a time above 0 minutes"),
    ],
)
def test_a_malformed_training_option_is_refused_by_the_parser(
    option: list[str], said: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(train, "run", _never)
    with pytest.raises(SystemExit) as stopped:
        cli.main(["train", "data", *option])
    assert stopped.value.code == 2
    line = _one_line(capsys.readouterr().err)  # not the ten lines of usage above it
    assert line == f"handd train: error: {said} (`handd train --help` lists the options)"


def test_a_malformed_eval_option_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["eval", "clips", "data", "--split", "every"], ["eval", "stream", "data", "--minutes", "x"]):
        with pytest.raises(SystemExit) as stopped:
            cli.main(argv)
        assert stopped.value.code == 2
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"handd {' '.join(argv[:2])}: error: argument ") and "--help` lists" in line


@pytest.mark.parametrize(
    "option",
    [
        ["--quantization", "float16"],
        ["--pooling", "attention"],
        ["--finetune-epochs", "0"],
        ["--placed-copies", "1"],
        ["--placed-half-words", "1"],
    ],
)
def test_a_whisper_only_option_is_refused_for_the_small_models(
    option: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(train, "run", _never)
    assert cli.main(["train", "data", "--arch", "kws", *option]) == 2
    assert _one_line(capsys.readouterr().err) == f"handd train: {option[0]} is for --arch whisper, not kws"


def test_the_training_settings_come_from_the_command_line(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[train.TrainSettings] = []
    monkeypatch.setattr(train, "run", lambda data_dir, out, settings, *rest: seen.append(settings))
    assert cli.main(["train", "data", "--arch", "paper", "--epochs", "3", "--max-minutes", "2.5"]) == 0
    assert (seen[-1].arch, seen[-1].epochs, seen[-1].max_minutes) == ("paper", 3, 2.5)
    assert cli.main(["train", "data"]) == 0
    assert (seen[-1].epochs, seen[-1].max_minutes) == (train.TrainSettings().epochs, 30.0)


def test_an_unexpected_error_is_one_line_not_a_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def broken(*args: Any) -> None:
        raise ValueError("expected non-negative integer")

    monkeypatch.setattr(train, "run", broken)
    assert cli.main(["train", "data"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert line == "handd train: internal error: ValueError: expected non-negative integer"


def test_a_full_disk_is_one_line_naming_the_step(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def full(*args: Any) -> None:
        error = OSError(errno.ENOSPC, "No space left on device")
        error.add_note("(while writing models/kws.tflite, its sidecar and the report models/kws-report)")
        raise error

    monkeypatch.setattr(train, "run", full)
    assert cli.main(["train", "data"]) == 1
    assert _one_line(capsys.readouterr().err) == (
        "handd train: No space left on device (while writing models/kws.tflite, its sidecar and the report "
        "models/kws-report)"
    )


@pytest.mark.parametrize("which", ["--out", "--report", "--cache"])
def test_an_output_folder_that_cannot_be_written_is_refused_before_any_feature(
    which: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = labelled_folder(tmp_path / "clips")
    (tmp_path / "a_file").write_text("")
    outputs = {"--out": tmp_path / "m" / "kws.tflite", "--report": tmp_path / "r", "--cache": tmp_path / "c"}
    outputs[which] = tmp_path / "a_file" / ("kws.tflite" if which == "--out" else "sub")
    monkeypatch.setattr(train, "feature_set", _never)
    args = [f"{k}={v}" for k, v in outputs.items()]
    assert cli.main(["train", str(folder), "--synth", "off", *args]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"handd train: {which} ") and "a_file is a file, not a folder" in line
    assert not (tmp_path / "m").exists() and not (tmp_path / "r").exists(), "the check leaves no folders"


def test_a_folder_without_a_command_word_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Folders named by number, say: every word is "unknown", and a model trained on them hears nothing.
    folder = tmp_path / "numbered"
    for index, wav in enumerate(sorted(FIXTURES.glob("*_sc2test_0.wav"))):
        (folder / str(index % 3)).mkdir(parents=True, exist_ok=True)
        shutil.copy(wav, folder / str(index % 3) / wav.name)
    monkeypatch.setattr(train, "feature_set", _never)
    out = tmp_path / "models" / "kws.tflite"
    assert cli.main(["train", str(folder), "--synth", "off", "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"handd train: {folder}: no clip of a command word (zero, one,")
    assert "the words found (0, 1, 2) are all 'unknown'" in line
    assert not out.parent.exists()


def test_a_training_set_without_a_label_is_refused(tmp_path: Path) -> None:
    folder = labelled_folder(tmp_path / "clips", ("zero", "one", "unknown"))
    dataset = data.load_folder(folder)
    with pytest.raises(TrainingError, match=r"the training speakers say no two, three, four, five, on, off"):
        train.require_labels(folder, dataset, dataset.select("all"))
    train.require_labels(folder, dataset, None)  # commands are there: the coverage waits for the synthesis


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _features(clips: list[data.Clip], cache: Path) -> None:
    settings = train.quick_settings(processes=1)
    train.feature_set(clips, train.FEATURE_OF_ARCH["kws"], cache, settings, AugmentSettings(), [], "clean")


def test_feature_progress_is_a_bar_with_an_eta_on_a_terminal_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    clips = data.load_folder(labelled_folder(tmp_path / "clips")).select("all")
    terminal = _Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    _features(clips, tmp_path / "a")
    bar = terminal.getvalue()
    assert "clean logmel features:" in bar and f"/{len(clips)} [" in bar
    assert re.search(r"\[\d\d:\d\d<(\d\d:\d\d|\?),", bar), "tqdm's elapsed<remaining time (the ETA)"
    assert f"{len(clips)} clean logmel features in " in capsys.readouterr().out

    quiet = io.StringIO()
    monkeypatch.setattr("sys.stderr", quiet)
    _features(clips, tmp_path / "b")
    assert quiet.getvalue() == "", "no bar in a log file"
    assert capsys.readouterr().out.strip().endswith(" s"), "one line at the end, with the time"


def _features_if_interrupts_are_ignored(job: tuple[int, Path, str, int]) -> np.ndarray:
    assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN, "Ctrl-C is the parent's to handle"
    return np.zeros((job[3], *train.FEATURE_OF_ARCH["kws"].shape), np.float16)


def test_the_feature_workers_leave_ctrl_c_to_the_parent(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A Ctrl-C during the feature extraction printed "Process ForkPoolWorker-1:" (and a traceback) per
    # worker; the parent alone handles it (the pool ends, the run exits 130).
    monkeypatch.setattr(train, "_features_of", _features_if_interrupts_are_ignored)
    clips = [data.Clip(FIXTURES / "two_sc2test_0.wav", "two", "two", "toy", f"s{i}") for i in range(60)]
    settings = train.quick_settings(processes=2)
    params = train.FEATURE_OF_ARCH["kws"]
    got = train.feature_set(clips, params, tmp_path, settings, AugmentSettings(), [], "clean")
    assert got.x.shape == (60, *params.shape)


def test_synthesis_shows_its_progress(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A first run synthesizes thousands of clips (minutes) after one line that said "(cached)".
    from handd.learn import synth

    def make(cache_dir: Path, settings: Any, words: Any = None, progress: Any = None) -> list[data.Clip]:
        assert progress is not None, "the trainer shows the synthesis's progress"
        for done in range(1, 4):
            progress(done, 3)
        return []

    class Stop(Exception):
        pass

    def stop(*args: Any) -> None:
        raise Stop

    monkeypatch.setattr(synth, "synthesize", make)
    monkeypatch.setattr(train, "require_labels", lambda *args: None)
    monkeypatch.setattr(train, "feature_set", stop)
    terminal = _Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    folder = labelled_folder(tmp_path / "clips")
    with pytest.raises(Stop):
        train.run(folder, tmp_path / "m" / "kws.tflite", train.quick_settings(), tmp_path / "cache")
    assert "synthesized clips:" in terminal.getvalue() and "/3 [" in terminal.getvalue()
    out = capsys.readouterr().out
    assert "made once, reused by later runs" in out and "3 synthesized clips in " in out


def test_the_epoch_line_says_how_long_is_left() -> None:
    assert train.remaining(20.0, 3, 30.0) == ", about 60 s left"
    assert train.remaining(120.0, 10, 30.0) == ", about 20 min left"
    assert train.remaining(120.0, 10, 5.0) == ", about 5 min left", "the time box ends it sooner"
    assert train.remaining(20.0, 0, 30.0) == "", "nothing after the last epoch"
    assert train.remaining(0.01, 2, 30.0) == ", about 1 s left", "never 'about 0 s'"


def test_sidecars_name_data_by_relative_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "speech").mkdir(parents=True)
    assert data.portable_path(tmp_path / "data" / "speech") == "data/speech"
    assert data.portable_path(Path("../shared/data/speech")) == "../shared/data/speech"
    assert data.portable_path("/srv/corpora/speech_commands") == "speech_commands"


@pytest.mark.skipif(not KWS.is_file(), reason="models/kws.tflite not trained yet")
def test_eval_clips_refuses_an_unwritable_out_before_scoring(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = labelled_folder(tmp_path / "clips")
    (tmp_path / "a_file").write_text("")
    monkeypatch.setattr(evaluate, "main_clips", _never)
    out = tmp_path / "a_file" / "eval"
    assert cli.main(["eval", "clips", str(folder), "--model", str(KWS), "--out", str(out)]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"handd eval clips: --out {out}: {tmp_path / 'a_file'} is a file, not a folder"
    )


def test_eval_clips_says_a_full_disk_and_a_bug_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def full(*args: Any) -> int:
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "summary.md"))

    monkeypatch.setattr(evaluate, "main_clips", full)
    base = ["eval", "clips", str(tmp_path), "--out", str(tmp_path / "out")]
    assert cli.main(base) == 1
    line = _one_line(capsys.readouterr().err)
    assert line == f"handd eval clips: {tmp_path / 'out' / 'summary.md'}: No space left on device"

    monkeypatch.setattr(evaluate, "main_clips", lambda *args: np.zeros(2)[5])
    assert cli.main(base) == 1
    assert _one_line(capsys.readouterr().err).startswith("handd eval clips: internal error: IndexError: ")


def test_a_corrupt_clip_in_the_training_folder_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = labelled_folder(tmp_path / "clips")
    shutil.copy(FIXTURES / "truncated.wav", folder / "two" / "two_bad_0.wav")
    monkeypatch.setattr(train, "require_labels", lambda *args: None)  # the few fixtures: any split
    monkeypatch.setattr(train, "fit", _never)
    args = ["train", str(folder), "--synth", "off", "--out", str(tmp_path / "m" / "kws.tflite")]
    assert cli.main([*args, "--cache", str(tmp_path / "cache")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("handd train: ") and "two_bad_0.wav: not a readable WAV file" in line
    assert not (tmp_path / "m" / "kws.tflite").exists()
