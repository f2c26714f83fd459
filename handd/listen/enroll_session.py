"""Guided enrollment: prompt each word, judge each take, collect the wearer's voice. Pure, on audio time.

The daemon feeds every trigger window (with the general model's prediction) to `GuidedSession.window` and
the level of every chunk to `GuidedSession.level`; both return the records to emit. A take is asked for
again when it is

- ``clipped``: samples at full scale (the microphone gain is too high, or the mouth too close);
- ``too_quiet``: its loudest 10 ms is below ``min_peak_dbfs``;
- ``cut_off``: the sound ran past the window (``max_speech``) or began before it;
- ``other_word``: the general model is sure it heard a different command word (``other_word_confidence``):
  the wearer said the wrong word, which an enrollment must never learn.

A take the model does not recognise (``unknown``, low confidence) is kept: that is what enrollment is for.
Records (``event``): ``enroll_prompt`` {word, take, takes}, ``enroll_take`` {word, take, accepted, reason,
level_dbfs, heard, confidence}, ``enroll_level`` {level_dbfs}, ``enroll_free_speech`` {seconds, needed},
``enroll_skipped`` {word, takes} when a word ran out of attempts with fewer than ``min_takes``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from handd.settings import setting

FULL_SCALE = 32768.0
Phase = Literal["words", "free_speech", "done"]


@dataclass(frozen=True)
class EnrollSettings:
    """The guided enrollment (`handctl enroll`)."""

    words: tuple[str, ...] = setting(
        ("zero", "one", "two", "three", "four", "five", "on", "off"), "the words prompted, in order"
    )
    takes: int = setting(5, "takes collected per word", min=3, max=20)
    min_takes: int = setting(3, "a word that runs out of attempts keeps its takes if it has this many", min=1)
    attempts_per_take: int = setting(3, "windows heard per wanted take before a word is given up", min=1)
    free_speech_s: float = setting(
        6.0, "seconds of free speech collected for the voice profile (0: none)", min=0.0, max=60.0
    )
    min_peak_dbfs: float = setting(-35.0, "a take whose loudest 10 ms is below this is too quiet, dBFS")
    clip_samples: int = setting(3, "samples at full scale that make a take clipped", min=1)
    other_word_confidence: float = setting(
        0.8,
        "a take the general model hears as another command this surely is asked again (0-1)",
        min=0.0,
        max=1.0,
    )
    level_every_chunks: int = setting(2, "an enroll_level record every this many audio chunks", min=1)

    def check(self, key_path: str) -> None:
        from handd.errors import ConfigError

        if self.min_takes > self.takes:
            raise ConfigError(f"{key_path}.min_takes", f"{self.min_takes} is more than takes {self.takes}")
        if not self.words:
            raise ConfigError(f"{key_path}.words", "needs at least one word")


@dataclass
class Take:
    """An accepted take: the window's audio, the general model's scores, its embedding."""

    word: str
    samples: npt.NDArray[np.float64]
    scores: npt.NDArray[np.float32]
    embedding: npt.NDArray[np.float32]


@dataclass
class GuidedSession:
    """One guided enrollment, from the first prompt to the last second of free speech."""

    settings: EnrollSettings
    labels: tuple[str, ...]
    started_t: float = 0.0
    phase: Phase = "words"
    word_index: int = 0
    attempts: int = 0
    takes: list[Take] = field(default_factory=list)
    free_speech: list[Take] = field(default_factory=list)
    free_speech_s: float = 0.0
    skipped: list[str] = field(default_factory=list)
    _chunks: int = 0

    @property
    def word(self) -> str | None:
        return self.settings.words[self.word_index] if self.phase == "words" else None

    def taken(self, word: str) -> int:
        return sum(1 for take in self.takes if take.word == word)

    def begin(self, now: float) -> list[dict[str, Any]]:
        self.started_t = now
        return [self._prompt(now)]

    def status(self) -> dict[str, Any]:
        return {
            "phase": self.phase,
            "word": self.word,
            "takes": {w: self.taken(w) for w in self.settings.words},
            "wanted": self.settings.takes,
            "free_speech_s": round(self.free_speech_s, 2),
            "free_speech_wanted_s": self.settings.free_speech_s,
            "skipped": list(self.skipped),
        }

    def level(self, chunk: npt.NDArray[Any], now: float) -> dict[str, Any] | None:
        """An ``enroll_level`` record every few chunks (the meter `handctl enroll` draws)."""
        self._chunks += 1
        if self._chunks % self.settings.level_every_chunks:
            return None
        return {"event": "enroll_level", "level_dbfs": round(_dbfs(chunk), 1), "audio_t": round(now, 3)}

    def window(
        self,
        samples: npt.NDArray[Any],
        reason: str,
        speech_start_t: float,
        speech_end_t: float,
        start_t: float,
        end_t: float,
        scores: npt.NDArray[np.float32],
        embedding: npt.NDArray[np.float32],
        now: float,
    ) -> list[dict[str, Any]]:
        """One trigger window heard during the session: judged, kept or refused; the records to emit."""
        if self.phase == "done":
            return []
        heard_index = int(np.argmax(scores))
        heard, confidence = self.labels[heard_index], float(scores[heard_index])
        if self.phase == "free_speech":
            self.free_speech.append(
                Take("", np.asarray(samples, np.float64), np.asarray(scores), np.asarray(embedding))
            )
            self.free_speech_s += max(0.0, min(speech_end_t, end_t) - max(speech_start_t, start_t))
            records: list[dict[str, Any]] = [
                {
                    "event": "enroll_free_speech",
                    "seconds": round(self.free_speech_s, 2),
                    "needed": self.settings.free_speech_s,
                    "audio_t": round(now, 3),
                }
            ]
            if self.free_speech_s >= self.settings.free_speech_s:
                self.phase = "done"
            return records
        word = self.word
        assert word is not None
        problem = self.judge(samples, reason, speech_start_t, start_t, heard, confidence, word)
        take_number = self.taken(word) + 1
        record = {
            "event": "enroll_take",
            "word": word,
            "take": take_number,
            "takes": self.settings.takes,
            "accepted": problem is None,
            "reason": problem or "ok",
            "level_dbfs": round(_peak_dbfs(samples), 1),
            "heard": heard,
            "confidence": round(confidence, 4),
            "audio_t": round(now, 3),
        }
        self.attempts += 1
        if problem is None:
            self.takes.append(
                Take(word, np.asarray(samples, np.float64), np.asarray(scores), np.asarray(embedding))
            )
        out = [record]
        if self.taken(word) >= self.settings.takes:
            out += self._next(now)
        elif self.attempts >= self.settings.attempts_per_take * self.settings.takes:
            if self.taken(word) < self.settings.min_takes:
                self.takes = [take for take in self.takes if take.word != word]
                self.skipped.append(word)
                out.append({"event": "enroll_skipped", "word": word, "audio_t": round(now, 3)})
            out += self._next(now)
        else:
            out.append(self._prompt(now))
        return out

    def judge(
        self,
        samples: npt.NDArray[Any],
        reason: str,
        speech_start_t: float,
        start_t: float,
        heard: str,
        confidence: float,
        word: str,
    ) -> str | None:
        s = self.settings
        x = np.asarray(samples, np.float64)
        if int(np.sum(np.abs(x) >= FULL_SCALE - 1)) >= s.clip_samples:
            return "clipped"
        if _peak_dbfs(x) < s.min_peak_dbfs:
            return "too_quiet"
        if reason == "max_speech" or speech_start_t < start_t - 1e-6:
            return "cut_off"
        if heard not in (word, "unknown") and confidence >= s.other_word_confidence:
            return "other_word"
        return None

    def _next(self, now: float) -> list[dict[str, Any]]:
        self.attempts = 0
        self.word_index += 1
        if self.word_index < len(self.settings.words):
            return [self._prompt(now)]
        if self.settings.free_speech_s > 0:
            self.phase = "free_speech"
            return [
                {
                    "event": "enroll_prompt",
                    "word": None,
                    "free_speech_s": self.settings.free_speech_s,
                    "audio_t": round(now, 3),
                }
            ]
        self.phase = "done"
        return []

    def _prompt(self, now: float) -> dict[str, Any]:
        word = self.word
        return {
            "event": "enroll_prompt",
            "word": word,
            "take": self.taken(word) + 1 if word else 0,
            "takes": self.settings.takes,
            "audio_t": round(now, 3),
        }


def _dbfs(samples: npt.NDArray[Any]) -> float:
    x = np.asarray(samples, np.float64)
    rms = math.sqrt(float(np.mean(x * x))) if x.size else 0.0
    return 20 * math.log10(max(rms, 1e-3) / FULL_SCALE)


def _peak_dbfs(samples: npt.NDArray[Any], frame: int = 160) -> float:
    """The loudest 10 ms frame's RMS level, dBFS."""
    x = np.asarray(samples, np.float64)
    n = x.size // frame * frame
    if n == 0:
        return _dbfs(x)
    power = (x[:n].reshape(-1, frame) ** 2).mean(axis=1)
    return 20 * math.log10(max(math.sqrt(float(power.max())), 1e-3) / FULL_SCALE)
