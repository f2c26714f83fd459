"""`handd enroll`, `handd classify --enrollment` and `decision.enrollment` in the daemon (issue 15).

The "wearer" is felix (tests/data/*_felix_3.wav: one take each of one..five and another word).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from daemon_helpers import HANDD, MODEL, env, records, replay, write_config

from handd import cli
from handd.listen import enroll_store
from handd.listen.wearer import label_of_file, speech_windows

DATA = Path(__file__).parent / "data"
LABELS = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    # Enrollments here are made for, and used with, the model the daemon tests run (daemon_helpers.MODEL),
    # not the default model: an enrollment is tied to one model.
    model = ["--model", str(MODEL)] if args and args[0] in ("enroll", "classify") else []
    return subprocess.run([*HANDD, *args, *model], capture_output=True, text=True, timeout=300, env=env())


def test_labels_come_from_the_folder_else_the_file_name(tmp_path: Path) -> None:
    assert label_of_file(Path("speech/two/abc_nohash_0.wav"), LABELS) == "two"
    assert label_of_file(Path("speech/dog/abc_nohash_0.wav"), LABELS) is None  # other speech
    assert label_of_file(Path("data/three_felix_3.wav"), LABELS) == "three"
    assert label_of_file(Path("data/Off-take 2.wav"), LABELS) == "off"
    assert label_of_file(Path("data/unknown_felix_3.wav"), LABELS) is None
    assert label_of_file(Path("data/free speech.wav"), LABELS) is None


def test_long_free_speech_becomes_overlapping_windows_of_speech() -> None:
    import numpy as np

    speech = np.zeros(16000 * 6)
    speech[16000:48000] = 3000 * np.sin(np.arange(32000) * 0.05)
    windows = speech_windows(speech)
    assert all(w.shape == (16000,) for w in windows)
    assert 3 <= len(windows) <= 5  # the two seconds of sound, not the silence


@pytest.fixture(scope="module")
def enrollment(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("enroll")
    out = folder / "state" / "enrollment.json"
    result = run("enroll", *[str(p) for p in sorted(DATA.glob("*_felix_3.wav"))], "--out", str(out))
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["words"] == {"one": 1, "two": 1, "three": 1, "four": 1, "five": 1}
    assert summary["files"]["other speech"] == 1 and summary["voice_profile"] is True
    return out


@pytest.mark.slow
def test_classify_with_an_enrollment(enrollment: Path) -> None:
    wavs = [str(DATA / "two_felix_3.wav"), str(DATA / "two_fsdd_2.wav"), str(DATA / "unknown_sc2test_0.wav")]
    result = run("classify", *wavs, "--enrollment", str(enrollment))
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [line["file"] for line in lines] == wavs
    for line in lines:
        assert {"file", "label", "confidence", "scores", "general", "voice_match"} <= set(line)
        assert set(line["scores"]) == set(LABELS)
    assert lines[0]["label"] == "two" and lines[0]["confidence"] >= lines[0]["general"]["confidence"]
    assert lines[2]["label"] == "unknown"


@pytest.mark.slow
def test_a_corrupt_or_foreign_enrollment_is_refused_by_classify(enrollment: Path, tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_bytes(enrollment.read_bytes()[:-40])
    result = run("classify", str(DATA / "two_felix_3.wav"), "--enrollment", str(corrupt))
    assert result.returncode == 2 and "corrupt.json" in result.stderr and not result.stdout
    foreign = tmp_path / "foreign.json"
    payload = enroll_store.load(enrollment)
    payload["model"] = {"name": "paper", "sha256": "0" * 64}
    enroll_store.save(foreign, payload)
    result = run("classify", str(DATA / "two_felix_3.wav"), "--enrollment", str(foreign))
    assert result.returncode == 2 and "made for model paper" in result.stderr


def test_enroll_names_what_is_wrong(tmp_path: Path) -> None:
    result = run("enroll", str(DATA / "not_a_wav.wav"), "--out", str(tmp_path / "e.json"))
    assert result.returncode == 1 and "not_a_wav.wav" in result.stderr
    result = run("enroll", str(DATA / "unknown_felix_3.wav"), "--out", str(tmp_path / "e.json"))
    assert result.returncode == 1 and "no recording of a command word" in result.stderr
    assert not (tmp_path / "e.json").exists()


@pytest.mark.slow
def test_the_daemon_uses_a_good_enrollment_and_runs_without_a_bad_one(
    enrollment: Path, tmp_path: Path
) -> None:
    good = write_config(tmp_path, decision={"enrollment": str(enrollment), "owner_only": True})
    result = replay(DATA / "two_felix_3.wav", good)
    assert result.returncode == 0, result.stderr[-2000:]
    recs = records(result.stdout)
    loaded = [r for r in recs if r.get("event") == "enrollment_loaded"]
    assert loaded and loaded[0]["words"]["two"] == 1 and loaded[0]["voice_encoder"].startswith("ge2e:")
    utterances = [r for r in recs if r.get("event") == "utterance"]
    assert utterances and "adapted_label" in utterances[0] and "voice_match" in utterances[0]
    assert [r["word"] for r in recs if r.get("event") == "command"] == ["two"]  # the wearer's own voice

    other = replay(DATA / "two_sc2gap_1.wav", good)  # "two" in another voice: rejected, and said so
    assert other.returncode == 0, other.stderr[-2000:]
    recs = records(other.stdout)
    assert not [r for r in recs if r.get("event") == "command"]
    refused = [r for r in recs if r.get("event") == "not_owner"]
    assert (
        refused and refused[0]["word"] == "two" and refused[0]["voice_match"] < refused[0]["voice_threshold"]
    )
    assert any(r.get("event") == "utterance" and r.get("rejected") == "not_owner" for r in recs)

    bad = tmp_path / "bad.json"
    shutil.copy(enrollment, bad)
    bad.write_bytes(bad.read_bytes().replace(b'"two"', b'"tw0"', 1))
    config = write_config(tmp_path, decision={"enrollment": str(bad)})
    result = replay(DATA / "two_felix_3.wav", config)
    assert result.returncode == 0, result.stderr[-2000:]
    recs = records(result.stdout)
    refused = [r for r in recs if r.get("event") == "enrollment_refused"]
    assert len(refused) == 1 and "checksum" in refused[0]["message"] and refused[0]["file"] == str(bad)
    assert any(r.get("event") == "utterance" and "adapted_label" not in r for r in recs)
    assert MODEL.is_file()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "enroll", "data", "--free-clips", "-1"], "argument --free-clips: -1 is below 0"),
        (
            ["train", "data", "--placed-copies", "two"],
            "argument --placed-copies: 'two' is not a whole number",
        ),
        (["train", "data", "--placed-half-words", "-5"], "argument --placed-half-words: -5 is below 0"),
    ],
)
def test_counts_on_the_command_line_are_checked(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(argv)
    assert exited.value.code == 2
    assert message in capsys.readouterr().err
