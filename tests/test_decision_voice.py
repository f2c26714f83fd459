"""Decision by voice: the other-voice bar (owner-only off) and owner-only (on), and the config key.

With owner-only off and an enrollment with a voice profile, a word in a voice that is not the wearer's needs
`DecisionSettings.other_voice_threshold` (0.99); the wearer's voice keeps the threshold; a voice that
cannot be measured gets the bar (towards no movement). Voices are (match, threshold) as the daemon passes
them (`Wearer.voice`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handd.config import load_config
from handd.errors import ConfigError
from handd.listen.decision import Accepted, Decider, DecisionSettings, Rejected
from handd.listen.enrollment import fit

LABELS = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")
WEARER = (0.8, 0.6)  # (voice match, the profile's threshold): the wearer's voice
OTHER = (0.2, 0.6)  # someone else's
REPO = Path(__file__).resolve().parent.parent


def scores(top: str, p: float) -> dict[str, float]:
    rest = [label for label in LABELS if label != top]
    return {label: (1.0 - p) / len(rest) for label in rest} | {top: p}


def enrolled(**decision: object) -> Decider:
    """A decider as the daemon runs it with an enrollment with a voice profile and owner-only off."""
    decider = Decider(DecisionSettings(threshold=0.7, **decision))  # type: ignore[arg-type]
    decider.wearer_voice = True
    return decider


def test_the_bar_is_on_by_default_at_0_99() -> None:
    assert DecisionSettings().other_voice_threshold == 0.99 and DecisionSettings().other_voice_on


def test_a_window_at_0_9_passes_in_the_wearers_voice_and_not_in_anothers() -> None:
    decider = enrolled()
    assert decider.needs_voice(scores("four", 0.9))  # between the threshold and the bar: ask whose
    assert decider.decide(scores("four", 0.9), 1.0, WEARER) == Accepted("four", 0.9, 1.0)
    rejected = decider.decide(scores("four", 0.9), 5.0, OTHER)
    assert rejected == Rejected("four", 0.9, 5.0, "other_voice", voice_match=0.2, required=0.99)
    assert decider.last_reason == "other_voice"
    off = decider.decide(scores("off", 0.9), 9.0, OTHER)  # relaxing is a movement too
    assert isinstance(off, Rejected) and off.reason == "other_voice"
    nan = decider.decide(scores("four", 0.9), 13.0, (float("nan"), 0.6))
    assert isinstance(nan, Rejected) and nan.reason == "other_voice"


def test_a_window_at_0_995_passes_in_any_voice_without_a_voice_measurement() -> None:
    decider = enrolled()
    assert not decider.needs_voice(scores("four", 0.995))  # the speaker encoder is not run
    assert decider.decide(scores("four", 0.995), 1.0, None) == Accepted("four", 0.995, 1.0)
    assert decider.decide(scores("five", 0.99), 5.0, OTHER) == Accepted("five", 0.99, 5.0)  # at the bar


def test_a_voice_that_cannot_be_measured_needs_the_bar() -> None:
    decider = enrolled()  # e.g. the profile's speaker encoder did not load: `Wearer.voice` gives None
    rejected = decider.decide(scores("two", 0.95), 1.0, None)
    assert rejected == Rejected("two", 0.95, 1.0, "voice_unverified", required=0.99)
    assert decider.decide(scores("two", 0.999), 5.0, None) == Accepted("two", 0.999, 5.0)


def test_only_windows_between_the_threshold_and_the_bar_need_a_voice() -> None:
    decider = enrolled()
    assert not decider.needs_voice(scores("four", 0.6))  # below the threshold whatever the voice
    assert not decider.needs_voice(scores("unknown", 0.9))
    assert not decider.needs_voice({})
    assert not decider.needs_voice(scores("four", float("nan")))
    assert decider.needs_voice(scores("four", 0.7))
    decider.wearer_voice = False  # no enrollment with a voice profile: nothing to ask
    assert not decider.needs_voice(scores("four", 0.9))
    decider.owner_only = True  # owner-only asks for every candidate, however confident
    assert decider.needs_voice(scores("four", 0.9)) and decider.needs_voice(scores("four", 0.999))


def test_a_word_whose_own_threshold_is_at_or_above_the_bar_keeps_it() -> None:
    decider = enrolled(word_thresholds={"off": 0.5, "zero": 0.995})
    assert decider.settings.other_voice_bar("zero") is None
    assert decider.decide(scores("zero", 0.996), 1.0, OTHER) == Accepted("zero", 0.996, 1.0)
    low = decider.decide(scores("off", 0.6), 5.0, OTHER)  # a lower threshold still meets the bar
    assert isinstance(low, Rejected) and low.reason == "other_voice" and low.required == 0.99


def decisions(decider: Decider, events: list[tuple[str, float, tuple[float, float] | None]]) -> list[object]:
    out: list[object] = []
    for i, (word, p, voice) in enumerate(events):
        out.append(decider.decide(scores(word, p), 2.0 * i, voice))
    return out


EVENTS = st.lists(
    st.tuples(
        st.sampled_from(LABELS),
        st.floats(min_value=0.0, max_value=1.0),
        st.one_of(st.none(), st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))),
    ),
    max_size=30,
)


@settings(max_examples=150, deadline=None)
@given(EVENTS, st.sampled_from([None, 0.7, 0.5]))
def test_a_bar_off_or_at_the_threshold_is_todays_decision(
    events: list[tuple[str, float, tuple[float, float] | None]], bar: float | None
) -> None:
    def today() -> Decider:
        return Decider(DecisionSettings(threshold=0.7, other_voice_threshold=None))

    barless = enrolled(other_voice_threshold=bar)
    assert not barless.settings.other_voice_on
    assert decisions(barless, events) == decisions(today(), events)
    no_profile = Decider(DecisionSettings(threshold=0.7))  # the bar on, but no voice profile active
    assert decisions(no_profile, events) == decisions(today(), events)


@settings(max_examples=150, deadline=None)
@given(EVENTS)
def test_owner_only_is_unchanged_by_the_bar(
    events: list[tuple[str, float, tuple[float, float] | None]],
) -> None:
    with_bar = enrolled(owner_only=True)
    without = enrolled(owner_only=True, other_voice_threshold=None)
    assert decisions(with_bar, events) == decisions(without, events)
    assert not any(
        isinstance(d, Rejected) and d.reason in ("other_voice", "voice_unverified")
        for d in decisions(enrolled(owner_only=True), events)
    )


def test_owner_only_still_rejects_a_confident_other_voice_and_an_unmeasured_one() -> None:
    decider = enrolled(owner_only=True)
    rejected = decider.decide(scores("four", 0.995), 1.0, OTHER)
    assert isinstance(rejected, Rejected) and rejected.reason == "not_owner" and rejected.required is None
    closed = decider.decide(scores("four", 0.995), 5.0, None)
    assert isinstance(closed, Rejected) and closed.reason == "no_voice_profile"


def test_the_decider_and_the_evaluation_apply_one_rule() -> None:
    """`handd eval enroll` decides with `Enrollment.required_confidences`, the daemon with `Decider`."""
    rng = np.random.default_rng(5)
    voices = rng.normal(size=(12, 8)).astype(np.float32)
    enrollment = fit(
        {"two": list(rng.normal(size=(3, 16)).astype(np.float32))},
        labels=LABELS,
        model_sha256="f" * 64,
        voice_windows=list(voices),
        voice_encoder="speaker-encoder",
    )
    assert enrollment.voice is not None
    threshold = enrollment.voice.threshold
    decider = enrolled()
    bar = decider.settings.other_voice_threshold
    for i in range(300):
        match = float(rng.uniform(-1, 1))
        confidence = float(rng.choice([rng.uniform(0.7, 1.0), rng.uniform(0.98, 1.0)]))
        need = enrollment.required_confidence(match, 0.7, bar)
        outcome = decider.decide(scores("four", confidence), 10.0 * i, (match, threshold))
        assert isinstance(outcome, Accepted) == (confidence >= need), (match, confidence, need)
        unmeasured = decider.decide(scores("four", confidence), 10.0 * i + 5.0, None)
        assert isinstance(unmeasured, Accepted) == (
            confidence >= enrollment.required_confidence(None, 0.7, bar)
        )


def config_with(tmp_path: Path, value: str) -> Path:
    path = tmp_path / "handd.yaml"
    path.write_text(f"decision:\n  other_voice_threshold: {value}\n")
    return path


def test_the_config_key_is_read_and_checked(tmp_path: Path) -> None:
    assert load_config(REPO / "etc" / "handd.yaml").decision.other_voice_threshold == 0.99
    assert load_config(config_with(tmp_path, "0.95")).decision.other_voice_threshold == 0.95
    off = load_config(config_with(tmp_path, "null")).decision
    assert off.other_voice_threshold is None and not off.other_voice_on
    assert not load_config(config_with(tmp_path, "0.6")).decision.other_voice_on  # below the threshold 0.7
    for value, message in [
        ("1.5", "1.5 is above the maximum 1.0"),
        ("-0.1", "-0.1 is below the minimum 0.0"),
        ("high", "must be a number"),
        ("true", "must be a number"),
        (".nan", "must be finite"),
    ]:
        with pytest.raises(ConfigError) as error:
            load_config(config_with(tmp_path, value))
        text = str(error.value)
        assert text.startswith("decision.other_voice_threshold: ") and message in text, text
        assert "\n" not in text
