"""`handd train --arch whisper`: a head on the pretrained Whisper tiny.en encoder, one TFLite graph.

1. `handd.learn.data` splits DATA by speaker; `handd.learn.synth` adds synthetic speech (and extra clips of
   the near-words, "often", "of", "won", ...) to train only.
2. The encoder is converted once (`handd.learn.encoder`, float32) and every window's encoder output
   (75 steps x 384) is computed once, in 2 processes, and cached under ``--cache`` keyed by everything that
   decides it. Training windows: ``copies`` augmented 1.5 s windows per clip (`RoomAugmenter`: speed,
   pitch, simulated rooms, background recordings and babble at 0-30 dB, band-limiting, level) and hard
   negatives labelled ``unknown``: background alone, and half-words (the word cut at the window's edge).
   Validation and test: each clip's clean 1.5 s window and the same window over the background noise at
   5-30 dB SNR (`augment.noisy_window`).
3. The head (mean and max over time, dense, dropout, dense) trains on the cached features in minutes; the
   epoch and the unknown bias are chosen on the validation speakers, speaker-balanced (each speaker weighs
   the same within a class), at the daemon's threshold. ``pooling`` attention replaces the mean by a
   learned softmax weighting of the steps (`AttentionPooling`), trained with the head on the steps;
   ``pooling`` conv adds the mean and max of a small temporal convolution over the steps (`ConvPooling`).
4. Encoder and head are converted into one TFLite graph with two outputs (scores and the pooled encoder
   features, the embedding); the sidecar carries the feature (Whisper's log-mel, 1.5 s), provenance (the
   wheel and the sha256 of its weights file), licence, metrics per split and per source.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from handd import __version__
from handd.errors import AudioError, TrainingError, noting_step
from handd.learn import data, encoder, evaluate, synth
from handd.learn.augment import NOISY_SNR_DB, RoomAugmenter, RoomAugmentSettings, noisy_window
from handd.learn.data import Clip
from handd.learn.synth import ignore_interrupt
from handd.learn.train import (
    os_error_line,
    progress,
    remaining,
    require_labels,
    staged,
    synthesized,
    writable_folder,
    write_sidecar,
)
from handd.listen import features, wavfile
from handd.listen.classifier import LABELS, SIDECAR_FORMAT, Classifier, sha256_of
from handd.settings import setting

if TYPE_CHECKING:
    from handd.learn import finetune

NEAR_WORDS: tuple[str, ...] = ("often", "of", "won", "to", "tree", "for", "fife", "hero", "own")
"""Words that sound like a command (issue 14): synthesized again, ``near_word_clips`` each."""
PARAMS = features.WHISPER
CACHE_VERSION = "whisper-v2"


@dataclass(frozen=True)
class WhisperTrainSettings:
    """One training run of the encoder model's head."""

    epochs: int = setting(40, "most epochs over the cached features", min=1)
    batch_size: int = setting(256, "windows per step", min=1)
    learning_rate: float = setting(1e-3, "Adam's initial step size (cosine-decayed)", min=0)
    hidden: int = setting(256, "units of the head's hidden layer", min=1)
    dropout: float = setting(0.3, "dropout before and after the hidden layer", min=0, max=0.9)
    copies: int = setting(3, "augmented windows per training clip", min=1)
    noise_windows: int = setting(600, "background-only training windows (unknown)", min=0)
    half_word_windows: int = setting(800, "half-word training windows (unknown)", min=0)
    near_word_clips: int = setting(20, "extra synthetic clips per near-word", min=0)
    rare_word_below: int = setting(
        40, "an other word the real training speakers say fewer times than this is a rare word", min=1
    )
    rare_word_clips: int = setting(0, "extra synthetic clips of each rare other word (`rare_words`)", min=0)
    rare_word_copies: int = setting(
        0, "extra augmented windows of each real training clip of a rare other word", min=0
    )
    seed: int = setting(0, "fixes the split, the augmentation, the weights and the batch order")
    synth: bool = setting(True, "add synthesized speech to the training set")
    processes: int = setting(2, "feature workers", min=1)
    quantization: str = setting("float32", "float32, float16 or dynamic_int8 (weights)")
    threshold: float = setting(0.7, "the daemon's decision threshold, at which the unknown bias is chosen")
    unknown_accepted_target: float = setting(
        0.01, "validation unknown accepted (speaker-balanced, at threshold) the unknown bias aims at", min=0
    )
    max_minutes: float = setting(60.0, "stop training after this many minutes (wall clock)", min=0)
    heads: int = setting(5, "heads (seeds seed, seed + 1, ...), one process each; logits averaged", min=1)
    calibrate_on: str = setting(
        "clean+noisy",
        "validation windows the epoch and the unknown bias are chosen on: clean, clean+noisy, or"
        " clean+noisy+placed (one more augmented window per validation clip, placed as the trigger places a"
        " word)",
    )
    mixup: float = setting(0.0, "Beta(mixup, mixup) mixing of training pairs (0: none)", min=0)
    unknown_weight: float = setting(1.0, "extra weight of the unknown (negative) training windows", min=0)
    placed_copies: int = setting(
        0,
        "augmented windows per training clip placed as the trigger places a word (its end at the window's"
        " end minus a lag drawn from the augmentation's trigger_end_lag_s), besides the centred `copies`",
        min=0,
    )
    placed_half_word_windows: int = setting(
        0, "half-word training windows (unknown) placed the same way, besides the edge-placed ones", min=0
    )
    pooling: str = setting(
        "mean+max",
        "how a head pools the encoder's steps: mean+max, or attention (each head's own softmax weights over"
        " the steps, from a small scoring layer: the weighted mean beside the max), or attention+mean (the"
        " weighted mean beside the mean and the max), or conv (the mean and max over time of a temporal"
        " convolution of the steps, beside the encoder's own mean and max)",
    )
    attention_hidden: int = setting(64, "units of the attention pooling's scoring layer", min=1)
    conv_channels: int = setting(64, "output channels of the conv pooling's temporal convolution", min=1)
    conv_kernel: int = setting(3, "steps the conv pooling's temporal convolution spans", min=1)
    finetune_epochs: int = setting(
        2,
        "epochs of training the encoder's last blocks and ln_post with the heads, after the heads"
        " (`handd.learn.finetune`; the best epoch on validation kept, the frozen one included; 0: frozen)",
        min=0,
    )
    finetune_blocks: int = setting(2, "how many of the encoder's last blocks fine-tuning trains", min=1)
    finetune_learning_rate: float = setting(2e-5, "Adam's step size for the encoder's variables", min=0)
    finetune_head_learning_rate: float = setting(
        2e-4, "Adam's step size for the heads while fine-tuning", min=0
    )
    finetune_batch_size: int = setting(64, "windows per fine-tuning step", min=1)
    finetune_keep: float = setting(
        0.7,
        "how far the shipped encoder tail and heads go from their weights before fine-tuning to the epoch"
        " kept (WiSE-FT; 1: the fine-tuned weights; the unknown bias is chosen again; docs/MODEL.md,"
        ' "Session 13")',
        min=0,
        max=1,
    )


@dataclass
class EncodedSet:
    """Encoder outputs of a set of windows, with what they are."""

    x: npt.NDArray[np.float16]
    """(n, steps, width) encoder outputs."""
    y: npt.NDArray[np.int64]
    sources: list[str]
    speakers: list[str]
    mels: npt.NDArray[np.float32] | None = None
    """(n, n_mels, frames) log-mel inputs (validation and test only: to score the exported model)."""


