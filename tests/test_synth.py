"""Synthesis: one word with espeak-ng, cached and deterministic; the vocabulary; the voice plan."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from handd.learn import synth
from handd.learn.data import COMMANDS
from handd.listen import wavfile

needs_espeak = pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng is not installed")
ESPEAK_ONLY = synth.SynthSettings(
    per_command=2, per_unknown=1, engines=("espeak",), shares=(1.0,), processes=1
)


@needs_espeak
def test_espeak_makes_a_trimmed_16_khz_word_and_caches_it(tmp_path: Path) -> None:
    clips = synth.synthesize(tmp_path, ESPEAK_ONLY, words=["five"])
    assert len(clips) == 2
    for clip in clips:
        assert clip.label == "five" and clip.source == "synth-espeak" and clip.split == "train"
        assert clip.path.is_relative_to(tmp_path / "espeak" / "five")
        samples, rate = wavfile.read_native(clip.path)
        assert rate == 16000
        assert 0.2 < samples.size / rate < 1.5, "a single word, with the silence around it trimmed"
        assert np.abs(samples).max() > 1000, "audible"
        loud = np.abs(samples) > 0.1 * np.abs(samples).max()
        assert loud[: int(0.06 * rate)].sum() < loud.sum(), "speech starts soon after the start"
    stamps = [clip.path.stat().st_mtime_ns for clip in clips]
    again = synth.synthesize(tmp_path, ESPEAK_ONLY, words=["five"])
    assert [clip.path for clip in again] == [clip.path for clip in clips]
    assert [clip.path.stat().st_mtime_ns for clip in again] == stamps, "cached clips are not made again"


@needs_espeak
def test_an_unknown_word_is_labelled_unknown(tmp_path: Path) -> None:
    (clip,) = synth.synthesize(tmp_path, ESPEAK_ONLY, words=["forty"])
    assert clip.label == "unknown" and clip.word == "forty"


def test_plan_is_deterministic_and_follows_the_seed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The plan is pure given the engines found: fix them, so the test runs (and means the same) whether or
    # not any synthesizer is installed here.
    monkeypatch.setattr(synth, "available_engines", lambda: ["espeak", "flite", "festival", "piper"])
    settings = synth.SynthSettings(per_command=20, per_unknown=3)
    first = synth.plan(tmp_path, settings, ["zero", "hero"])
    again = synth.plan(tmp_path, settings, ["zero", "hero"])
    other = synth.plan(tmp_path, synth.SynthSettings(per_command=20, per_unknown=3, seed=1), ["zero", "hero"])
    assert first == again
    assert [job.path for job in first] != [job.path for job in other]
    assert len({job.path for job in first}) == len(first), "no two jobs write the same file"
    assert sum(job.word == "zero" for job in first) <= 20 and sum(job.word == "hero" for job in first) <= 3


def test_plan_leaves_out_missing_engines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(synth, "available_engines", lambda: ["flite"])
    jobs = synth.plan(tmp_path, synth.SynthSettings(per_command=10), ["on"])
    assert jobs and {job.engine for job in jobs} == {"flite"}
    monkeypatch.setattr(synth, "available_engines", lambda: [])
    with pytest.raises(synth.TrainingError, match="no speech synthesizer"):
        synth.plan(tmp_path, synth.SynthSettings(), ["on"])


def test_unknown_vocabulary_has_near_homophones_and_no_commands() -> None:
    vocabulary = set(synth.UNKNOWN_WORDS)
    assert not vocabulary & set(COMMANDS)
    for word in (
        "won",
        "to",
        "too",
        "for",
        "forty",
        "fourteen",
        "tree",
        "free",
        "fine",
        "of",
        "often",
        "honey",
        "zebra",
        "hero",
        "six",
        "seven",
        "eight",
        "nine",
        "yes",
        "marvin",
    ):
        assert word in vocabulary, word
    assert len(vocabulary) >= 100


def test_trim_keeps_the_word_and_a_margin() -> None:
    word = 5000 * np.sin(np.arange(4000) * 0.1)
    padded = np.concatenate([np.zeros(8000), word, np.zeros(8000)])
    trimmed = synth.trim(padded, pad=800)
    assert 4000 <= trimmed.size <= 4000 + 2 * 800 + 320
    assert np.abs(trimmed).max() == pytest.approx(np.abs(word).max())
