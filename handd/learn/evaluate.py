"""Evaluation: how well a model tells the commands apart and rejects every other word.

Numbers (`metrics`): per-class recall, balanced 9-class accuracy (the mean of the recalls), plain accuracy,
and the share of ``unknown`` clips accepted as a command. "Accepted" is the top label being a command word;
the daemon also applies a confidence threshold, so every number is also given at thresholds (a command
below the threshold counts as ``unknown``), for choosing one.

`Report` gathers results for several splits and variants (float, int8, models), writes a markdown summary,
confusion-matrix PNGs and the training curves (like the paper's Fig. 3). `main_clips` is
``handd eval clips DIR [--model M ...] [--split all|val|test] [--out DIR]``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import AudioError, HanddError
from handd.listen import features, wavfile
from handd.listen.classifier import DEFAULT_MODEL, LABELS, Classifier

UNKNOWN = LABELS.index("unknown")
THRESHOLDS: tuple[float, ...] = (0.5, 0.7)
Probabilities = npt.NDArray[np.float32]
Labels = npt.NDArray[np.int64]


def decide(probs: Probabilities, threshold: float = 0.0) -> Labels:
    """Predicted label index per row: the top label, or unknown below ``threshold``."""
    top = np.argmax(probs, axis=1)
    confident = probs[np.arange(len(top)), top] >= threshold
    return np.where(confident, top, UNKNOWN).astype(np.int64)


def confusion(y: Labels, predicted: Labels) -> npt.NDArray[np.int64]:
    """Counts, rows = true label, columns = predicted label, in `LABELS` order."""
    matrix = np.zeros((len(LABELS), len(LABELS)), np.int64)
    np.add.at(matrix, (y, predicted), 1)
    return matrix


def scores_of(y: Labels, predicted: Labels) -> dict[str, Any]:
    """Recall per class, balanced accuracy (over classes present), accuracy, unknown accepted."""
    recall = {}
    for index, label in enumerate(LABELS):
        members = y == index
        if members.any():
            recall[label] = float(np.mean(predicted[members] == index))
    unknown = y == UNKNOWN
    return {
        "clips": len(y),
        "accuracy": float(np.mean(predicted == y)) if len(y) else 0.0,
        "balanced_accuracy": float(np.mean(list(recall.values()))) if recall else 0.0,
        "per_class_recall": recall,
        "unknown_accepted": float(np.mean(predicted[unknown] != UNKNOWN)) if unknown.any() else 0.0,
    }


def metrics(y: Labels, probs: Probabilities, thresholds: Sequence[float] = THRESHOLDS) -> dict[str, Any]:
    """`scores_of` at the plain decision rule, and again at each threshold."""
    result = scores_of(y, decide(probs))
    result["at_threshold"] = {f"{t:g}": scores_of(y, decide(probs, t)) for t in thresholds}
    return result


def int8_scores(classifier: Classifier, x: npt.NDArray[np.float32]) -> Probabilities:
    """The TFLite model's probabilities for each feature (rows of ``x``)."""
    return np.stack([classifier.scores(feature) for feature in x]).astype(np.float32)


@dataclass
class Result:
    split: str
    variant: str
    y: Labels
    probs: Probabilities
    sources: list[str]
    metrics: dict[str, Any]


@dataclass
class Report:
    """Results of several (split, variant) pairs, and optionally the training history."""

    title: str
    results: list[Result] = field(default_factory=list)
    history: dict[str, list[float]] | None = None

    def add(self, split: str, variant: str, y: Labels, probs: Probabilities, sources: Sequence[str]) -> None:
        self.results.append(Result(split, variant, y, probs, list(sources), metrics(y, probs)))

    def markdown(self) -> str:
        lines = [f"# Evaluation: {self.title}", ""]
        lines += [
            "Accepted = the top label is a command; at threshold t a command below t counts as unknown.",
            "",
        ]
        lines += [
            "| split | variant | clips | balanced acc | accuracy | unknown accepted | "
            + " | ".join(f"bal acc @{t:g} | unk acc @{t:g}" for t in THRESHOLDS)
            + " |"
        ]
        lines += ["|---" * (6 + 2 * len(THRESHOLDS)) + "|"]
        for r in self.results:
            m = r.metrics
            cells = [
                r.split,
                r.variant,
                str(m["clips"]),
                _pct(m["balanced_accuracy"]),
                _pct(m["accuracy"]),
                _pct(m["unknown_accepted"]),
            ]
            for t in THRESHOLDS:
                at = m["at_threshold"][f"{t:g}"]
                cells += [_pct(at["balanced_accuracy"]), _pct(at["unknown_accepted"])]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "Per-class recall:", ""]
        lines += ["| split | variant | " + " | ".join(LABELS) + " |", "|---" * (2 + len(LABELS)) + "|"]
        for r in self.results:
            recall = r.metrics["per_class_recall"]
            lines.append(
                f"| {r.split} | {r.variant} | "
                + " | ".join(_pct(recall[k]) if k in recall else "-" for k in LABELS)
                + " |"
            )
        lines += ["", "Accuracy by source:", ""]
        lines += ["| split | variant | source | clips | accuracy |", "|---|---|---|---|---|"]
        for r in self.results:
            predicted = decide(r.probs)
            sources = np.array(r.sources)
            for source in sorted(set(r.sources)):
                chosen = sources == source
                lines.append(
                    f"| {r.split} | {r.variant} | {source} | {int(chosen.sum())} | "
                    f"{_pct(float(np.mean(predicted[chosen] == r.y[chosen])))} |"
                )
        return "\n".join(lines) + "\n"

    def write(self, folder: Path) -> str:
        """summary.md, confusion_<split>_<variant>.png, curves.png (with a history); returns the markdown."""
        folder.mkdir(parents=True, exist_ok=True)
        text = self.markdown()
        pictures = []
        for r in self.results:
            name = f"confusion_{_slug(r.split)}_{_slug(r.variant)}.png"
            plot_confusion(
                confusion(r.y, decide(r.probs)), f"{self.title}: {r.split}, {r.variant}", folder / name
            )
            pictures.append(name)
        if self.history:
            plot_curves(self.history, f"{self.title}: training", folder / "curves.png")
            pictures.append("curves.png")
        text += "\n" + "\n".join(f"![{p}]({p})" for p in pictures) + "\n"
        (folder / "summary.md").write_text(text)
        return text


