"""Decision: classifier scores for one window -> an accepted word, or a rejection with its reason.

Pure and synchronous, on audio time (``now`` in stream seconds). Rules, in the order they are checked:

1. ``unknown`` is never accepted (``reason="unknown"``).
2. The top score must reach the word's threshold (``word_thresholds`` or the global ``threshold``).
3. The top score must lead the runner-up by ``margin`` (0 turns this off).
4. Within ``refractory_s`` after an accepted word, other words are rejected (``reason="refractory"``),
   so one utterance that produces two windows moves the hand once. ``safety_words`` (``off`` by
   default) pass through the refractory time: relaxing the hand must never wait.
5. In owner-only mode (``owner_only``, or `Decider.owner_only` switched at run time), a word whose voice
   match to the enrollment's voice profile is below the profile's threshold is rejected
   (``reason="not_owner"``), ``off`` included: a person beside the wearer must not move the hand. Without a
   voice match (no usable voice profile: no enrollment, a refused one, or its speaker encoder not loaded)
   owner-only cannot tell the wearer from anyone else and fails closed: every word is rejected
   (``reason="no_voice_profile"``). For a prosthetic hand a movement nobody wanted is worse than a missed
   word; ``handctl stop`` still relaxes, and ``handctl owner-only off`` (a deliberate act) lets words
   through again.
6. With owner-only off and an enrollment with a voice profile active (`Decider.wearer_voice`), a voice
   that is not the wearer's needs a higher confidence, ``other_voice_threshold`` (0.99 by default; never
   below the word's own threshold): a word below it whose voice match is below the profile's threshold is
   rejected (``reason="other_voice"``), ``off`` included, and so is one whose voice could not be measured
   (the profile's speaker encoder not loaded: ``reason="voice_unverified"``, towards no movement). The
   wearer's voice keeps the threshold. A window at or above the bar needs no voice match
   (`Decider.needs_voice`), so the speaker encoder runs only for the windows between the two. The bar
   turns away other speakers' near-words ("forward" heard as "four") that the wearer's enrollment cannot,
   at the price of a share of their real commands (docs/ENROLL.md).
7. A window rejected only for its confidence whose best command reached ``second_look_from`` may be
   classified again on more audio (`Decider.wants_second_look`; the daemon asks the trigger for the
   window ending ``trigger.second_look_s`` after the speech end), and that window is decided like any
   other: a word close to its threshold gets a later look at its end, at that wait's latency.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

from handd.errors import ConfigError
from handd.listen.classifier import LABELS
from handd.settings import setting

RejectReason = Literal[
    "no_scores",
    "invalid_scores",
    "unknown",
    "below_threshold",
    "margin",
    "refractory",
    "not_owner",
    "no_voice_profile",
    "other_voice",
    "voice_unverified",
]


@dataclass(frozen=True)
class DecisionSettings:
    """When a classified window becomes a command."""

    threshold: float = setting(0.7, "minimum top-1 probability to accept a word (0-1)", min=0.0, max=1.0)
    word_thresholds: Mapping[str, float] = setting(
        doc="per-word thresholds that replace `threshold` for those words, e.g. {'off': 0.5} (0-1)",
        default_factory=lambda: MappingProxyType({}),
        min=0.0,
        max=1.0,
    )
    margin: float = setting(
        0.0, "minimum lead of the top-1 probability over the top-2 (0 = off)", min=0.0, max=1.0
    )
    refractory_s: float = setting(
        1.0, "seconds of audio after an accepted word during which other words are rejected", min=0.0
    )
    unknown_label: str = setting("unknown", "the label that is never accepted")
    safety_words: tuple[str, ...] = setting(
        ("off",), "words accepted even within the refractory time (relaxing must never wait)"
    )
    enrollment: str = setting(
        "",
        "the wearer's enrollment file (`handctl enroll` writes it; the unit's state directory, "
        "/var/lib/handd/enrollment.json when installed); empty: none, the general model alone",
    )
    owner_only: bool = setting(
        False,
        "accept commands only in the enrolled wearer's voice (needs an enrollment with a voice profile; "
        "without a usable one every command is rejected)",
    )
    second_look_from: float | None = setting(
        None,
        "a window rejected with its best command at or above this (but below its threshold) is classified "
        "again on more audio (trigger.second_look_s), and that window decides (0-1; null: never)",
        min=0.0,
        max=1.0,
    )
    other_voice_threshold: float | None = setting(
        0.99,
        "with owner-only off and an enrollment with a voice profile: the minimum top-1 probability for a "
        "word in a voice that is not the wearer's, or that cannot be measured (0-1; null, or a value at or "
        "below a word's threshold: that threshold for every voice)",
        min=0.0,
        max=1.0,
    )

    def check(self, key_path: str) -> None:
        prefix = f"{key_path}." if key_path else ""
        words = [label for label in LABELS if label != self.unknown_label]
        for word in self.word_thresholds:
            if word not in LABELS:
                raise ConfigError(
                    f"{prefix}word_thresholds.{word}",
                    f"{word!r} is not a word the model knows; words: {', '.join(words)}",
                    word,
                )
        for word in self.safety_words:
            if word not in LABELS:
                raise ConfigError(
                    f"{prefix}safety_words",
                    f"{word!r} is not a word the model knows; words: {', '.join(words)}",
                    list(self.safety_words),
                )
        if self.unknown_label in self.word_thresholds:
            raise ConfigError(
                f"{prefix}word_thresholds.{self.unknown_label}",
                f"{self.unknown_label!r} is never accepted, so it cannot have a threshold",
            )
        if self.unknown_label in self.safety_words:
            raise ConfigError(
                f"{prefix}safety_words", f"{self.unknown_label!r} is never accepted, so it cannot be one"
            )

    def threshold_for(self, word: str) -> float:
        return self.word_thresholds.get(word, self.threshold)

    def other_voice_bar(self, word: str) -> float | None:
        """The confidence ``word`` needs in a voice that is not the wearer's (owner-only off, a voice
        profile active), or None where the bar changes nothing for it (off, or not above its threshold)."""
        bar = self.other_voice_threshold
        return bar if bar is not None and bar > self.threshold_for(word) else None

    @property
    def other_voice_on(self) -> bool:
        """Whether the other-voice bar is above the threshold of some word."""
        words = [label for label in LABELS if label != self.unknown_label]
        return any(self.other_voice_bar(word) is not None for word in words)


@dataclass(frozen=True)
class Accepted:
    """A word the recognizer accepts: the `command` record's fields."""

    word: str
    confidence: float
    audio_t: float


