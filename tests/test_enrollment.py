"""Enrollment in numpy (issue 15): prototypes lift the wearer's words, calibration keeps others out.

Synthetic embeddings: each word is a direction, each speaker a shift; the "general model" is unsure of
the wearer's takes. The real-speech figures are `handd eval enroll`'s (docs/ENROLL.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from handd.errors import EnrollmentError
from handd.listen.decision import Decider, DecisionSettings
from handd.listen.enrollment import Enrollment, Negatives, fit

LABELS = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")
DIM = 32
RNG = np.random.default_rng(15)
WORDS = {label: RNG.normal(size=DIM) for label in LABELS}
WEARER = RNG.normal(size=DIM) * 0.8


def embed(word: str, voice: np.ndarray, n: int, noise: float = 0.3) -> np.ndarray:
    return np.stack([WORDS[word] + voice + RNG.normal(scale=noise, size=DIM) for _ in range(n)]).astype(
        np.float32
    )


def unsure(word: str, n: int, p: float = 0.5) -> np.ndarray:
    """General-model scores that lean to ``word`` at ``p`` (below the 0.7 threshold) and unknown."""
    scores = np.full((n, len(LABELS)), (1 - p) / (len(LABELS) - 1), np.float32)
    scores[:, LABELS.index(word)] = p
    return scores


def bank(n_per_word: int = 20) -> Negatives:
    embeddings, scores = [], []
    for word in LABELS:
        voice = RNG.normal(size=DIM) * 0.8
        embeddings.append(embed(word, voice, n_per_word))
        scores.append(unsure(word, n_per_word, 0.9 if word != "unknown" else 0.6))
    return Negatives(np.concatenate(embeddings), np.concatenate(scores))


def wearer_enrollment(words: tuple[str, ...] = ("two", "three"), **extra: object) -> Enrollment:
    return fit(
        {w: list(embed(w, WEARER, 5)) for w in words},
        labels=LABELS,
        model_sha256="f" * 64,
        model_name="test",
        take_scores={w: list(unsure(w, 5)) for w in words},
        bank=bank(),
        voice_windows=[e for w in ("unknown", *words) for e in embed(w, WEARER, 5)],
        **extra,  # type: ignore[arg-type]
    )


def test_the_wearers_unsure_words_are_lifted_over_the_threshold() -> None:
    enrollment = wearer_enrollment()
    for word in ("two", "three"):
        adapted = enrollment.adapt_many(unsure(word, 20), embed(word, WEARER, 20))
        assert np.mean(adapted.argmax(axis=1) == LABELS.index(word)) == 1.0
        assert np.mean(adapted.max(axis=1) >= 0.7) >= 0.9
        assert np.allclose(adapted.sum(axis=1), 1.0, atol=1e-5)


def test_a_word_without_takes_keeps_the_general_model() -> None:
    enrollment = wearer_enrollment(("two",))
    assert "four" not in enrollment.words
    scores = unsure("four", 10, 0.8)
    adapted = enrollment.adapt_many(scores, embed("four", WEARER, 10))
    four, unknown = LABELS.index("four"), LABELS.index("unknown")
    # only an enrolled word's score is ever raised: four against unknown is the general model's
    assert np.allclose(
        adapted[:, four] / adapted[:, unknown], scores[:, four] / scores[:, unknown], rtol=1e-3
    )


def test_calibration_accepts_no_bank_window_more_often() -> None:
    negatives = bank()
    enrollment = fit(
        {"two": list(embed("two", WEARER, 5))},
        labels=LABELS,
        model_sha256="f" * 64,
        take_scores={"two": list(unsure("two", 5))},
        bank=negatives,
    )
    before = (negatives.scores.argmax(1) == 2) & (negatives.scores.max(1) >= 0.7)
    adapted = enrollment.adapt_many(negatives.scores, negatives.embeddings)
    after = (adapted.argmax(1) == 2) & (adapted.max(1) >= 0.7)
    assert after.sum() <= before.sum()
    assert enrollment.info["calibration"]["two"]["accepted_by_model"] == int(before.sum())


def test_the_payload_round_trips() -> None:
    enrollment = wearer_enrollment()
    again = Enrollment.from_payload(enrollment.to_payload())
    scores, embeddings = unsure("two", 5), embed("two", WEARER, 5)
    assert np.allclose(
        again.adapt_many(scores, embeddings), enrollment.adapt_many(scores, embeddings), atol=1e-4
    )
    assert again.voice is not None and enrollment.voice is not None
    assert again.voice.threshold == enrollment.voice.threshold
    assert again.summary() == enrollment.summary()


@pytest.mark.parametrize(
    "mangle",
    [
        lambda p: p.pop("center"),
        lambda p: p.update(version=99),
        lambda p: p["words"].update(seven={"tau": 0.5, "takes": [[0.0] * DIM]}),
        lambda p: p["words"]["two"].update(takes=[[0.0] * (DIM + 1)]),
    ],
)
def test_a_payload_that_does_not_hold_together_is_refused(mangle: object) -> None:
    payload = wearer_enrollment().to_payload()
    mangle(payload)  # type: ignore[operator]
    with pytest.raises(EnrollmentError):
        Enrollment.from_payload(payload, "e.json")


def test_fit_refuses_non_commands_and_nothing() -> None:
    with pytest.raises(EnrollmentError, match="not one of the model's commands"):
        fit({"seven": [np.zeros(DIM)]}, labels=LABELS, model_sha256="f" * 64)
    with pytest.raises(EnrollmentError, match="no takes"):
        fit({"two": []}, labels=LABELS, model_sha256="f" * 64)


def voices(voice: np.ndarray, n: int) -> np.ndarray:
    return np.stack([voice + RNG.normal(scale=0.4, size=DIM) for _ in range(n)]).astype(np.float32)


def test_the_voice_profile_tells_the_wearer_from_others() -> None:
    others = np.concatenate([voices(RNG.normal(size=DIM), 10) for _ in range(30)])
    negatives = bank()
    negatives = Negatives(negatives.embeddings, negatives.scores, others[: len(negatives)])
    enrollment = fit(
        {"two": list(embed("two", WEARER, 5))},
        labels=LABELS,
        model_sha256="f" * 64,
        bank=negatives,
        voice_windows=list(voices(WEARER, 10)),
        voice_encoder="speaker-encoder",
    )
    voice = enrollment.voice
    assert voice is not None and voice.encoder == "speaker-encoder"
    own = np.array([voice.match(v) for v in voices(WEARER, 50)])
    theirs = np.array([voice.match(v) for v in voices(RNG.normal(size=DIM), 50)])
    assert np.mean(own >= voice.threshold) >= 0.95
    assert np.mean(theirs >= voice.threshold) <= 0.1
    with_model = wearer_enrollment()  # the model's own embedding as the voice: a profile all the same
    assert with_model.voice is not None and with_model.voice.encoder == "model"


def test_owner_only_rejects_another_voice_even_off() -> None:
    decider = Decider(DecisionSettings(owner_only=True))
    scores = {label: 0.0 for label in LABELS} | {"off": 0.95}
    rejected = decider.decide(scores, 1.0, voice=(0.2, 0.6))
    assert rejected.reason == "not_owner"  # type: ignore[union-attr]
    accepted = decider.decide(scores, 3.0, voice=(0.8, 0.6))
    assert accepted.word == "off" and not hasattr(accepted, "reason")
    decider.owner_only = False
    assert decider.step(scores, 5.0, voice=(0.2, 0.6)) is not None  # switched off at run time
    decider.owner_only = True
    closed = decider.decide(scores, 7.0, voice=None)  # no usable profile: owner-only fails closed
    assert closed.reason == "no_voice_profile"  # type: ignore[union-attr]


def labelled_bank(n_per_word: int = 20) -> Negatives:
    """A bank whose unknown windows the general model often takes for a command (above the target)."""
    plain = bank(n_per_word)
    labels = np.repeat(np.arange(len(LABELS)), n_per_word)
    scores = plain.scores.copy()
    unknown_rows = np.flatnonzero(labels == LABELS.index("unknown"))
    scores[unknown_rows[: n_per_word // 4]] = unsure("two", n_per_word // 4, 0.75)  # 25 % false accepts
    return Negatives(plain.embeddings, scores, None, labels)


def test_the_false_accept_target_holds_on_the_bank_and_the_levers_round_trip() -> None:
    negatives = labelled_bank()
    enrollment = fit(
        {"two": list(embed("two", WEARER, 5))},
        labels=LABELS,
        model_sha256="f" * 64,
        take_scores={"two": list(unsure("two", 5))},
        other_speech=list(embed("unknown", WEARER, 4)),
        other_scores=list(unsure("unknown", 4, 0.6)),
        bank=negatives,
        gate=0.2,
        demote_near_other=True,
        max_false=0.05,
    )
    assert enrollment.unknown_offset > 0 and enrollment.own_other is not None
    unknown = LABELS.index("unknown")
    rows = negatives.labels == unknown  # type: ignore[comparison-overlap]
    adapted = enrollment.adapt_many(negatives.scores[rows], negatives.embeddings[rows])
    false = (adapted.argmax(1) != unknown) & (adapted.max(1) >= 0.7)
    assert false.mean() <= 0.05
    lifted = enrollment.adapt_many(unsure("two", 20), embed("two", WEARER, 20))
    assert np.mean((lifted.argmax(1) == LABELS.index("two")) & (lifted.max(1) >= 0.7)) >= 0.9
    again = Enrollment.from_payload(enrollment.to_payload())
    assert again.gate == 0.2 and again.unknown_offset == enrollment.unknown_offset
    scores, embeddings = unsure("two", 5), embed("two", WEARER, 5)
    assert np.allclose(
        again.adapt_many(scores, embeddings), enrollment.adapt_many(scores, embeddings), atol=1e-4
    )


def confusable(n: int, voice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Another word that sounds like "two" (as "forward" does "four"): near it in the embedding, and the
    general model takes it for "two" at 0.95, well over the threshold."""
    away = WORDS["unknown"] * 1.2
    embeddings = np.stack(
        [WORDS["two"] + away + voice + RNG.normal(scale=0.3, size=DIM) for _ in range(n)]
    ).astype(np.float32)
    return embeddings, unsure("two", n, 0.95)


