"""The loader on tiny generated folders: Speech Commands layout, its lists, a manifest; the speaker split."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from handd.errors import TrainingError
from handd.learn import data
from handd.listen import wavfile
from handd.listen.classifier import LABELS


def _tone(seconds: float = 0.3) -> np.ndarray:
    t = np.arange(int(16000 * seconds)) / 16000
    return 3000 * np.sin(2 * np.pi * 440 * t)


def _speech_commands(root: Path, words: dict[str, list[str]], lists: bool) -> None:
    """words -> speakers; one file per (word, speaker), named like Speech Commands."""
    for word, speakers in words.items():
        (root / word).mkdir(parents=True)
        for speaker in speakers:
            wavfile.write(root / word / f"{speaker}_nohash_0.wav", _tone())
    noise = root / "_background_noise_"
    noise.mkdir()
    wavfile.write(noise / "hum.wav", _tone(2.0))
    if lists:
        (root / "validation_list.txt").write_text("zero/s3_nohash_0.wav\nbed/s3_nohash_0.wav\n")
        (root / "testing_list.txt").write_text("zero/s4_nohash_0.wav\non/s4_nohash_0.wav\n")


def test_speech_commands_words_map_to_handd_labels(tmp_path: Path) -> None:
    _speech_commands(tmp_path, {"zero": ["s1"], "on": ["s1"], "bed": ["s1"], "six": ["s2"]}, lists=False)
    dataset = data.load_folder(tmp_path)
    by_word = {clip.word: clip.label for clip in dataset.clips}
    assert by_word == {"zero": "zero", "on": "on", "bed": "unknown", "six": "unknown"}
    assert [p.name for p in dataset.noise] == ["hum.wav"]
    assert {clip.speaker for clip in dataset.clips} == {f"{tmp_path.name}:s1", f"{tmp_path.name}:s2"}


def test_all_35_speech_commands_words_are_known() -> None:
    assert len(data.SPEECH_COMMANDS_WORDS) == 35
    mapped = {data.label_of(word) for word in data.SPEECH_COMMANDS_WORDS}
    assert mapped == set(LABELS)


def test_validation_and_testing_lists_decide_the_split(tmp_path: Path) -> None:
    speakers = ["s1", "s2", "s3", "s4"]
    _speech_commands(tmp_path, {"zero": speakers, "on": speakers, "bed": speakers}, lists=True)
    dataset = data.load_folder(tmp_path)
    split_of = {f"{clip.path.parent.name}/{clip.path.name}": clip.split for clip in dataset.clips}
    assert split_of["zero/s3_nohash_0.wav"] == "val"
    assert split_of["bed/s3_nohash_0.wav"] == "val"
    assert split_of["zero/s4_nohash_0.wav"] == "test"
    assert split_of["on/s4_nohash_0.wav"] == "test"
    assert split_of["on/s3_nohash_0.wav"] == "train"  # not in a list: train, as Speech Commands means it
    assert sum(1 for s in split_of.values() if s == "train") == 8


def _manifest_folder(root: Path, speakers_per_source: dict[str, int], shared: int = 0) -> None:
    """Speakers ``{source}{i}``; the first ``shared`` of the first source also speak in the second."""
    rows = []
    people = {source: [f"{source}{s}" for s in range(n)] for source, n in speakers_per_source.items()}
    sources = list(people)
    if shared:
        people[sources[1]][:shared] = people[sources[0]][:shared]
    for source, names in people.items():
        for s, person in enumerate(names):
            for word in ("zero", "on", "bed"):
                label = data.label_of(word)
                relative = f"{label}/{source}_{word}_{s}.wav"
                (root / label).mkdir(parents=True, exist_ok=True)
                wavfile.write(root / relative, _tone())
                rows.append(
                    {"path": relative, "label": label, "word": word, "source": source, "speaker": person}
                )
    with (root / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["path", "label", "word", "source", "speaker"])
        writer.writeheader()
        writer.writerows(rows)


def test_manifest_split_is_speaker_disjoint_and_splits_every_source(tmp_path: Path) -> None:
    _manifest_folder(tmp_path, {"big": 40, "few": 6, "solo": 1})
    dataset = data.load_folder(tmp_path)
    splits_of_speaker: dict[str, set[str | None]] = {}
    for clip in dataset.clips:
        splits_of_speaker.setdefault(clip.speaker, set()).add(clip.split)
    assert all(len(s) == 1 for s in splits_of_speaker.values()), "a speaker is in two splits"

    def speakers(source: str, split: str) -> int:
        return len({c.speaker for c in dataset.clips if c.source == source and c.split == split})

    assert (speakers("few", "train"), speakers("few", "val"), speakers("few", "test")) == (4, 1, 1)
    assert (speakers("solo", "train"), speakers("solo", "val"), speakers("solo", "test")) == (1, 0, 0)
    assert speakers("big", "val") == 8 and speakers("big", "test") == 8 and speakers("big", "train") == 24


def test_a_speaker_in_two_sources_is_in_one_split(tmp_path: Path) -> None:
    _manifest_folder(tmp_path, {"sc2test": 20, "sc2gap": 10}, shared=6)
    dataset = data.load_folder(tmp_path)
    split_of: dict[str, set[str | None]] = {}
    for clip in dataset.clips:
        split_of.setdefault(clip.speaker, set()).add(clip.split)
    assert len(split_of) == 24
    assert all(len(s) == 1 for s in split_of.values()), "a person split across train and test"
    assert {c.source for c in dataset.clips if c.speaker == "sc2test0"} == {"sc2test", "sc2gap"}


def test_split_is_deterministic_and_follows_the_seed(tmp_path: Path) -> None:
    _manifest_folder(tmp_path, {"big": 30})
    first = {c.path: c.split for c in data.load_folder(tmp_path, seed=0).clips}
    again = {c.path: c.split for c in data.load_folder(tmp_path, seed=0).clips}
    other = {c.path: c.split for c in data.load_folder(tmp_path, seed=1).clips}
    assert first == again
    assert first != other


def test_select_and_summary(tmp_path: Path) -> None:
    _manifest_folder(tmp_path, {"big": 10})
    dataset = data.load_folder(tmp_path)
    parts = [dataset.select(split) for split in data.SPLITS]
    assert sum(len(p) for p in parts) == len(dataset.select("all")) == 30
    summary = data.summary(dataset.select("all"))
    assert summary["clips"] == 30 and summary["speakers"] == 10
    assert summary["by_label"] == {"on": 10, "unknown": 10, "zero": 10}


def test_folder_without_label_subfolders_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TrainingError, match="no labelled"):
        data.load_folder(tmp_path)
    with pytest.raises(TrainingError, match="not a folder"):
        data.load_folder(tmp_path / "missing")


def test_manifest_without_speaker_column_is_refused(tmp_path: Path) -> None:
    (tmp_path / "manifest.csv").write_text("path,label\nzero/a.wav,zero\n")
    with pytest.raises(TrainingError, match="speaker"):
        data.load_folder(tmp_path)