def _pct(value: float) -> str:
    return f"{100 * value:.1f} %"


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")


def plot_confusion(matrix: npt.NDArray[np.int64], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    draw_confusion(ax, matrix, title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def draw_confusion(ax: Any, matrix: npt.NDArray[np.int64], title: str, font_size: float = 10) -> None:
    """A confusion matrix on a matplotlib axis: colour is the share of the row, numbers are counts."""
    share = matrix / np.maximum(matrix.sum(axis=1, keepdims=True), 1)
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(LABELS)), LABELS, rotation=45 if font_size >= 9 else 60, fontsize=font_size - 2)
    ax.set_yticks(range(len(LABELS)), LABELS, fontsize=font_size - 2)
    ax.set_xlabel("predicted", fontsize=font_size - 1)
    ax.set_ylabel("true", fontsize=font_size - 1)
    ax.set_title(title, fontsize=font_size)
    for i in range(len(LABELS)):
        for j in range(len(LABELS)):
            if matrix[i, j]:
                color = "white" if share[i, j] > 0.5 else "black"
                ax.text(
                    j, i, str(matrix[i, j]), ha="center", va="center", fontsize=font_size - 2, color=color
                )


def plot_curves(history: dict[str, list[float]], title: str, path: Path) -> None:
    """Loss and accuracy per epoch, training and validation (the paper's Fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = np.arange(1, len(history["loss"]) + 1)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    left.plot(epochs, history["loss"], "o-", markersize=3, label="training")
    left.plot(epochs, history["val_loss"], "o-", markersize=3, label="validation")
    left.set_xlabel("epoch")
    left.set_ylabel("loss")
    left.legend()
    right.plot(epochs, history["accuracy"], "o-", markersize=3, label="training accuracy")
    right.plot(epochs, history["val_accuracy"], "o-", markersize=3, label="validation accuracy")
    if "val_balanced_accuracy" in history:
        right.plot(epochs, history["val_balanced_accuracy"], label="validation balanced accuracy")
    right.set_xlabel("epoch")
    right.set_ylabel("accuracy")
    right.set_ylim(0, 1)
    right.legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


EVAL_SEED = 0
"""The split seed of `handd eval` (``load_folder``'s default, `handd train`'s default ``--seed``)."""


def main_clips(
    folder: Path, models: Sequence[Path] | None, split: str, out: Path, noisy: bool = False
) -> int:
    """``handd eval clips``: each model on the chosen split of a labelled folder; markdown on stdout.

    With ``noisy``, each clip is scored once more over the folder's background noise at 5-30 dB SNR
    (`handd.learn.augment.noisy_window`, the same windows as the noisy rows of `handd train`'s report).
    """
    from handd.learn import data
    from handd.learn.augment import noisy_window

    try:
        dataset = data.load_folder(folder)
        clips = dataset.select(split)  # type: ignore[arg-type]
        if not clips:
            print(f"handd eval clips: {folder}: no clips in split {split!r}", file=sys.stderr)
            return 2
        loaded = [Classifier.load(path) for path in (models or [DEFAULT_MODEL])]
    except HanddError as error:
        print(f"handd eval clips: {error}", file=sys.stderr)
        return 2
    try:
        noise = [wavfile.read(path) for path in dataset.noise] if noisy else []
        noise = [recording for recording in noise if recording.size > 0]
    except AudioError as error:
        print(f"handd eval clips: background noise: {error}", file=sys.stderr)
        return 2
    if noisy and not noise:
        print(
            f"handd eval clips: --noisy needs non-empty {folder}/{data.NOISE_FOLDER}/*.wav", file=sys.stderr
        )
        return 2
    windows, noisy_windows, kept, failures = [], [], [], 0
    for index, clip in enumerate(clips):
        try:
            window = wavfile.one_second(wavfile.read(clip.path))
        except AudioError as error:
            print(f"handd eval clips: skipped {error}", file=sys.stderr)
            failures += 1
            continue
        windows.append(window)
        if noisy:
            noisy_windows.append(noisy_window(window, noise, EVAL_SEED, index))
        kept.append(clip)
    y = np.array([LABELS.index(clip.label) for clip in kept], np.int64)
    report = Report(title=f"{folder} ({split} split)")
    sets = [(split, windows)] + ([(f"{split} noisy", noisy_windows)] if noisy else [])
    for name, chosen in sets:
        for model in loaded:
            x = np.stack([features.compute(w, model.params) for w in chosen])
            probs = int8_scores(model, x)
            variant = f"{model.model_path.name} ({model.input_quant.dtype})"
            report.add(name, variant, y, probs, [clip.source for clip in kept])
    print(report.write(out), end="")
    return 1 if failures else 0
