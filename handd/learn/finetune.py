"""Fine-tuning the encoder's last blocks together with the heads (`handd train --arch whisper`).

The heads first train on the frozen encoder's pooled features (`train_whisper.fit_head`, numpy, minutes).
Then the last ``finetune_blocks`` transformer blocks and ln_post train together with those heads, in
TensorFlow, on the cached input of those blocks (`encoder.encoder_graph` with ``upto``, computed once for the
same windows as the encoder features and cached beside them): the blocks before stay frozen, so an epoch
costs one block's forward and backward pass per window instead of the whole encoder's.

- Adam, ``finetune_learning_rate`` for the encoder's variables and ``finetune_head_learning_rate`` for the
  heads' (the heads move 10 times faster: they start where their own training left them), constant,
  batches of ``finetune_batch_size``;
- the loss is each head's sample-weighted cross-entropy (the same class weights as the heads' training),
  averaged over the heads: they stay an ensemble, not one wide head;
- dropout as the heads trained (half of ``dropout`` on the pooled features, ``dropout`` on the hidden layer).

After every epoch the heads' averaged logits on the validation windows get their unknown bias
(`train_whisper.calibrated`, at ``threshold`` for ``unknown_accepted_target``) and the epoch with the best
calibrated speaker-balanced accuracy is kept; epoch 0, the frozen encoder, competes too, so fine-tuning
never ships a model that validates worse than the frozen one.

Then the kept tail and heads move back towards their weights before fine-tuning: each becomes
``finetune_keep`` (0.7) of the kept epoch's value and the rest of the value before (WiSE-FT, Wortsman et al.,
2022), and the unknown bias is chosen again on the same validation windows. On the validation streams this
gave 0.9 (pieces) and 1.8 (continuous noise) points more recall at equal false movements (docs/MODEL.md,
"Session 13").

Measured (docs/MODEL.md, "Five heads on one fine-tuned block"; speaker-balanced at 0.7, the shipped two
blocks): validation clean + noisy 97.0 % / 0.8 % unknown accepted against 94.6 % / 0.9 % frozen; test
95.2 % / 2.1 % against 91.9 % / 1.7 %; the Speech Commands test speakers 93.8 % against 89.3 %.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from handd.learn import encoder

if TYPE_CHECKING:
    from handd.learn.train_whisper import DenseHead, EncodedSet, WhisperTrainSettings


@dataclass
class Tuned:
    """What fine-tuning kept: the encoder with its tuned tail, the heads, the unknown bias, and why."""

    weights: encoder.EncoderWeights
    heads: list[DenseHead]
    unknown_bias: float
    epoch: int
    """The epoch kept (0: the frozen encoder and the heads as they came)."""
    history: list[dict[str, float]]
    """Per epoch (0 first): loss (none for 0), calibrated validation accuracy and unknown accepted, bias."""
    tuned: list[str]
    """The encoder variables fine-tuning changed (`encoder.tail_variables`)."""
    interpolated: dict[str, float] | None = None
    """With ``finetune_keep`` below 1: that share, the bias chosen again and its validation figures."""


def finetune(
    weights: encoder.EncoderWeights,
    train: EncodedSet,
    sample_weights: npt.NDArray[np.float32],
    val: EncodedSet,
    heads: Sequence[DenseHead],
    settings: WhisperTrainSettings,
) -> Tuned:
    """Fine-tune the last ``settings.finetune_blocks`` blocks, ln_post and the mean+max ``heads`` on
    ``train`` (its x: the (n, steps, width) input of those blocks), choosing the epoch and the unknown bias
    on ``val`` (the same kind of input); see the module's docstring."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf

    from handd.learn import train_whisper
    from handd.learn.train import progress as progress_bar

    start = weights.layers - settings.finetune_blocks
    names = encoder.tail_variables(weights, start)
    tf.keras.utils.set_random_seed(settings.seed)
    encoder_vars = {n: tf.Variable(weights.variables[n], name=n.replace("/", "_")) for n in names}
    tail = encoder.TailGraph(encoder_vars, weights.heads, int(train.x.shape[1]), start, weights.layers)
    head_vars = [[tf.Variable(np.asarray(a, np.float32)) for a in (h.w1, h.b1, h.w2, h.b2)] for h in heads]
    keep_in, keep = 1 - settings.dropout / 2, 1 - settings.dropout

    def all_logits(x: Any, training: bool) -> list[Any]:
        encoded = tail(x)
        pooled = tf.concat([tf.reduce_mean(encoded, 1), tf.reduce_max(encoded, 1)], -1)
        out = []
        for w1, b1, w2, b2 in head_vars:
            h = tf.nn.dropout(pooled, 1 - keep_in) if training else pooled
            h = tf.nn.relu(h @ w1 + b1)
            if training:
                h = tf.nn.dropout(h, 1 - keep)
            out.append(h @ w2 + b2)
        return out

    block_opt = tf.keras.optimizers.Adam(settings.finetune_learning_rate)
    head_opt = tf.keras.optimizers.Adam(settings.finetune_head_learning_rate)
    block_list = list(encoder_vars.values())
    head_list = [v for four in head_vars for v in four]

    @tf.function(reduce_retracing=True)  # type: ignore[untyped-decorator, misc, unused-ignore]
    def step(x: Any, y: Any, w: Any) -> Any:
        with tf.GradientTape() as tape:
            losses = [
                tf.reduce_sum(w * tf.nn.sparse_softmax_cross_entropy_with_logits(y, z))
                for z in all_logits(x, True)
            ]
            loss = tf.add_n(losses) / tf.cast(tf.shape(x)[0], tf.float32) / len(head_vars)
        grads = tape.gradient(loss, block_list + head_list)
        block_opt.apply_gradients(zip(grads[: len(block_list)], block_list, strict=True))
        head_opt.apply_gradients(zip(grads[len(block_list) :], head_list, strict=True))
        return loss

    @tf.function(reduce_retracing=True)  # type: ignore[untyped-decorator, misc, unused-ignore]
    def infer(x: Any) -> Any:
        return tf.add_n(all_logits(x, False)) / len(head_vars)

    def val_logits() -> npt.NDArray[np.float32]:
        return np.concatenate(
            [
                infer(tf.constant(np.asarray(val.x[i : i + 256], np.float32))).numpy()
                for i in range(0, len(val.y), 256)
            ]
        )

    def snapshot() -> tuple[dict[str, npt.NDArray[np.float32]], list[DenseHead]]:
        tuned = {n: np.asarray(v.numpy(), np.float32) for n, v in encoder_vars.items()}
        heads = []
        for four in head_vars:
            w1, b1, w2, b2 = (np.asarray(v.numpy(), np.float32) for v in four)
            heads.append(train_whisper.DenseHead(w1, b1, w2, b2))
        return tuned, heads

    history: list[dict[str, float]] = []
    best: tuple[Any, ...] | None = None
    kept: tuple[int, float, dict[str, npt.NDArray[np.float32]], list[DenseHead]] | None = None

    def judge(epoch: int, loss: float | None) -> None:
        nonlocal best, kept
        probs = train_whisper._softmax(val_logits())
        bias, scores = train_whisper.calibrated(
            probs, val, settings.threshold, settings.unknown_accepted_target
        )
        accuracy, accepted = scores["balanced_accuracy"], scores["unknown_accepted"]
        reached = accepted <= settings.unknown_accepted_target
        key = (reached, accuracy if reached else -accepted)
        row = {"epoch": epoch, "balanced_accuracy": accuracy, "unknown_accepted": accepted, "bias": bias}
        if loss is not None:
            row["loss"] = loss
        history.append(row)
        marker = ""
        if best is None or key > best:
            best, marker = key, " *"
            kept = (epoch, bias, *snapshot())
        print(
            f"fine-tuning epoch {epoch}/{settings.finetune_epochs}"
            + (f"  loss {loss:.4f}" if loss is not None else "  (the frozen encoder)")
            + f"; validation at {settings.threshold:g} with bias {bias:.2f}: speaker-balanced"
            f" {accuracy:.4f} / unknown accepted {accepted:.4f}{marker}",
            flush=True,
        )

    started = time.monotonic()
    judge(0, None)
    rng = np.random.default_rng([settings.seed, 37])
    size = settings.finetune_batch_size
    for epoch in range(1, settings.finetune_epochs + 1):
        if (time.monotonic() - started) / 60 > settings.max_minutes:
            print(f"time box: fine-tuning stops after {settings.max_minutes} minutes", flush=True)
            break
        order = rng.permutation(len(train.y))
        losses: list[float] = []
        progress = progress_bar(
            int(np.ceil(len(order) / size)), f"batches of fine-tuning epoch {epoch}", "batch"
        )
        for begin in range(0, len(order), size):
            batch = np.sort(order[begin : begin + size])  # sorted: reads a memory map in order
            losses.append(
                float(
                    step(
                        tf.constant(np.asarray(train.x[batch], np.float32)),
                        tf.constant(train.y[batch]),
                        tf.constant(sample_weights[batch]),
                    )
                )
            )
            progress(len(losses))
        progress(None)
        judge(epoch, float(np.mean(losses)))
    assert kept is not None
    epoch, bias, tuned, tuned_heads = kept
    print(f"fine-tuning: kept epoch {epoch} (unknown bias {bias:.2f})", flush=True)
    interpolated = None
    keep = settings.finetune_keep
    if epoch and keep < 1.0:
        # WiSE-FT (Wortsman et al., 2022): the weights a share ``keep`` of the way from those before
        # fine-tuning to the fine-tuned ones, the bias chosen again on the same validation windows.
        tuned = {n: (keep * tuned[n] + (1 - keep) * weights.variables[n]).astype(np.float32) for n in names}
        tuned_heads = [
            _between(before, after, keep) for before, after in zip(heads, tuned_heads, strict=True)
        ]
        for n, variable in encoder_vars.items():
            variable.assign(tuned[n])
        for four, head in zip(head_vars, tuned_heads, strict=True):
            for variable, value in zip(four, (head.w1, head.b1, head.w2, head.b2), strict=True):
                variable.assign(value)
        probs = train_whisper._softmax(val_logits())
        bias, scores = train_whisper.calibrated(
            probs, val, settings.threshold, settings.unknown_accepted_target
        )
        interpolated = {"keep": keep, "bias": bias, **scores}
        print(
            f"fine-tuning: {100 * keep:g} % of the way to epoch {epoch}; validation at {settings.threshold:g}"
            f" with bias {bias:.2f}: speaker-balanced {scores['balanced_accuracy']:.4f} / unknown accepted"
            f" {scores['unknown_accepted']:.4f}",
            flush=True,
        )
    return Tuned(
        encoder.EncoderWeights({**weights.variables, **tuned}, weights.heads),
        tuned_heads,
        bias,
        epoch,
        history,
        names,
        interpolated,
    )


def _between(before: DenseHead, after: DenseHead, keep: float) -> DenseHead:
    """The head a share ``keep`` of the way from ``before`` to ``after``."""
    from handd.learn import train_whisper

    old, new = (before.w1, before.b1, before.w2, before.b2), (after.w1, after.b1, after.w2, after.b2)
    w1, b1, w2, b2 = ((keep * b + (1 - keep) * a).astype(np.float32) for a, b in zip(old, new, strict=True))
    return train_whisper.DenseHead(w1, b1, w2, b2)