Mode = Literal["augmented", "clean", "noisy", "noise_only", "half_word", "placed", "placed_half_word"]
PLACED_MODES: tuple[Mode, ...] = ("placed", "placed_half_word")
"""Windows placed as the trigger places them (`RoomAugmenter`'s ``placed``)."""
CALIBRATE_ON: dict[str, tuple[str, ...]] = {
    "clean": ("val",),
    "clean+noisy": ("val", "val noisy"),
    "clean+noisy+placed": ("val", "val noisy", "val placed"),
}
"""`WhisperTrainSettings.calibrate_on`: the validation sets each choice decides on (those the data has)."""
POOLINGS: tuple[str, ...] = ("mean+max", "attention", "attention+mean", "conv")
"""`WhisperTrainSettings.pooling`: mean+max pools once before training; attention (weighted mean and max),
attention+mean (weighted mean, mean and max) and conv (mean and max, and those of a temporal convolution)
train on the steps."""


def main(args: Any) -> int:
    settings = WhisperTrainSettings(
        seed=args.seed,
        synth=args.synth == "on",
        max_minutes=args.max_minutes,
        quantization=getattr(args, "quantization", None) or "float32",
        placed_copies=getattr(args, "placed_copies", None) or 0,
        placed_half_word_windows=getattr(args, "placed_half_words", None) or 0,
        pooling=getattr(args, "pooling", None) or "mean+max",
        **({"epochs": args.epochs} if args.epochs else {}),
        **(
            {"finetune_epochs": args.finetune_epochs}
            if getattr(args, "finetune_epochs", None) is not None
            else {}
        ),
    )
    try:
        run(args.data, args.out, settings, Path(args.cache), args.report)
    except TrainingError as error:
        print(f"handd train: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"handd train: {os_error_line(error)}", file=sys.stderr)
        return 1
    return 0


def run(
    data_dir: Path,
    out: Path,
    settings: WhisperTrainSettings,
    cache: Path,
    report_dir: Path | None = None,
    augment_settings: RoomAugmentSettings | None = None,
    synth_settings: synth.SynthSettings | None = None,
    weights_path: Path | None = None,
) -> dict[str, Any]:
    """Train the head, export encoder + head, evaluate; writes ``out``, its sidecar and the report.
    ``weights_path`` replaces the wheel's model.bin (tests: a tiny random encoder)."""
    started = time.monotonic()
    if settings.quantization not in encoder.QUANTIZATIONS:
        raise TrainingError(f"quantization {settings.quantization!r} is not one of {encoder.QUANTIZATIONS}")
    if settings.pooling not in POOLINGS:
        raise TrainingError(f"pooling {settings.pooling!r} is not one of {POOLINGS}")
    if settings.calibrate_on not in CALIBRATE_ON:
        raise TrainingError(f"calibrate_on {settings.calibrate_on!r} is not one of {tuple(CALIBRATE_ON)}")
    if settings.finetune_epochs and settings.pooling != "mean+max":
        raise TrainingError(
            f"fine-tuning trains mean+max heads only, not {settings.pooling}: pass --finetune-epochs 0"
        )
    # The folder and the output first: a bad one is refused before the encoder is converted.
    dataset = data.load_folder(data_dir, settings.seed)
    require_labels(data_dir, dataset, None if settings.synth else dataset.select("train"))
    report_folder = report_dir or out.parent / f"{out.stem}-report"
    writable_folder(out.parent, "--out")
    writable_folder(report_folder, "--report")
    writable_folder(cache, "--cache")
    if weights_path is None:
        weights_path, provenance = encoder.weights_source()
    else:
        provenance = {
            "file": data.portable_path(weights_path),
            "sha256": sha256_of(weights_path),
            "licence": "test",
        }
    weights = encoder.EncoderWeights.from_ct2(encoder.read_ct2(weights_path))
    if settings.finetune_epochs and settings.finetune_blocks > weights.layers:
        raise TrainingError(
            f"finetune_blocks {settings.finetune_blocks}: the encoder has {weights.layers} blocks"
        )
    frames = PARAMS.shape[1]
    encoder_path = cache / "whisper" / f"encoder-{provenance['sha256'][:16]}-{frames}.tflite"
    if not encoder_path.is_file():
        print(f"converting the encoder to {encoder_path}", flush=True)
        encoder_path.parent.mkdir(parents=True, exist_ok=True)
        encoder_path.with_suffix(".part").write_bytes(encoder.convert(weights, frames, "float32"))
        encoder_path.with_suffix(".part").replace(encoder_path)

    train_clips = dataset.select("train")
    val_clips, test_clips = dataset.select("val"), dataset.select("test")
    if not val_clips:
        raise TrainingError(f"{data_dir}: no validation speakers (need a source with 3 or more speakers)")
    try:
        noise = [wavfile.read(path) for path in dataset.noise]
    except AudioError as error:
        raise TrainingError(f"background noise: {error}") from error
    rng = np.random.default_rng([settings.seed, 11])
    unknown_train = [c for c in train_clips if c.label == "unknown"]
    talkers = [
        wavfile.read(unknown_train[int(i)].path)
        for i in rng.choice(len(unknown_train), size=min(300, len(unknown_train)), replace=False)
    ]
    augment_cfg = augment_settings or RoomAugmentSettings(window_samples=PARAMS.window_samples)
    from handd.learn.augment import simulated_room_impulses

    impulses = simulated_room_impulses(augment_cfg.rooms, settings.seed)
    augmenter = RoomAugmenter(augment_cfg, noise, talkers, impulses)
    noise_anchor = Clip(Path(data_dir), "unknown", "(background)", "background", "background", "train")

    context = _Context(encoder_path, augmenter, settings.seed, settings.processes)
    # Real speech first (validation, test, training), then the synthetic clips: one cache file each.
    sets: dict[str, EncodedSet] = {}
    recipes: dict[str, tuple[Sequence[Clip], Mode, int]] = {}

    def encode(name: str, clips: Sequence[Clip], mode: Mode, copies: int, keep_mels: bool = False) -> None:
        recipes[name] = (clips, mode, copies)
        sets[name] = encoded_set(clips, mode, copies, cache, context, augment_cfg, keep_mels)

    for name, clips in (("val", val_clips), ("test", test_clips)):
        encode(name, clips, "clean", 1, keep_mels=True)
        if noise:
            encode(f"{name} noisy", clips, "noisy", 1, keep_mels=True)
    if settings.calibrate_on == "clean+noisy+placed":
        encode("val placed", val_clips, "placed", 1)
    print(f"encoder features: {len(train_clips)} real training clips x {settings.copies}", flush=True)
    encode("train", train_clips, "augmented", settings.copies)
    if settings.placed_copies:
        print(f"encoder features: {len(train_clips)} real training clips x {settings.placed_copies}, placed")
        encode("train placed", train_clips, "placed", settings.placed_copies)
    encode("noise_only", [noise_anchor] * settings.noise_windows, "noise_only", 1)
    synthetic: list[Clip] = []
    if settings.synth:
        synth_cfg = synth_settings or synth.SynthSettings(seed=settings.seed)
        print(f"synthetic speech under {cache / 'synth'} (made once, reused by later runs)", flush=True)
        synthetic = synthesized(cache / "synth", synth_cfg)
        if settings.near_word_clips:
            near = synth.SynthSettings(
                per_command=0,
                per_unknown=settings.near_word_clips,
                seed=synth_cfg.seed + 1,
                processes=synth_cfg.processes,
                engines=synth_cfg.engines,
                shares=synth_cfg.shares,
            )
            synthetic += synthesized(cache / "synth", near, words=NEAR_WORDS)
    if settings.synth:
        require_labels(data_dir, dataset, train_clips + synthetic)
    if synthetic:
        print(f"encoder features: {len(synthetic)} synthetic training clips x {settings.copies}", flush=True)
        encode("synthetic", synthetic, "augmented", settings.copies)
        if settings.placed_copies:
            encode("synthetic placed", synthetic, "placed", settings.placed_copies)
    rare = rare_words(train_clips, settings.rare_word_below)
    if rare and (settings.rare_word_clips or settings.rare_word_copies):
        print(f"rare other words (fewer than {settings.rare_word_below} real clips): {', '.join(rare)}")
    if rare and settings.synth and settings.rare_word_clips:
        rare_cfg = synth_settings or synth.SynthSettings(seed=settings.seed)
        extra = synthesized(
            cache / "synth",
            replace(rare_cfg, per_command=0, per_unknown=settings.rare_word_clips, seed=rare_cfg.seed + 2),
            words=rare,
        )
        print(f"encoder features: {len(extra)} synthetic clips of rare words x {settings.copies}", flush=True)
        encode("synthetic rare", extra, "augmented", settings.copies)
        synthetic += extra
    if rare and settings.rare_word_copies:
        rare_clips = [c for c in train_clips if c.label == "unknown" and c.word in rare]
        if rare_clips:
            print(
                f"encoder features: {len(rare_clips)} real clips of rare words x {settings.rare_word_copies}"
            )
            encode("train rare", rare_clips, "augmented", settings.rare_word_copies)
    commands = [c for c in train_clips + synthetic if c.label != "unknown"]
    negatives_from = [commands[int(i)] for i in rng.integers(0, len(commands), settings.half_word_windows)]
    print(f"encoder features: {len(negatives_from)} half-word windows", flush=True)
    encode("half_word", negatives_from, "half_word", 1)
    if settings.placed_half_word_windows:
        placed_from = [
            commands[int(i)] for i in rng.integers(0, len(commands), settings.placed_half_word_windows)
        ]
        print(f"encoder features: {len(placed_from)} half-word windows, placed", flush=True)
        encode("placed_half_word", placed_from, "placed_half_word", 1)
    print(f"encoder features ready in {(time.monotonic() - started) / 60:.1f} min", flush=True)
    training = (
        "train",
        "train placed",
        "synthetic",
        "synthetic placed",
        "synthetic rare",
        "train rare",
        "noise_only",
        "half_word",
        "placed_half_word",
    )
    train_set = _concat([sets[k] for k in training if k in sets])

    chosen_on = [k for k in CALIBRATE_ON[settings.calibrate_on] if k in sets]
    choose_on = _concat([sets[k] for k in chosen_on])
    head, history, unknown_bias, heads = fit_head(train_set, choose_on, settings, time.monotonic())
    tuned = None
    if settings.finetune_epochs:
        tuned = _finetuned(
            weights,
            provenance,
            heads,
            [[recipes[k] for k in training if k in recipes], [recipes[k] for k in chosen_on]],
            settings,
            cache,
            context,
            augment_cfg,
        )
        weights, unknown_bias = tuned.weights, tuned.unknown_bias
        head = build_head(train_set.x.shape[1], train_set.x.shape[2], settings.hidden, len(tuned.heads))
        set_head_weights(head, tuned.heads, unknown_bias)
    blob = encoder.convert(weights, frames, settings.quantization, head=head)  # type: ignore[arg-type]
    # Built in a hidden folder beside --out (`train.staged`), moved into place once the report is written.
    writing = f"writing {out}, its sidecar and the report {report_folder}"
    with noting_step(writing), staged(out) as built:
        built.write_bytes(blob)
        sidecar = _sidecar(
            built, settings, augment_cfg, provenance, dataset, synthetic, train_set, unknown_bias, tuned
        )
        sidecar["training"]["epochs_run"] = len(history["loss"])
        write_sidecar(built, sidecar)
        Classifier.load(built)  # refuses a model its sidecar disagrees with, before the scoring

        report = evaluate.Report(title=f"whisper ({out.name})")
        metrics: dict[str, Any] = {}
        for name in ("val", "test", "val noisy", "test noisy"):
            if name not in sets or not len(sets[name].y):
                continue
            chosen = sets[name]
            assert chosen.mels is not None
            probs = _scores_of(built, chosen.mels, settings.processes)
            result = report.add(
                name, f"tflite {settings.quantization}", chosen.y, probs, chosen.sources, chosen.speakers
            )
            metrics[name] = {
                "clips": result.metrics,
                "speaker_balanced": {rule: people.to_dict() for rule, people in result.people.items()},
            }
        sidecar["metrics"] = metrics
        sidecar["training"]["minutes"] = round((time.monotonic() - started) / 60, 1)
        write_sidecar(built, sidecar)
        report.history = history
        if tuned is not None:
            report.notes = finetune_notes(sidecar["finetune"], settings)
        text = report.write(report_folder)
        print(text, flush=True)
    print(f"handd train: {out} in {sidecar['training']['minutes']} min", flush=True)
    return sidecar


def _finetuned(
    weights: encoder.EncoderWeights,
    provenance: dict[str, Any],
    heads: list[DenseHead],
    recipes: list[list[tuple[Sequence[Clip], Mode, int]]],
    settings: WhisperTrainSettings,
    cache: Path,
    context: _Context,
    augment_cfg: RoomAugmentSettings,
) -> finetune.Tuned:
    """`finetune.finetune` of the last blocks on their cached input: the same windows as the training and
    validation sets (``recipes``: the training sets', then the validation sets'), through the blocks before
    (`encoder.convert` with ``upto``, its own cache entries)."""
    from handd.learn import finetune  # TensorFlow: imported when fine-tuning runs

    start = weights.layers - settings.finetune_blocks
    frames = PARAMS.shape[1]
    path = cache / "whisper" / f"encoder-{provenance['sha256'][:16]}-{frames}-upto{start}.tflite"
    if not path.is_file():
        print(f"converting the encoder up to block {start + 1} to {path}", flush=True)
        path.with_suffix(".part").write_bytes(encoder.convert(weights, frames, "float32", upto=start))
        path.with_suffix(".part").replace(path)
    upto = _Context(path, context.augmenter, context.seed, context.processes)
    print(f"fine-tuning: the input of block {start + 1} for the same windows (cached)", flush=True)
    train, val = (
        _concat([encoded_set(clips, mode, copies, cache, upto, augment_cfg) for clips, mode, copies in part])
        for part in recipes
    )
    return finetune.finetune(weights, train, _sample_weights(train.y, settings), val, heads, settings)


_SCORER: Classifier | None = None


def _score_chunk(mels: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    assert _SCORER is not None
    return np.stack([_SCORER.scores(m.astype(np.float32)) for m in mels]).astype(np.float32)


def _scores_of(model_path: Path, mels: npt.NDArray[np.float32], processes: int) -> npt.NDArray[np.float32]:
    """The exported model's scores of ``mels`` through LiteRT (one thread each, ``processes`` of them)."""
    global _SCORER
    chunks = np.array_split(mels, max(1, min(processes, len(mels) // 50)))
    _SCORER = Classifier.load(model_path)
    try:
        if len(chunks) == 1:
            return _score_chunk(mels)
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(len(chunks), ignore_interrupt) as pool:
            return np.concatenate(pool.map(_score_chunk, chunks, chunksize=1))
    finally:
        _SCORER = None


# ---------------------------------------------------------------------------------------------- features


@dataclass
class _Context:
    encoder_path: Path
    augmenter: RoomAugmenter
    seed: int
    processes: int


_WORKER: _Context | None = None
_INTERPRETER: Any = None


def rare_words(clips: Sequence[Clip], below: int) -> tuple[str, ...]:
    """The other Speech Commands words that ``clips`` (the real training clips) hold fewer than ``below``
    times: "forward", "wow", "bird"... are 4-14 clips each against 130-280 for "up" or "left", and most of
    the other words the validation streams hear as a command are among them."""
    said = Counter(clip.word for clip in clips if clip.label == "unknown")
    return tuple(w for w in data.SPEECH_COMMANDS_WORDS if data.label_of(w) == "unknown" and said[w] < below)


def encoded_set(
    clips: Sequence[Clip],
    mode: Mode,
    copies: int,
    cache: Path,
    context: _Context,
    augment_cfg: RoomAugmentSettings,
    keep_mels: bool = False,
) -> EncodedSet:
    """Encoder outputs of ``clips``' windows (``copies`` each), cached on disk."""
    key = _cache_key(clips, mode, copies, context, augment_cfg)
    path = cache / "whisper" / f"{mode}-{key}.npz"
    sources = [clip.source for clip in clips for _ in range(copies)]
    speakers = [clip.speaker for clip in clips for _ in range(copies)]
    y = np.repeat(np.array([LABELS.index(clip.label) for clip in clips], np.int64), copies)
    if path.is_file():
        stored = np.load(path)
        return EncodedSet(stored["x"], y, sources, speakers, stored["mels"] if keep_mels else None)
    global _WORKER
    _WORKER = context
    jobs = [(i, clip.path, mode, copies) for i, clip in enumerate(clips)]
    steps = (PARAMS.shape[1] - 1) // 2 + 1
    x: npt.NDArray[np.float16] | None = None
    mels = np.zeros(
        (len(jobs) * copies, *PARAMS.shape) if keep_mels else (len(jobs) * copies, 1, 1), np.float32
    )
    update = progress(len(jobs), f"{mode} windows")
    if len(jobs) > 50 and context.processes > 1:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(context.processes, ignore_interrupt) as pool:
            results = pool.imap(_encode_job, jobs, chunksize=16)
            for i, (block, mel) in enumerate(results):
                if x is None:
                    x = np.zeros((len(jobs) * copies, steps, block.shape[-1]), np.float16)
                x[i * copies : (i + 1) * copies] = block
                if keep_mels:
                    mels[i * copies : (i + 1) * copies] = mel
                update(i + 1)
    else:
        for i, job in enumerate(jobs):
            block, mel = _encode_job(job)
            if x is None:
                x = np.zeros((len(jobs) * copies, steps, block.shape[-1]), np.float16)
            x[i * copies : (i + 1) * copies] = block
            if keep_mels:
                mels[i * copies : (i + 1) * copies] = mel
            update(i + 1)
    update(None)
    if x is None:
        x = np.zeros((0, steps, 1), np.float16)
    path.parent.mkdir(parents=True, exist_ok=True)
    stored_mels = mels if keep_mels else np.zeros((0, 1, 1), np.float32)
    np.savez(path.with_suffix(".part.npz"), x=x, mels=stored_mels)
    path.with_suffix(".part.npz").replace(path)
    return EncodedSet(x, y, sources, speakers, mels if keep_mels else None)


def _encode_job(job: tuple[int, Path, Mode, int]) -> tuple[npt.NDArray[np.float16], npt.NDArray[np.float32]]:
    global _INTERPRETER
    index, path, mode, copies = job
    assert _WORKER is not None
    context = _WORKER
    if _INTERPRETER is None:
        from handd.listen.classifier import make_interpreter

        _INTERPRETER = make_interpreter(context.encoder_path, threads=1)
    interpreter = _INTERPRETER
    rng = np.random.default_rng([context.seed, index, _MODE_SEED[mode]])
    samples = np.zeros(1)
    if mode != "noise_only":
        try:
            samples = wavfile.read(path)
        except AudioError as error:
            raise TrainingError(str(error)) from error
    window_samples = context.augmenter.settings.window_samples
    outs, mels = [], []
    for _ in range(copies):
        if mode in ("augmented", "placed"):
            window = context.augmenter(samples, rng, placed=mode == "placed")
        elif mode == "noise_only":
            window = context.augmenter.noise_only(rng)
        elif mode in ("half_word", "placed_half_word"):
            window = context.augmenter.half_word(samples, rng, placed=mode == "placed_half_word")
        elif mode == "noisy":
            window = noisy_window(
                wavfile.one_second(samples, window_samples), context.augmenter.noise, context.seed, index
            )
        else:
            window = wavfile.one_second(samples, window_samples)
        mel = features.compute(window, PARAMS)
        inp = interpreter.get_input_details()[0]
        interpreter.set_tensor(inp["index"], mel[None])
        interpreter.invoke()
        out = interpreter.get_tensor(interpreter.get_output_details()[0]["index"])[0]
        outs.append(out.astype(np.float16))
        mels.append(mel)
    return np.stack(outs), np.stack(mels)


_MODE_SEED: dict[str, int] = {
    "augmented": 0, "clean": 1, "noisy": 2, "noise_only": 3, "half_word": 4,
    "placed": 5, "placed_half_word": 6,
}  # fmt: skip


def _cache_key(
    clips: Sequence[Clip], mode: Mode, copies: int, context: _Context, augment_cfg: RoomAugmentSettings
) -> str:
    digest = hashlib.sha1()
    decided_by: dict[str, Any] = {"mode": mode, "copies": copies, "seed": context.seed}
    if mode in ("augmented", "noise_only", "half_word", *PLACED_MODES):
        decided_by["augment"] = asdict(augment_cfg)
        if mode not in PLACED_MODES:  # the placement decides only placed windows: the others keep their key
            del decided_by["augment"]["trigger_end_lag_s"]
    if mode == "noisy":
        decided_by["noisy_snr_db"] = list(NOISY_SNR_DB)
    digest.update(
        json.dumps(
            [PARAMS.to_dict(), decided_by, context.encoder_path.name, CACHE_VERSION], sort_keys=True
        ).encode()
    )
    # By content, not by path or mtime: a copy of the data folder, or the same folder named from another
    # directory, reuses the features (35 minutes of extraction from nothing).
    for clip in clips:
        content = hashlib.sha1(clip.path.read_bytes()).hexdigest() if clip.path.is_file() else "-"
        digest.update(f"{clip.path.name}|{content}|{clip.label}\n".encode())
    return digest.hexdigest()[:20]


def _concat(sets: Sequence[EncodedSet]) -> EncodedSet:
    return EncodedSet(
        np.concatenate([s.x for s in sets if len(s.y)]),
        np.concatenate([s.y for s in sets]),
        [src for s in sets for src in s.sources],
        [spk for s in sets for spk in s.speakers],
    )


# -------------------------------------------------------------------------------------------------- head


def build_head(
    steps: int,
    width: int,
    hidden: int,
    heads: int = 1,
    pooling: str = "mean+max",
    attention_hidden: int = 64,
    conv_channels: int = 64,
    conv_kernel: int = 3,
) -> Any:
    """Encoder features (steps, width) -> pooling -> ``heads`` dense heads (hidden ReLU, logits) -> their
    logits averaged -> probabilities: what ships (training is `train_dense_head`). ``pooling`` mean+max is
    shared by the heads; attention is each head's own (`AttentionPooling`: layers ``attention_i`` and
    ``attention_score_i``) beside the shared max; conv each head's own convolution (`ConvPooling`: layer
    ``conv_i``) beside the shared mean+max."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import keras

    inputs = keras.Input((steps, width), name="encoded")
    maximum = keras.layers.GlobalMaxPooling1D()(inputs)
    mean_max = keras.layers.Concatenate(name="pool")([keras.layers.GlobalAveragePooling1D()(inputs), maximum])

    def pooled(i: int) -> Any:
        if pooling == "mean+max":
            return mean_max
        if pooling == "conv":
            conv = keras.layers.Conv1D(conv_channels, conv_kernel, activation="relu", name=f"conv_{i}")(
                inputs
            )
            over_time = [keras.layers.GlobalAveragePooling1D()(conv), keras.layers.GlobalMaxPooling1D()(conv)]
            return keras.layers.Concatenate(name=f"pool_{i}")([mean_max, *over_time])
        kept = [mean_max] if pooling == "attention+mean" else [maximum]
        scores = keras.layers.Dense(1, use_bias=False, name=f"attention_score_{i}")(
            keras.layers.Dense(attention_hidden, activation="tanh", name=f"attention_{i}")(inputs)
        )
        share = keras.layers.Softmax(axis=1, name=f"attention_weights_{i}")(scores)  # (steps, 1)
        weighted = keras.layers.Reshape((width,))(keras.layers.Dot(axes=1)([share, inputs]))
        return keras.layers.Concatenate(name=f"pool_{i}")([weighted, *kept])

    logits = [
        keras.layers.Dense(len(LABELS), name=f"logits_{i}")(
            keras.layers.Dense(hidden, activation="relu", name=f"hidden_{i}")(pooled(i))
        )
        for i in range(heads)
    ]
    averaged = keras.layers.Average(name="logits")(logits) if heads > 1 else logits[0]
    return keras.Model(inputs, keras.layers.Softmax(name="scores")(averaged), name="whisper_head")


@dataclass
class AttentionPooling:
    """Softmax weights over the steps, ``a_t = softmax_t(tanh(x_t @ w + b) @ v)``; pools (n, steps, width)
    encoder features into the weighted mean ``sum_t a_t x_t`` beside the max over time (2 x width, the size
    of mean+max), or with ``with_mean`` beside the mean and the max (3 x width). ``v`` starts at zero: equal
    weights, so a head starts as a mean+max head (or one that sees the mean twice)."""

    w: npt.NDArray[np.float32]
    b: npt.NDArray[np.float32]
    v: npt.NDArray[np.float32]
    with_mean: bool = False

    def weights(self, x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """(n, steps) attention weights of (n, steps, width) features; each row sums to 1."""
        return self._forward(x)[2]

    def __call__(self, x: npt.NDArray[Any], chunk: int = 500) -> npt.NDArray[np.float32]:
        """The pooled features (n, 2 x width) of float16 or float32 encoder features, a chunk at a time."""
        if not len(x):
            return np.zeros((0, (3 if self.with_mean else 2) * x.shape[-1]), np.float32)
        return np.concatenate(
            [self.forward(x[i : i + chunk].astype(np.float32))[0] for i in range(0, len(x), chunk)]
        )

    def _forward(
        self, x: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        tanh = np.tanh(x @ self.w + self.b)
        scores = tanh @ self.v
        share = np.exp(scores - scores.max(axis=1, keepdims=True))
        share /= share.sum(axis=1, keepdims=True)
        return x, tanh, share

    def forward(self, x: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.float32], Any]:
        """(pooled features, what `backward` needs) of float32 (n, steps, width) features."""
        saved = self._forward(x)
        share = saved[2]
        weighted = (share[:, None, :] @ x)[:, 0]
        kept = [x.mean(axis=1), x.max(axis=1)] if self.with_mean else [x.max(axis=1)]
        return np.concatenate([weighted, *kept], axis=1), saved

    def backward(
        self, d_pooled: npt.NDArray[np.float32], saved: Any
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Gradients (w, b, v) from the gradient of the pooled features (mean and max have no parameters)."""
        x, tanh, share = saved
        width, units = x.shape[2], tanh.shape[2]
        d_share = (x @ d_pooled[:, :width, None])[:, :, 0]
        d_scores = share * (d_share - np.sum(share * d_share, axis=1, keepdims=True))
        d_v = d_scores.reshape(-1) @ tanh.reshape(-1, units)
        d_pre = (d_scores[:, :, None] * self.v) * (1 - tanh * tanh)
        d_w = x.reshape(-1, width).T @ d_pre.reshape(-1, units)
        return d_w, d_pre.sum(axis=(0, 1)), d_v

    @property
    def size(self) -> int:
        """Pooled values per window."""
        return (3 if self.with_mean else 2) * int(self.w.shape[0])

    @property
    def parameters(self) -> list[npt.NDArray[np.float32]]:
        """The trained arrays, in `backward`'s order (updated in place)."""
        return [self.w, self.b, self.v]

    def copy(self) -> AttentionPooling:
        return AttentionPooling(self.w.copy(), self.b.copy(), self.v.copy(), self.with_mean)


@dataclass
class ConvPooling:
    """A temporal convolution over the steps, ``c_t = relu(sum_k x_(t+k) @ kernel[k] + b)`` (no padding:
    steps - kernel + 1 outputs of ``channels`` each), pooled by its mean and max over time beside the
    encoder's own mean and max: 2 x width + 2 x channels values, the first 2 x width of them mean+max.
    ``kernel`` is (kernel steps, width, channels), Keras' Conv1D layout."""

    kernel: npt.NDArray[np.float32]
    b: npt.NDArray[np.float32]

    def convolved(self, x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """(n, steps - kernel + 1, channels) ReLU outputs of (n, steps, width) float32 features."""
        span, width, channels = self.kernel.shape
        outputs = x.shape[1] - span + 1
        # One matmul against every tap's weights side by side, then the taps shifted and summed.
        taps = x @ self.kernel.transpose(1, 0, 2).reshape(width, span * channels)
        pre = self.b + sum(taps[:, k : k + outputs, k * channels : (k + 1) * channels] for k in range(span))
        return np.maximum(pre, 0)

    def __call__(self, x: npt.NDArray[Any], chunk: int = 500) -> npt.NDArray[np.float32]:
        """The pooled features of float16 or float32 encoder features, a chunk at a time."""
        if not len(x):
            return np.zeros((0, self.size), np.float32)
        return np.concatenate(
            [self.forward(x[i : i + chunk].astype(np.float32))[0] for i in range(0, len(x), chunk)]
        )

    def forward(self, x: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.float32], Any]:
        """(pooled features, what `backward` needs) of float32 (n, steps, width) features."""
        conv = self.convolved(x)
        pooled = np.concatenate([x.mean(axis=1), x.max(axis=1), conv.mean(axis=1), conv.max(axis=1)], axis=1)
        return pooled, (x, conv, conv.argmax(axis=1))

    def backward(
        self, d_pooled: npt.NDArray[np.float32], saved: Any
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Gradients (kernel, b) from the gradient of the pooled features (the encoder's mean and max have
        no parameters); the max's gradient goes to the step that gave it."""
        x, conv, at_max = saved
        span, width, channels = self.kernel.shape
        n, outputs, _ = conv.shape
        d_mean, d_max = d_pooled[:, 2 * width : 2 * width + channels], d_pooled[:, 2 * width + channels :]
        d_conv = np.repeat(d_mean[:, None, :] / outputs, outputs, axis=1)
        d_conv[np.arange(n)[:, None], at_max, np.arange(channels)[None, :]] += d_max
        d_pre = d_conv * (conv > 0)
        d_taps = np.zeros((n, x.shape[1], span * channels), d_pre.dtype)
        for k in range(span):
            d_taps[:, k : k + outputs, k * channels : (k + 1) * channels] = d_pre
        d_side_by_side = x.reshape(-1, width).T @ d_taps.reshape(-1, span * channels)
        return d_side_by_side.reshape(width, span, channels).transpose(1, 0, 2), d_pre.sum(axis=(0, 1))

    @property
    def size(self) -> int:
        """Pooled values per window."""
        return 2 * int(self.kernel.shape[1]) + 2 * int(self.kernel.shape[2])

    @property
    def parameters(self) -> list[npt.NDArray[np.float32]]:
        """The trained arrays, in `backward`'s order (updated in place)."""
        return [self.kernel, self.b]

    def copy(self) -> ConvPooling:
        return ConvPooling(self.kernel.copy(), self.b.copy())


@dataclass
class DenseHead:
    """One head on the pooled encoder features: ``relu(x @ w1 + b1) @ w2 + b2`` are its logits. With
    ``pooling`` (attention, conv) it takes the (n, steps, width) encoder features and pools them itself."""

    w1: npt.NDArray[np.float32]
    b1: npt.NDArray[np.float32]
    w2: npt.NDArray[np.float32]
    b2: npt.NDArray[np.float32]
    pooling: AttentionPooling | ConvPooling | None = None

    def logits(self, x: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        if self.pooling is not None:
            x = self.pooling(x)
        return np.asarray(np.maximum(x @ self.w1 + self.b1, 0) @ self.w2 + self.b2, np.float32)

    def copy(self) -> DenseHead:
        pooling = None if self.pooling is None else self.pooling.copy()
        return DenseHead(self.w1.copy(), self.b1.copy(), self.w2.copy(), self.b2.copy(), pooling)


def train_dense_head(
    x: npt.NDArray[Any],
    y: npt.NDArray[np.int64],
    weights: npt.NDArray[np.float32],
    settings: WhisperTrainSettings,
    seed: int,
) -> Iterator[tuple[int, DenseHead, float]]:
    """Train one head on the pooled features (or, with ``settings.pooling`` attention or conv, on the (n,
    steps, width) encoder features, pooled by the head's own `AttentionPooling` or `ConvPooling`), yielding
    (epoch, head, mean training loss) after each epoch.

    Adam (Keras' defaults), the step size cosine-decayed to 5 % over the run, Glorot-uniform weights,
    dropout/2 on the (pooled) input and dropout on the hidden layer, sample-weighted cross-entropy; with
    ``settings.mixup`` each batch is mixed with itself shuffled (Beta(mixup, mixup) proportions, labels
    and weights mixed alike). numpy, because a Keras epoch costs 5 times the arithmetic on a busy 2-core
    machine and an ensemble trains several heads."""
    classes = len(LABELS)
    rng = np.random.default_rng([seed, 23])

    def glorot(fan_in: int, fan_out: int, draw: np.random.Generator = rng) -> npt.NDArray[np.float32]:
        limit = np.sqrt(6 / (fan_in + fan_out))
        return draw.uniform(-limit, limit, (fan_in, fan_out)).astype(np.float32)

    pooling: AttentionPooling | ConvPooling | None = None
    if settings.pooling == "conv":
        # Glorot over the kernel's fan-in and fan-out, as Keras' Conv1D; its own generator, as below.
        span, channels = settings.conv_kernel, settings.conv_channels
        limit = np.sqrt(6 / (span * x.shape[2] + span * channels))
        draw = np.random.default_rng([seed, 31])
        pooling = ConvPooling(
            draw.uniform(-limit, limit, (span, x.shape[2], channels)).astype(np.float32),
            np.zeros(channels, np.float32),
        )
    elif settings.pooling != "mean+max":
        # Its own generator, so the dense layers' draws (and a mean+max head of the same seed) stay put.
        units = settings.attention_hidden
        pooling = AttentionPooling(
            glorot(x.shape[2], units, np.random.default_rng([seed, 29])),
            np.zeros(units, np.float32),
            np.zeros(units, np.float32),
            with_mean=settings.pooling == "attention+mean",
        )
    head = DenseHead(
        glorot(x.shape[1] if pooling is None else pooling.size, settings.hidden),
        np.zeros(settings.hidden, np.float32),
        glorot(settings.hidden, classes),
        np.zeros(classes, np.float32),
        pooling,
    )
    params = [head.w1, head.b1, head.w2, head.b2]
    if pooling is not None:
        params += pooling.parameters
    first = [np.zeros_like(p) for p in params]
    second = [np.zeros_like(p) for p in params]
    targets = np.eye(classes, dtype=np.float32)
    keep_in, keep = np.float32(1 - settings.dropout / 2), np.float32(1 - settings.dropout)
    total = settings.epochs * int(np.ceil(len(y) / settings.batch_size))
    step = 0
    for epoch in range(1, settings.epochs + 1):
        order = rng.permutation(len(y))
        losses: list[float] = []
        for begin in range(0, len(y), settings.batch_size):
            batch = order[begin : begin + settings.batch_size]
            xb, tb, wb = x[batch].astype(np.float32), targets[y[batch]], weights[batch]
            if settings.mixup > 0:
                share = rng.beta(settings.mixup, settings.mixup, (len(batch), 1)).astype(np.float32)
                pair = rng.permutation(len(batch))
                mixed = share.reshape(-1, *[1] * (xb.ndim - 1))
                xb = mixed * xb + (1 - mixed) * xb[pair]
                tb = share * tb + (1 - share) * tb[pair]
                wb = share[:, 0] * wb + (1 - share[:, 0]) * wb[pair]
            saved = None
            if pooling is not None:
                xb, saved = pooling.forward(xb)
            in_mask = (rng.random(xb.shape, dtype=np.float32) < keep_in) / keep_in
            xd = xb * in_mask
            pre = xd @ head.w1 + head.b1
            mask = (rng.random(pre.shape, dtype=np.float32) < keep) / keep
            hd = np.maximum(pre, 0) * mask
            z = hd @ head.w2 + head.b2
            z -= z.max(axis=1, keepdims=True)
            probs = np.exp(z)
            probs /= probs.sum(axis=1, keepdims=True)
            losses.append(float(np.sum(wb * -np.sum(tb * np.log(np.maximum(probs, 1e-7)), 1)) / len(batch)))
            dz = (probs - tb) * (wb / len(batch))[:, None]
            dh = (dz @ head.w2.T) * mask * (pre > 0)
            grads: tuple[npt.NDArray[Any], ...] = (xd.T @ dh, dh.sum(0), hd.T @ dz, dz.sum(0))
            if pooling is not None:
                grads += pooling.backward(np.asarray((dh @ head.w1.T) * in_mask, np.float32), saved)
            step += 1
            rate = settings.learning_rate * (0.05 + 0.475 * (1 + np.cos(np.pi * min(step, total) / total)))
            fix1, fix2 = 1 - 0.9**step, 1 - 0.999**step
            for param, grad, m, v in zip(params, grads, first, second, strict=True):
                m *= 0.9
                m += 0.1 * grad
                v *= 0.999
                v += 0.001 * grad * grad
                param -= (rate * (m / fix1) / (np.sqrt(v / fix2) + 1e-7)).astype(np.float32)
        yield epoch, head, float(np.mean(losses))


def pool_all(x: npt.NDArray[np.float16], chunk: int = 2000) -> npt.NDArray[np.float32]:
    """`encoder.pooled` of many windows' encoder outputs, a chunk at a time (float16 in, float32 out)."""
    if not len(x):
        return np.zeros((0, 2 * x.shape[-1]), np.float32)
    return np.concatenate(
        [encoder.pooled(x[i : i + chunk].astype(np.float32)) for i in range(0, len(x), chunk)]
    )


def _class_weights(y: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
    counts = np.bincount(y, minlength=len(LABELS)).astype(np.float64)
    weights = np.where(counts > 0, np.sqrt(counts.sum() / (len(LABELS) * np.maximum(counts, 1))), 0.0)
    return np.asarray(weights[y], np.float32)


def _sample_weights(y: npt.NDArray[np.int64], settings: WhisperTrainSettings) -> npt.NDArray[np.float32]:
    """The training loss's weight of each window: `_class_weights`, the unknowns' times ``unknown_weight``."""
    weights = _class_weights(y)
    weights[y == LABELS.index("unknown")] *= settings.unknown_weight
    return weights


def balanced_with(
    weights: npt.NDArray[np.float64], y: npt.NDArray[np.int64], predicted: npt.NDArray[np.int64]
) -> tuple[float, float]:
    """(speaker-balanced accuracy, speaker-balanced unknown accepted) from `evaluate.speaker_weights`: the
    same figures as `evaluate.speaker_balanced` without its intervals, fast enough for a search."""
    unknown = y == LABELS.index("unknown")
    right = predicted == y
    accuracy = float(np.sum(weights * right))
    if not unknown.any():
        return accuracy, 0.0
    share = weights[unknown] / weights[unknown].sum()
    return accuracy, float(np.sum(share * ~right[unknown]))


def calibrated(
    probs: npt.NDArray[np.float32], chosen: EncodedSet, threshold: float, target: float
) -> tuple[float, dict[str, float]]:
    """The unknown-logit bias that keeps speaker-balanced unknown accepted at ``threshold`` at or below
    ``target`` with the best speaker-balanced accuracy (or the lowest unknown accepted), and its scores."""
    unknown = LABELS.index("unknown")
    weights = evaluate.speaker_weights(chosen.y, chosen.speakers)
    log_probs = np.log(np.maximum(probs, 1e-9))
    best: tuple[bool, float, float] | None = None
    chosen_bias: tuple[float, dict[str, float]] = (0.0, {})
    for bias in np.arange(-2.0, 8.01, 0.25):
        shifted = log_probs.copy()
        shifted[:, unknown] += bias
        shifted = np.exp(shifted - shifted.max(axis=1, keepdims=True))
        shifted /= shifted.sum(axis=1, keepdims=True)
        accuracy, accepted = balanced_with(weights, chosen.y, evaluate.decide(shifted, threshold))
        reached = accepted <= target
        key = (reached, accuracy if reached else -accepted, -abs(bias))
        if best is None or key > best:
            best = key
            chosen_bias = (float(bias), {"balanced_accuracy": accuracy, "unknown_accepted": accepted})
    return chosen_bias


def _softmax(logits: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    shifted = np.exp(logits - logits.max(axis=1, keepdims=True))
    return np.asarray(shifted / shifted.sum(axis=1, keepdims=True), np.float32)


@dataclass
class _HeadJob:
    x: npt.NDArray[Any]
    """Pooled features (mean+max), or the (n, steps, width) encoder features (attention, conv)."""
    y: npt.NDArray[np.int64]
    weights: npt.NDArray[np.float32]
    val_x: npt.NDArray[Any]
    val_set: EncodedSet
    settings: WhisperTrainSettings
    started: float


_HEAD_JOB: _HeadJob | None = None


def _fit_one_head(index: int) -> tuple[DenseHead, dict[str, list[float]]]:
    """Head ``index`` of the ensemble (seed ``settings.seed + index``), its epoch best at calibrated
    speaker-balanced validation accuracy; in a worker process, so it reads the job from a fork."""
    job = _HEAD_JOB
    assert job is not None
    settings, val_set = job.settings, job.val_set
    val_weights = evaluate.speaker_weights(val_set.y, val_set.speakers)
    every = max(1, len(job.x) // 4000)
    history: dict[str, list[float]] = {
        k: [] for k in ("loss", "accuracy", "val_loss", "val_accuracy", "val_balanced_accuracy")
    }
    best: tuple[float, DenseHead | None, int, float] = (-1.0, None, 0, 0.0)
    began = time.monotonic()
    for epoch, head, loss in train_dense_head(job.x, job.y, job.weights, settings, settings.seed + index):
        probs = _softmax(head.logits(job.val_x))
        accuracy, accepted = balanced_with(val_weights, val_set.y, evaluate.decide(probs))
        bias, scores = calibrated(probs, val_set, settings.threshold, settings.unknown_accepted_target)
        history["loss"].append(loss)
        history["accuracy"].append(
            float(np.mean(np.argmax(head.logits(job.x[::every]), 1) == job.y[::every]))
        )
        history["val_loss"].append(
            float(np.mean(-np.log(np.maximum(probs[np.arange(len(val_set.y)), val_set.y], 1e-7))))
        )
        history["val_accuracy"].append(float(np.mean(np.argmax(probs, 1) == val_set.y)))
        history["val_balanced_accuracy"].append(accuracy)
        marker = ""
        if scores["balanced_accuracy"] > best[0]:
            best = (scores["balanced_accuracy"], head.copy(), epoch, bias)
            marker = " *"
        left = remaining(
            (time.monotonic() - began) / epoch,
            settings.epochs - epoch,
            settings.max_minutes - (time.monotonic() - job.started) / 60,
        )
        print(
            f"head {index + 1}/{settings.heads} epoch {epoch:3d}/{settings.epochs}  loss {loss:.4f}"
            f"  val_loss {history['val_loss'][-1]:.4f}  val speaker-balanced {accuracy:.4f} (unknown"
            f" accepted {accepted:.4f}); at {settings.threshold:g} with bias {bias:.2f}:"
            f" {scores['balanced_accuracy']:.4f} / {scores['unknown_accepted']:.4f}{left}{marker}",
            flush=True,
        )
        if (time.monotonic() - job.started) / 60 > settings.max_minutes:
            print(f"time box: head {index + 1} stops after {settings.max_minutes} minutes", flush=True)
            break
    assert best[1] is not None
    print(f"head {index + 1}: kept epoch {best[2]} ({best[0]:.4f} with bias {best[3]:.2f})", flush=True)
    return best[1], history


def fit_head(
    train_set: EncodedSet, val_set: EncodedSet, settings: WhisperTrainSettings, started: float
) -> tuple[Any, dict[str, list[float]], float, list[DenseHead]]:
    """Train ``settings.heads`` heads (seeds ``seed``, ``seed + 1``, ...); keep each one's epoch best at
    calibrated speaker-balanced accuracy on ``val_set`` (the clean validation windows, or clean and noisy
    together); average their logits and choose the unknown bias for the average on ``val_set``; write it
    into each head's last layer. Returns (the Keras ensemble head, per-epoch history averaged over the
    heads, unknown bias, the numpy heads)."""
    global _HEAD_JOB
    # mean+max pools once (an epoch is then a second of arithmetic); attention and conv heads pool the
    # steps themselves, every epoch (75 times the data).
    pools_once = settings.pooling == "mean+max"
    x = pool_all(train_set.x) if pools_once else train_set.x
    val_x = pool_all(val_set.x) if pools_once else val_set.x
    _HEAD_JOB = _HeadJob(
        x, train_set.y, _sample_weights(train_set.y, settings), val_x, val_set, settings, started
    )
    indices = list(range(settings.heads))
    if settings.heads > 1 and settings.processes > 1:
        import multiprocessing

        # One process per head: the heads are independent, and on a shared machine the ensemble then
        # trains in about the time of one head. An attention head is 75 times the arithmetic: as many
        # processes as ``processes`` (the cores), not one per head.
        workers = settings.heads if pools_once else min(settings.heads, settings.processes)
        with multiprocessing.get_context("fork").Pool(workers, ignore_interrupt) as pool:
            fitted = pool.map(_fit_one_head, indices, chunksize=1)
    else:
        fitted = [_fit_one_head(index) for index in indices]
    _HEAD_JOB = None
    kept = [head for head, _ in fitted]
    histories = [history for _, history in fitted]
    averaged = np.mean([head.logits(val_x) for head in kept], axis=0)
    bias, scores = calibrated(
        _softmax(averaged), val_set, settings.threshold, settings.unknown_accepted_target
    )
    print(
        f"{len(kept)} heads averaged: unknown bias {bias:.2f}, calibrated validation speaker-balanced"
        f" accuracy {scores['balanced_accuracy']:.4f} / unknown accepted {scores['unknown_accepted']:.4f}"
        f" at threshold {settings.threshold:g}",
        flush=True,
    )
    shipped = build_head(
        train_set.x.shape[1],
        train_set.x.shape[2],
        settings.hidden,
        len(kept),
        settings.pooling,
        settings.attention_hidden,
        settings.conv_channels,
        settings.conv_kernel,
    )
    set_head_weights(shipped, kept, bias)
    length = min(len(h["loss"]) for h in histories)
    history = {k: [float(np.mean([h[k][i] for h in histories])) for i in range(length)] for k in histories[0]}
    return shipped, history, bias, kept


def set_head_weights(shipped: Any, heads: Sequence[DenseHead], unknown_bias: float) -> None:
    """Write the numpy ``heads`` into `build_head`'s Keras model, ``unknown_bias`` added to each head's
    unknown logit (the mean of the heads' logits moves by the same bias)."""
    unknown = LABELS.index("unknown")
    for index, head in enumerate(heads):
        offsets = head.b2.copy()
        offsets[unknown] += unknown_bias
        shipped.get_layer(f"hidden_{index}").set_weights([head.w1, head.b1])
        shipped.get_layer(f"logits_{index}").set_weights([head.w2, offsets])
        if isinstance(head.pooling, ConvPooling):
            shipped.get_layer(f"conv_{index}").set_weights([head.pooling.kernel, head.pooling.b])
        elif head.pooling is not None:
            shipped.get_layer(f"attention_{index}").set_weights([head.pooling.w, head.pooling.b])
            shipped.get_layer(f"attention_score_{index}").set_weights([head.pooling.v[:, None]])


# ------------------------------------------------------------------------------------------------ report


def _sidecar(
    out: Path,
    settings: WhisperTrainSettings,
    augment_cfg: RoomAugmentSettings,
    provenance: dict[str, Any],
    dataset: data.Dataset,
    synthetic: list[Clip],
    train_set: EncodedSet,
    unknown_bias: float,
    tuned: finetune.Tuned | None = None,
) -> dict[str, Any]:
    encoder_words = "pretrained, frozen"
    if tuned is not None and tuned.epoch:
        blocks = settings.finetune_blocks
        encoder_words = (
            f"pretrained; its last {'block' if blocks == 1 else f'{blocks} blocks'} and ln_post"
            f" fine-tuned with the heads ({tuned.epoch} epoch{'s' if tuned.epoch > 1 else ''}"
            + (
                f"; then WiSE-FT: {1 - tuned.interpolated['keep']:g} x the weights before fine-tuning"
                f" + {tuned.interpolated['keep']:g} x the tuned ones"
                if tuned.interpolated
                else ""
            )
            + ")"
        )
    side: dict[str, Any] = {
        "format": SIDECAR_FORMAT,
        "handd_version": __version__,
        "architecture": "whisper",
        "description": (
            f"Whisper tiny.en encoder ({encoder_words}) + {_POOLING_WORDS[settings.pooling]} +"
            f" {settings.heads} dense heads (logits averaged)"
        ),
        "labels": list(LABELS),
        "feature": PARAMS.to_dict(),
        "quantization": settings.quantization,
        "embedding": {
            "size": 2 * int(train_set.x.shape[2]),
            "what": "mean and max over time of the encoder's output (ln_post), concatenated",
        },
        "licence": "MIT (Whisper weights: MIT, OpenAI; the head: handd's MIT)",
        "provenance": provenance,
        "seed": settings.seed,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "training": {**asdict(settings), "unknown_bias": unknown_bias, "augment": asdict(augment_cfg)},
        "finetune": None
        if tuned is None
        else {
            "kept_epoch": tuned.epoch,
            "epochs": tuned.history,
            "tuned_variables": tuned.tuned if tuned.epoch else [],
            "interpolated": tuned.interpolated,
            "what": (
                "the source weights (provenance) with these encoder variables replaced by their fine-tuned"
                " values (with interpolated: that share of the way from the source weights to them); epoch 0"
                " is the frozen encoder"
            ),
        },
        "training_data": {
            "folder": data.portable_path(dataset.root),
            "sources": sorted({clip.source for clip in dataset.clips}),
            "split": {name: data.summary(dataset.select(name)) for name in data.SPLITS},
            "synthetic": data.summary(synthetic) if synthetic else {"clips": 0},
            "training_windows": len(train_set.y),
            "validation_and_test": "real speech only, speakers disjoint from training",
            "noisy_validation_and_test": (
                f"each val/test clip once more over the background noise at {NOISY_SNR_DB[0]:g}-"
                f"{NOISY_SNR_DB[1]:g} dB SNR"
            ),
        },
    }
    side.update(_tensor_entries(out))
    return side


def finetune_notes(finetune: dict[str, Any], settings: WhisperTrainSettings) -> list[str]:
    """The report's lines on fine-tuning: each epoch's calibrated validation figures, and the one kept."""
    chosen = {"clean": "clean", "clean+noisy": "clean and noisy"}.get(
        settings.calibrate_on, "clean, noisy and trigger-placed"
    )
    lines = [
        f"Fine-tuning (`handd.learn.finetune`): the encoder's last {settings.finetune_blocks} block(s) and"
        f" ln_post trained with the {settings.heads} heads; each epoch's unknown bias chosen on the"
        f" validation speakers' {chosen} windows for at most"
        f" {100 * settings.unknown_accepted_target:g} % unknown accepted at {settings.threshold:g},"
        " speaker-balanced; epoch 0 is the frozen encoder.",
        "",
        "| epoch | training loss | validation balanced accuracy | unknown accepted | unknown bias | kept |",
        "|---|---|---|---|---|---|",
    ]
    for row in finetune["epochs"]:
        loss = f"{row['loss']:.4f}" if "loss" in row else "-"
        lines.append(
            f"| {row['epoch']} | {loss} | {_percent(row['balanced_accuracy'])} |"
            f" {_percent(row['unknown_accepted'])} | {row['bias']:.2f} |"
            f" {'yes' if row['epoch'] == finetune['kept_epoch'] else ''} |"
        )
    mixed = finetune.get("interpolated")
    if mixed:
        lines += [
            "",
            f"Shipped: {100 * mixed['keep']:g} % of the way from the weights before fine-tuning to epoch"
            f" {finetune['kept_epoch']}'s (WiSE-FT), the unknown bias chosen again: {mixed['bias']:.2f},"
            f" validation {_percent(mixed['balanced_accuracy'])} / {_percent(mixed['unknown_accepted'])}"
            " unknown accepted.",
        ]
    return lines


def _percent(value: float) -> str:
    return f"{100 * value:.1f} %"


_POOLING_WORDS = {
    "mean+max": "mean/max pooling",
    "attention": "attention (each head's) and max pooling",
    "attention+mean": "attention (each head's), mean and max pooling",
    "conv": "mean/max pooling beside a temporal convolution's (each head's) mean/max",
}


def _tensor_entries(model_path: Path) -> dict[str, Any]:
    """The sidecar's input and output (the scores) entries, read from the model."""
    from handd.listen.classifier import make_interpreter

    interpreter = make_interpreter(model_path)
    outputs = interpreter.get_output_details()
    scores = next(d for d in outputs if int(np.prod(d["shape"])) == len(LABELS))
    entries: dict[str, Any] = {}
    for what, detail in (("input", interpreter.get_input_details()[0]), ("output", scores)):
        scale, zero_point = detail["quantization"]
        entries[what] = {
            "shape": [int(d) for d in detail["shape"]],
            "quantization": {
                "dtype": np.dtype(detail["dtype"]).name,
                "scale": float(scale),
                "zero_point": int(zero_point),
            },
        }
    entries["tflite_sha256"] = sha256_of(model_path)
    return entries
