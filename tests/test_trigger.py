"""Trigger: one window per utterance over realistic noise, none on noise alone, chunk-size invariance,
window placement, latency in audio time, min/max speech, settings errors."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handd.config import load_config
from handd.errors import ConfigError
from handd.listen import vad as vads
from handd.listen import wavfile
from handd.listen.trigger import Trigger, TriggerSettings, Window
from handd.settings import build

SR = 16000
DATA = Path(__file__).resolve().parent / "data"


# -- signals ----------------------------------------------------------------------------------------------


def white(seconds: float, rms: float, rng: np.random.Generator) -> np.ndarray:
    return rng.standard_normal(int(seconds * SR)) * rms


def pink(seconds: float, rms: float, rng: np.random.Generator) -> np.ndarray:
    n = int(seconds * SR)
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1 / SR)
    spectrum[1:] /= np.sqrt(f[1:])
    spectrum[0] = 0
    x = np.fft.irfft(spectrum, n)
    return x * rms / np.sqrt(np.mean(x * x))


def voiced_burst(seconds: float, rng: np.random.Generator, f0: float = 140.0) -> np.ndarray:
    """Speech-like: harmonics with vibrato, syllable-rate amplitude modulation and soft edges (rms 1)."""
    t = np.arange(int(seconds * SR)) / SR
    pitch = f0 * (1 + 0.05 * np.sin(2 * np.pi * 5 * t + rng.uniform(0, 6)))
    phase = 2 * np.pi * np.cumsum(pitch) / SR
    voice = sum(np.sin(k * phase) / k for k in range(1, 25))
    syllables = 0.6 + 0.4 * np.sin(2 * np.pi * 4 * t + rng.uniform(0, 6))
    edge = min(int(0.02 * SR), t.shape[0] // 2)
    envelope = np.ones_like(t)
    envelope[:edge] = np.hanning(2 * edge)[:edge]
    envelope[-edge:] = np.hanning(2 * edge)[edge:]
    x = voice * syllables * envelope
    return x / np.sqrt(np.mean(x * x))


def run(trigger: Trigger, audio: np.ndarray, chunk: int = 1600) -> list[Window]:
    windows: list[Window] = []
    for i in range(0, audio.shape[0], chunk):
        windows.extend(trigger.process(audio[i : i + chunk]))
    return windows


def mix(bed: np.ndarray, bursts: list[tuple[float, np.ndarray]]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    out = bed.copy()
    spans = []
    for at_s, burst in bursts:
        start = int(at_s * SR)
        out[start : start + burst.shape[0]] += burst
        spans.append((start, start + burst.shape[0]))
    return np.clip(out, -32768, 32767), spans


def assert_one_window_each(windows: list[Window], spans: list[tuple[int, int]], context: str) -> None:
    """Every span gets exactly one window, which holds it whole; no window is elsewhere."""
    for start, end in spans:
        hits = [w for w in windows if w.speech_end_t * SR > start and w.speech_start_t * SR < end]
        assert len(hits) == 1, (
            f"{context}: burst at {start / SR:.2f}-{end / SR:.2f} s got {len(hits)} windows"
        )
        w = hits[0]
        assert w.start_t * SR <= start and w.end_t * SR >= end, (
            f"{context}: window {w.start_t:.3f}-{w.end_t:.3f} s cuts {start / SR:.3f}-{end / SR:.3f} s"
        )
    assert len(windows) == len(spans), f"{context}: {len(windows)} windows for {len(spans)} bursts"


# -- realistic input --------------------------------------------------------------------------------------

NOISE_RMS = 300.0  # about -41 dBFS: a quiet room through a USB microphone


@pytest.mark.parametrize("noise", ["white", "pink"])
@pytest.mark.parametrize("snr_db", [10, 20, 30])
def test_each_speech_like_burst_gives_exactly_one_window_holding_it(noise: str, snr_db: int) -> None:
    rng = np.random.default_rng(snr_db)
    bed = (white if noise == "white" else pink)(24.0, NOISE_RMS, rng)
    gain = NOISE_RMS * 10 ** (snr_db / 20)
    durations = [0.25, 0.4, 0.55, 0.7, 0.8, 0.35, 0.6]
    bursts = [
        (1.5 + 3.0 * i, gain * voiced_burst(d, rng, f0=rng.uniform(100, 220)))
        for i, d in enumerate(durations)
    ]
    audio, spans = mix(bed, bursts)
    assert_one_window_each(run(Trigger(), audio), spans, f"{noise} noise, {snr_db} dB SNR")


@pytest.mark.parametrize("snr_db", [10, 20])
def test_real_words_in_noise_give_one_window_holding_most_of_the_word(snr_db: int) -> None:
    rng = np.random.default_rng(7)
    names = [
        "zero_sc2test_0",
        "one_felix_3",
        "two_fsdd_2",
        "three_sc2gap_1",
        "four_sc2test_0",
        "five_felix_3",
    ]
    names += ["on_sc2test_0", "off_sc2test_1", "unknown_felix_3"]
    clips = [wavfile.read(DATA / f"{name}.wav") for name in names]
    bed = pink(3.0 * len(clips) + 3.0, NOISE_RMS, rng)
    bursts = []
    for i, clip in enumerate(clips):
        loud = _loudest_part(clip)
        clip = clip * NOISE_RMS * 10 ** (snr_db / 20) / np.sqrt(np.mean(loud * loud))
        bursts.append((1.5 + 3.0 * i, clip))
    audio, spans = mix(bed, bursts)
    windows = run(Trigger(), audio)
    assert len(windows) == len(clips), [(w.speech_start_t, w.speech_end_t) for w in windows]
    for (start, end), (_, clip), name in zip(spans, bursts, names, strict=True):
        hits = [w for w in windows if w.speech_end_t * SR > start and w.speech_start_t * SR < end]
        assert len(hits) == 1, f"{name}: {len(hits)} windows"
        w = hits[0]
        lo, hi = round(w.start_t * SR) - start, round(w.end_t * SR) - start
        energy = clip * clip
        inside = energy[max(0, lo) : max(0, hi)].sum() / energy.sum()
        assert inside > 0.9, f"{name} at {snr_db} dB: only {inside:.0%} of its energy in the window"


def _loudest_part(clip: np.ndarray) -> np.ndarray:
    frames = clip[: clip.shape[0] // 160 * 160].reshape(-1, 160)
    level = np.mean(frames * frames, axis=1)
    return frames[level > level.max() / 100].ravel()


@pytest.mark.parametrize(
    "kind",
    ["white", "pink", "pink_drifting_level", "white_loud", "digital_silence_then_noise"],
)
def test_noise_alone_gives_no_window(kind: str) -> None:
    rng = np.random.default_rng(3)
    seconds = 40.0
    if kind == "white":
        audio = white(seconds, NOISE_RMS, rng)
    elif kind == "white_loud":
        audio = white(seconds, 6000.0, rng)
    elif kind == "pink":
        audio = pink(seconds, NOISE_RMS, rng)
    elif kind == "pink_drifting_level":
        # +-8 dB over 30 s plus a 6 dB ramp: at most ~1.9 dB/s, below the floor's rise rate.
        t = np.arange(int(seconds * SR)) / SR
        gain_db = 8 * np.sin(2 * np.pi * t / 30) + 6 * t / seconds
        audio = pink(seconds, NOISE_RMS, rng) * 10 ** (gain_db / 20)
    else:
        audio = np.concatenate([np.zeros(SR // 2), white(seconds, NOISE_RMS, rng)])
    records: list[dict[str, Any]] = []
    windows = run(Trigger(emit=records.append), np.clip(audio, -32768, 32767))
    assert windows == [], [(w.speech_start_t, w.speech_end_t) for w in windows]


# -- chunk-size invariance --------------------------------------------------------------------------------


def _fields(w: Window) -> tuple[Any, ...]:
    return (w.samples.tobytes(), w.start_t, w.end_t, w.speech_start_t, w.speech_end_t, w.decided_t, w.reason)


def test_same_audio_in_any_chunking_gives_identical_windows() -> None:
    rng = np.random.default_rng(11)
    bed = pink(9.0, NOISE_RMS, rng)
    gain = NOISE_RMS * 10 ** (15 / 20)
    audio, _ = mix(bed, [(1.0, gain * voiced_burst(0.5, rng)), (4.0, gain * voiced_burst(2.5, rng))])
    audio = np.round(audio).astype(np.int16)
    by_chunk = {n: [_fields(w) for w in run(Trigger(), audio, chunk=n)] for n in (160, 333, 4000, 16001)}
    ones = Trigger()
    by_chunk[1] = [_fields(w) for s in audio for w in ones.process(np.array([s]))]
    reference = by_chunk[160]
    assert len(reference) == 2
    for n, windows in by_chunk.items():
        assert windows == reference, f"chunks of {n} samples"


# -- placement, latency and lengths -----------------------------------------------------------------------


def _quiet_stream(seconds: float, rng: np.random.Generator) -> np.ndarray:
    return white(seconds, 30.0, rng)


def test_window_is_the_stream_audio_and_ends_by_the_decision_time() -> None:
    rng = np.random.default_rng(1)
    audio, spans = mix(_quiet_stream(5.0, rng), [(2.0, 8000 * voiced_burst(0.4, rng))])
    s = TriggerSettings()
    [w] = run(Trigger(s), audio)
    start = round(w.start_t * SR)
    assert w.samples.shape == (SR,) and w.samples.dtype == np.float64
    assert np.array_equal(w.samples, audio[start : start + SR])
    assert w.end_t - w.start_t == pytest.approx(1.0)
    assert w.end_t <= w.decided_t + 1e-9  # never waits for audio beyond the decision
    # Decided as soon as the hangover after the speech end has passed: latency in audio time.
    assert w.decided_t - w.speech_end_t == pytest.approx(s.hangover_frames * s.frame_ms / 1000)
    assert w.speech_start_t == pytest.approx(spans[0][0] / SR, abs=0.03)
    assert w.speech_end_t == pytest.approx(spans[0][1] / SR, abs=0.03)
    assert w.reason == "end" and w.peak_db > 30


def test_onset_placement_keeps_the_pre_roll_when_allowed_to_wait() -> None:
    rng = np.random.default_rng(2)
    audio, _ = mix(_quiet_stream(5.0, rng), [(2.0, 8000 * voiced_burst(0.3, rng))])
    s = TriggerSettings(placement="onset", pre_roll_s=0.2, max_wait_s=1.0)
    [w] = run(Trigger(s), audio)
    assert w.start_t == pytest.approx(w.speech_start_t - 0.2, abs=1 / SR)
    assert w.decided_t == pytest.approx(w.end_t, abs=0.0101)  # emitted as soon as its last sample arrived
    # Without waiting, the same window is shifted earlier so that it ends where the audio seen ends.
    [now] = run(Trigger(dataclasses.replace(s, max_wait_s=0.0)), audio)
    assert now.end_t == pytest.approx(now.decided_t)
    assert now.decided_t - now.speech_end_t == pytest.approx(s.hangover_frames * s.frame_ms / 1000)


def test_a_limited_wait_completes_the_window_on_time() -> None:
    rng = np.random.default_rng(12)
    audio, _ = mix(
        _quiet_stream(6.0, rng), [(2.0, 8000 * voiced_burst(0.3, rng)), (3.0, 8000 * voiced_burst(0.3, rng))]
    )
    s = TriggerSettings(max_wait_s=0.1)
    windows = run(Trigger(s), audio)
    assert len(windows) == 2
    for w in windows:
        hangover_s = s.hangover_frames * s.frame_ms / 1000
        assert w.decided_t - w.speech_end_t <= hangover_s + 0.1 + 1e-9
        assert w.end_t <= w.decided_t + 1e-9
        assert w.start_t <= w.speech_start_t - s.pre_roll_s + 1e-6


def _by_chunk(trigger: Trigger, audio: np.ndarray, chunk: int) -> list[tuple[int, Window]]:
    """(index of the chunk whose `process` call returned it, window)."""
    return [
        (i // chunk, w)
        for i in range(0, audio.shape[0], chunk)
        for w in trigger.process(audio[i : i + chunk])
    ]


def test_the_rest_of_the_chunk_extends_the_window_without_delaying_it() -> None:
    rng = np.random.default_rng(13)
    bursts = [(1.0 + 1.5 * i, 8000 * voiced_burst(0.3 + 0.037 * i, rng)) for i in range(6)]
    audio, _ = mix(_quiet_stream(10.5, rng), bursts)
    chunk = 1600
    plain = _by_chunk(Trigger(TriggerSettings()), audio, chunk)
    rest = _by_chunk(Trigger(TriggerSettings(chunk_rest_s=0.1)), audio, chunk)
    assert len(plain) == len(rest) == 6
    later = 0
    for (i, before), (j, after) in zip(plain, rest, strict=True):
        assert j == i  # handed over by the same chunk: no latency added
        chunk_end_t = (i + 1) * chunk / SR
        assert after.end_t == pytest.approx(chunk_end_t) and after.decided_t == pytest.approx(chunk_end_t)
        assert before.end_t == pytest.approx(before.decided_t) and before.end_t <= after.end_t + 1e-9
        later += int(after.end_t > before.end_t + 1e-6)
        start = round(after.start_t * SR)
        assert np.array_equal(after.samples, audio[start : start + SR])  # the stream's audio, to its end
        assert (after.speech_start_t, after.speech_end_t) == (before.speech_start_t, before.speech_end_t)
    assert later >= 4  # the declarations fall at different frames of their chunks


def test_the_rest_of_the_chunk_is_capped_and_needs_a_chunk_to_have_a_rest() -> None:
    rng = np.random.default_rng(14)
    audio, _ = mix(
        _quiet_stream(6.0, rng), [(1.0, 8000 * voiced_burst(0.4, rng)), (3.2, 8000 * voiced_burst(0.3, rng))]
    )
    plain = [_fields(w) for w in run(Trigger(TriggerSettings()), audio, chunk=160)]
    one_frame = [_fields(w) for w in run(Trigger(TriggerSettings(chunk_rest_s=0.1)), audio, chunk=160)]
    assert one_frame == plain  # a chunk of one frame has no rest to take
    s = TriggerSettings(chunk_rest_s=0.05)
    for w in run(Trigger(s), audio, chunk=len(audio)):  # one chunk: the rest is capped at chunk_rest_s
        assert w.end_t == pytest.approx(w.speech_end_t + s.hangover_frames * s.frame_ms / 1000 + 0.05)


def test_a_second_look_is_the_same_utterance_on_later_audio() -> None:
    rng = np.random.default_rng(15)
    bursts = [(1.0, 8000 * voiced_burst(0.4, rng)), (3.5, 8000 * voiced_burst(0.3, rng))]
    audio, _ = mix(_quiet_stream(6.0, rng), bursts)
    chunk = 1600
    trigger = Trigger(TriggerSettings(second_look_s=0.3, chunk_rest_s=0.1))
    out: list[tuple[int, Window]] = []
    for i in range(0, audio.shape[0], chunk):
        for w in trigger.process(audio[i : i + chunk]):
            out.append((i // chunk, w))
            if w.second_look:
                assert not trigger.look_again(w)  # one second look per utterance
            elif len(out) == 1:
                assert trigger.look_again(w)
    firsts = [(i, w) for i, w in out if not w.second_look]
    seconds = [(i, w) for i, w in out if w.second_look]
    assert len(firsts) == 2 and len(seconds) == 1
    (i_first, first), (i_second, second) = firsts[0], seconds[0]
    assert (second.speech_start_t, second.speech_end_t) == (first.speech_start_t, first.speech_end_t)
    due = round((first.speech_end_t + 0.3) * SR)
    assert i_second == math.ceil(due / chunk) - 1 > i_first  # out with the chunk that holds that audio
    assert second.end_t == pytest.approx((i_second + 1) * chunk / SR) and second.decided_t == second.end_t
    start = round(second.start_t * SR)
    assert np.array_equal(second.samples, audio[start : start + SR])
    assert not Trigger(TriggerSettings()).look_again(first)  # second_look_s 0: never


def test_centre_placement_keeps_the_pre_roll_and_the_end_for_short_words() -> None:
    rng = np.random.default_rng(4)
    s = TriggerSettings(pre_roll_s=0.1)
    for seconds in (0.2, 0.5, 0.8):
        audio, _ = mix(_quiet_stream(5.0, rng), [(2.0, 8000 * voiced_burst(seconds, rng))])
        [w] = run(Trigger(s), audio)
        assert w.start_t <= w.speech_start_t - 0.1 + 1e-6
        assert w.end_t >= w.speech_end_t


def test_speech_at_the_stream_start_is_zero_padded() -> None:
    rng = np.random.default_rng(5)
    audio, _ = mix(_quiet_stream(3.0, rng), [(0.4, 8000 * voiced_burst(0.3, rng))])
    [w] = run(Trigger(TriggerSettings(warmup_s=0.2)), audio)
    assert w.start_t < 0
    lead = round(-w.start_t * SR)
    assert np.all(w.samples[:lead] == 0)
    assert np.array_equal(w.samples[lead:], audio[: SR - lead])


def test_clicks_and_sounds_shorter_than_min_speech_are_ignored() -> None:
    rng = np.random.default_rng(6)
    click = np.zeros(80)
    click[:40] = 20000  # 2.5 ms: fewer loud frames than onset_frames, never even starts
    knock = 8000 * voiced_burst(0.05, rng)  # 50 ms: starts, but is shorter than min_speech_s
    audio, _ = mix(_quiet_stream(5.0, rng), [(1.0, click), (2.5, knock), (3.5, knock)])
    records: list[dict[str, Any]] = []
    assert run(Trigger(TriggerSettings(min_speech_s=0.1), emit=records.append), audio) == []
    assert [r["reason"] for r in records] == ["too_short", "too_short"]


def test_a_long_sound_gets_one_window_at_max_speech_then_is_ignored_until_it_ends() -> None:
    rng = np.random.default_rng(8)
    s = TriggerSettings(max_speech_s=1.5)
    long_sound = 8000 * voiced_burst(4.0, rng)
    audio, _ = mix(_quiet_stream(10.0, rng), [(1.0, long_sound), (7.0, 8000 * voiced_burst(0.4, rng))])
    windows = run(Trigger(s), audio)
    assert [w.reason for w in windows] == ["max_speech", "end"]
    first = windows[0]
    assert first.decided_t - first.speech_start_t == pytest.approx(1.5, abs=0.011)
    assert first.speech_start_t - s.pre_roll_s - 1e-6 <= first.start_t
    assert first.end_t <= first.decided_t + 1e-9
    assert windows[1].speech_start_t == pytest.approx(7.0, abs=0.03)


def test_a_noise_that_steps_up_and_stays_becomes_background() -> None:
    # One window when a loud fan starts (it looks like a sound), none after: the floor catches up.
    rng = np.random.default_rng(9)
    audio = np.concatenate([white(3.0, 100.0, rng), white(30.0, 3000.0, rng)])
    windows = run(Trigger(), audio)
    assert len(windows) <= 1
    assert all(w.speech_start_t < 3.5 for w in windows)


def test_emit_reports_each_utterance() -> None:
    rng = np.random.default_rng(10)
    audio, _ = mix(_quiet_stream(5.0, rng), [(2.0, 8000 * voiced_burst(0.4, rng))])
    records: list[dict[str, Any]] = []
    [w] = run(Trigger(emit=records.append), audio)
    [record] = records
    assert record["event"] == "speech" and record["reason"] == "end"
    assert record["audio_t"] == pytest.approx(w.decided_t)
    assert record["speech_start_t"] == pytest.approx(w.speech_start_t, abs=1e-4)


def test_bad_input_and_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="1-D"):
        Trigger().process(np.zeros((10, 2)))
    with pytest.raises(ConfigError, match=r"trigger\.band_low_hz"):
        build(TriggerSettings, {"band_low_hz": 5000, "band_high_hz": 4000}, "trigger")
    with pytest.raises(ConfigError, match=r"trigger\.release_margin_db"):
        build(TriggerSettings, {"margin_db": 6, "release_margin_db": 8}, "trigger")
    with pytest.raises(ConfigError, match=r"trigger\.placement"):
        build(TriggerSettings, {"placement": "middle"}, "trigger")
    s = build(TriggerSettings, {"hangover_frames": 20, "placement": "onset"}, "trigger")
    assert dataclasses.replace(s, hangover_frames=12) == TriggerSettings(placement="onset")


def test_a_loud_word_ends_on_time_even_when_the_noise_after_it_rises() -> None:
    # A word at 30 dB SNR, then the background steps up 6 dB (above floor + release margin, but far below
    # the word): the utterance still ends with the word, not when the floor has caught up with the noise.
    rng = np.random.default_rng(5)
    quiet = white(3.0, 30.0, rng)
    louder = white(3.0, 60.0, rng)
    word = voiced_burst(0.4, rng) * 30.0 * 10 ** (30 / 20)
    audio, spans = mix(np.concatenate([quiet, louder]), [(2.6, word)])
    windows = run(Trigger(), audio)
    assert len(windows) == 1
    end_s = spans[0][1] / SR
    settings = TriggerSettings()
    assert windows[0].speech_end_t <= end_s + 0.03
    assert windows[0].decided_t <= end_s + settings.hangover_frames * settings.frame_ms / 1000 + 0.05


def test_noise_that_stays_above_the_floor_after_a_word_does_not_swallow_the_next_word() -> None:
    # The background steps up 6 dB as the first word ends (above floor + release margin until the floor
    # catches up, seconds later): the tail after the word is bounded, so the next word still gets a window.
    rng = np.random.default_rng(6)
    quiet = white(3.0, 30.0, rng)
    louder = white(5.0, 60.0, rng)
    first = voiced_burst(0.4, rng) * 30.0 * 10 ** (30 / 20)
    second = voiced_burst(0.4, rng) * 30.0 * 10 ** (30 / 20)
    audio, spans = mix(np.concatenate([quiet, louder]), [(2.6, first), (4.2, second)])
    assert_one_window_each(run(Trigger(), audio), spans, "bounded tail")
    # The same audio with an effectively unbounded tail loses the second word: the bound is what saves it.
    unbounded = Trigger(dataclasses.replace(TriggerSettings(), tail_max_s=5.0))
    assert len(run(unbounded, audio)) == 1


# -- the speech detector inside the trigger (trigger.vad) -------------------------------------------------

VADS = ["energy", "webrtc", "silero"]


def _words_in_noise(
    rng: np.random.Generator, snr_db: float = 15.0
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Three real command words (fixtures, 16 kHz) over pink noise, 3 s apart."""
    bed = pink(12.0, NOISE_RMS, rng)
    bursts = []
    for i, name in enumerate(("two_sc2test_0.wav", "off_sc2test_0.wav", "four_sc2gap_1.wav")):
        word = wavfile.read(DATA / name)
        frames = word[: word.shape[0] // 160 * 160].reshape(-1, 160)
        loud = frames[(frames**2).mean(axis=1) > (frames**2).mean(axis=1).max() / 1000].ravel()
        gain = NOISE_RMS * 10 ** (snr_db / 20) / np.sqrt(np.mean(loud * loud))
        bursts.append((1.5 + 3.5 * i, word * gain))
    return mix(bed, bursts)


@pytest.mark.parametrize("vad", VADS)
def test_each_vad_gives_identical_windows_in_any_chunking(vad: str) -> None:
    pytest.importorskip({"energy": "numpy", "webrtc": "webrtcvad", "silero": "onnxruntime"}[vad])
    audio, _ = _words_in_noise(np.random.default_rng(5))
    audio = np.round(audio).astype(np.int16)
    settings = TriggerSettings(vad=vad)  # type: ignore[arg-type]
    by_chunk = {
        n: [_fields(w) for w in run(Trigger(settings), audio, chunk=n)] for n in (160, 333, 512, 7919)
    }
    reference = by_chunk[160]
    assert reference, f"{vad}: no window at all"
    for n, windows in by_chunk.items():
        assert windows == reference, f"{vad}: chunks of {n} samples"


@pytest.mark.parametrize("vad", VADS)
def test_each_vad_finds_real_words_and_holds_them(vad: str) -> None:
    pytest.importorskip({"energy": "numpy", "webrtc": "webrtcvad", "silero": "onnxruntime"}[vad])
    audio, spans = _words_in_noise(np.random.default_rng(6))
    windows = run(Trigger(TriggerSettings(vad=vad)), audio)  # type: ignore[arg-type]
    for start, end in spans:
        centre = (start + end) / 2 / SR
        hits = [w for w in windows if w.start_t <= centre <= w.end_t]
        assert hits, f"{vad}: no window holds the word at {start / SR:.2f}-{end / SR:.2f} s"


def test_vad_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"trigger\.vad"):
        build(TriggerSettings, {"vad": "loudness"}, "trigger")
    with pytest.raises(ConfigError, match=r"trigger\.frame_ms"):
        build(TriggerSettings, {"vad": "webrtc", "frame_ms": 12.5}, "trigger")


