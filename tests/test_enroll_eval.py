"""`handd eval enroll`'s protocol on a synthetic table (the real run: docs/ENROLL.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handd.cli import LEVER_NAMES
from handd.learn.data import Clip
from handd.learn.enroll_eval import (
    BAR,
    LEVERS,
    VOICE_BAR,
    Table,
    eer,
    markdown,
    protocol,
    speaker_fold,
    summarize,
    validation_folds,
)
from handd.listen.classifier import LABELS
from handd.listen.decision import DecisionSettings

RNG = np.random.default_rng(3)
DIM = 24
WORDS = {label: RNG.normal(size=DIM) for label in LABELS}


def table(speakers: dict[str, dict[str, int]]) -> Table:
    clips, scores, embeddings = [], [], []
    for speaker, counts in speakers.items():
        voice = RNG.normal(size=DIM) * 0.5
        for word, n in counts.items():
            for i in range(n):
                clips.append(Clip(Path(f"{speaker}/{word}/{i}.wav"), word, word, "synth", speaker))
                p = np.full(len(LABELS), 0.4 / (len(LABELS) - 1), np.float32)
                p[LABELS.index(word)] = 0.6
                scores.append(p)
                embeddings.append(WORDS[word] + voice + RNG.normal(scale=0.3, size=DIM))
    e = np.asarray(embeddings, np.float32)
    return Table(clips, np.asarray(scores, np.float32), e, {"model": e})


def test_eer_is_zero_for_separated_scores_and_half_for_equal_ones() -> None:
    assert eer(np.array([0.9, 0.8]), np.array([0.1, 0.2])) == 0.0
    assert eer(np.array([0.5, 0.5]), np.array([0.5, 0.5])) == 0.5


def test_the_protocol_enrols_qualifying_speakers_only() -> None:
    test = table({"a": {"two": 7, "three": 7, "unknown": 8}, "b": {"two": 2, "unknown": 5}, "c": {"on": 4}})
    bank = table({"v": {"two": 5, "unknown": 10}})
    rows = protocol(test, bank, ks=(1, 3, 5), reps=2)
    assert {(r["speaker"], r["k"]) for r in rows} == {
        ("a", 1),
        ("a", 3),
        ("a", 5),
        ("b", 1),
        ("c", 1),
        ("c", 3),
    }
    five = [r for r in rows if r["k"] == 5]
    assert all(r["held"] == 4 and r["words"] == ["two", "three"] for r in five)
    summary = summarize(rows)
    assert summary["k=5 model"]["speakers"] == 1
    assert summary["k=5 model"]["recall_after"] >= summary["k=5 model"]["recall_before"]
    assert "| k=5 model | 1 |" in markdown(summary, {1: 3, 3: 2, 5: 1}, "synthetic")


def test_validation_folds_test_each_half_against_a_bank_of_the_other() -> None:
    speakers = {f"s{i}": {"two": 4, "three": 4, "unknown": 6} for i in range(8)}
    val = table(speakers)
    folds = {s: speaker_fold(s) for s in speakers}
    assert set(folds.values()) == {0, 1} and folds == {s: speaker_fold(s) for s in speakers}
    rows = validation_folds(val, reps=1)
    assert {r["speaker"] for r in rows} == set(speakers)
    in_fold = np.array([folds[s] == 0 for s in val.speakers()])
    half = val.subset(in_fold)
    assert set(half.speakers()) == {s for s, f in folds.items() if f == 0}
    assert len(half.clips) == len(half.scores) == len(half.voices["model"]) == int(in_fold.sum())
    alone = protocol(half, val.subset(~in_fold), reps=1)  # the first half, against the second
    timeless = [{k: v for k, v in r.items() if k != "fit_s"} for r in rows if folds[r["speaker"]] == 0]
    assert timeless == [{k: v for k, v in r.items() if k != "fit_s"} for r in alone]


def test_the_cli_offers_every_lever() -> None:
    assert tuple(LEVERS) == LEVER_NAMES


def test_the_synthetic_near_words_join_a_bank_as_unknowns_of_no_speaker(tmp_path: Path) -> None:
    from handd.learn.enroll_eval import _synthetic_options, synthetic_clips, with_negatives

    for engine, label, name in (
        ("espeak", "unknown", "for__en-us-m1-50-150.wav"),  # a near-homophone of "four"
        ("piper", "unknown", "often__1.0-0.6.wav"),
        ("espeak", "unknown", "coffee__en-gb-f2-40-170.wav"),  # an everyday word: not a near-word
        ("espeak", "four", "four__en-us-m1-50-150.wav"),  # a command: never a negative
    ):
        (tmp_path / engine / label).mkdir(parents=True, exist_ok=True)
        (tmp_path / engine / label / name).write_bytes(b"")
    clips = synthetic_clips(tmp_path)
    assert [(c.word, c.label, c.source) for c in clips] == [
        ("for", "unknown", "synth-espeak"),
        ("often", "unknown", "synth-piper"),
    ]
    assert len({c.speaker for c in clips}) == 2
    bank = table({"v": {"two": 5, "unknown": 10}})
    bank.voices["ge2e"] = RNG.normal(size=(15, 8)).astype(np.float32)
    extra = Table(clips, bank.scores[:2], bank.embeddings[:2], {})
    both = with_negatives(bank, extra)
    assert len(both.clips) == 17 and list(both.labels()[-2:]) == [LABELS.index("unknown")] * 2
    assert both.voices["ge2e"] is bank.voices["ge2e"]  # the real speakers' voices only
    options, added = _synthetic_options(LEVERS["hard-negatives"], extra)
    assert added is extra and options == {}
    options, added = _synthetic_options(LEVERS["hard-negatives-unenrolled"], extra)
    assert added is None and len(options["hard_negatives"]) == 2 and options["verify_all"]


def test_the_voice_bar_lever_at_the_threshold_changes_nothing_and_above_one_is_owner_only() -> None:
    test = table({s: {"two": 5, "three": 5, "unknown": 8} for s in ("a", "b", "c")})
    bank = table({"v": {"two": 6, "three": 6, "unknown": 12}, "w": {"two": 6, "unknown": 12}})

    def timeless(rows: list[dict[str, object]]) -> list[dict[str, object]]:
        return [{k: v for k, v in r.items() if k not in ("fit_s", "lever")} for r in rows]

    off = protocol(test, bank, ks=(1, 3), reps=1, options=LEVERS["voice-bar-off"])
    assert timeless(protocol(test, bank, ks=(1, 3), reps=1, options={BAR: 0.7})) == timeless(off)
    closed = protocol(test, bank, ks=(1, 3), reps=1, options={BAR: 1.01})
    for row in closed:  # nothing in a voice below the owner-only threshold can reach 1.01
        assert row["unknown_after"] == row["unknown_owner_only"]
        assert row["others_accepted"] == row["others_accepted_owner_only"]
    assert sum(r["others_accepted"] for r in closed) < sum(r["others_accepted"] for r in off)
    assert all(LEVERS[name][BAR] >= 0.9 for name in LEVERS if name.startswith("voice-bar-0"))


def test_the_default_rows_decide_with_the_daemons_other_voice_bar() -> None:
    assert VOICE_BAR == DecisionSettings().other_voice_threshold == 0.99
    test = table({s: {"two": 5, "three": 5, "unknown": 8} for s in ("a", "b", "c")})
    bank = table({"v": {"two": 6, "three": 6, "unknown": 12}, "w": {"two": 6, "unknown": 12}})

    def timeless(rows: list[dict[str, object]]) -> list[dict[str, object]]:
        return [{k: v for k, v in r.items() if k not in ("fit_s", "lever")} for r in rows]

    shipped = protocol(test, bank, ks=(1, 3), reps=1)
    assert timeless(shipped) == timeless(protocol(test, bank, ks=(1, 3), reps=1, options={BAR: 0.99}))