def test_the_verifier_turns_away_a_confusable_word_and_keeps_the_wearers() -> None:
    plain = bank()
    near, near_scores = confusable(10, RNG.normal(size=DIM) * 0.8)  # a validation speaker's confusions
    negatives = Negatives(
        np.concatenate([plain.embeddings, near]),
        np.concatenate([plain.scores, near_scores]),
        None,
        np.concatenate([np.repeat(np.arange(len(LABELS)), 20), np.full(10, LABELS.index("unknown"))]),
    )
    options = dict(
        labels=LABELS,
        model_sha256="f" * 64,
        take_scores={w: list(unsure(w, 5)) for w in ("two", "three")},
        other_speech=list(embed("unknown", WEARER, 4)),
        other_scores=list(unsure("unknown", 4, 0.6)),
        bank=negatives,
        max_false=None,  # the rise of unknown is another lever: this is the verifier alone
    )
    takes = {w: list(embed(w, WEARER, 5)) for w in ("two", "three")}
    without = fit(takes, verifier=None, **options)  # type: ignore[arg-type]
    verified = fit(takes, verifier=0.0, **options)  # type: ignore[arg-type]
    assert verified.words["two"].head is not None and without.words["two"].head is None
    test, test_scores = confusable(40, RNG.normal(size=DIM) * 0.8)  # another speaker's, never seen

    def accepted(enrollment: Enrollment, scores: np.ndarray, embeddings: np.ndarray) -> float:
        adapted = enrollment.adapt_many(scores, embeddings)
        return float(np.mean((adapted.argmax(1) == LABELS.index("two")) & (adapted.max(1) >= 0.7)))

    assert accepted(without, test_scores, test) >= 0.9  # the lift alone leaves the model's mistake
    assert accepted(verified, test_scores, test) <= 0.1
    wearer = embed("two", WEARER, 40)
    assert accepted(verified, unsure("two", 40), wearer) >= 0.9  # the wearer's own are still lifted
    assert accepted(verified, unsure("two", 40, 0.95), wearer) >= 0.9
    again = Enrollment.from_payload(verified.to_payload())
    assert again.verifier == 0.0 and again.words["two"].head is not None
    assert np.allclose(again.adapt_many(test_scores, test), verified.adapt_many(test_scores, test), atol=1e-4)
    payload = verified.to_payload()
    payload["words"]["two"]["head"] = payload["words"]["two"]["head"][:-1]
    with pytest.raises(EnrollmentError, match="verifier does not fit"):
        Enrollment.from_payload(payload, "e.json")


