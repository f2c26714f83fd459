"""Decision: thresholds (global and per word), unknown rejection, margin, refractory time, safety words."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handd.errors import ConfigError
from handd.listen.decision import Accepted, Decider, DecisionSettings, Rejected
from handd.settings import build

LABELS = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")


def scores(top: str, p: float, runner_up: str | None = None, q: float = 0.0) -> dict[str, float]:
    rest = [label for label in LABELS if label not in (top, runner_up)]
    remaining = max(0.0, 1.0 - p - q)
    out = {label: remaining / len(rest) for label in rest}
    out[top] = p
    if runner_up is not None:
        out[runner_up] = q
    return out


def test_a_confident_word_is_accepted_with_its_time() -> None:
    decider = Decider(DecisionSettings(threshold=0.7))
    assert decider.step(scores("two", 0.9), now=3.25) == Accepted("two", 0.9, 3.25)
    assert decider.last_reason is None


def test_unknown_is_never_accepted_however_confident() -> None:
    decider = Decider(DecisionSettings(threshold=0.0))
    assert decider.step(scores("unknown", 1.0), now=1.0) is None
    assert decider.last_reason == "unknown"


def test_below_threshold_is_rejected_and_per_word_thresholds_apply() -> None:
    decider = Decider(DecisionSettings(threshold=0.8, word_thresholds={"off": 0.5, "five": 0.95}))
    assert decider.step(scores("two", 0.79), now=1.0) is None
    assert decider.last_reason == "below_threshold"
    assert decider.step(scores("off", 0.55), now=10.0) == Accepted("off", 0.55, 10.0)
    assert decider.step(scores("five", 0.9), now=20.0) is None
    assert isinstance(decider.last, Rejected) and decider.last.word == "five"
    assert decider.step(scores("five", 0.96), now=30.0) is not None


def test_margin_between_top_two() -> None:
    decider = Decider(DecisionSettings(threshold=0.4, margin=0.2))
    assert decider.step(scores("two", 0.5, "three", 0.4), now=1.0) is None
    assert decider.last_reason == "margin"
    assert decider.step(scores("two", 0.65, "three", 0.3), now=2.0) is not None


def test_refractory_rejects_other_words_but_lets_off_through() -> None:
    decider = Decider(DecisionSettings(threshold=0.5, refractory_s=1.0))
    assert decider.step(scores("two", 0.9), now=5.0) is not None
    assert decider.step(scores("two", 0.9), now=5.4) is None  # the same utterance's second window
    assert decider.last_reason == "refractory"
    assert decider.step(scores("three", 0.9), now=5.99) is None
    assert decider.step(scores("off", 0.9), now=5.5) == Accepted("off", 0.9, 5.5)  # safety word
    # off restarted the refractory time
    assert decider.step(scores("on", 0.9), now=6.2) is None
    assert decider.step(scores("on", 0.9), now=6.5) == Accepted("on", 0.9, 6.5)


def test_a_rejected_window_does_not_extend_the_refractory_time() -> None:
    decider = Decider(DecisionSettings(threshold=0.5, refractory_s=1.0))
    decider.step(scores("one", 0.9), now=0.0)
    assert decider.step(scores("two", 0.9), now=0.9) is None
    assert decider.step(scores("two", 0.9), now=1.0) is not None


def test_decide_reports_the_rejection_object() -> None:
    decider = Decider()
    outcome = decider.decide(scores("one", 0.3), now=2.0)
    assert outcome == Rejected("one", 0.3, 2.0, "below_threshold")
    assert decider.decide({}, now=2.0).reason == "no_scores"
    assert decider.decide({"one": float("nan"), "two": 0.1}, now=2.0).reason == "invalid_scores"


def test_reset_forgets_the_refractory_time() -> None:
    decider = Decider(DecisionSettings(refractory_s=10.0))
    decider.step(scores("one", 0.9), now=0.0)
    decider.reset()
    assert decider.step(scores("two", 0.9), now=0.5) is not None


def test_settings_from_yaml_mapping_and_their_errors() -> None:
    s = build(DecisionSettings, {"threshold": 0.6, "word_thresholds": {"off": 0.4}}, "decision")
    assert s.threshold_for("off") == 0.4 and s.threshold_for("two") == 0.6
    with pytest.raises(ConfigError, match=r"decision\.word_thresholds\.off: 1\.5 is above the maximum 1\.0"):
        build(DecisionSettings, {"word_thresholds": {"off": 1.5}}, "decision")
    with pytest.raises(ConfigError, match=r"decision\.word_thresholds\.unknown"):
        build(DecisionSettings, {"word_thresholds": {"unknown": 0.5}}, "decision")
    with pytest.raises(ConfigError, match=r"decision\.refractory_s"):
        build(DecisionSettings, {"refractory_s": -1}, "decision")


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(LABELS), st.floats(min_value=0.0, max_value=1.0), st.floats(0.0, 0.5)),
        max_size=40,
    )
)
def test_properties_over_random_streams(events: list[tuple[str, float, float]]) -> None:
    s = DecisionSettings(threshold=0.6, refractory_s=1.0)
    decider = Decider(s)
    now = 0.0
    last_accepted: float | None = None
    for word, p, gap in events:
        now += gap
        accepted = decider.step(scores(word, p), now)
        if accepted is None:
            assert decider.last_reason is not None
            continue
        assert accepted.word != "unknown"
        assert accepted.confidence >= 0.6
        if last_accepted is not None and now - last_accepted < 1.0:
            assert accepted.word == "off"  # only the safety word passes within the refractory time
        last_accepted = now


def test_a_second_look_is_asked_only_for_a_confidence_rejection_near_the_threshold() -> None:
    decider = Decider(DecisionSettings(threshold=0.75, second_look_from=0.5))
    near, far = scores("off", 0.6), scores("off", 0.4)
    decider.decide(near, now=1.0)
    assert decider.last_reason == "below_threshold" and decider.wants_second_look(near)
    decider.decide(far, now=3.0)
    assert not decider.wants_second_look(far)
    unsure = scores("unknown", 0.5, "two", 0.45)  # unknown on top, a command close behind
    decider.decide(unsure, now=4.0)
    assert decider.last_reason == "unknown" and not decider.wants_second_look(unsure)
    lenient = Decider(DecisionSettings(threshold=0.75, second_look_from=0.4))
    lenient.decide(unsure, now=4.0)
    assert lenient.wants_second_look(unsure)
    accepted = scores("two", 0.9)
    decider.decide(accepted, now=5.0)
    assert not decider.wants_second_look(accepted)  # accepted: nothing to look at again
    late = scores("three", 0.8)
    decider.decide(late, now=5.5)
    assert decider.last_reason == "refractory" and not decider.wants_second_look(late)
    off = Decider(DecisionSettings(threshold=0.75))  # second_look_from null: never
    off.decide(near, now=1.0)
    assert not off.wants_second_look(near)
