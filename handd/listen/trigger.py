"""Trigger: a voice-activity detector that picks the window around each utterance for the classifier.

Pure and on audio time: `Trigger.process(chunk)` takes int16-unit samples in any chunking and returns the
windows completed by them. A window is as long as the model asks (``window_samples``, from its sidecar's
feature: 1 s for the DS-CNN). Internally the stream is cut into fixed frames of ``frame_ms`` (leftovers kept),
and every decision is made per frame, so the same audio in any chunking gives the same windows.

Per frame:

1. Level: the frame's RMS in dBFS after a band-pass (``band_low_hz``-``band_high_hz``, 2nd-order
   Butterworth, state carried across frames), which ignores hum, rumble and hiss outside speech.
2. Noise floor: falls quickly towards quieter frames (``floor_fall``, a fraction of the gap per frame)
   and rises slowly (``floor_rise_db_per_s``), so it follows the low envelope of the noise, tracks a
   level that drifts slower than the rise rate, and barely moves during a word.
3. Speech starts after ``onset_frames`` consecutive frames above floor + ``margin_db`` (and above
   ``min_level_dbfs``); it continues while frames stay above floor + ``release_margin_db`` and ends after
   ``hangover_frames`` frames below that. Segments shorter than ``min_speech_s`` are clicks, not words.
   With ``vad`` ``webrtc`` or ``silero`` (`handd.listen.vad`) that detector's per-frame decision replaces
   both level tests (a frame is still never speech below ``min_level_dbfs``); the floor is still kept,
   for the window's placement and the utterance's peak.
4. The window is emitted as soon as the utterance ends (hangover elapsed) or reaches ``max_speech_s``
   (then the rest of that sound is ignored until it ends). It is placed on the utterance: ``centre``
   centres it on the energy centroid but keeps ``pre_roll_s`` before the onset and the speech end inside
   it when the utterance fits; ``onset`` starts it ``pre_roll_s`` before the onset. The window may wait
   at most ``max_wait_s`` for audio after the utterance is declared over (0: it ends where the audio
   seen so far ends, so the classifier can run at once; the window is shifted earlier to fit).
   With ``chunk_rest_s`` it also takes the audio that came in the same `process` call (the capture
   chunk) after the declaration, up to that long: the daemon classifies once the whole chunk is in, so
   that audio costs no latency, and a window cut at the chunk's end holds more of the word's end (a weak
   final fricative the detector ended early). Only then do the windows depend on the chunking (a chunk of
   one frame gives the windows of ``chunk_rest_s`` 0). Audio before the stream start is zeros.
5. A word that ended below its peak (``release_below_peak_db``) while its sound goes on (a weak final
   fricative, a noisy room) leaves a tail: no new utterance starts until that sound is over, or for at most
   ``tail_max_s``, so noise that keeps fluctuating above the floor cannot make the trigger deaf.

Frames quieter than ``min_level_dbfs`` are never speech. Frames below -85 dBFS (digital silence, a muted
input) also leave the floor alone: they say nothing about the room's noise. The floor is learnt from the
20th percentile of the first ``warmup_s`` of non-silent frames, during which nothing triggers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from handd.errors import ConfigError
from handd.listen import vad as vads
from handd.listen.features import SAMPLE_RATE, WINDOW_SAMPLES
from handd.listen.ring_buffer import RingBuffer
from handd.settings import setting

Float64Array = npt.NDArray[np.float64]
Emit = Callable[[dict[str, Any]], None]

_INT16_FULL_SCALE_SQ = 32768.0**2
_TINY = 1e-12  # keeps log10 finite for digital silence (-120 dBFS)
_SILENCE_DBFS = -85.0  # below ~2 LSB RMS: digital silence or a muted input, not room noise


@dataclass(frozen=True)
class TriggerSettings:
    """How speech is found in the stream and which second of it is classified."""

    frame_ms: float = setting(10.0, "VAD frame length, ms (whole samples at 16 kHz)", min=5.0, max=50.0)
    vad: Literal["energy", "webrtc", "silero"] = setting(
        "energy",
        "the speech test per frame: energy (level over the noise floor), webrtc (WebRTC VAD), "
        "silero (Silero VAD, ONNX); webrtc and silero need the vad extra",
    )
    webrtc_mode: int = setting(
        3, "WebRTC VAD aggressiveness, 0-3 (3 rejects the most non-speech)", min=0, max=3
    )
    silero_threshold: float = setting(
        0.5, "Silero speech probability that starts speech (it ends 0.15 lower)", min=0.05, max=0.95
    )
    band_low_hz: float = setting(200.0, "lower edge of the band whose level is measured, Hz", min=20.0)
    band_high_hz: float = setting(4000.0, "upper edge of that band, Hz", max=7900.0)
    margin_db: float = setting(9.0, "speech starts this far above the noise floor, dB", min=1.0, max=60.0)
    release_margin_db: float = setting(
        4.0, "speech goes on while frames stay this far above the floor, dB", min=0.0, max=60.0
    )
    release_below_peak_db: float = setting(
        20.0, "speech also ends once frames stay this far below the utterance's loudest frame, dB", min=6.0
    )
    min_level_dbfs: float = setting(-60.0, "frames quieter than this are never speech, dBFS", max=0.0)
    floor_rise_db_per_s: float = setting(
        2.0, "how fast the noise floor may rise towards louder frames, dB/s", min=0.01, max=100.0
    )
    floor_fall: float = setting(
        0.3, "fraction of the gap the floor falls per frame towards a quieter frame", min=0.001, max=1.0
    )
    warmup_s: float = setting(
        0.3, "audio (not digital silence) at the start used only to learn the floor, s", min=0.0
    )
    overlong_floor_rise_db_per_s: float = setting(
        20.0,
        "floor rise while a sound outlasts max_speech_s: a lasting sound becomes background, dB/s",
        min=0.01,
        max=1000.0,
    )
    onset_frames: int = setting(3, "consecutive loud frames that start speech", min=1, max=100)
    hangover_frames: int = setting(
        12, "quiet frames that end speech (adds frame_ms each to the latency)", min=1, max=200
    )
    min_speech_s: float = setting(0.06, "shorter sounds are ignored, s", min=0.0, max=5.0)
    max_speech_s: float = setting(
        1.5, "a sound this long gets its window at once; the rest of it is ignored, s", min=0.2, max=10.0
    )
    placement: Literal["centre", "onset"] = setting("centre", "where the window sits on the utterance")
    pre_roll_s: float = setting(0.1, "audio kept before the speech onset, s", min=0.0, max=0.9)
    tail_max_s: float = setting(
        0.3,
        "after a word, listening resumes once its sound is over or after this long, whichever is first, s",
        min=0.0,
        max=5.0,
    )
    max_wait_s: float = setting(
        0.0,
        "longest the window may wait for audio after the utterance is declared over (adds latency), s",
        min=0.0,
        max=1.0,
    )
    second_look_s: float = setting(
        0.0,
        "a window the decision finds close to its threshold is classified again ending this long after the "
        "speech end (`Trigger.look_again`; it waits for that audio), s (0: never)",
        min=0.0,
        max=1.0,
    )
    chunk_rest_s: float = setting(
        0.0,
        "audio after the utterance was declared over that the window may take from the same capture chunk "
        "(no latency: the chunk is classified once it is all in), s",
        min=0.0,
        max=1.0,
    )

    def check(self, key_path: str) -> None:
        prefix = f"{key_path}." if key_path else ""
        if self.band_low_hz >= self.band_high_hz:
            raise ConfigError(
                f"{prefix}band_low_hz", f"{self.band_low_hz} must be below band_high_hz {self.band_high_hz}"
            )
        if self.release_margin_db > self.margin_db:
            raise ConfigError(
                f"{prefix}release_margin_db",
                f"{self.release_margin_db} is above margin_db {self.margin_db} (speech would end at once)",
            )
        if self.vad == "webrtc" and self.frame_ms not in (10.0, 20.0, 30.0):
            raise ConfigError(f"{prefix}frame_ms", f"{self.frame_ms:g}: the webrtc VAD takes 10, 20 or 30")
        if self.min_speech_s >= self.max_speech_s:
            raise ConfigError(
                f"{prefix}min_speech_s", f"{self.min_speech_s} must be below max_speech_s {self.max_speech_s}"
            )

    @property
    def frame_samples(self) -> int:
        return round(self.frame_ms * SAMPLE_RATE / 1000.0)


@dataclass(frozen=True, eq=False)  # holds an array: compare fields, not windows
class Window:
    """The audio to classify and where it sits in the stream (audio time, seconds)."""

    samples: Float64Array
    """(window_samples,) float64 in int16 units, like `handd.listen.wavfile.read`."""
    start_t: float
    end_t: float
    speech_start_t: float
    speech_end_t: float
    decided_t: float
    """Audio time at which the window was complete and emitted (latency = decided_t - speech_end_t)."""
    reason: Literal["end", "max_speech"]
    peak_db: float
    """Loudest frame of the utterance above the noise floor, dB (a rough SNR)."""
    second_look: bool = False
    """The utterance's second window (`Trigger.look_again`), not its first."""