def test_a_word_gets_a_verifier_from_three_takes() -> None:
    enrollment = fit(
        {"two": list(embed("two", WEARER, 3)), "three": list(embed("three", WEARER, 2))},
        labels=LABELS,
        model_sha256="f" * 64,
        bank=bank(),
    )
    assert enrollment.verifier == 0.0  # on by default
    assert enrollment.words["two"].head is not None
    assert enrollment.words["three"].head is None  # two takes: the lift alone


def test_the_banks_windows_of_a_word_keep_its_verifier_from_turning_away_other_ways_of_saying_it() -> None:
    rng = np.random.default_rng(7)

    def said(word: str, voice: np.ndarray, n: int) -> np.ndarray:
        return (WORDS[word] + voice + rng.normal(scale=0.3, size=(n, DIM))).astype(np.float32)

    rows = [(w, rng.normal(size=DIM) * 0.8) for w in LABELS for _ in range(6)]  # 6 voices a word
    negatives = Negatives(
        np.concatenate([said(w, voice, 4) for w, voice in rows]),
        np.concatenate([unsure(w, 4, 0.9 if w != "unknown" else 0.6) for w, _ in rows]),
        None,
        np.repeat([LABELS.index(w) for w, _ in rows], 4),
    )
    words = ("two", "three")
    options = dict(
        labels=LABELS,
        model_sha256="f" * 64,
        take_scores={w: list(unsure(w, 3)) for w in words},
        other_speech=list(said("unknown", WEARER, 4)),
        other_scores=list(unsure("unknown", 4, 0.6)),
        bank=negatives,
    )
    takes = {w: list(said(w, WEARER, 3)) for w in words}
    # "two" as other voices say it, far from the wearer's three takes; the general model is sure of it
    theirs = np.concatenate([said("two", rng.normal(size=DIM) * 1.5, 4) for _ in range(10)])

    def accepted(enrollment: Enrollment) -> float:
        adapted = enrollment.adapt_many(unsure("two", len(theirs), 0.9), theirs)
        return float(np.mean((adapted.argmax(1) == LABELS.index("two")) & (adapted.max(1) >= 0.7)))

    takes_only = fit(takes, verifier_others=0.0, **options)  # type: ignore[arg-type]
    with_bank = fit(takes, **options)  # type: ignore[arg-type]
    assert accepted(with_bank) >= 0.95
    assert accepted(takes_only) <= accepted(with_bank) - 0.1


