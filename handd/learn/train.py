"""Training: Keras models (`paper`, `kws`), features precomputed once, int8 export, the model sidecar.

``handd train DATA --arch paper|kws --out models/X.tflite``:

1. `handd.learn.data` loads DATA and splits it by speaker; `handd.learn.synth` adds synthetic speech to train
   only.
2. Every training clip becomes ``copies`` augmented 1 s windows (`handd.learn.augment`), every val/test clip
   its clean 1 s window (as `handd classify` takes it) and the same window once more over the background noise
   at 5-30 dB SNR (as the daemon hears a word in a room, and as `handd eval stream` mixes it, for the
   report); their features are computed once, in 2 processes, and cached under ``--cache`` keyed by
   everything that decides them.
3. Adam on class-weighted cross-entropy, SpecAugment masks drawn anew each epoch, early stopping on the
   calibrated balanced accuracy of the clean validation windows (best weights kept), one progress line per
   epoch; the unknown bias is chosen on the same windows.
   With ``--teacher MODEL`` (Hinton's knowledge distillation) the loss mixes the hard labels with the
   teacher's temperature-softened scores on each training clip (`teacher_scores`: the teacher's own window
   of the clip, computed once and cached; `distillation_loss`).
4. Full-integer int8 export (int8 input and output) with a representative set of training features; the
   sidecar is written, the model is loaded back through `Classifier.load` and scored float vs int8 on val
   and test; the report (markdown, confusion matrices, training curves) goes beside the model.

TensorFlow is imported here only, and only after the feature workers have forked.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from handd import __version__
from handd.errors import AudioError, ModelError, TrainingError, noting_step
from handd.learn import data, evaluate, synth
from handd.learn.augment import NOISY_SNR_DB, Augmenter, AugmentSettings, noisy_window
from handd.learn.data import Clip
from handd.learn.synth import ignore_interrupt
from handd.listen import features, wavfile
from handd.listen.classifier import LABELS, SIDECAR_FORMAT, Classifier, sha256_of, sidecar_path
from handd.listen.features import FeatureParams
from handd.settings import setting

ARCHITECTURES = ("paper", "kws")
FEATURE_OF_ARCH: dict[str, FeatureParams] = {"paper": features.PAPER, "kws": features.LOGMEL_FLOOR}
PAPER_PARAMETERS = 22657
"""The paper's Table I total (22,577 trainable + 80 BatchNorm moving statistics)."""


@dataclass(frozen=True)
class TrainSettings:
    """One training run."""

    arch: str = setting("kws", "paper (the paper's Table I) or kws (the shipped design)")
    epochs: int = setting(14, "most epochs (the learning rate decays over exactly this many)", min=1)
    batch_size: int = setting(128, "clips per step", min=1)
    learning_rate: float = setting(3e-3, "Adam's initial step size (cosine-decayed)", min=0)
    patience: int = setting(6, "epochs without a better validation score before stopping", min=1)
    copies: int = setting(3, "augmented windows per training clip", min=1)
    seed: int = setting(0, "fixes the split, the augmentation, the weights and the batch order")
    synth: bool = setting(True, "add synthesized speech to the training set")
    max_minutes: float = setting(30.0, "stop training after this many minutes (wall clock)", min=0)
    processes: int = setting(2, "feature workers", min=1)
    spec_augment: bool = setting(True, "mask frequency bands and time steps each epoch")
    representative: int = setting(500, "training features used to calibrate int8", min=1)
    unknown_accepted_target: float = setting(
        0.04,
        "validation share of unknown clips accepted as a command that the unknown bias aims at",
        min=0,
        max=1,
    )
    teacher: str = setting(
        "", "a model whose scores on each training clip teach this one (knowledge distillation); '': none"
    )
    distill_weight: float = setting(
        0.7, "share of the loss from the teacher's softened scores (the rest: the hard labels)", min=0, max=1
    )
    temperature: float = setting(
        3.0, "divides the teacher's and the student's log-probabilities in the distillation term", min=1
    )


@dataclass
class FeatureSet:
    x: npt.NDArray[np.float32]
    """(n, rows, cols) features."""
    y: npt.NDArray[np.int64]
    """(n,) label indices into `LABELS`."""
    sources: list[str]
    speakers: list[str]
    """(n,) who said each clip (the speaker-balanced figures count people, `evaluate.speaker_balanced`)."""
    soft: npt.NDArray[np.float32] | None = None
    """(n, labels) the teacher's softened scores (`soften`), when a teacher teaches."""


@dataclass
class RunResult:
    sidecar: dict[str, Any]
    model: Any
    """The trained Keras model (float)."""
    val: FeatureSet
    test: FeatureSet


