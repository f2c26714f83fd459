"""Augmentation properties: each transform does what its name says, and the chain is seeded."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handd.learn import augment
from handd.learn.augment import Augmenter, AugmentSettings

RATE = 16000


def _tone(hz: float, seconds: float = 1.0, amplitude: float = 3000.0) -> np.ndarray:
    t = np.arange(int(RATE * seconds)) / RATE
    return amplitude * np.sin(2 * np.pi * hz * t)


def _peak_hz(x: np.ndarray) -> float:
    spectrum = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    return float(np.fft.rfftfreq(x.size, 1 / RATE)[np.argmax(spectrum)])


@pytest.mark.parametrize("snr_db", [0.0, 7.5, 20.0])
def test_noise_is_mixed_at_the_requested_snr(snr_db: float) -> None:
    rng = np.random.default_rng(1)
    speech = _tone(500)
    noise = np.random.default_rng(2).standard_normal(3 * RATE) * 100
    mixed = augment.add_noise(speech, noise, snr_db, rng)
    added = mixed - speech
    measured = 10 * np.log10(augment._active_power(speech) / np.mean(added**2))
    assert measured == pytest.approx(snr_db, abs=0.01)
    assert mixed.shape == speech.shape


def test_noise_shorter_than_the_clip_is_repeated() -> None:
    mixed = augment.add_noise(_tone(500), np.ones(100), 10.0, np.random.default_rng(0))
    assert mixed.shape == (RATE,)


@settings(max_examples=30, deadline=None)
@given(st.integers(min_value=-RATE + 1, max_value=RATE - 1))
def test_time_shift_moves_samples_and_keeps_the_length(shift: int) -> None:
    x = np.arange(1, RATE + 1, dtype=np.float64)
    y = augment.time_shift(x, shift)
    assert y.shape == x.shape
    if shift >= 0:
        assert np.array_equal(y[shift:], x[: RATE - shift]) and not y[:shift].any()
    else:
        assert np.array_equal(y[: RATE + shift], x[-shift:]) and not y[RATE + shift :].any()


@settings(max_examples=30, deadline=None)
@given(st.floats(min_value=-30, max_value=30))
def test_gain_scales_by_decibels_and_clips_to_int16(db: float) -> None:
    x = _tone(300, 0.1, amplitude=1000)
    y = augment.gain(x, db)
    assert np.all(np.abs(y) <= 32768)
    unclipped = np.abs(x * 10 ** (db / 20)) < 32767
    assert np.allclose(y[unclipped], x[unclipped] * 10 ** (db / 20))


def test_speed_changes_length_and_pitch_together() -> None:
    y = augment.speed(_tone(400), 1.25)
    assert y.size == pytest.approx(RATE / 1.25, abs=2)
    assert _peak_hz(y) == pytest.approx(500, rel=0.02)


@pytest.mark.parametrize("semitones", [-3.0, 2.0])
def test_pitch_shift_changes_pitch_not_length(semitones: float) -> None:
    y = augment.pitch_shift(_tone(400), semitones)
    assert y.size == pytest.approx(RATE, rel=0.05)
    assert _peak_hz(y) == pytest.approx(400 * 2 ** (semitones / 12), rel=0.03)


def test_band_limit_removes_everything_above_4_khz() -> None:
    white = np.random.default_rng(3).standard_normal(RATE) * 1000
    y = augment.band_limit(white)
    assert y.shape == white.shape
    spectrum = np.abs(np.fft.rfft(y)) ** 2
    freqs = np.fft.rfftfreq(RATE, 1 / RATE)
    assert spectrum[freqs > 4500].sum() < 1e-4 * spectrum[freqs < 3800].sum()
    assert spectrum[freqs < 3800].sum() == pytest.approx(
        (np.abs(np.fft.rfft(white)) ** 2)[freqs < 3800].sum(), rel=0.1
    )


def test_reverb_keeps_level_and_length_and_adds_a_tail() -> None:
    x = np.zeros(RATE)
    x[1000:2000] = _tone(700, 1000 / RATE)
    y = augment.reverb(x, 0.5, np.random.default_rng(4))
    assert y.shape == x.shape
    assert augment._active_power(y) == pytest.approx(augment._active_power(x), rel=0.01)
    assert np.abs(y[3000:6000]).max() > 10, "no reverberant tail after the burst"
    assert not np.abs(x[3000:6000]).any()


def test_room_impulse_decays_by_60_db_over_rt60() -> None:
    impulse = augment.room_impulse(0.4, np.random.default_rng(5))
    early = np.mean(impulse[100:800] ** 2)
    late = np.mean(impulse[int(0.38 * RATE) : int(0.4 * RATE)] ** 2)
    assert 10 * np.log10(early / late) > 45


def test_spec_augment_masks_with_the_mean_and_leaves_the_input_alone() -> None:
    feature = np.random.default_rng(6).standard_normal((40, 98)).astype(np.float32)
    before = feature.copy()
    out = augment.spec_augment(
        feature, np.random.default_rng(7), freq_masks=1, max_freq=6, time_masks=1, max_time=10
    )
    assert np.array_equal(feature, before)
    assert out.shape == feature.shape
    masked = out == np.float32(feature.mean())
    assert masked.any()
    full_rows = masked.all(axis=1).sum()
    full_cols = masked.all(axis=0).sum()
    assert full_rows <= 6 and full_cols <= 10 and full_rows + full_cols > 0
    again = augment.spec_augment(
        feature, np.random.default_rng(7), freq_masks=1, max_freq=6, time_masks=1, max_time=10
    )
    assert np.array_equal(out, again)


def test_augmenter_gives_one_second_seeded_windows() -> None:
    word = _tone(300, 0.4)
    chain = Augmenter(AugmentSettings(), [np.random.default_rng(8).standard_normal(2 * RATE) * 200])
    first = chain(word, np.random.default_rng(9))
    again = chain(word, np.random.default_rng(9))
    other = chain(word, np.random.default_rng(10))
    assert first.shape == (RATE,) and other.shape == (RATE,)
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)
    long_clip = np.concatenate([np.zeros(2 * RATE), word, np.zeros(RATE)])
    assert chain(long_clip, np.random.default_rng(11)).shape == (RATE,)


def test_augmenter_with_everything_off_only_fits_the_window() -> None:
    off = AugmentSettings(
        noise_probability=0,
        shift_max_s=0,
        gain_min_db=0,
        gain_max_db=0,
        speed_probability=0,
        pitch_probability=0,
        band_limit_probability=0,
        reverb_probability=0,
    )
    word = _tone(300, 0.5)
    out = Augmenter(off, [])(word, np.random.default_rng(0))
    assert np.allclose(out[4000:12000], word)


# ------------------------------------------------------------- windows placed as the trigger places them


def _room_off(**changes: object) -> augment.RoomAugmentSettings:
    off = dict(
        speed_probability=0.0,
        pitch_probability=0.0,
        room_probability=0.0,
        band_limit_probability=0.0,
        noise_probability=0.0,
        gain_min_db=0.0,
        gain_max_db=0.0,
        shift_max_s=0.0,
    )
    return augment.RoomAugmentSettings(**{**off, **changes})  # type: ignore[arg-type]


def _clip_with_word(word_s: float = 0.4, before_s: float = 0.3, after_s: float = 0.3) -> np.ndarray:
    """A 1 s-ish clip: quiet, a tone burst (the word), quiet."""
    quiet = np.random.default_rng(3).standard_normal
    return np.concatenate([quiet(int(before_s * RATE)), _tone(300, word_s), quiet(int(after_s * RATE))])


def _word_bounds_s(window: np.ndarray) -> tuple[float, float]:
    from handd.learn.stream_eval import speech_bounds

    start, end = speech_bounds(window)
    return start / RATE, end / RATE


@pytest.mark.parametrize("lag_s", [0.1, 0.0, 0.18])
def test_placed_window_ends_the_given_lag_after_the_word(lag_s: float) -> None:
    clip = _clip_with_word()
    chain = augment.RoomAugmenter(_room_off(trigger_end_lag_s=(lag_s,)), [], [], [])
    window = chain(clip, np.random.default_rng(0), placed=True)
    assert window.size == 24000
    start, end = _word_bounds_s(window)
    assert abs((1.5 - end) - lag_s) <= 0.011  # speech_bounds counts 10 ms frames
    assert abs((end - start) - 0.4) <= 0.011  # the whole word is in
    # The centred window of the same clip has the word in its middle: the setting is what moved it.
    centred = chain(clip, np.random.default_rng(0))
    start, end = _word_bounds_s(centred)
    assert abs(0.5 * (start + end) - 0.75) <= 0.02


def test_placed_window_with_a_negative_lag_cuts_the_word_end() -> None:
    chain = augment.RoomAugmenter(_room_off(trigger_end_lag_s=(-0.15,)), [], [], [])
    window = chain(_clip_with_word(), np.random.default_rng(0), placed=True)
    start, end = _word_bounds_s(window)
    assert end == 1.5 and abs((end - start) - 0.25) <= 0.011


def test_placed_lags_follow_the_quantiles() -> None:
    rng = np.random.default_rng(5)
    quantiles = augment.TRIGGER_END_LAG_S
    lags = np.array([augment.draw_end_lag(quantiles, rng) for _ in range(20000)])
    assert quantiles[0] <= lags.min() and lags.max() <= quantiles[-1]
    assert abs(np.median(lags) - quantiles[10]) < 0.005
    assert abs(np.mean(lags < 0) - np.interp(0.0, quantiles, np.linspace(0, 1, len(quantiles)))) < 0.01
    chain = augment.RoomAugmenter(_room_off(), [], [], [])
    ends = [
        1.5 - _word_bounds_s(chain(_clip_with_word(), np.random.default_rng(i), placed=True))[1]
        for i in range(200)
    ]
    assert abs(np.median(ends) - quantiles[10]) < 0.02


def test_placed_half_word_puts_the_piece_where_the_trigger_would() -> None:
    clip = _clip_with_word(word_s=0.6)
    chain = augment.RoomAugmenter(_room_off(trigger_end_lag_s=(0.1,)), [], [], [])
    for seed in range(12):
        window = chain.half_word(clip, np.random.default_rng(seed), placed=True)
        start, end = _word_bounds_s(window)
        assert abs((1.5 - end) - 0.1) <= 0.011  # the piece ends 0.1 s before the window does
        assert end - start < 0.6 * 0.6  # at most 45 % of the word's energy: under 60 % of its length
    edge = chain.half_word(clip, np.random.default_rng(0))
    start, end = _word_bounds_s(edge)
    assert end == 1.5 or start == 0.0  # unplaced: at the window's edge