def near(word: str, n: int, voice: np.ndarray, p: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Another word that sounds like ``word`` ("forward" as "four"): near it in the embedding, and the
    general model takes it for ``word`` at ``p``, over the threshold."""
    away = WORDS["unknown"] * 1.2
    embeddings = (WORDS[word] + away + voice + RNG.normal(scale=0.3, size=(n, DIM))).astype(np.float32)
    return embeddings, unsure(word, n, p)


def accepted_as(word: str, enrollment: Enrollment, scores: np.ndarray, embeddings: np.ndarray) -> float:
    adapted = enrollment.adapt_many(scores, embeddings)
    return float(np.mean((adapted.argmax(1) == LABELS.index(word)) & (adapted.max(1) >= 0.7)))


def test_a_word_without_takes_gets_a_verifier_from_the_bank_that_turns_away_its_near_words() -> None:
    rows = [(w, RNG.normal(size=DIM) * 0.8) for w in LABELS for _ in range(6)]  # 6 voices a word
    planted = [near("four", 4, RNG.normal(size=DIM) * 0.8) for _ in range(4)]  # validation speakers'
    negatives = Negatives(
        np.concatenate([embed(w, voice, 4) for w, voice in rows] + [e for e, _ in planted]),
        np.concatenate(
            [unsure(w, 4, 0.9 if w != "unknown" else 0.6) for w, _ in rows] + [p for _, p in planted]
        ),
        None,
        np.concatenate(
            [np.repeat([LABELS.index(w) for w, _ in rows], 4), np.full(16, LABELS.index("unknown"))]
        ),
    )
    takes = {w: list(embed(w, WEARER, 5)) for w in ("two", "three")}  # "four" has no takes
    options = dict(
        labels=LABELS,
        model_sha256="f" * 64,
        take_scores={w: list(unsure(w, 5)) for w in takes},
        other_speech=list(embed("unknown", WEARER, 4)),
        other_scores=list(unsure("unknown", 4, 0.6)),
        bank=negatives,
    )
    plain = fit(takes, **options)  # type: ignore[arg-type]
    every = fit(takes, verify_all=True, verify_few=False, **options)  # type: ignore[arg-type]
    assert not plain.bank_heads and set(every.bank_heads) == {"zero", "one", "four", "five", "on", "off"}
    theirs, their_scores = near("four", 40, RNG.normal(size=DIM) * 0.8)  # a new voice's near-word
    assert accepted_as("four", plain, their_scores, theirs) >= 0.9  # the general model's mistake stays
    assert accepted_as("four", every, their_scores, theirs) <= 0.1
    fours = negatives.labels == LABELS.index("four")  # the bank's "four" stays a command
    assert accepted_as("four", every, negatives.scores[fours], negatives.embeddings[fours]) >= 0.95
    # and so does the wearer's, though the wearer's own free speech is among the head's negatives (how
    # well it keeps a new voice's "four" is `handd eval enroll`'s "others' commands accepted")
    assert accepted_as("four", every, unsure("four", 40, 0.9), embed("four", WEARER, 40)) >= 0.9
    again = Enrollment.from_payload(every.to_payload())
    assert set(again.bank_heads) == set(every.bank_heads)
    assert np.allclose(
        again.adapt_many(their_scores, theirs), every.adapt_many(their_scores, theirs), atol=1e-4
    )
    payload = every.to_payload()
    payload["bank_heads"]["four"] = payload["bank_heads"]["four"][:-1]
    with pytest.raises(EnrollmentError, match="verifier does not fit"):
        Enrollment.from_payload(payload, "e.json")
    # a word the bank holds too few windows of keeps the general model
    thin = fit(takes, verify_all=True, **{**options, "bank": bank(n_per_word=5)})  # type: ignore[arg-type]
    assert not thin.bank_heads


def test_the_leave_one_out_bar_sits_below_the_takes_held_out_log_odds() -> None:
    from handd.listen.enrollment import _fit_head

    rng = np.random.default_rng(3)
    x = (rng.normal(size=(300, 24)) / 5).astype(np.float32)
    positive = np.arange(300) < 5
    x[:5] += 0.3
    weight = np.where(positive, 50.0, 1.0)
    _head, held = _fit_head(x, positive, 1.0, weight, loo=5)
    for i in range(5):  # the one-step estimate agrees with a refit without the take
        rest = np.arange(300) != i
        refit, _ = _fit_head(x[rest], positive[rest], 1.0, weight[rest])
        assert abs(float(x[i] @ refit[:-1] + refit[-1]) - held[i]) < 0.15
    enrollment = wearer_enrollment(loo_margin=1.0, loo_max=2.0)
    bars = enrollment.info["calibration"]["verifier_bars"]
    assert set(bars) == {"two", "three"} and all(bar <= 2.0 for bar in bars.values())
    assert all(enrollment.words[w].bar == bars[w] for w in bars)
    again = Enrollment.from_payload(enrollment.to_payload())
    assert all(again.words[w].bar == bars[w] for w in bars)
    # a bar over every log-odds turns the word away: the bar is what the demotion uses
    strict = Enrollment.from_payload(
        {
            **enrollment.to_payload(),
            "words": {w: {**e, "bar": 99.0} for w, e in enrollment.to_payload()["words"].items()},
        }
    )
    assert accepted_as("two", enrollment, unsure("two", 20), embed("two", WEARER, 20)) >= 0.9
    assert accepted_as("two", strict, unsure("two", 20), embed("two", WEARER, 20)) == 0.0


def voice_profiled() -> Enrollment:
    """The wearer enrolled on "two" with a speaker-encoder voice profile."""
    others = np.concatenate([voices(RNG.normal(size=DIM), 10) for _ in range(30)])
    negatives = bank()
    negatives = Negatives(negatives.embeddings, negatives.scores, others[: len(negatives)])
    return fit(
        {"two": list(embed("two", WEARER, 5))},
        labels=LABELS,
        model_sha256="f" * 64,
        take_scores={"two": list(unsure("two", 5))},
        bank=negatives,
        voice_windows=list(voices(WEARER, 10)),
        voice_encoder="speaker-encoder",
    )


def test_the_voice_bar_refuses_in_another_voice_the_window_it_accepts_in_the_wearers() -> None:
    enrollment = voice_profiled()
    voice = enrollment.voice
    assert voice is not None
    wearer = next(m for m in (voice.match(v) for v in voices(WEARER, 20)) if m >= voice.threshold)
    stranger = next(
        m for m in (voice.match(v) for v in voices(RNG.normal(size=DIM), 20)) if m < voice.threshold
    )
    # one window: another word the general model takes for "four" (no takes of it) at 0.85
    scores, embedding = unsure("four", 1, 0.85), embed("unknown", WEARER, 1)
    confidence = float(enrollment.adapt_many(scores, embedding)[0, LABELS.index("four")])
    assert 0.7 <= confidence < 0.95
    need = enrollment.required_confidence
    assert confidence >= need(wearer, 0.7, 0.95) == 0.7  # the wearer: today's rule
    assert confidence < need(stranger, 0.7, 0.95) == 0.95  # another voice: refused
    assert need(None, 0.7, 0.95) == 0.95  # no voice match: towards no movement
    assert need(float("nan"), 0.7, 0.95) == 0.95
    assert need(stranger, 0.97, 0.95) == 0.97  # never below the decision threshold
    just_below = voice.threshold - 0.05
    assert need(just_below, 0.7, 0.95) == 0.95
    assert need(just_below, 0.7, 0.95, margin=0.1) == 0.7  # a second threshold below the profile's
    assert need(voice.threshold + 0.05, 0.7, 0.95, margin=-0.1) == 0.95


def test_a_voice_bar_at_the_threshold_or_off_is_todays_decision() -> None:
    matches = np.array([-1.0, -0.2, 0.0, 0.3, 0.9, np.nan])
    enrollment = voice_profiled()
    for bar in (None, 0.7, 0.5):
        assert np.array_equal(enrollment.required_confidences(matches, 0.7, bar), np.full(len(matches), 0.7))
    no_profile = fit({"two": list(embed("two", WEARER, 5))}, labels=LABELS, model_sha256="f" * 64)
    assert no_profile.voice is None  # nothing to tell voices apart with: the threshold for every voice
    assert np.array_equal(no_profile.required_confidences(matches, 0.7, 0.99), np.full(len(matches), 0.7))


def test_the_enrollment_file_holds_no_decision_policy() -> None:
    payload = voice_profiled().to_payload()  # the bar is the config's (decision.other_voice_threshold)
    assert not {"voice_bar", "voice_bar_margin"} & set(payload)
    assert not {f.name for f in dataclasses.fields(Enrollment)} & {"voice_bar", "voice_bar_margin"}
