"""The wearer, as the daemon runs it: the active enrollment, owner-only mode, and a guided session.

`Wearer.load` reads the configured enrollment at start. A missing file is no enrollment; a corrupt one, one
of another format or one made for another model is refused with one ``enrollment_refused`` record naming
the file and why, and the daemon runs on the general model. `adapt` applies the enrollment to a window's
prediction; `voice` gives (match, threshold) for owner-only and the other-voice bar
(`DecisionSettings.other_voice_threshold`, which `Decider` applies). A guided session (`start`) takes the
windows (`window` returns True for each one it consumed, so the daemon does not act on them) until it has
its takes and free speech; `finish` then fits, saves (atomically, `enroll_store`) and activates the new
enrollment. The hand side of enrolling (relaxed, disarmed) is the daemon's business.
"""

from __future__ import annotations

import time
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import ControlError, EnrollmentError
from handd.listen import enroll_store
from handd.listen.classifier import Classifier, Prediction
from handd.listen.decision import DecisionSettings
from handd.listen.enroll_session import EnrollSettings, GuidedSession
from handd.listen.enrollment import Enrollment, Negatives, fit
from handd.listen.speaker import SpeakerEncoder

Record = dict[str, Any]
BANK_FORMAT = "handd-enroll-bank/1"


def bank_path(model_path: str | Path) -> Path:
    """Where a model's calibration bank sits: ``models/kws.tflite`` -> ``models/kws.bank.npz``."""
    return Path(model_path).with_suffix(".bank.npz")


def load_bank(model: Classifier, speaker: SpeakerEncoder | None = None) -> Negatives | None:
    """The model's bank of other speakers' windows (embeddings, scores, labels), None if it ships none;
    with the voices of a subset of them when they were made with ``speaker``. A bank that is not this
    model's (its sha256), of another format or unreadable raises `EnrollmentError`: calibrating on another
    network's embeddings would be meaningless."""
    path = bank_path(model.model_path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["format"]) != BANK_FORMAT:
                raise EnrollmentError(str(path), f"calibration bank format is not {BANK_FORMAT!r}")
            if str(data["model_sha256"]) != model.sha256:
                raise EnrollmentError(
                    str(path),
                    f"calibration bank was made for model sha256 {str(data['model_sha256'])[:12]}..., not "
                    f"{model.model_path.name} ({model.sha256[:12]}...): handd eval enroll --write-bank",
                )
            speakers = None
            if (
                speaker is not None
                and "speakers" in data.files
                and str(data["speakers_encoder"]) == speaker.tag
            ):
                speakers = data["speakers"].astype(np.float32)
            labels = data["labels"].astype(np.int64) if "labels" in data.files else None
            return Negatives(
                data["embeddings"].astype(np.float32), data["scores"].astype(np.float32), speakers, labels
            )
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise EnrollmentError(str(path), f"calibration bank is unreadable ({error})") from None


def fit_session(
    session: GuidedSession,
    model: Classifier,
    threshold: float,
    bank: Negatives | None,
    speaker: SpeakerEncoder | None = None,
) -> Enrollment:
    """The enrollment a finished guided session makes."""
    takes: dict[str, list[npt.NDArray[np.float32]]] = {}
    take_scores: dict[str, list[npt.NDArray[np.float32]]] = {}
    for take in session.takes:
        takes.setdefault(take.word, []).append(take.embedding)
        take_scores.setdefault(take.word, []).append(take.scores)
    free = [take.embedding for take in session.free_speech]
    voices = [take.embedding for take in session.takes] + free
    if speaker is not None:
        voices = [speaker.embed(take.samples) for take in [*session.takes, *session.free_speech]]
    return fit(
        takes,
        labels=model.labels,
        model_sha256=model.sha256,
        model_name=model.model_path.stem,
        threshold=threshold,
        take_scores=take_scores,
        other_speech=free,
        other_scores=[take.scores for take in session.free_speech],
        bank=bank,
        voice_windows=voices,
        voice_encoder=speaker.tag if speaker is not None else "model",
    )