@dataclass(frozen=True)
class Rejected:
    """A window that did not become a command, and why (``reason`` is a stable code)."""

    word: str
    confidence: float
    audio_t: float
    reason: RejectReason
    voice_match: float | None = None
    required: float | None = None
    """The confidence the word needed in this voice (``other_voice``, ``voice_unverified``)."""


class Decider:
    """Thresholds, unknown rejection, the refractory time and the voice rules; one call per classified
    window."""

    def __init__(self, settings: DecisionSettings | None = None) -> None:
        self.settings = settings or DecisionSettings()
        self._last_accepted_t: float | None = None
        self.last: Accepted | Rejected | None = None
        """The outcome of the latest call, with the rejection reason."""
        self.owner_only = self.settings.owner_only
        """Owner-only mode now (the config's value at start; `handctl owner-only` switches it)."""
        self.wearer_voice = False
        """Whether an enrollment with a voice profile is active now (the daemon sets it each window): only
        then does a voice that is not the wearer's need ``other_voice_threshold``."""

    @property
    def last_reason(self) -> str | None:
        """Why the latest window was rejected (None when it was accepted or nothing was decided yet)."""
        return self.last.reason if isinstance(self.last, Rejected) else None

    def wants_second_look(self, scores: Mapping[str, float]) -> bool:
        """Whether the window just decided (`last`) should be classified again on more audio: it was
        rejected only for its confidence (below the threshold, or `unknown` on top, or the margin) while its
        best command reached ``second_look_from``. Never after a refractory or a voice rejection."""
        low = self.settings.second_look_from
        if low is None or not isinstance(self.last, Rejected):
            return False
        if self.last.reason not in ("below_threshold", "unknown", "margin"):
            return False
        commands = [float(v) for label, v in scores.items() if label != self.settings.unknown_label]
        return bool(commands) and max(commands) >= low

    def needs_voice(self, scores: Mapping[str, float]) -> bool:
        """Whether the decision of ``scores`` depends on whose voice it is, so the speaker encoder must run
        first: in owner-only mode, any window whose top word reaches its threshold; with owner-only off and
        the other-voice bar on, one whose top word lies between its threshold and the bar."""
        top = self._top(scores)
        if top is None:
            return False
        word, confidence = top
        if word == self.settings.unknown_label or not confidence >= self.settings.threshold_for(word):
            return False
        if self.owner_only:
            return True
        bar = self._other_voice_bar(word)
        return bar is not None and confidence < bar

    def step(
        self, scores: Mapping[str, float], now: float, voice: tuple[float, float] | None = None
    ) -> Accepted | None:
        """The accepted word for ``scores`` at audio time ``now``, or None (see `last_reason`).

        ``voice`` is (match, threshold) against the wearer's voice profile; None when it was not measured
        (no usable profile: owner-only then rejects every word, ``no_voice_profile``; a word below the
        other-voice bar is rejected, ``voice_unverified``). Call `needs_voice` first: a voice left
        unmeasured where it is needed fails towards no movement."""
        outcome = self.decide(scores, now, voice)
        return outcome if isinstance(outcome, Accepted) else None

    def decide(
        self, scores: Mapping[str, float], now: float, voice: tuple[float, float] | None = None
    ) -> Accepted | Rejected:
        """Like `step`, but a rejection comes back as a `Rejected` carrying its reason."""
        outcome = self._decide(scores, now)
        if isinstance(outcome, Accepted) and self.owner_only:
            if voice is None:  # fail closed: nobody can be told from the wearer
                outcome = Rejected(outcome.word, outcome.confidence, now, "no_voice_profile")
            elif not voice[0] >= voice[1]:  # NaN fails too
                outcome = Rejected(outcome.word, outcome.confidence, now, "not_owner", round(voice[0], 4))
        elif isinstance(outcome, Accepted):
            bar = self._other_voice_bar(outcome.word)
            if bar is not None and outcome.confidence < bar:
                if voice is None:  # a voice that cannot be told is not taken for the wearer's
                    outcome = Rejected(
                        outcome.word, outcome.confidence, now, "voice_unverified", required=bar
                    )
                elif not voice[0] >= voice[1]:  # NaN fails too
                    outcome = Rejected(
                        outcome.word, outcome.confidence, now, "other_voice", round(voice[0], 4), bar
                    )
        if isinstance(outcome, Accepted):
            self._last_accepted_t = now
        self.last = outcome
        return outcome

    def reset(self) -> None:
        """Forget the refractory time (e.g. after the stream restarts)."""
        self._last_accepted_t = None
        self.last = None

    def _other_voice_bar(self, word: str) -> float | None:
        return self.settings.other_voice_bar(word) if self.wearer_voice and not self.owner_only else None

    @staticmethod
    def _top(scores: Mapping[str, float]) -> tuple[str, float] | None:
        if not scores:
            return None
        word = max(scores, key=lambda label: float(scores[label]))
        return word, float(scores[word])

    def _decide(self, scores: Mapping[str, float], now: float) -> Accepted | Rejected:
        s = self.settings
        if not scores:
            return Rejected("", 0.0, now, "no_scores")
        values = [float(v) for v in scores.values()]
        if not all(math.isfinite(v) for v in values):
            return Rejected("", 0.0, now, "invalid_scores")
        ranked = sorted(scores.items(), key=lambda item: float(item[1]), reverse=True)
        word, confidence = ranked[0][0], float(ranked[0][1])
        if word == s.unknown_label:
            return Rejected(word, confidence, now, "unknown")
        if confidence < s.threshold_for(word):
            return Rejected(word, confidence, now, "below_threshold")
        if s.margin > 0.0 and len(ranked) > 1 and confidence - float(ranked[1][1]) < s.margin:
            return Rejected(word, confidence, now, "margin")
        in_refractory = self._last_accepted_t is not None and now - self._last_accepted_t < s.refractory_s
        if in_refractory and word not in s.safety_words:
            return Rejected(word, confidence, now, "refractory")
        return Accepted(word, confidence, now)
