"""`handd.learn.finetune`: the encoder's last block trained with the heads, on a tiny random encoder.

The windows are block inputs drawn around a centre per class; the heads start from random weights, so the
frozen encoder validates near chance and fine-tuning has something to win.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("tensorflow")

from handd.learn import encoder, finetune, train_whisper
from handd.listen.classifier import LABELS

WIDTH = 16


def _windows(n: int, seed: int, centres: np.ndarray) -> train_whisper.EncodedSet:
    draw = np.random.default_rng(seed)
    y = draw.integers(0, len(LABELS), n).astype(np.int64)
    x = centres[y][:, None, :] + draw.standard_normal((n, 6, WIDTH)).astype(np.float32)
    return train_whisper.EncodedSet(x.astype(np.float16), y, ["toy"] * n, [f"s{i % 7}" for i in range(n)])


def _heads(count: int, hidden: int = 8) -> list[train_whisper.DenseHead]:
    draw = np.random.default_rng(3)
    return [
        train_whisper.DenseHead(
            (draw.standard_normal((2 * WIDTH, hidden)) * 0.3).astype(np.float32),
            np.zeros(hidden, np.float32),
            (draw.standard_normal((hidden, len(LABELS))) * 0.3).astype(np.float32),
            np.zeros(len(LABELS), np.float32),
        )
        for _ in range(count)
    ]


def _run(rate: float, epochs: int = 3, keep: float = 1.0) -> tuple[encoder.EncoderWeights, finetune.Tuned]:
    weights = encoder.EncoderWeights.from_ct2(encoder.random_weights(width=WIDTH, heads=2, layers=2))
    centres = np.random.default_rng(5).standard_normal((len(LABELS), WIDTH)).astype(np.float32)
    train, val = _windows(720, 0, centres), _windows(270, 1, centres)
    settings = train_whisper.WhisperTrainSettings(
        finetune_epochs=epochs,
        finetune_learning_rate=rate,
        finetune_head_learning_rate=rate,
        finetune_batch_size=32,
        finetune_blocks=1,
        unknown_accepted_target=1.0,
        dropout=0.0,
        finetune_keep=keep,
    )
    return weights, finetune.finetune(
        weights, train, train_whisper._sample_weights(train.y, settings), val, _heads(2), settings
    )


def test_fine_tuning_learns_and_changes_only_the_tail_and_the_heads() -> None:
    weights, tuned = _run(rate=0.01)
    assert [row["epoch"] for row in tuned.history] == [0, 1, 2, 3] and "loss" not in tuned.history[0]
    assert tuned.epoch > 0
    assert tuned.history[tuned.epoch]["balanced_accuracy"] > tuned.history[0]["balanced_accuracy"] + 0.2
    assert tuned.unknown_bias == tuned.history[tuned.epoch]["bias"]
    assert tuned.tuned == encoder.tail_variables(weights, 1)
    changed = {
        name
        for name, value in weights.variables.items()
        if not np.array_equal(value, tuned.weights.variables[name])
    }
    assert changed and changed <= set(tuned.tuned)
    assert any(name.startswith("layer_norm/") for name in changed)
    assert all(not name.startswith(("layer_0/", "conv", "position")) for name in changed)
    assert not np.array_equal(tuned.heads[0].w1, _heads(2)[0].w1)


def test_with_nothing_learned_the_frozen_encoder_is_kept() -> None:
    """Epoch 0 competes: an epoch that validates no better never replaces it."""
    weights, tuned = _run(rate=0.0, epochs=2)
    assert tuned.epoch == 0 and len(tuned.history) == 3
    for name, value in weights.variables.items():
        np.testing.assert_array_equal(value, tuned.weights.variables[name])
    np.testing.assert_array_equal(tuned.heads[1].w2, _heads(2)[1].w2)


def test_interpolated_weights_lie_between_those_before_and_the_kept_epoch() -> None:
    """finetune_keep (WiSE-FT): every tuned variable and head array is that share of the way from its value
    before fine-tuning to the kept epoch's, and the bias is chosen again for them."""
    weights, full = _run(rate=0.01)
    _, half = _run(rate=0.01, keep=0.5)
    assert full.interpolated is None and half.interpolated is not None
    assert half.epoch == full.epoch > 0 and half.interpolated["keep"] == 0.5
    for name in full.tuned:
        expected = 0.5 * full.weights.variables[name] + 0.5 * weights.variables[name]
        np.testing.assert_allclose(half.weights.variables[name], expected, rtol=1e-4, atol=1e-4)
    before = _heads(2)
    for b, f, h in zip(before, full.heads, half.heads, strict=True):
        np.testing.assert_allclose(h.w2, 0.5 * (b.w2 + f.w2), rtol=1e-4, atol=1e-4)
        assert not np.allclose(h.w2, f.w2)
    assert half.unknown_bias == half.interpolated["bias"]
    assert 0.0 <= half.interpolated["balanced_accuracy"] <= 1.0