class Wearer:
    """The daemon's enrollment state. All calls happen on the event loop, except `finish` (a thread)."""

    def __init__(
        self,
        settings: DecisionSettings,
        enroll: EnrollSettings,
        model: Classifier,
        emit: Callable[[Record], None],
        speaker: SpeakerEncoder | None = None,
    ) -> None:
        self.settings = settings
        self.speaker = speaker
        self.enroll_settings = enroll
        self.model = model
        self.emit = emit
        self.path = Path(settings.enrollment) if settings.enrollment else None
        self.active: Enrollment | None = None
        self.problem: str | None = None
        self.session: GuidedSession | None = None
        self.bank: Negatives | None = None
        self.bank_problem: str | None = None
        if model.has_embedding:
            try:
                self.bank = load_bank(model, speaker)
            except EnrollmentError as error:
                self.bank_problem = str(error)
                emit({"event": "bank_refused", **error.context()})
            else:
                if self.bank is None:
                    self.bank_problem = f"no calibration bank {bank_path(model.model_path)} for this model"
        self.owner_only = settings.owner_only

    # -- start-up

    def load(self) -> None:
        self.active, self.problem = None, None
        if self.path is not None and self.path.exists():
            try:
                payload = enroll_store.load(self.path, self.model.sha256)
                self.active = Enrollment.from_payload(payload, str(self.path))
            except EnrollmentError as error:
                self.problem = str(error)
                self.emit({"event": "enrollment_refused", **error.context()})
            else:
                self.emit({"event": "enrollment_loaded", "file": str(self.path), **self.active.summary()})
        self._say_if_closed()

    def _say_if_closed(self) -> None:
        """One record when owner-only is on without a usable voice profile: it then rejects every word;
        likewise when the other-voice bar is on but the profile's voices cannot be measured."""
        if self.owner_only and not self.voice_available:
            self.emit(
                {
                    "event": "owner_only_unavailable",
                    "why": self.voice_problem(),
                    "commands": "rejected (no_voice_profile) until an enrollment with a voice profile is "
                    "active or owner-only is turned off",
                }
            )
        elif not self.owner_only and self.other_voice_on and not self.voice_available:
            self.emit(
                {
                    "event": "other_voice_unverified",
                    "why": self.voice_problem(),
                    "commands": f"below {self.settings.other_voice_threshold} rejected (voice_unverified) "
                    "in every voice until the speaker encoder loads",
                }
            )

    def voice_problem(self) -> str:
        """Why owner-only cannot match voices now (empty when it can)."""
        voice = self.active.voice if self.active is not None else None
        if self.active is None:
            if self.problem:
                return f"the enrollment was refused: {self.problem}"
            if self.path is None:
                return "no enrollment is configured (decision.enrollment)"
            return f"no enrollment at {self.path}"
        if voice is None:
            return "the enrollment has no voice profile"
        if not self.voice_available:
            return f"the voice profile was made with {voice.encoder}, which is not loaded"
        return ""

    # -- every window

    def adapt(self, prediction: Prediction) -> Mapping[str, float]:
        if self.active is None or prediction.embedding is None:
            return prediction.scores
        return self.active.adapt_scores(prediction.scores, prediction.embedding)

    @property
    def has_voice_profile(self) -> bool:
        """Whether the active enrollment has a voice profile (then, with owner-only off, the other-voice bar
        applies: to a voice that is not the wearer's, or to every voice if it cannot be measured)."""
        return self.active is not None and self.active.voice is not None

    @property
    def other_voice_on(self) -> bool:
        """Whether the other-voice bar is in force now (a voice profile, owner-only off, the bar set)."""
        return self.has_voice_profile and not self.owner_only and self.settings.other_voice_on

    @property
    def voice_available(self) -> bool:
        """Whether the active enrollment's voice profile can be matched (its encoder is the one loaded)."""
        voice = self.active.voice if self.active is not None else None
        if voice is None:
            return False
        return voice.encoder == "model" or (self.speaker is not None and voice.encoder == self.speaker.tag)

    def voice(self, prediction: Prediction, samples: npt.NDArray[Any]) -> tuple[float, float] | None:
        """(match, threshold) of the window's voice against the wearer's, when there is a profile
        (the speaker encoder's ~0.1-1 s: call it in a thread, and only when the decision needs it:
        `Decider.needs_voice`)."""
        active = self.active
        if active is None or active.voice is None or not self.voice_available:
            return None
        if active.voice.encoder == "model":
            if prediction.embedding is None:
                return None
            return active.voice.match(prediction.embedding), active.voice.threshold
        assert self.speaker is not None
        return active.voice.match(self.speaker.embed(samples)), active.voice.threshold

    # -- control requests

    def status(self) -> Record:
        owner = "on" if self.owner_only else "off"
        if self.owner_only and not self.voice_available:
            owner = f"on, rejecting every command ({self.voice_problem()})"
        status: Record = {
            "active": self.active is not None,
            "file": str(self.path) if self.path else None,
            "owner_only": owner,
            **self._other_voice_status(),
        }
        if self.active is not None:
            status.update(self.active.summary())
        if self.problem:
            status["problem"] = self.problem
        if self.session is not None:
            status["session"] = self.session.status()
        return status

    def _other_voice_status(self) -> Record:
        """``other_voice``: whether (and why not) a voice that is not the wearer's needs a higher confidence;
        ``other_voice_threshold``: that confidence while the bar is in force, else None."""
        bar = self.settings.other_voice_threshold
        if not self.settings.other_voice_on:
            text = "off (decision.other_voice_threshold)"
        elif not self.has_voice_profile:
            text = "off (no enrollment with a voice profile)"
        elif self.owner_only:
            text = "off (owner-only is on)"
        elif not self.voice_available:
            text = f"on: {bar} for every voice, none can be measured ({self.voice_problem()})"
        else:
            text = f"on: {bar} for voices not the wearer's"
        return {"other_voice": text, "other_voice_threshold": bar if self.other_voice_on else None}

    def set_owner_only(self, on: bool) -> Record:
        if on and not self.voice_available:
            still = (
                "; it is on now and rejects every command until then (handctl owner-only off lets words "
                "through)"
                if self.owner_only
                else ""
            )
            # `handctl enroll` itself is refused while no enrollment file is configured: say what comes first
            fix = (
                "set decision.enrollment, restart handd, then handctl enroll"
                if self.path is None
                else "handctl enroll"
            )
            raise ControlError(
                "refused",
                f"owner-only needs an active enrollment with a voice profile, and {self.voice_problem()}: "
                f"{fix}{still}",
            )
        self.owner_only = on
        self.emit({"event": "owner_only", "on": on})
        self._say_if_closed()  # off, with a profile whose voices cannot be measured: the bar for every voice
        return {"owner_only": on}

    def start(self, args: Mapping[str, Any], now: float) -> Record:
        if self.path is None:
            raise ControlError("refused", "no enrollment file is configured (decision.enrollment)")
        if not self.model.has_embedding:
            raise ControlError("refused", "the model exposes no embedding to enroll on")
        if self.bank is None:  # uncalibrated, an enrollment would let other words through more often
            raise ControlError("refused", f"cannot calibrate an enrollment: {self.bank_problem}")
        if self.session is not None:
            raise ControlError("refused", "an enrollment is already running")
        settings = self.enroll_settings
        words = tuple(args.get("words", settings.words))
        unknown = [w for w in words if w not in self.model.labels or w == "unknown"]
        if unknown:
            raise ControlError("refused", f"{unknown[0]!r} is not a command word of the model")
        takes = int(args.get("takes", settings.takes))
        settings = replace(
            settings,
            words=words,
            takes=takes,
            min_takes=min(settings.min_takes, takes),
            free_speech_s=float(args.get("free_speech_s", settings.free_speech_s)),
        )
        self.session = GuidedSession(settings, self.model.labels)
        self.emit({"event": "enroll_started", "words": list(words), "takes": takes, "audio_t": round(now, 3)})
        for record in self.session.begin(now):
            self.emit(record)
        return {"session": self.session.status()}

    def cancel(self, now: float) -> Record:
        if self.session is None:
            raise ControlError("refused", "no enrollment is running")
        self.session = None
        self.emit({"event": "enroll_cancelled", "audio_t": round(now, 3)})
        return {"cancelled": True}

    def reset(self) -> Record:
        if self.session is not None:
            raise ControlError("refused", "an enrollment is running: cancel it first")
        removed = False
        if self.path is not None:
            try:
                removed = enroll_store.remove(self.path)
            except EnrollmentError as error:
                raise ControlError("refused", str(error)) from None
        self.active, self.problem = None, None
        self.emit(
            {"event": "enrollment_reset", "file": str(self.path) if self.path else None, "removed": removed}
        )
        self._say_if_closed()
        return {"removed": removed}

    # -- the guided session

    def chunk(self, samples: npt.NDArray[Any], now: float) -> None:
        if self.session is not None:
            record = self.session.level(samples, now)
            if record is not None:
                self.emit(record)

    def window(
        self,
        samples: npt.NDArray[Any],
        reason: str,
        speech: tuple[float, float],
        span: tuple[float, float],
        prediction: Prediction,
        now: float,
    ) -> bool:
        """True when a guided session took the window (the daemon then does not act on it)."""
        session = self.session
        if session is None or session.phase == "done":
            return False
        scores = np.array([prediction.scores[label] for label in self.model.labels], np.float32)
        embedding = prediction.embedding
        if embedding is None:
            return True
        for record in session.window(
            samples, reason, speech[0], speech[1], span[0], span[1], scores, embedding, now
        ):
            self.emit(record)
        return True

    @property
    def finished(self) -> bool:
        return self.session is not None and self.session.phase == "done"

    def finish(self, now: float) -> Record:
        """Fit, save and activate the finished session's enrollment (blocking: run it in a thread)."""
        session = self.session
        assert session is not None and self.path is not None
        started = time.perf_counter()
        try:
            if not session.takes:
                raise EnrollmentError(str(self.path), "no take was kept: nothing to enroll")
            enrollment = fit_session(session, self.model, self.settings.threshold, self.bank, self.speaker)
            enroll_store.save(self.path, enrollment.to_payload())
        except EnrollmentError as error:
            self.session = None
            record = {"event": "enroll_failed", **error.context(), "audio_t": round(now, 3)}
            self.emit(record)
            return record
        self.session = None
        self.active, self.problem = enrollment, None
        record = {
            "event": "enroll_done",
            "file": str(self.path),
            **enrollment.summary(),
            "skipped": session.skipped,
            "fit_s": round(time.perf_counter() - started, 3),
            "audio_t": round(now, 3),
        }
        self.emit(record)
        return record