@dataclass(frozen=True)
class _Utterance:
    speech_start_t: float
    speech_end_t: float
    reason: Literal["end", "max_speech"]
    peak_db: float
    second_look: bool = False


class Trigger:
    """Speech segmentation and window placement; see the module docstring."""

    _IDLE, _SPEECH, _OVERLONG, _TAIL = 0, 1, 2, 3

    def __init__(
        self,
        settings: TriggerSettings | None = None,
        emit: Emit | None = None,
        window_samples: int = WINDOW_SAMPLES,
    ) -> None:
        from scipy.signal import butter, sosfilt

        self.settings = s = settings or TriggerSettings()
        self.emit = emit
        if window_samples < 1:
            raise ValueError(f"window_samples must be positive, got {window_samples}")
        self.window_samples = window_samples
        self._window_s = window_samples / SAMPLE_RATE
        self._frame = s.frame_samples
        self.vad = vads.make(s.vad, self._frame, s.webrtc_mode, s.silero_threshold)
        self._frame_s = self._frame / SAMPLE_RATE
        self._sosfilt = sosfilt
        self._sos = butter(2, [s.band_low_hz, s.band_high_hz], btype="bandpass", fs=SAMPLE_RATE, output="sos")
        self._zi: Float64Array = np.zeros((self._sos.shape[0], 2))
        self._pending: Float64Array = np.zeros(self._frame)
        self._pending_len = 0
        history_s = (
            s.max_speech_s
            + s.pre_roll_s
            + max(s.max_wait_s, s.chunk_rest_s, s.second_look_s + s.chunk_rest_s)
            + self._window_s
            + (s.hangover_frames + s.onset_frames + 2) * self._frame_s
        )
        self._max_wait_samples = round(s.max_wait_s * SAMPLE_RATE)
        self._chunk_rest_samples = round(s.chunk_rest_s * SAMPLE_RATE)
        self._waiting: list[tuple[int, int, _Utterance]] = []
        """(window start sample, sample by which it must be out, utterance), in order: a window is out when
        its last sample is seen, or at the end of the chunk once the second is reached (`chunk_rest_s`)."""
        self._ring = RingBuffer(math.ceil(history_s * SAMPLE_RATE) + window_samples, np.float64)
        self._frames_seen = 0
        self._warmup_frames = max(1, math.ceil(s.warmup_s / self._frame_s))
        self._rise_per_frame = s.floor_rise_db_per_s * self._frame_s
        self._overlong_rise_per_frame = s.overlong_floor_rise_db_per_s * self._frame_s
        self._warmup_levels: list[float] = []
        self.floor_db: float | None = None
        """The current noise floor, dBFS (None until the warm-up is over)."""
        self._state = self._IDLE
        self._loud_run: list[tuple[float, float, float]] = []  # (frame start s, weight, level above floor)
        self._quiet = 0
        self._quiet_floor = 0
        """Frames in a row below the floor-based release (the sound, not just the word, is over)."""
        self._speech_start = 0.0
        self._speech_end = 0.0
        self._weight_sum = 0.0
        self._weighted_t = 0.0
        self._peak_db = 0.0
        self._tail_max_frames = max(1, round(s.tail_max_s / self._frame_s))
        self._tail_frames_left = 0

    @property
    def samples_seen(self) -> int:
        """Samples taken in whole frames so far (audio time x 16000)."""
        return self._frames_seen * self._frame

    def process(self, chunk: npt.NDArray[Any]) -> list[Window]:
        """Feed the next samples (1-D, int16 units); returns the windows they complete, oldest first."""
        x = np.asarray(chunk, dtype=np.float64)
        if x.ndim != 1:
            raise ValueError(f"trigger input must be 1-D, got shape {x.shape}")
        windows: list[Window] = []
        frame = self._frame
        if self._pending_len:
            x = np.concatenate((self._pending[: self._pending_len], x))
        whole = x.shape[0] // frame * frame
        if whole:
            # One filter call per chunk, not per frame (the state carries over, so any chunking gives the
            # same samples); the per-frame decisions then read the levels.
            filtered, self._zi = self._sosfilt(self._sos, x[:whole], zi=self._zi)
            power = np.mean((filtered * filtered).reshape(-1, frame), axis=1)
            levels = 10.0 * np.log10(power / _INT16_FULL_SCALE_SQ + _TINY)
            for i in range(whole // frame):
                self._step(x[i * frame : (i + 1) * frame], float(levels[i]), windows)
        rest = x.shape[0] - whole
        self._pending[:rest] = x[whole:]
        self._pending_len = rest
        self._release_due(windows)
        return windows

    # -- per frame ---------------------------------------------------------------------------------------

    def _step(self, frame: Float64Array, level: float, windows: list[Window]) -> None:
        s = self.settings
        self._ring.write(frame)
        frame_start = self._frames_seen * self._frame_s
        self._frames_seen += 1
        frame_end = self._frames_seen * self._frame_s
        self._release_waiting(windows)

        audible = level > s.min_level_dbfs
        informative = level > _SILENCE_DBFS
        # The detector sees every frame, warm-up included, so its state follows the whole stream.
        detected = self.vad.is_speech(frame) if self.vad is not None else None
        if self.floor_db is None:
            if informative:
                # Learn the floor from a low percentile: robust to a click or a word during the warm-up.
                self._warmup_levels.append(level)
                if len(self._warmup_levels) >= self._warmup_frames:
                    self.floor_db = float(np.percentile(self._warmup_levels, 20))
            return
        floor = self.floor_db
        if informative:
            self._update_floor(level, floor)
        above = level - floor
        if detected is not None:
            loud = sounding = on = audible and detected
        else:
            loud = audible and above > s.margin_db
            # Speech goes on while it stays above the floor and within release_below_peak_db of the
            # utterance's loudest frame: a word's end is found even when the noise after it fluctuates
            # above the floor.
            sounding = audible and above > s.release_margin_db
            on = sounding
            if self._state == self._SPEECH:
                on = sounding and above > self._peak_db - s.release_below_peak_db
        weight = 10.0 ** (level / 10.0) - 10.0 ** (floor / 10.0)

        if self._state == self._IDLE:
            if not loud:
                self._loud_run.clear()
                return
            self._loud_run.append((frame_start, weight, above))
            if len(self._loud_run) < s.onset_frames:
                return
            self._state = self._SPEECH
            self._speech_start = self._loud_run[0][0]
            self._weight_sum = self._weighted_t = self._peak_db = 0.0
            for start, w, a in self._loud_run:
                self._accumulate(start, w, a)
            self._loud_run.clear()
            self._speech_end = frame_end
            self._quiet = self._quiet_floor = 0
        elif self._state == self._SPEECH:
            if on:
                self._accumulate(frame_start, weight, above)
                self._speech_end = frame_end
                self._quiet = self._quiet_floor = 0
            else:
                self._quiet += 1
                self._quiet_floor = 0 if sounding else self._quiet_floor + 1
                if self._quiet >= s.hangover_frames:
                    # Ended below its peak but still above the floor (a weak final fricative, a noisy
                    # room): no new utterance starts until that sound is over.
                    done = self._quiet_floor >= s.hangover_frames
                    self._state = self._IDLE if done else self._TAIL
                    self._quiet = self._quiet_floor
                    self._tail_frames_left = self._tail_max_frames
                    self._finish("end", frame_end, windows)
                    return
            if frame_end - self._speech_start >= s.max_speech_s - 1e-9:
                self._state = self._OVERLONG
                self._quiet = 0
                self._speech_end = frame_end
                self._finish("max_speech", frame_end, windows)
        else:  # overlong or tail: wait for the sound to end before listening again
            self._quiet = 0 if sounding else self._quiet + 1
            if self._state == self._TAIL:
                # Bounded: in noise that keeps fluctuating above the floor the sound never seems to end,
                # and an unbounded tail would swallow the next word.
                self._tail_frames_left -= 1
                if self._tail_frames_left <= 0:
                    self._state = self._IDLE
                    return
            if self._quiet >= s.hangover_frames:
                self._state = self._IDLE

    def _update_floor(self, level: float, floor: float) -> None:
        if level < floor:
            self.floor_db = floor + self.settings.floor_fall * (level - floor)
        else:
            rise = self._overlong_rise_per_frame if self._state == self._OVERLONG else self._rise_per_frame
            self.floor_db = floor + min(rise, level - floor)

    def _accumulate(self, frame_start: float, weight: float, above: float) -> None:
        if weight > 0.0:
            self._weight_sum += weight
            self._weighted_t += weight * (frame_start + 0.5 * self._frame_s)
        self._peak_db = max(self._peak_db, above)

    def _finish(self, reason: Literal["end", "max_speech"], now: float, windows: list[Window]) -> None:
        s = self.settings
        duration = self._speech_end - self._speech_start
        accepted = duration >= s.min_speech_s - 1e-9
        if self.emit is not None:
            self.emit(
                {
                    "event": "speech",
                    "audio_t": now,
                    "speech_start_t": round(self._speech_start, 4),
                    "speech_end_t": round(self._speech_end, 4),
                    "reason": reason if accepted else "too_short",
                    "peak_db": round(self._peak_db, 1),
                }
            )
        if not accepted:
            return
        utterance = _Utterance(self._speech_start, self._speech_end, reason, self._peak_db)
        start_sample = self._place()
        due = min(start_sample + self.window_samples, self.samples_seen + self._max_wait_samples)
        self._waiting.append((start_sample, due, utterance))
        self._release_waiting(windows)

    def look_again(self, window: Window) -> bool:
        """Classify ``window``'s utterance once more, in a window ending ``second_look_s`` after its speech
        end (and the rest of that chunk): `process` returns it, flagged `Window.second_look`, once that
        audio is in. For a decision close to its threshold: the classifier hears more of the word's end, at
        the latency of that wait for this utterance only. False (nothing scheduled) when ``second_look_s``
        is 0, for a second look itself, or when that window would end before ``window`` does."""
        s = self.settings
        if s.second_look_s <= 0.0 or window.second_look:
            return False
        due = round((window.speech_end_t + s.second_look_s) * SAMPLE_RATE)
        if due <= round(window.end_t * SAMPLE_RATE):
            return False
        u = _Utterance(window.speech_start_t, window.speech_end_t, window.reason, window.peak_db, True)
        start_sample = due + self._chunk_rest_samples - self.window_samples
        self._waiting.append((start_sample, due, u))
        self._waiting.sort(key=lambda entry: entry[1])
        return True

    def _release_waiting(self, windows: list[Window]) -> None:
        """Emit the placed windows whose last sample has now been seen."""
        while self._waiting and self._waiting[0][0] + self.window_samples <= self.samples_seen:
            start_sample, _, u = self._waiting.pop(0)
            windows.append(self._window(start_sample, u))

    def _release_due(self, windows: list[Window]) -> None:
        """At the end of a chunk: emit the windows that took the rest of it (`chunk_rest_s`) and need no
        more, each ending at the last sample seen."""
        while self._waiting and self._waiting[0][1] <= self.samples_seen:
            start_sample, _, u = self._waiting.pop(0)
            windows.append(self._window(min(start_sample, self.samples_seen - self.window_samples), u))

    def _window(self, start_sample: int, u: _Utterance) -> Window:
        return Window(
            samples=self._read_window(start_sample),
            start_t=start_sample / SAMPLE_RATE,
            end_t=(start_sample + self.window_samples) / SAMPLE_RATE,
            speech_start_t=u.speech_start_t,
            speech_end_t=u.speech_end_t,
            decided_t=self.samples_seen / SAMPLE_RATE,
            reason=u.reason,
            peak_db=u.peak_db,
            second_look=u.second_look,
        )

    def _place(self) -> int:
        """First sample of the window for the utterance just declared over (at `samples_seen`), at the
        latest it may end (the wait, or the rest of the chunk)."""
        s = self.settings
        onset_bound = self._speech_start - s.pre_roll_s  # latest start that keeps the pre-roll
        end_bound = self._speech_end - self._window_s  # earliest start that keeps the speech end
        if s.placement == "onset":
            start = onset_bound
        else:
            if self._weight_sum > 0.0:
                centre = self._weighted_t / self._weight_sum
            else:
                centre = 0.5 * (self._speech_start + self._speech_end)
            start = centre - 0.5 * self._window_s
            if end_bound <= onset_bound:  # the utterance fits: keep both ends in
                start = min(max(start, end_bound), onset_bound)
            else:  # longer than the window: stay within the utterance
                start = min(max(start, onset_bound), end_bound)
        start_sample = round(start * SAMPLE_RATE)
        wait = max(self._max_wait_samples, self._chunk_rest_samples)
        latest = self.samples_seen + wait - self.window_samples
        return min(start_sample, latest)

    def _read_window(self, start_sample: int) -> Float64Array:
        end_sample = start_sample + self.window_samples
        held_from = max(start_sample, self._ring.oldest_index, 0)
        samples = np.zeros(self.window_samples)
        samples[held_from - start_sample :] = self._ring.read_range(held_from, end_sample)
        return samples