def test_an_installed_handd_finds_the_silero_model_in_its_share(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Installed, the package sits in the venv's site-packages with no models/ beside it: `make install`
    puts the ONNX model in <venv>/share/handd/models/, and that is where the detector looks."""
    assert vads.silero_model() == vads.SILERO_MODEL  # a checkout
    monkeypatch.setattr(vads, "SILERO_MODEL", tmp_path / "site-packages" / "models" / vads.SILERO_NAME)
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "opt" / "handd"))
    assert vads.silero_model() == tmp_path / "opt" / "handd" / "share" / "handd" / "models" / vads.SILERO_NAME


def test_the_window_is_as_long_as_the_model_asks() -> None:
    rng = np.random.default_rng(2)
    audio, spans = mix(_quiet_stream(6.0, rng), [(2.0, 8000 * voiced_burst(0.4, rng))])
    for samples in (16000, 24000):
        windows = run(Trigger(window_samples=samples), audio)
        assert len(windows) == 1 and windows[0].samples.shape == (samples,)
        w = windows[0]
        assert w.end_t - w.start_t == pytest.approx(samples / SR)
        assert w.start_t * SR <= spans[0][0] and w.end_t * SR >= spans[0][1]


def test_the_installed_config_ships_silero_with_its_hangover_and_threshold() -> None:
    # Chosen for the whisper model on the validation streams (docs/MODEL.md, "Measured with the whisper
    # model"); the built-in defaults stay the kws model's energy trigger, which the tests above assume.
    config = load_config(Path(__file__).resolve().parent.parent / "etc" / "handd.yaml")
    assert config.trigger.vad == "silero" and config.trigger.hangover_frames == 6
    assert config.decision.threshold == 0.85
    # The second look (trigger.second_look_s, decision.second_look_from) with the daemon's wiring.
    assert config.trigger.second_look_s == 0.3 and config.decision.second_look_from == 0.5
    assert TriggerSettings().second_look_s == 0.0
    assert TriggerSettings().vad == "energy" and TriggerSettings().hangover_frames == 12
    # The rest of the capture chunk (issue 14, session 11): 1.0-1.5 points of recall at equal false
    # movements on the validation streams, at no latency; off in the built-in defaults (the stage tests).
    assert config.trigger.chunk_rest_s >= config.audio.capture.chunk_samples / 16000 - 0.01
    assert TriggerSettings().chunk_rest_s == 0.0