# ----------------------------------------------------------------------------------------------- offline

COMMAND_SEPARATORS = "_-. "


def label_of_file(path: Path, labels: tuple[str, ...], unknown: str = "unknown") -> str | None:
    """A recording's word: its folder's name (Speech Commands layout), else its file name's first word;
    None when neither is a command (the file is other speech: voice profile and calibration only)."""
    commands = [label for label in labels if label != unknown]
    folder = path.parent.name.lower()
    if folder in commands:
        return folder
    first = path.stem.lower()
    for separator in COMMAND_SEPARATORS:
        first = first.split(separator)[0]
    return first if first in commands else None


def recordings(paths: list[Path]) -> list[Path]:
    """WAV files named on the command line: files as given, folders searched (sorted) for ``*.wav``."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            found += sorted(p for p in path.rglob("*.wav") if not p.name.startswith("."))
        else:
            found.append(path)
    return found


def speech_windows(
    samples: npt.NDArray[np.float64],
    window: int = 16000,
    hop: int | None = None,
    below_peak_db: float = 20.0,
) -> list[npt.NDArray[np.float64]]:
    """A long recording of free speech as windows of the model's length (half overlapping: ``hop``) that
    hold speech: windows within ``below_peak_db`` of the loudest one. A clip of 1.5 windows or less is one
    window, as `classify` takes it."""
    from handd.listen.wavfile import one_second

    hop = hop or window // 2
    if samples.shape[0] <= window * 3 // 2:
        return [one_second(samples, window)]
    starts = range(0, samples.shape[0] - window + 1, hop)
    chunks = [samples[start : start + window] for start in starts]
    power = np.array([float(np.mean(c * c)) + 1e-9 for c in chunks])
    loud = 10 * np.log10(power / power.max()) >= -below_peak_db
    return [chunk for chunk, keep in zip(chunks, loud, strict=True) if keep]


def enroll_files(
    paths: list[Path], model: Classifier, threshold: float = 0.7, speaker: SpeakerEncoder | None = None
) -> tuple[Enrollment, dict[str, list[str]]]:
    """An enrollment from recordings (see `label_of_file`); raises `AudioError` for an unreadable one."""
    from handd.listen import wavfile

    takes: dict[str, list[npt.NDArray[np.float32]]] = {}
    take_scores: dict[str, list[npt.NDArray[np.float32]]] = {}
    other: list[npt.NDArray[np.float32]] = []
    other_scores: list[npt.NDArray[np.float32]] = []
    voices: list[npt.NDArray[np.float32]] = []
    used: dict[str, list[str]] = {}
    for path in recordings(paths):
        samples = wavfile.read(path)
        word = label_of_file(path, model.labels)
        length = model.window_samples
        windows = [wavfile.one_second(samples, length)] if word else speech_windows(samples, length)
        for window in windows:
            prediction = model.classify(window)
            assert prediction.embedding is not None
            scores = np.array([prediction.scores[label] for label in model.labels], np.float32)
            voices.append(speaker.embed(window) if speaker is not None else prediction.embedding)
            if word:
                takes.setdefault(word, []).append(prediction.embedding)
                take_scores.setdefault(word, []).append(scores)
            else:
                other.append(prediction.embedding)
                other_scores.append(scores)
        used.setdefault(word or "other speech", []).append(str(path))
    if not takes:
        raise EnrollmentError(
            "enrollment", "no recording of a command word (name a folder or file after the word)"
        )
    bank = load_bank(model, speaker)
    if bank is None:  # uncalibrated, an enrollment would let other words through more often
        raise EnrollmentError(
            str(bank_path(model.model_path)),
            "no calibration bank for this model: handd eval enroll --write-bank",
        )
    enrollment = fit(
        takes,
        labels=model.labels,
        model_sha256=model.sha256,
        model_name=model.model_path.stem,
        threshold=threshold,
        take_scores=take_scores,
        other_speech=other,
        other_scores=other_scores,
        bank=bank,
        voice_windows=voices,
        voice_encoder=speaker.tag if speaker is not None else "model",
    )
    return enrollment, used
