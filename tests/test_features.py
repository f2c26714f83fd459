"""The features are exactly what the paper computed, at any rate and dtype, and agree with the sidecar."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from handd.errors import ModelError
from handd.listen import features
from handd.listen.features import LOGMEL, PAPER, FeatureParams


@pytest.fixture
def speechlike() -> np.ndarray:
    rng = np.random.default_rng(0)
    t = np.arange(16000) / 16000
    tone = 8000 * np.sin(2 * np.pi * 440 * t) * np.hanning(16000)
    return np.round(tone + rng.normal(0, 300, 16000)).astype(np.int16)


def test_paper_feature_is_the_direct_scipy_call(speechlike: np.ndarray) -> None:
    expected = np.log(scipy.signal.spectrogram(speechlike, fs=16000)[2] + 1e-10)
    got = features.compute(speechlike, PAPER)
    assert got.shape == (129, 71) == PAPER.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)


def test_float_input_in_int16_units_equals_int16(speechlike: np.ndarray) -> None:
    from_float = features.compute(speechlike.astype(np.float32), PAPER)
    np.testing.assert_allclose(from_float, features.compute(speechlike, PAPER), atol=1e-4)
    unit_float = speechlike.astype(np.float32) / features.INT16_SCALE
    np.testing.assert_allclose(
        features.compute(unit_float * features.INT16_SCALE, PAPER),
        features.compute(speechlike, PAPER),
        atol=1e-3,
    )


def test_other_rates_are_resampled_to_16k(speechlike: np.ndarray) -> None:
    at_48k = scipy.signal.resample_poly(speechlike.astype(np.float64), 3, 1)
    got = features.compute(at_48k, PAPER, rate=48000)
    direct = features.compute(speechlike, PAPER)
    # Resampling up and back loses little of a band-limited signal: the loud bins agree closely.
    loud = direct > np.percentile(direct, 50)
    assert np.median(np.abs(got[loud] - direct[loud])) < 0.05


def test_short_input_is_padded_long_is_cut(speechlike: np.ndarray) -> None:
    assert features.compute(speechlike[:8000], PAPER).shape == (129, 71)
    assert features.compute(np.tile(speechlike, 2), PAPER).shape == (129, 71)


def test_logmel_shape_and_response(speechlike: np.ndarray) -> None:
    got = features.compute(speechlike, LOGMEL)
    assert got.shape == LOGMEL.shape == (40, 98)
    band = int(np.argmax(got[:, 49]))
    # 440 Hz sits in a low mel band, far below the middle of 40 bands up to 7.6 kHz.
    assert band < 12
    assert np.all(np.isfinite(got))


def test_logmel_float32_path_equals_a_float64_reference(speechlike: np.ndarray) -> None:
    # The definition, in float64 and plain numpy: Hann frames, |rfft|^2, mel matrix, log.
    x = speechlike.astype(np.float64)
    frames = np.lib.stride_tricks.sliding_window_view(x, 400)[::160] * np.hanning(401)[:-1]
    power = np.abs(np.fft.rfft(frames, n=512)) ** 2
    expected = np.log(features.mel_filterbank(LOGMEL) @ power.T / 32768.0**2 + 1e-10)
    np.testing.assert_allclose(features.compute(speechlike, LOGMEL), expected, atol=1e-4)
    silence = features.compute(np.zeros(16000, np.int16), LOGMEL)
    np.testing.assert_allclose(silence, np.log(1e-10), rtol=1e-6)


def test_stereo_is_refused() -> None:
    with pytest.raises(ValueError, match="mono"):
        features.compute(np.zeros((16000, 2)), PAPER)


def test_params_round_trip_and_refuse_unknown() -> None:
    assert FeatureParams.from_dict(LOGMEL.to_dict()) == LOGMEL
    with pytest.raises(ModelError, match="not known"):
        FeatureParams.from_dict({**PAPER.to_dict(), "dither": 1})
    with pytest.raises(ModelError, match="kind"):
        FeatureParams.from_dict({**PAPER.to_dict(), "kind": "mfcc"})


def test_check_params_refuses_a_mismatched_model() -> None:
    features.check_params(PAPER, (1, 129, 71, 1), "m.tflite")
    with pytest.raises(ModelError, match="does not match"):
        features.check_params(PAPER, (1, 40, 98, 1), "m.tflite")


def test_logmel_floor_is_each_band_above_its_own_quiet_frames(speechlike: np.ndarray) -> None:
    floor_params = features.LOGMEL_FLOOR
    plain = features.compute(speechlike, LOGMEL)
    got = features.compute(speechlike, floor_params)
    k = round(floor_params.floor_percentile / 100 * (plain.shape[1] - 1))
    expected = plain - np.maximum(np.sort(plain, axis=1)[:, k : k + 1], floor_params.floor_min)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    # Level-free above floor_min: 20 dB louder (noise and tone alike) gives the same feature.
    louder = features.compute(speechlike.astype(np.float64) * 10, floor_params)
    np.testing.assert_allclose(louder, got, atol=1e-4)
    # Digital silence sits at floor_min, not at the log of 1e-10 minus itself.
    silence = features.compute(np.zeros(16000), floor_params)
    np.testing.assert_allclose(silence, np.log(1e-10) - floor_params.floor_min, rtol=1e-5)


def test_a_sidecar_without_the_floor_keys_means_no_floor() -> None:
    old = {k: v for k, v in LOGMEL.to_dict().items() if not k.startswith("floor")}
    assert FeatureParams.from_dict(old) == LOGMEL
    assert FeatureParams.from_dict(old).floor_percentile == 0.0
    with pytest.raises(ModelError, match="floor_percentile"):
        FeatureParams.from_dict({**old, "floor_percentile": 100.0})
    with pytest.raises(ModelError, match="logmel only"):
        FeatureParams.from_dict({**PAPER.to_dict(), "floor_percentile": 20.0})
