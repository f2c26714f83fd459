"""Augmentation: make one recording sound like many microphones, rooms and speakers.

Waveform transforms take and return float64 samples in int16 units at 16 kHz and a `numpy` Generator, so a
seed fixes them: background noise at a random SNR, time shift, gain, speed and pitch perturbation,
band-limiting to 4 kHz (the 8 kHz FSDD clips), reverberation from a synthetic room. `spec_augment` masks
frequency bands and time steps of a feature (SpecAugment). `Augmenter` chains them with the probabilities in
`AugmentSettings`.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import numpy.typing as npt

from handd.listen.features import SAMPLE_RATE
from handd.listen.wavfile import one_second
from handd.settings import setting

Samples = npt.NDArray[np.float64]


def add_noise(x: Samples, noise: Samples, snr_db: float, rng: np.random.Generator) -> Samples:
    """``x`` plus a random stretch of ``noise`` scaled to ``snr_db`` (speech power over noise power)."""
    if noise.size < x.size:
        noise = np.tile(noise, int(np.ceil(x.size / max(1, noise.size))))
    start = int(rng.integers(0, noise.size - x.size + 1))
    piece = noise[start : start + x.size]
    speech_power = _active_power(x)
    noise_power = float(np.mean(piece * piece))
    if speech_power <= 0.0 or noise_power <= 0.0:
        return x.copy()
    scale = np.sqrt(speech_power / (noise_power * 10 ** (snr_db / 10)))
    return np.asarray(x + scale * piece, dtype=np.float64)


NOISY_SNR_DB = (5.0, 30.0)
"""SNR range of the noisy val/test windows: that of `handd eval stream`'s utterances."""
NOISY_SEED_STREAM = 1
"""Seeds a clip's noisy window apart from its augmented training copies."""


def noisy_window(window: Samples, noise: list[Samples], seed: int, index: int) -> Samples:
    """Clip ``index``'s window over a random stretch of one of ``noise`` at a random SNR in `NOISY_SNR_DB`:
    a word as the daemon hears it in a room. One fixed draw per (seed, index), so `handd train`'s report
    and `handd eval clips --noisy` score the same noisy windows."""
    usable = [n for n in noise if n.size > 0]
    if not usable:
        return window.copy()
    rng = np.random.default_rng([seed, index, NOISY_SEED_STREAM])
    recording = usable[int(rng.integers(len(usable)))]
    return add_noise(window, recording, float(rng.uniform(*NOISY_SNR_DB)), rng)