def main(args: argparse.Namespace) -> int:
    """`handd train` (arguments as cli.py defines them)."""
    if args.arch == "whisper":
        from handd.learn import train_whisper

        if getattr(args, "teacher", None):
            print("handd train: --teacher is for the kws and paper models", file=sys.stderr)
            return 2

        return train_whisper.main(args)
    given = [option for option, name in WHISPER_ONLY if getattr(args, name, None) is not None]
    if given:
        print(f"handd train: {given[0]} is for --arch whisper, not {args.arch}", file=sys.stderr)
        return 2
    settings = TrainSettings(
        arch=args.arch,
        seed=args.seed,
        synth=args.synth == "on",
        max_minutes=args.max_minutes,
        teacher=str(args.teacher) if getattr(args, "teacher", None) else "",
        **({"epochs": args.epochs} if args.epochs else {}),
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


WHISPER_ONLY: tuple[tuple[str, str], ...] = (
    ("--quantization", "quantization"),
    ("--placed-copies", "placed_copies"),
    ("--placed-half-words", "placed_half_words"),
    ("--pooling", "pooling"),
    ("--finetune-epochs", "finetune_epochs"),
)
"""`handd train` options (and their argparse names) that only ``--arch whisper`` reads: refused for the
others rather than ignored."""


def os_error_line(error: OSError) -> str:
    """One line for a file the run could not read or write (a full disk, a read-only or missing folder)."""
    what = error.strerror or str(error) or type(error).__name__
    where = [f"{error.filename}:"] if error.filename is not None else []
    return " ".join([*where, what, *getattr(error, "__notes__", ())])


def writable_folder(folder: Path, what: str) -> None:
    """Refuse, before any long work, a ``folder`` that cannot take the result (a file in the way, a
    read-only or missing parent): it is created if need be and a file written there; what this check
    created is removed again, so a run refused later leaves no empty folders behind."""
    created = [parent for parent in (folder, *folder.parents) if not parent.exists()]
    blocker = next((p for p in (folder, *folder.parents) if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise TrainingError(f"{what} {folder}: {blocker} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".handd-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise TrainingError(f"{what} {folder}: cannot write there ({error.strerror or error})") from error
    finally:
        for made in created:  # the deepest first
            with contextlib.suppress(OSError):
                made.rmdir()


@contextlib.contextmanager
def staged(out: Path) -> Iterator[Path]:
    """Where a run builds ``out`` and its sidecar (a hidden folder beside ``out``): they replace the old
    pair only when the block ends without an error, so a failed or interrupted run leaves no new model
    without its sidecar (or beside the old one's sidecar) and the old pair as it was."""
    folder = out.parent / f".{out.name}.partial"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    model = folder / out.name
    try:
        yield model
        model.replace(out)
        sidecar_path(model).replace(sidecar_path(out))
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def require_labels(data_dir: Path, dataset: data.Dataset, training: Sequence[Clip] | None) -> None:
    """Refuse a folder whose words are not handd's (no command word at all: folders named in another
    language, or by number), and a ``training`` set (with its synthetic speech; None: not yet known) that
    lacks a label."""
    words = sorted({clip.word for clip in dataset.clips})
    if not any(clip.label != "unknown" for clip in dataset.clips):
        shown = ", ".join(words[:8]) + (", ..." if len(words) > 8 else "")
        raise TrainingError(
            f"{data_dir}: no clip of a command word ({', '.join(data.COMMANDS)}): the words found "
            f"({shown}) are all 'unknown' (a label folder is named after its word)"
        )
    if training is None:
        return
    missing = [label for label in LABELS if label not in {clip.label for clip in training}]
    if missing:
        raise TrainingError(
            f"{data_dir}: the training speakers say no {', '.join(missing)} (add clips of "
            f"{'it' if len(missing) == 1 else 'them'}, or --synth on)"
        )


def progress(total: int, what: str, unit: str = "clip", summary: bool = True) -> Callable[[int | None], None]:
    """A tqdm bar on stderr with its ETA when stderr is a terminal; quiet otherwise. Returns
    ``update(done)``; ``update(None)`` ends it, with a line saying how long it took (unless not
    ``summary``: the caller prints its own)."""
    started = time.monotonic()
    bar = None
    if sys.stderr.isatty():
        try:
            from tqdm import tqdm

            bar = tqdm(total=total, desc=what, unit=unit, leave=False, file=sys.stderr)
        except ImportError:
            bar = None
    last = [0]

    def update(done: int | None) -> None:
        if done is None:
            if bar is not None:
                bar.close()
            if summary:
                print(f"  {total} {what} in {time.monotonic() - started:.0f} s", flush=True)
            return
        if bar is not None:
            bar.update(done - last[0])
        last[0] = done

    return update


def synthesized(
    cache_dir: Path, settings: synth.SynthSettings, words: Sequence[str] | None = None
) -> list[Clip]:
    """`synth.synthesize` with its clips still to make on a `progress` bar (the first run makes thousands:
    minutes of espeak and piper; a rerun finds them all in the cache and shows nothing)."""
    bar: list[Callable[[int | None], None]] = []

    def made(done: int, total: int) -> None:
        if not bar:
            bar.append(progress(total, "synthesized clips"))
        bar[0](done)

    clips = synth.synthesize(cache_dir, settings, words=words, progress=made)
    if bar:
        bar[0](None)
    return clips


def remaining(seconds_per_epoch: float, epochs_left: int, minutes_left: float) -> str:
    """The epoch line's ETA: the epochs still to run at the mean epoch time so far, or the time box if that
    ends sooner (early stopping may end it sooner still)."""
    seconds = min(seconds_per_epoch * epochs_left, max(0.0, 60 * minutes_left))
    if epochs_left <= 0 or seconds <= 0:
        return ""
    shown = f"{max(1, round(seconds))} s" if seconds < 90 else f"{seconds / 60:.0f} min"
    return f", about {shown} left"


def run(
    data_dir: Path,
    out: Path,
    settings: TrainSettings,
    cache: Path,
    report_dir: Path | None = None,
    synth_settings: synth.SynthSettings | None = None,
    augment_settings: AugmentSettings | None = None,
) -> RunResult:
    """Train, export, evaluate; writes ``out`` (.tflite), its sidecar and the report."""
    if settings.arch not in ARCHITECTURES:
        raise TrainingError(f"architecture {settings.arch!r} is not one of {', '.join(ARCHITECTURES)}")
    started = time.monotonic()
    params = FEATURE_OF_ARCH[settings.arch]
    dataset = data.load_folder(data_dir, settings.seed)
    require_labels(data_dir, dataset, None)
    report_folder = report_dir or out.parent / f"{out.stem}-report"
    writable_folder(out.parent, "--out")
    writable_folder(report_folder, "--report")
    writable_folder(cache, "--cache")
    if settings.teacher:
        try:
            Classifier.load(Path(settings.teacher))
        except ModelError as error:
            raise TrainingError(f"teacher: {error}") from error
    train_clips = dataset.select("train")
    val_clips, test_clips = dataset.select("val"), dataset.select("test")
    if not val_clips:
        raise TrainingError(f"{data_dir}: no validation speakers (need a source with 3 or more speakers)")
    synthetic: list[Clip] = []
    if settings.synth:
        synth_cfg = synth_settings or synth.SynthSettings(seed=settings.seed)
        print(f"synthetic speech under {cache / 'synth'} (made once, reused by later runs)", flush=True)
        synthetic = synthesized(cache / "synth", synth_cfg)
    require_labels(data_dir, dataset, train_clips + synthetic)
    try:
        noise = [wavfile.read(path) for path in dataset.noise]
    except AudioError as error:
        raise TrainingError(f"background noise: {error}") from error
    augment_cfg = augment_settings or AugmentSettings()
    print(
        f"features: {len(train_clips)} real + {len(synthetic)} synthetic training clips x {settings.copies}, "
        f"{len(val_clips)} val, {len(test_clips)} test ({params.kind})",
        flush=True,
    )
    with noting_step(f"computing the features, cached under {cache}"):
        train_set = feature_set(
            train_clips + synthetic, params, cache, settings, augment_cfg, noise, "augmented"
        )
        val_set = feature_set(val_clips, params, cache, settings, augment_cfg, noise, "clean")
        test_set = feature_set(test_clips, params, cache, settings, augment_cfg, noise, "clean")
        noisy: dict[str, FeatureSet] = {}
        if noise:
            noisy["val"] = feature_set(val_clips, params, cache, settings, augment_cfg, noise, "noisy")
            noisy["test"] = feature_set(test_clips, params, cache, settings, augment_cfg, noise, "noisy")
    print(f"features ready in {time.monotonic() - started:.0f} s", flush=True)
    teacher: dict[str, Any] | None = None
    fit_started = started
    if settings.teacher:
        t0 = time.monotonic()
        probs, teacher = teacher_scores(
            train_clips + synthetic, Path(settings.teacher), cache, settings.processes
        )
        train_set.soft = soften(np.repeat(probs, settings.copies, axis=0), settings.temperature)
        # The teacher's scores are a one-time cost (cached): left out of the time box, so a first distilled
        # run trains as long as its reruns (the encoder teacher took 24 minutes on a loaded machine here).
        fit_started += time.monotonic() - t0
        print(f"teacher scores ready in {time.monotonic() - t0:.0f} s", flush=True)

    # The epoch and the unknown bias are chosen on the clean validation windows. (Choosing them on the clean
    # and the noisy ones together, with training noise at the stream's 5-30 dB, was measured worse on the
    # validation stream: docs/MODEL.md.) The noisy windows are reported: what the daemon hears in a room.
    model, history = fit(train_set, val_set, params, settings, fit_started)
    unknown_bias = calibrate_unknown(model, val_set, settings.unknown_accepted_target)
    # Built in a hidden folder beside --out, moved into place only once the report is written too.
    with noting_step(f"writing {out}, its sidecar and the report {report_folder}"), staged(out) as built:
        keras_path = cache / "keras" / f"{out.stem}-{settings.arch}-seed{settings.seed}.keras"
        keras_path.parent.mkdir(parents=True, exist_ok=True)
        model.save(keras_path)
        rng = np.random.default_rng(settings.seed)
        pick = rng.choice(
            len(train_set.x), size=min(settings.representative, len(train_set.x)), replace=False
        )
        export_int8(model, train_set.x[pick], built)
        parameters, trainable = count_parameters(model)
        sidecar: dict[str, Any] = {
            "format": SIDECAR_FORMAT,
            "handd_version": __version__,
            "architecture": settings.arch,
            "labels": list(LABELS),
            "feature": params.to_dict(),
            "parameters": parameters,
            "trainable_parameters": trainable,
            "seed": settings.seed,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "training": {
                **asdict(settings),
                "teacher": teacher,
                "unknown_bias": unknown_bias,
                "epochs_run": len(history["loss"]),
                "minutes": round((time.monotonic() - started) / 60, 1),
            },
            "training_data": {
                "folder": data.portable_path(data_dir),
                "sources": sorted({clip.source for clip in dataset.clips}),
                "split": {name: data.summary(dataset.select(name)) for name in data.SPLITS},
                "synthetic": data.summary(synthetic) if synthetic else {"clips": 0},
                "augmented_copies_per_training_clip": settings.copies,
                "validation_and_test": "real speech only, speakers disjoint from training",
                "noisy_validation_and_test": (
                    "each val/test clip once more over the background noise at "
                    f"{NOISY_SNR_DB[0]:g}-{NOISY_SNR_DB[1]:g} dB SNR"
                    if noise
                    else "none (the folder has no background noise)"
                ),
            },
        }
        sidecar.update(_quantization_entries(built))
        write_sidecar(built, sidecar)
        classifier = Classifier.load(built)
        metrics: dict[str, Any] = {"float": {}, "int8": {}, "speaker_balanced": {"float": {}, "int8": {}}}
        report = evaluate.Report(title=f"{settings.arch} ({built.name})")
        splits = [("val", val_set), ("test", test_set)] + [(f"{k} noisy", v) for k, v in noisy.items()]
        for name, split_set in splits:
            if not len(split_set.y):
                continue
            float_probs = model.predict(split_set.x[..., None], batch_size=256, verbose=0)
            int8_probs = evaluate.int8_scores(classifier, split_set.x)
            for variant, probs in (("float", float_probs), ("int8", int8_probs)):
                result = report.add(name, variant, split_set.y, probs, split_set.sources, split_set.speakers)
                metrics[variant][name] = result.metrics
                metrics["speaker_balanced"][variant][name] = {
                    rule: people.to_dict() for rule, people in result.people.items()
                }
        sidecar["metrics"] = metrics
        sidecar["training"]["minutes"] = round((time.monotonic() - started) / 60, 1)
        write_sidecar(built, sidecar)
        report.history = history
        text = report.write(report_folder)
        print(text, flush=True)
    print(f"handd train: {out} in {sidecar['training']['minutes']} min", flush=True)
    return RunResult(sidecar, model, val_set, test_set)


# ---------------------------------------------------------------------------------------------- features


def feature_set(
    clips: Sequence[Clip],
    params: FeatureParams,
    cache: Path,
    settings: TrainSettings,
    augment_cfg: AugmentSettings,
    noise: list[npt.NDArray[np.float64]],
    mode: WindowMode,
) -> FeatureSet:
    """Features of ``clips``, cached on disk: ``augmented`` copies (training), the ``clean`` 1 s window, or
    that window ``noisy`` (`handd.learn.augment.noisy_window`: one fixed draw per clip, so every run is scored
    on the same noisy windows)."""
    copies = settings.copies if mode == "augmented" else 1
    decided_by: dict[str, Any] | None = None
    if mode == "augmented":
        decided_by = asdict(augment_cfg)
    elif mode == "noisy":
        decided_by = {"noisy_snr_db": list(NOISY_SNR_DB)}
    key = _cache_key(clips, params, decided_by, copies, settings.seed)
    path = cache / "features" / f"{key}.npz"
    sources = [clip.source for clip in clips for _ in range(copies)]
    speakers = [clip.speaker for clip in clips for _ in range(copies)]
    if path.is_file():
        stored = np.load(path)
        return FeatureSet(stored["x"].astype(np.float32), stored["y"], sources, speakers)
    jobs = [(i, clip.path, mode, copies) for i, clip in enumerate(clips)]
    global _WORKER
    _WORKER = (params, Augmenter(augment_cfg, noise), settings.seed)
    rows, cols = params.shape
    x = np.zeros((len(clips) * copies, rows, cols), np.float16)
    update = progress(len(jobs), f"{mode} {params.kind} features")
    if settings.processes > 1 and len(jobs) > 50:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(settings.processes, ignore_interrupt) as pool:
            results = pool.imap(_features_of, jobs, chunksize=32)
            for i, block in enumerate(results):
                x[i * copies : (i + 1) * copies] = block
                update(i + 1)
    else:
        for i, job in enumerate(jobs):
            x[i * copies : (i + 1) * copies] = _features_of(job)
            update(i + 1)
    update(None)
    y = np.repeat(np.array([LABELS.index(clip.label) for clip in clips], np.int64), copies)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path.with_suffix(".part.npz"), x=x, y=y)
    path.with_suffix(".part.npz").replace(path)
    return FeatureSet(x.astype(np.float32), y, sources, speakers)


WindowMode = Literal["augmented", "clean", "noisy"]
_WORKER: tuple[FeatureParams, Augmenter, int] | None = None


def _features_of(job: tuple[int, Path, WindowMode, int]) -> npt.NDArray[np.float16]:
    index, path, mode, copies = job
    assert _WORKER is not None
    params, augmenter, seed = _WORKER
    try:
        samples = wavfile.read(path)
    except AudioError as error:
        raise TrainingError(str(error)) from error
    out = np.zeros((copies, *params.shape), np.float16)
    rng = np.random.default_rng([seed, index])
    for copy in range(copies):
        if mode == "augmented":
            window = augmenter(samples, rng)
        elif mode == "noisy":
            window = noisy_window(wavfile.one_second(samples), augmenter.noise, seed, index)
        else:
            window = wavfile.one_second(samples)
        out[copy] = features.compute(window, params)
    return out


def _cache_key(
    clips: Sequence[Clip], params: FeatureParams, decided_by: dict[str, Any] | None, copies: int, seed: int
) -> str:
    digest = hashlib.sha1()
    digest.update(
        json.dumps(
            [params.to_dict(), decided_by, copies, seed, "v2"],
            sort_keys=True,
        ).encode()
    )
    for clip in clips:
        stat = clip.path.stat()
        digest.update(f"{clip.path}|{stat.st_size}|{stat.st_mtime_ns}|{clip.label}\n".encode())
    return digest.hexdigest()[:20]


def spec_augment_batch(
    x: npt.NDArray[np.float32], rng: np.random.Generator, max_freq: int, max_time: int, masks: int = 2
) -> npt.NDArray[np.float32]:
    """SpecAugment on a whole array at once: ``masks`` frequency and time masks per feature, mean-filled."""
    n, rows, cols = x.shape
    out = x.copy()
    fill = x.mean(axis=(1, 2), keepdims=True)
    row_index = np.arange(rows)[None, :, None]
    col_index = np.arange(cols)[None, None, :]
    mask = np.zeros((n, rows, cols), bool)
    for _ in range(masks):
        width = rng.integers(0, max_freq + 1, (n, 1, 1))
        start = rng.integers(0, rows - max_freq, (n, 1, 1))
        mask |= (row_index >= start) & (row_index < start + width)
        width = rng.integers(0, max_time + 1, (n, 1, 1))
        start = rng.integers(0, cols - max_time, (n, 1, 1))
        mask |= (col_index >= start) & (col_index < start + width)
    return np.where(mask, fill, out).astype(np.float32)


# ----------------------------------------------------------------------------------------------- teacher


def teacher_scores(
    clips: Sequence[Clip], teacher_path: Path, cache: Path, processes: int = 1
) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
    """The teacher's class probabilities on each of ``clips`` (its own window of the clip: the loudest one of
    the length its sidecar asks for, as `handd classify` takes it; 1.5 s for the encoder model), and what
    the student's sidecar records of the teacher (file, sha256, architecture, window).

    One row per clip, shared by the clip's augmented copies. Cached under ``cache/teacher`` keyed by the
    teacher's sha256 and the clips, so a rerun (another student setting, another seed) costs nothing.
    """
    from handd.errors import ModelError

    try:
        teacher = Classifier.load(teacher_path)
    except ModelError as error:
        raise TrainingError(f"teacher: {error}") from error
    info: dict[str, Any] = {
        "file": data.portable_path(teacher_path),
        "sha256": teacher.sha256,
        "architecture": teacher.sidecar.get("architecture"),
        "feature": teacher.params.kind,
        "window_samples": teacher.window_samples,
        "scores_on": "each training clip's own window (the loudest of the teacher's length), shared by its "
        "augmented copies",
    }
    key = _cache_key(clips, teacher.params, {"teacher_sha256": teacher.sha256}, 1, 0)
    path = cache / "teacher" / f"{key}.npz"
    if path.is_file():
        return np.load(path)["probs"].astype(np.float32), info
    print(
        f"teacher {teacher_path}: scoring {len(clips)} training clips (cached in {path.parent})", flush=True
    )
    jobs = [clip.path for clip in clips]
    probs = np.zeros((len(clips), len(LABELS)), np.float32)
    global _TEACHER
    if processes > 1 and len(jobs) > 50:
        import multiprocessing

        # Each worker loads its own interpreter (a LiteRT interpreter is not shared across processes).
        _TEACHER = None
        with multiprocessing.get_context("fork").Pool(
            processes, initializer=_load_teacher, initargs=(teacher_path,)
        ) as pool:
            for i, row in enumerate(pool.imap(_teacher_scores_of, jobs, chunksize=32)):
                probs[i] = row
    else:
        _TEACHER = teacher
        for i, job in enumerate(jobs):
            probs[i] = _teacher_scores_of(job)
    _TEACHER = None
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path.with_suffix(".part.npz"), probs=probs)
    path.with_suffix(".part.npz").replace(path)
    return probs, info


_TEACHER: Classifier | None = None


def _load_teacher(path: Path) -> None:
    global _TEACHER
    ignore_interrupt()
    _TEACHER = Classifier.load(path)


def _teacher_scores_of(path: Path) -> npt.NDArray[np.float32]:
    assert _TEACHER is not None
    try:
        samples = wavfile.read(path)
    except AudioError as error:
        raise TrainingError(str(error)) from error
    window = wavfile.one_second(samples, _TEACHER.window_samples)
    probs: npt.NDArray[np.float32] = _TEACHER.scores(features.compute(window, _TEACHER.params))
    return probs


def soften(probs: npt.NDArray[np.float32], temperature: float) -> npt.NDArray[np.float32]:
    """``probs`` at a temperature: softmax(log(probs) / T) (the teacher's logits up to a constant)."""
    logits = np.log(np.maximum(probs.astype(np.float64), 1e-12)) / temperature
    logits -= logits.max(axis=1, keepdims=True)
    exp = np.exp(logits)
    softened: npt.NDArray[np.float32] = (exp / exp.sum(axis=1, keepdims=True)).astype(np.float32)
    return softened


def distillation_loss(weight: float, temperature: float) -> Any:
    """Hinton's loss on a softmax output: ``(1 - weight)`` x cross-entropy on the hard label plus ``weight``
    x T^2 x KL(teacher_T || student_T), the student softened as the teacher was (`soften`). The T^2 keeps
    the soft term's gradients at the hard term's scale. ``y_true`` is (n, 1 + labels): the label index,
    then the teacher's softened scores."""
    from keras import ops

    def loss(y_true: Any, y_pred: Any) -> Any:
        hard = ops.cast(y_true[:, 0], "int32")
        soft = y_true[:, 1:]
        log_p = ops.log(ops.clip(y_pred, 1e-7, 1.0))
        cross_entropy = -ops.sum(ops.one_hot(hard, len(LABELS)) * log_p, axis=-1)
        log_student = ops.log_softmax(log_p / temperature, axis=-1)
        kl = ops.sum(soft * (ops.log(ops.clip(soft, 1e-12, 1.0)) - log_student), axis=-1)
        return (1.0 - weight) * cross_entropy + weight * temperature**2 * kl

    return loss


def _hard_accuracy(y_true: Any, y_pred: Any) -> Any:
    from keras import ops

    return ops.cast(ops.equal(ops.argmax(y_pred, axis=-1), ops.cast(y_true[:, 0], "int64")), "float32")


# ------------------------------------------------------------------------------------------------ models


def build_model(arch: str, shape: tuple[int, int], mean: float, std: float) -> Any:
    """The Keras model; ``mean``/``std`` of the training features are folded into its first layer."""
    import keras

    inputs = keras.Input((*shape, 1), name="feature")
    # Normalization lives in the model (a constant affine, no weights): the sidecar's feature is the raw one.
    x = keras.layers.Rescaling(1.0 / std, offset=-mean / std, name="normalize")(inputs)
    if arch == "paper":
        outputs = _paper_layers(x)
    elif arch == "kws":
        outputs = _kws_layers(x)
    else:
        raise TrainingError(f"architecture {arch!r} is not one of {', '.join(ARCHITECTURES)}")
    return keras.Model(inputs, outputs, name=arch)


def _paper_layers(x: Any) -> Any:
    """The paper's Table I: 129x71 -> 120x65x8 -> 17x13x8 -> 11x9x32 -> 2x3x32 -> 192 -> 64 -> 9."""
    from keras import layers

    x = layers.Conv2D(8, (10, 7), activation="relu", name="conv1")(x)
    x = layers.MaxPooling2D((7, 5), name="pool1")(x)
    x = layers.BatchNormalization(momentum=BN_MOMENTUM, name="bn1")(x)
    x = layers.Conv2D(32, (7, 5), activation="relu", name="conv2")(x)
    x = layers.MaxPooling2D((5, 3), name="pool2")(x)
    x = layers.BatchNormalization(momentum=BN_MOMENTUM, name="bn2")(x)
    x = layers.Flatten(name="flatten")(x)
    x = layers.Dense(64, activation="relu", name="dense1")(x)
    x = layers.Dropout(0.3, name="dropout")(x)
    return layers.Dense(len(LABELS), activation="softmax", name="scores")(x)


KWS_CHANNELS = 112
"""Width of every layer (78,185 parameters). On plain logmel, 96 scored 2 points of test balanced accuracy
above 64 and 14 points of stream recall. On the floor-relative logmel, 112 beat 96 on the validation
speakers at the daemon's threshold 0.7 (docs/MODEL.md, "What moved the numbers"). 128 (99,593 parameters)
was better still on the validation stream, but at about 2 minutes an epoch here it took 31 minutes (past
`make model`'s 30); cut to 12 epochs it was worse on the validation stream than 112."""
BN_MOMENTUM = 0.9
"""Faster than Keras's 0.99, so the moving statistics are right after a short run too."""
KWS_BLOCKS = ((2, 2), (1, 1), (1, 1), (1, 1), (1, 1))
"""Depthwise-separable blocks as (frequency stride, time stride)."""


def _kws_layers(x: Any) -> Any:
    """DS-CNN (Zhang et al. 2017, "Hello Edge") sized for <= 1 ms here: a strided 10x4 convolution, five
    depthwise-separable blocks (the first one strided, so they all run on 10x25), average pool, dense."""
    from keras import layers

    x = layers.Conv2D(KWS_CHANNELS, (10, 4), strides=(2, 2), padding="same", use_bias=False, name="conv")(x)
    x = layers.BatchNormalization(momentum=BN_MOMENTUM, name="conv_bn")(x)
    x = layers.ReLU(name="conv_relu")(x)
    for i, strides in enumerate(KWS_BLOCKS):
        x = layers.DepthwiseConv2D((3, 3), strides=strides, padding="same", use_bias=False, name=f"dw{i}")(x)
        x = layers.BatchNormalization(momentum=BN_MOMENTUM, name=f"dw{i}_bn")(x)
        x = layers.ReLU(name=f"dw{i}_relu")(x)
        x = layers.Conv2D(KWS_CHANNELS, (1, 1), use_bias=False, name=f"pw{i}")(x)
        x = layers.BatchNormalization(momentum=BN_MOMENTUM, name=f"pw{i}_bn")(x)
        x = layers.ReLU(name=f"pw{i}_relu")(x)
    x = layers.GlobalAveragePooling2D(name="pool")(x)
    x = layers.Dropout(0.2, name="dropout")(x)
    return layers.Dense(len(LABELS), activation="softmax", name="scores")(x)


def count_parameters(model: Any) -> tuple[int, int]:
    """(all, trainable) parameters of a Keras model."""
    trainable = int(sum(int(np.prod(w.shape)) for w in model.trainable_weights))
    total = trainable + int(sum(int(np.prod(w.shape)) for w in model.non_trainable_weights))
    return total, trainable


def _class_weights(y: npt.NDArray[np.int64]) -> dict[int, float]:
    """Square root of the balanced weights: rare commands count more, without drowning ``unknown``.

    (Fully balanced weights were tried: they push so hard towards the commands that the unknown bias needed
    afterwards costs more command recall than it saves.)
    """
    counts = np.bincount(y, minlength=len(LABELS)).astype(np.float64)
    weights = np.where(counts > 0, np.sqrt(counts.sum() / (len(LABELS) * np.maximum(counts, 1))), 0.0)
    return {i: float(w) for i, w in enumerate(weights)}


def unknown_bias_for(
    probs: npt.NDArray[np.float32], y: npt.NDArray[np.int64], target: float
) -> tuple[float, dict[str, Any]]:
    """The bias for the ``unknown`` logit that keeps unknown-accepted at or below ``target`` with the best
    balanced accuracy (or, if no bias reaches the target, the lowest unknown-accepted), and its scores."""
    unknown = LABELS.index("unknown")
    log_probs = np.log(np.maximum(probs, 1e-9))
    best: tuple[bool, float, float] | None = None
    chosen: tuple[float, dict[str, Any]] = (0.0, {})
    for bias in np.arange(0.0, 8.01, 0.25):
        shifted = log_probs.copy()
        shifted[:, unknown] += bias
        shifted = np.exp(shifted - shifted.max(axis=1, keepdims=True))
        scores = evaluate.scores_of(y, evaluate.decide(shifted / shifted.sum(axis=1, keepdims=True)))
        reached = scores["unknown_accepted"] <= target
        key = (reached, scores["balanced_accuracy"] if reached else -scores["unknown_accepted"], -bias)
        if best is None or key > best:
            best, chosen = key, (float(bias), scores)
    return chosen


def calibrate_unknown(model: Any, val_set: FeatureSet, target: float) -> float:
    """Add `unknown_bias_for` the validation set to the last layer's ``unknown`` bias; returns the bias.

    The class weights trade unknown rejection for command recall; this moves that trade to where the
    daemon needs it, on validation speakers only, inside the model (so the int8 export carries it).
    """
    probs = model.predict(val_set.x[..., None], batch_size=256, verbose=0)
    bias, scores = unknown_bias_for(probs, val_set.y, target)
    layer = model.get_layer("scores")
    kernel, offsets = layer.get_weights()
    offsets[LABELS.index("unknown")] += bias
    layer.set_weights([kernel, offsets])
    print(
        f"unknown bias {bias:.2f}: val balanced accuracy {scores['balanced_accuracy']:.4f}, "
        f"unknown accepted {scores['unknown_accepted']:.4f}",
        flush=True,
    )
    return bias


def fit(
    train_set: FeatureSet, val_set: FeatureSet, params: FeatureParams, settings: TrainSettings, started: float
) -> tuple[Any, dict[str, list[float]]]:
    """Train with Adam and early stopping on calibrated validation balanced accuracy; best weights kept."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import keras
    import tensorflow as tf

    keras.utils.set_random_seed(settings.seed)
    tf.config.experimental.enable_op_determinism()
    mean, std = float(train_set.x.mean()), float(train_set.x.std())
    model = build_model(settings.arch, params.shape, mean, std)
    steps = settings.epochs * int(np.ceil(len(train_set.y) / settings.batch_size))
    schedule = keras.optimizers.schedules.CosineDecay(settings.learning_rate, steps, alpha=0.05)
    targets: npt.NDArray[Any] = train_set.y
    if train_set.soft is not None:
        # The label and the teacher's softened scores travel together as the target of each window.
        targets = np.concatenate([train_set.y[:, None].astype(np.float32), train_set.soft], axis=1)
        model.compile(
            optimizer=keras.optimizers.Adam(schedule),
            loss=distillation_loss(settings.distill_weight, settings.temperature),
            metrics=[keras.metrics.MeanMetricWrapper(_hard_accuracy, name="accuracy")],
        )
    else:
        model.compile(
            optimizer=keras.optimizers.Adam(schedule),
            loss="sparse_categorical_crossentropy",
            metrics=["accuracy"],
        )
    weights = _class_weights(train_set.y)
    sample_weight = np.array([weights[int(label)] for label in train_set.y], np.float32)
    rng = np.random.default_rng(settings.seed)
    rows, cols = params.shape
    history: dict[str, list[float]] = {
        k: [] for k in ("loss", "accuracy", "val_loss", "val_accuracy", "val_balanced_accuracy")
    }
    best_score, best_weights, best_epoch = -1.0, model.get_weights(), 0
    best_raw, improved_epoch = -1.0, 0
    val_x = val_set.x[..., None]
    steps_per_epoch = int(np.ceil(len(train_set.y) / settings.batch_size))

    class Batches(keras.callbacks.Callback):  # type: ignore[misc, name-defined, unused-ignore]
        """The epoch's batches on the `progress` bar (a terminal only)."""

        def __init__(self, update: Callable[[int | None], None]) -> None:
            super().__init__()
            self.update, self.done = update, 0

        def on_train_batch_end(self, batch: int, logs: Any = None) -> None:
            self.done += 1
            self.update(self.done)

    epoch_seconds: list[float] = []
    for epoch in range(1, settings.epochs + 1):
        t0 = time.monotonic()
        x = train_set.x
        if settings.spec_augment:
            x = spec_augment_batch(x, rng, max_freq=max(1, rows // 8), max_time=max(1, cols // 8))
        bar = progress(steps_per_epoch, f"epoch {epoch}/{settings.epochs}", "batch", summary=False)
        result = model.fit(
            x[..., None],
            targets,
            sample_weight=sample_weight,
            batch_size=settings.batch_size,
            epochs=1,
            shuffle=True,
            verbose=0,
            callbacks=[Batches(bar)],
        )
        bar(None)
        probs = model.predict(val_x, batch_size=256, verbose=0)
        val_loss = float(np.mean(-np.log(np.maximum(probs[np.arange(len(val_set.y)), val_set.y], 1e-7))))
        val_metrics = evaluate.metrics(val_set.y, probs)
        history["loss"].append(float(result.history["loss"][-1]))
        history["accuracy"].append(float(result.history["accuracy"][-1]))
        history["val_loss"].append(val_loss)
        history["val_accuracy"].append(float(val_metrics["accuracy"]))
        history["val_balanced_accuracy"].append(float(val_metrics["balanced_accuracy"]))
        # The epoch kept is the one best at what the shipped model must do: balanced accuracy once the
        # unknown bias holds unknown-accepted to its target.
        bias, calibrated = unknown_bias_for(probs, val_set.y, settings.unknown_accepted_target)
        score = float(calibrated["balanced_accuracy"])
        marker = ""
        if score > best_score:
            best_score, best_weights, best_epoch, marker = score, model.get_weights(), epoch, " *"
            improved_epoch = epoch
        if val_metrics["balanced_accuracy"] > best_raw:
            # The calibrated score is noisy while the model is weak: still learning counts as progress.
            best_raw, improved_epoch = float(val_metrics["balanced_accuracy"]), epoch
        epoch_seconds.append(time.monotonic() - t0)
        left = remaining(
            float(np.mean(epoch_seconds)),
            settings.epochs - epoch,
            settings.max_minutes - (time.monotonic() - started) / 60,
        )
        print(
            f"epoch {epoch:3d}/{settings.epochs}  loss {history['loss'][-1]:.4f}"
            f"  acc {history['accuracy'][-1]:.4f}  val_loss {val_loss:.4f}"
            f"  val_acc {val_metrics['accuracy']:.4f}  val_bal_acc {val_metrics['balanced_accuracy']:.4f}"
            f"  val_unknown_accepted {val_metrics['unknown_accepted']:.4f}"
            f"  calibrated_bal_acc {score:.4f} (bias {bias:.2f})"
            f"  {epoch_seconds[-1]:.0f} s{left}{marker}",
            flush=True,
        )
        if epoch - improved_epoch >= settings.patience:
            print(
                f"early stop: no better validation balanced accuracy since epoch {improved_epoch}", flush=True
            )
            break
        if (time.monotonic() - started) / 60 > settings.max_minutes:
            print(f"time box: stopping after {settings.max_minutes} minutes", flush=True)
            break
    model.set_weights(best_weights)
    print(f"kept epoch {best_epoch} (calibrated validation balanced accuracy {best_score:.4f})", flush=True)
    return model, history


# ------------------------------------------------------------------------------------------------ export


def export_int8(model: Any, representative: npt.NDArray[np.float32], out: Path) -> None:
    """Full-integer int8 TFLite (int8 input and output), calibrated on ``representative`` features."""
    import tensorflow as tf

    def samples() -> Any:
        for feature in representative:
            yield [feature[None, ..., None].astype(np.float32)]

    converter = tf.lite.TFLiteConverter.from_keras_model(model)
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.representative_dataset = samples
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    converter.inference_input_type = tf.int8
    converter.inference_output_type = tf.int8
    # Keras prints the temporary SavedModel's path and every captured resource handle (60 lines): noise.
    with contextlib.redirect_stdout(io.StringIO()):
        blob = converter.convert()
    partial = out.with_suffix(".part")
    partial.write_bytes(blob)
    partial.replace(out)


def _quantization_entries(model_path: Path) -> dict[str, Any]:
    from handd.listen.classifier import make_interpreter

    interpreter = make_interpreter(model_path)
    entries: dict[str, Any] = {}
    for what, detail in (
        ("input", interpreter.get_input_details()[0]),
        ("output", interpreter.get_output_details()[0]),
    ):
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


def write_sidecar(model_path: Path, sidecar: dict[str, Any]) -> Path:
    """``model_path``'s sidecar, written atomically (the sha256 is taken from the file as it is now)."""
    sidecar = {**sidecar, "tflite_sha256": sha256_of(model_path)}
    path = sidecar_path(model_path)
    partial = path.with_suffix(".part")
    partial.write_text(json.dumps(sidecar, indent=2) + "\n")
    partial.replace(path)
    return path


def quick_settings(**changes: Any) -> TrainSettings:
    """`TrainSettings` with some fields changed (for tests and experiments)."""
    return replace(TrainSettings(), **changes)