def _active_power(x: Samples, frame: int = 160) -> float:
    """Mean power of the loudest half of the frames: SNR of the word, not of the silence around it."""
    n = x.size // frame
    if n == 0:
        return float(np.mean(x * x)) if x.size else 0.0
    power = (x[: n * frame].reshape(n, frame) ** 2).mean(axis=1)
    return float(np.mean(np.sort(power)[n // 2 :]))


def time_shift(x: Samples, shift_samples: int) -> Samples:
    """``x`` moved later (positive) or earlier (negative), zero-filled, same length."""
    out = np.zeros_like(x)
    if shift_samples >= 0:
        out[shift_samples:] = x[: x.size - shift_samples] if shift_samples < x.size else 0.0
    else:
        out[: x.size + shift_samples] = x[-shift_samples:]
    return out


def gain(x: Samples, db: float) -> Samples:
    """``x`` louder by ``db``, clipped to int16 range as a real converter would."""
    return np.clip(x * 10 ** (db / 20), -32768.0, 32767.0)


def speed(x: Samples, factor: float) -> Samples:
    """Played ``factor`` times faster: shorter and higher (resampling, like a tape)."""
    ratio = Fraction(factor).limit_denominator(50)
    from scipy.signal import resample_poly

    return np.asarray(resample_poly(x, ratio.denominator, ratio.numerator), dtype=np.float64)


def stretch(x: Samples, factor: float, frame: int = 400, hop: int = 200, tolerance: int = 80) -> Samples:
    """Longer by ``factor`` at the same pitch (WSOLA: each frame taken where it best continues the last)."""
    if x.size < frame + 2 * tolerance:
        return x.copy()
    from scipy.signal import correlate

    window = np.hanning(frame)
    n_out = int(x.size * factor)
    out = np.zeros(n_out + frame)
    norm = np.zeros_like(out)
    previous = 0
    for position in range(0, n_out - frame + 1, hop):
        nominal = min(int(position / factor), x.size - frame)
        if position == 0:
            start = nominal
        else:
            natural = min(previous + hop, x.size - frame)
            low = max(0, nominal - tolerance)
            high = min(x.size - frame, nominal + tolerance)
            region = x[low : high + frame]
            score = correlate(region, x[natural : natural + frame], mode="valid")
            start = low + int(np.argmax(score))
        out[position : position + frame] += x[start : start + frame] * window
        norm[position : position + frame] += window
        previous = start
    return (out / np.maximum(norm, 1e-3))[:n_out]


def pitch_shift(x: Samples, semitones: float) -> Samples:
    """Higher by ``semitones`` at about the same length (stretch, then resample back)."""
    factor = 2 ** (semitones / 12)
    return speed(stretch(x, factor), factor)


def band_limit(x: Samples, low_rate: int = 8000) -> Samples:
    """Through a ``low_rate`` Hz converter and back: nothing above ``low_rate / 2`` survives."""
    from scipy.signal import resample_poly

    down = resample_poly(x, low_rate, SAMPLE_RATE)
    return np.asarray(resample_poly(down, SAMPLE_RATE, low_rate), dtype=np.float64)[: x.size]


def room_impulse(rt60_s: float, rng: np.random.Generator, rate: int = SAMPLE_RATE) -> Samples:
    """A synthetic room: a direct path, then exponentially decaying noise (60 dB down after ``rt60_s``)."""
    n = max(1, int(rt60_s * rate))
    t = np.arange(n) / rate
    tail = rng.standard_normal(n) * np.exp(-6.9078 * t / rt60_s)
    delay = int(0.002 * rate)  # first reflections ~2 ms after the direct sound
    tail[:delay] = 0.0
    impulse = 0.3 * tail / max(1e-9, np.sqrt(np.sum(tail * tail)))
    impulse[0] = 1.0
    return np.asarray(impulse, dtype=np.float64)


def reverb(x: Samples, rt60_s: float, rng: np.random.Generator) -> Samples:
    """``x`` in a room with reverberation time ``rt60_s``, at the original level and length."""
    from scipy.signal import fftconvolve

    wet = fftconvolve(x, room_impulse(rt60_s, rng))[: x.size]
    level = np.sqrt(_active_power(x) / max(1e-9, _active_power(wet)))
    return np.asarray(wet * level, dtype=np.float64)


def spec_augment(
    feature: npt.NDArray[np.float32],
    rng: np.random.Generator,
    freq_masks: int = 2,
    max_freq: int = 6,
    time_masks: int = 2,
    max_time: int = 10,
) -> npt.NDArray[np.float32]:
    """A copy of ``feature`` (frequency x time) with bands and time steps set to its mean (SpecAugment)."""
    out = feature.copy()
    fill = float(feature.mean())
    rows, cols = out.shape
    for _ in range(freq_masks):
        width = int(rng.integers(0, max_freq + 1))
        start = int(rng.integers(0, max(1, rows - width + 1)))
        out[start : start + width, :] = fill
    for _ in range(time_masks):
        width = int(rng.integers(0, max_time + 1))
        start = int(rng.integers(0, max(1, cols - width + 1)))
        out[:, start : start + width] = fill
    return out


@dataclass(frozen=True)
class AugmentSettings:
    """Probabilities and ranges of the waveform augmentations (each applied independently)."""

    noise_probability: float = setting(0.8, "share of clips mixed with background noise", min=0, max=1)
    snr_min_db: float = setting(0.0, "lowest speech-to-noise ratio, dB")
    snr_max_db: float = setting(20.0, "highest speech-to-noise ratio, dB")
    shift_max_s: float = setting(0.1, "largest time shift either way, s", min=0)
    gain_min_db: float = setting(-12.0, "quietest gain, dB")
    gain_max_db: float = setting(6.0, "loudest gain, dB")
    speed_probability: float = setting(0.4, "share of clips sped up or slowed down", min=0, max=1)
    speed_max_change: float = setting(0.12, "largest relative speed change", min=0, max=0.5)
    pitch_probability: float = setting(0.25, "share of clips pitch-shifted", min=0, max=1)
    pitch_max_semitones: float = setting(3.0, "largest pitch shift either way, semitones", min=0)
    band_limit_probability: float = setting(
        0.2, "share of clips passed through an 8 kHz converter", min=0, max=1
    )
    reverb_probability: float = setting(0.3, "share of clips given room reverberation", min=0, max=1)
    rt60_max_s: float = setting(0.6, "longest reverberation time, s", min=0.05)


class Augmenter:
    """A random chain of the waveform augmentations; ``noise`` is a list of background recordings."""

    def __init__(self, settings: AugmentSettings, noise: list[Samples]) -> None:
        self.settings = settings
        self.noise = [n for n in noise if n.size > 0]

    def __call__(self, x: Samples, rng: np.random.Generator) -> Samples:
        """One augmented 1 s window from a whole clip (the word's loudest second, as `classify` takes it)."""
        s = self.settings
        if rng.random() < s.speed_probability:
            x = speed(x, 1.0 + float(rng.uniform(-s.speed_max_change, s.speed_max_change)))
        if rng.random() < s.pitch_probability:
            x = pitch_shift(x, float(rng.uniform(-s.pitch_max_semitones, s.pitch_max_semitones)))
        if rng.random() < s.reverb_probability:
            x = reverb(x, float(rng.uniform(0.1, s.rt60_max_s)), rng)
        if rng.random() < s.band_limit_probability:
            x = band_limit(x)
        x = one_second(x)
        max_shift = int(s.shift_max_s * SAMPLE_RATE)
        if max_shift:
            x = time_shift(x, int(rng.integers(-max_shift, max_shift + 1)))
        if self.noise and rng.random() < s.noise_probability:
            noise = self.noise[int(rng.integers(0, len(self.noise)))]
            x = add_noise(x, noise, float(rng.uniform(s.snr_min_db, s.snr_max_db)), rng)
        return gain(x, float(rng.uniform(s.gain_min_db, s.gain_max_db)))


# ------------------------------------------------------------------------------- the encoder model's rooms


def simulated_room_impulses(count: int, seed: int, rate: int = SAMPLE_RATE) -> list[Samples]:
    """``count`` room impulse responses from pyroomacoustics' image-source model: shoebox rooms 2.5-10 m
    wide, 2.4-4 m high, RT60 0.15-0.8 s, talker 0.3-3 m from the microphone, both anywhere inside; each
    normalized so its direct path has unit gain."""
    import pyroomacoustics as pra

    rng = np.random.default_rng([seed, 7])
    out: list[Samples] = []
    while len(out) < count:
        room = np.array([rng.uniform(2.5, 10.0), rng.uniform(2.5, 8.0), rng.uniform(2.4, 4.0)])
        rt60 = float(rng.uniform(0.15, 0.8))
        try:
            absorption, max_order = pra.inverse_sabine(rt60, room)
        except ValueError:  # RT60 too long for so small a room
            continue
        shoebox = pra.ShoeBox(
            room, fs=rate, materials=pra.Material(absorption), max_order=min(int(max_order), 14)
        )
        mic = rng.uniform([0.3, 0.3, 0.8], room - 0.3)
        direction = rng.standard_normal(3)
        source = mic + direction / np.linalg.norm(direction) * rng.uniform(0.3, 3.0)
        if np.any(source < 0.2) or np.any(source > room - 0.2):
            continue
        shoebox.add_source(source)
        shoebox.add_microphone(mic)
        shoebox.compute_rir()
        rir = np.asarray(shoebox.rir[0][0], dtype=np.float64)
        peak = int(np.argmax(np.abs(rir)))
        rir = rir[max(0, peak - 16) :]
        out.append(rir / max(1e-9, float(np.abs(rir).max())))
    return out


def babble(speech: list[Samples], n_talkers: int, length: int, rng: np.random.Generator) -> Samples:
    """``n_talkers`` recordings of other speech at random offsets and levels, summed: a room of people."""
    out = np.zeros(length)
    for _ in range(n_talkers):
        clip = speech[int(rng.integers(len(speech)))]
        if clip.size == 0:
            continue
        clip = np.tile(clip, int(np.ceil(length / clip.size)) + 1)
        start = int(rng.integers(0, clip.size - length + 1))
        piece = clip[start : start + length]
        power = _active_power(piece)
        if power > 0:
            out += piece / np.sqrt(power) * 10 ** (float(rng.uniform(-6, 0)) / 20)
    return out


TRIGGER_END_LAG_S: tuple[float, ...] = (
    -0.473, -0.162, -0.065, -0.025, 0.019, 0.049, 0.061, 0.066, 0.073, 0.087, 0.102,
    0.113, 0.125, 0.134, 0.142, 0.146, 0.155, 0.162, 0.172, 0.186, 0.216,
)  # fmt: skip
"""Where the shipped trigger (silero, hangover 6 frames, `etc/handd.yaml`) ends its 1.5 s window after the
word: window end minus the word's speech end (`stream_eval.speech_bounds`), s, at the quantiles 1, 5, 10, ...,
95, 99 % (21 values, the ends at 1 and 99 % rather than the extremes), measured on the 30-minute validation
streams of `handd eval stream --split val --seed 1`, both beds, 983 utterances with a window (docs/MODEL.md,
"Training on windows placed as the trigger places them"). Below zero the window ends before the word does
(17-20 % of the windows): the detector declared the end before the envelope's last frame within 30 dB."""


def draw_end_lag(quantiles: tuple[float, ...], rng: np.random.Generator) -> float:
    """A lag drawn from the distribution whose equally spaced quantiles (0-100 %) are ``quantiles``:
    uniform between neighbouring quantiles."""
    if not quantiles:
        raise ValueError("no end-lag quantiles to draw from")
    if len(quantiles) == 1:
        return float(quantiles[0])
    return float(np.interp(rng.random(), np.linspace(0.0, 1.0, len(quantiles)), quantiles))


def window_ending_at(x: Samples, end: int, length: int) -> Samples:
    """The ``length`` samples of ``x`` that end at sample ``end`` (exclusive), zero outside ``x``."""
    out = np.zeros(length)
    begin = end - length
    lo, hi = max(0, begin), min(x.size, end)
    if hi > lo:
        out[lo - begin : hi - begin] = x[lo:hi]
    return out


@dataclass(frozen=True)
class RoomAugmentSettings:
    """The encoder model's augmentation: speakers (speed, pitch), rooms (simulated impulse responses),
    backgrounds (recordings and babble), microphones (band-limiting, level) on windows of any length."""

    window_samples: int = setting(SAMPLE_RATE * 3 // 2, "samples per window (the model's)", min=1)
    shift_max_s: float = setting(0.3, "largest shift of the word from the window's centre, s", min=0)
    speed_probability: float = setting(0.4, "share of clips sped up or slowed down", min=0, max=1)
    speed_max_change: float = setting(0.12, "largest relative speed change", min=0, max=0.5)
    pitch_probability: float = setting(0.3, "share of clips pitch-shifted", min=0, max=1)
    pitch_max_semitones: float = setting(3.0, "largest pitch shift either way, semitones", min=0)
    room_probability: float = setting(0.5, "share of clips played in a simulated room", min=0, max=1)
    rooms: int = setting(200, "simulated rooms drawn once per run", min=1)
    band_limit_probability: float = setting(
        0.2, "share of clips passed through an 8 kHz converter", min=0, max=1
    )
    noise_probability: float = setting(0.85, "share of clips over a background", min=0, max=1)
    babble_share: float = setting(0.3, "share of those backgrounds that are babble", min=0, max=1)
    snr_min_db: float = setting(0.0, "lowest speech-to-background ratio, dB")
    snr_max_db: float = setting(30.0, "highest speech-to-background ratio, dB")
    gain_min_db: float = setting(-18.0, "quietest gain, dB")
    gain_max_db: float = setting(6.0, "loudest gain, dB")
    trigger_end_lag_s: tuple[float, ...] = setting(
        TRIGGER_END_LAG_S,
        "placed windows: quantiles (equally spaced, 0-100 %) of the window's end minus the word's end, s",
    )


class RoomAugmenter:
    """A random chain of `RoomAugmentSettings`' transforms; ``noise`` are background recordings,
    ``talkers`` other speech for babble, ``impulses`` simulated rooms."""

    def __init__(
        self,
        settings: RoomAugmentSettings,
        noise: list[Samples],
        talkers: list[Samples],
        impulses: list[Samples],
    ) -> None:
        self.settings = settings
        self.noise = [n for n in noise if n.size > 0]
        self.talkers = [t for t in talkers if t.size > 0]
        self.impulses = impulses

    def background(self, length: int, rng: np.random.Generator) -> Samples:
        """A stretch of background: a recording, or babble (when there are talkers)."""
        s = self.settings
        if self.talkers and (not self.noise or rng.random() < s.babble_share):
            return babble(self.talkers, int(rng.integers(3, 7)), length, rng)
        recording = self.noise[int(rng.integers(len(self.noise)))]
        if recording.size < length:
            recording = np.tile(recording, int(np.ceil(length / recording.size)))
        start = int(rng.integers(0, recording.size - length + 1))
        return recording[start : start + length]

    def __call__(self, x: Samples, rng: np.random.Generator, placed: bool = False) -> Samples:
        """One augmented window from a whole clip: its loudest window, moved by up to ``shift_max_s``; or,
        ``placed``, the window the trigger would cut: ending `draw_end_lag` after the word's speech end
        (`stream_eval.speech_bounds` of the clip before the room, so the room's tail does not move it)."""
        from scipy.signal import fftconvolve

        s = self.settings
        if rng.random() < s.speed_probability:
            x = speed(x, 1.0 + float(rng.uniform(-s.speed_max_change, s.speed_max_change)))
        if rng.random() < s.pitch_probability:
            x = pitch_shift(x, float(rng.uniform(-s.pitch_max_semitones, s.pitch_max_semitones)))
        speech_end = _speech_end(x) if placed else 0
        if self.impulses and rng.random() < s.room_probability:
            wet = fftconvolve(x, self.impulses[int(rng.integers(len(self.impulses)))])[: x.size]
            x = wet * np.sqrt(_active_power(x) / max(1e-9, _active_power(wet)))
        if rng.random() < s.band_limit_probability:
            x = band_limit(x)
        if placed:
            lag = round(draw_end_lag(s.trigger_end_lag_s, rng) * SAMPLE_RATE)
            x = window_ending_at(x, speech_end + lag, s.window_samples)
        else:
            x = one_second(x, s.window_samples)
            max_shift = int(s.shift_max_s * SAMPLE_RATE)
            if max_shift:
                x = time_shift(x, int(rng.integers(-max_shift, max_shift + 1)))
        if (self.noise or self.talkers) and rng.random() < s.noise_probability:
            x = add_noise(
                x, self.background(x.size, rng), float(rng.uniform(s.snr_min_db, s.snr_max_db)), rng
            )
        return gain(x, float(rng.uniform(s.gain_min_db, s.gain_max_db)))

    def noise_only(self, rng: np.random.Generator) -> Samples:
        """A window of background alone (a hard negative: ``unknown``), at a random level."""
        length = self.settings.window_samples
        x = self.background(length, rng) if (self.noise or self.talkers) else rng.standard_normal(length)
        level = np.sqrt(max(1e-9, _active_power(x)))
        return gain(x / level * 10 ** (float(rng.uniform(-60, -20)) / 20) * 32768.0, 0.0)

    def half_word(self, x: Samples, rng: np.random.Generator, placed: bool = False) -> Samples:
        """A window that holds only the start or the end of the word (a hard negative: ``unknown``): the
        trigger's window cut at the word's edge. The cut keeps 20-45 % of the word's energy. The piece sits
        at the window's edge (the start at its end, the end at its start); ``placed``, both pieces sit as
        the trigger places a sound it heard alone: the piece's end (the cut, or the word's speech end)
        `draw_end_lag` before the window's end, the rest of the window without the word."""
        length = self.settings.window_samples
        energy = np.cumsum(x * x)
        total = float(energy[-1]) if energy.size else 0.0
        if total <= 0:
            return self.noise_only(rng)
        keep = float(rng.uniform(0.2, 0.45))
        start_piece = rng.random() < 0.5
        if placed:
            speech_end = _speech_end(x)
            lag = round(draw_end_lag(self.settings.trigger_end_lag_s, rng) * SAMPLE_RATE)
            lag = max(0, lag)  # a later end would cut the piece again
            if start_piece:
                cut = int(np.searchsorted(energy, keep * total))
                piece, end = x[:cut], cut
            else:
                cut = int(np.searchsorted(energy, (1 - keep) * total))
                piece, end = np.concatenate([np.zeros(cut), x[cut:]]), min(x.size, max(cut, speech_end))
            window = window_ending_at(piece, end + lag, length)
        elif start_piece:  # the word's start, at the window's end
            cut = int(np.searchsorted(energy, keep * total))
            piece = x[:cut]
            window = np.zeros(length)
            window[length - min(length, piece.size) :] = piece[-length:]
        else:  # the word's end, at the window's start
            cut = int(np.searchsorted(energy, (1 - keep) * total))
            piece = x[cut:]
            window = np.zeros(length)
            window[: min(length, piece.size)] = piece[:length]
        if (self.noise or self.talkers) and rng.random() < self.settings.noise_probability:
            s = self.settings
            window = add_noise(
                window, self.background(length, rng), float(rng.uniform(s.snr_min_db, s.snr_max_db)), rng
            )
        return gain(window, float(rng.uniform(self.settings.gain_min_db, self.settings.gain_max_db)))


def _speech_end(x: Samples) -> int:
    """The clip's speech end as `handd eval stream` measures it (the truth the placement was measured on)."""
    from handd.learn.stream_eval import speech_bounds

    return speech_bounds(x)[1]
