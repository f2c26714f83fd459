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


# ------------------------------------------------------------------------------ counting people, not clips

SPEECH_COMMANDS_SOURCES: tuple[str, ...] = ("sc2test", "sc2gap", "sc1vinsis", "sc09wids")
"""The sources that are Google Speech Commands clips (one speaker-id scheme: they share speakers)."""
SOURCE_GROUPS: dict[str, tuple[str, ...]] = {"speech commands": SPEECH_COMMANDS_SOURCES}
"""Groups of sources scored together beside each source (a group's speakers are counted once)."""
BOOTSTRAP_REPLICATES = 2000
Interval = tuple[float, float]


@dataclass(frozen=True)
class PeopleScore:
    """Speaker-balanced scores of one group of clips (a split, one source of it, or a group of sources).

    Within each class every speaker who said it counts once, whatever the number of their clips (the
    speaker's recall of that class); the classes are then averaged. One speaker with 50 takes of "four"
    weighs as much as one with a single take, so no source or voice dominates a figure.
    """

    group: str
    clips: int
    speakers: int
    balanced_accuracy: float
    """Mean over the classes present of the speaker-balanced recall."""
    balanced_accuracy_ci95: Interval
    unknown_accepted: float
    """Speaker-balanced share of ``unknown`` clips accepted as a command (0 without unknown clips: see
    `accepted_cell`)."""
    unknown_accepted_ci95: Interval
    per_class_recall: dict[str, float]
    """Speaker-balanced recall per class present."""
    per_class_speakers: dict[str, int]
    clip_balanced_accuracy: float
    """The clip-counted balanced accuracy (`scores_of`), for comparison."""

    def accepted_cell(self) -> str:
        """Unknown accepted with its interval, or ``-`` when the group holds no unknown clips."""
        if "unknown" not in self.per_class_recall:
            return "-"
        return _pct_ci(self.unknown_accepted, self.unknown_accepted_ci95)

    def to_dict(self) -> dict[str, Any]:
        return {
            "group": self.group,
            "clips": self.clips,
            "speakers": self.speakers,
            "balanced_accuracy": round(self.balanced_accuracy, 4),
            "balanced_accuracy_ci95": [round(v, 4) for v in self.balanced_accuracy_ci95],
            "unknown_accepted": round(self.unknown_accepted, 4),
            "unknown_accepted_ci95": [round(v, 4) for v in self.unknown_accepted_ci95],
            "per_class_recall": {k: round(v, 4) for k, v in self.per_class_recall.items()},
            "per_class_speakers": self.per_class_speakers,
            "clip_balanced_accuracy": round(self.clip_balanced_accuracy, 4),
        }


@dataclass(frozen=True)
class PeopleReport:
    """`PeopleScore` of all the clips and of each source and source group, at one decision rule."""

    overall: PeopleScore
    by_source: tuple[PeopleScore, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"overall": self.overall.to_dict(), "by_source": [s.to_dict() for s in self.by_source]}

    def markdown(self) -> str:
        """A table: the overall row first, then each source and group."""
        lines = [
            "| clips of | clips | speakers | speaker-balanced acc (95 % interval) | "
            "unknown accepted (95 % interval) | clip-counted bal acc |",
            "|---|---|---|---|---|---|",
        ]
        for s in (self.overall, *self.by_source):
            accuracy = _pct_ci(s.balanced_accuracy, s.balanced_accuracy_ci95)
            accepted = s.accepted_cell()
            lines.append(
                f"| {s.group} | {s.clips} | {s.speakers} | {accuracy} | {accepted} "
                f"| {_pct(s.clip_balanced_accuracy)} |"
            )
        return "\n".join(lines) + "\n"


def speaker_weights(y: Labels, speakers: Sequence[str]) -> npt.NDArray[np.float64]:
    """Per-clip weights that make a weighted mean of correctness the speaker-balanced accuracy.

    A clip of class c by speaker s weighs 1 / (clips of s in c x speakers of c x classes present); the
    weights sum to 1. Use them wherever validation chooses something (an epoch, a bias, a threshold), so
    that a source with few speakers and many takes does not choose it.
    """
    y = np.asarray(y, np.int64)
    who = np.asarray(speakers, dtype=object)
    if len(who) != len(y):
        raise ValueError(f"{len(y)} labels but {len(who)} speakers")
    weights = np.zeros(len(y))
    classes = np.unique(y)
    for label in classes:
        members = y == label
        names, index, counts = np.unique(who[members], return_inverse=True, return_counts=True)
        weights[members] = 1.0 / (counts[index] * len(names) * len(classes))
    return weights


def speaker_balanced(
    y: Labels,
    predicted: Labels,
    speakers: Sequence[str],
    group: str = "all",
    replicates: int = BOOTSTRAP_REPLICATES,
    seed: int = 0,
) -> PeopleScore:
    """Speaker-balanced accuracy and unknown accepted of ``predicted`` against ``y``, with 95 % intervals.

    The interval is the wider of two:

    - a two-stage bootstrap over people: each replicate draws the group's speakers with replacement (all
      of a speaker's classes come along), then each drawn speaker's clips of each class with replacement,
      and recomputes the balanced figure (2.5th-97.5th percentile of the replicates). The first stage is
      how much the figure would move with other people, the second with other takes of the same people.
      A class that no drawn speaker said is left out of that replicate's mean.
    - the Jeffreys interval Beta(k + 1/2, n - k + 1/2) on the effective number of clips (Kish's
      n = 1 / sum of squared `speaker_weights`, k = the figure x n): the floor that the clip count allows,
      so that a group whose every clip is right (where every replicate agrees) still gets a width.

    With only a few speakers of a class (3 say "four" on the test split) the percentile bootstrap is, if
    anything, too narrow: read such intervals as a floor on the uncertainty.
    """
    y = np.asarray(y, np.int64)
    predicted = np.asarray(predicted, np.int64)
    who = np.asarray(speakers, dtype=object)
    if not (len(y) == len(predicted) == len(who)):
        raise ValueError(f"{len(y)} labels, {len(predicted)} predictions and {len(who)} speakers")
    if len(y) == 0:
        raise ValueError(f"{group}: no clips to score")
    names, speaker_index = np.unique(who, return_inverse=True)
    classes = np.unique(y)
    n = np.zeros((len(names), len(classes)), np.int64)
    k = np.zeros((len(names), len(classes)), np.int64)
    class_index = np.searchsorted(classes, y)
    np.add.at(n, (speaker_index, class_index), 1)
    np.add.at(k, (speaker_index, class_index), (predicted == y).astype(np.int64))
    said = n > 0
    recall_of = np.divide(k, n, out=np.zeros(k.shape), where=said)
    per_class = recall_of.sum(axis=0) / said.sum(axis=0)
    balanced = float(per_class.mean())
    weights = speaker_weights(y, list(who))

    rng = np.random.default_rng(seed)
    drawn = rng.multinomial(len(names), np.full(len(names), 1.0 / len(names)), size=replicates)
    recall_draws = np.zeros((replicates, *k.shape))
    recall_draws[:, said] = (
        rng.binomial(n[said], recall_of[said], size=(replicates, int(said.sum()))) / n[said]
    )
    weight = drawn[:, :, None] * said[None, :, :].astype(np.float64)  # (replicates, speakers, classes)
    present = weight.sum(axis=1)
    class_means = np.divide(
        (weight * recall_draws).sum(axis=1), present, out=np.zeros_like(present), where=present > 0
    )
    counted = present > 0
    replicate_balanced = (class_means * counted).sum(axis=1) / np.maximum(counted.sum(axis=1), 1)
    balanced_ci = _hull(
        _percentile_interval(replicate_balanced, balanced), _jeffreys(balanced, _effective_count(weights))
    )
    unknown_column = np.flatnonzero(classes == UNKNOWN)
    if unknown_column.size:
        column = int(unknown_column[0])
        unknown_recall = float(per_class[column])
        keep = counted[:, column]
        recall_ci = _hull(
            _percentile_interval(class_means[keep, column], unknown_recall),
            _jeffreys(unknown_recall, _effective_count(weights[y == UNKNOWN])),
        )
        unknown_accepted, unknown_ci = 1.0 - unknown_recall, (1.0 - recall_ci[1], 1.0 - recall_ci[0])
    else:
        unknown_accepted, unknown_ci = 0.0, (0.0, 0.0)
    return PeopleScore(
        group=group,
        clips=len(y),
        speakers=len(names),
        balanced_accuracy=balanced,
        balanced_accuracy_ci95=balanced_ci,
        unknown_accepted=unknown_accepted,
        unknown_accepted_ci95=unknown_ci,
        per_class_recall={LABELS[int(c)]: float(r) for c, r in zip(classes, per_class, strict=True)},
        per_class_speakers={LABELS[int(c)]: int(s) for c, s in zip(classes, said.sum(axis=0), strict=True)},
        clip_balanced_accuracy=float(scores_of(y, predicted)["balanced_accuracy"]),
    )


def _effective_count(weights: npt.NDArray[np.float64]) -> float:
    """Kish's effective sample size of a weighted mean."""
    return float(weights.sum() ** 2 / np.sum(weights * weights))


def _jeffreys(share: float, count: float) -> Interval:
    """The Jeffreys 95 % interval of a share observed on ``count`` (possibly fractional) trials."""
    from scipy.stats import beta

    hits = share * count
    low = 0.0 if hits <= 0 else float(beta.ppf(0.025, hits + 0.5, count - hits + 0.5))
    high = 1.0 if hits >= count else float(beta.ppf(0.975, hits + 0.5, count - hits + 0.5))
    return (low, high)


def _hull(a: Interval, b: Interval) -> Interval:
    return (min(a[0], b[0]), max(a[1], b[1]))


def _percentile_interval(values: npt.NDArray[np.float64], point: float) -> Interval:
    if values.size == 0:
        return (point, point)
    low, high = np.percentile(values, [2.5, 97.5])
    return (min(float(low), point), max(float(high), point))


def people(
    y: Labels,
    predicted: Labels,
    speakers: Sequence[str],
    sources: Sequence[str],
    groups: dict[str, tuple[str, ...]] | None = None,
    replicates: int = BOOTSTRAP_REPLICATES,
    seed: int = 0,
) -> PeopleReport:
    """`speaker_balanced` of all clips, of each source, and of each group of sources that is present
    (`SOURCE_GROUPS` by default: the Speech Commands speakers alone)."""
    y = np.asarray(y, np.int64)
    predicted = np.asarray(predicted, np.int64)
    who = np.asarray(speakers, dtype=object)
    origin = np.asarray(sources, dtype=object)
    if len(origin) != len(y):
        raise ValueError(f"{len(y)} labels but {len(origin)} sources")

    def score(chosen: npt.NDArray[np.bool_], name: str) -> PeopleScore:
        return speaker_balanced(y[chosen], predicted[chosen], list(who[chosen]), name, replicates, seed)

    overall = score(np.ones(len(y), bool), "all")
    rows = [score(origin == source, source) for source in sorted(set(origin.tolist()))]
    for name, members in (SOURCE_GROUPS if groups is None else groups).items():
        chosen = np.isin(origin, members)
        if chosen.any() and len(set(origin[chosen].tolist())) > 1:
            rows.append(score(chosen, name))
    return PeopleReport(overall, tuple(rows))


def people_metrics(
    y: Labels,
    probs: Probabilities,
    speakers: Sequence[str],
    sources: Sequence[str],
    thresholds: Sequence[float] = THRESHOLDS,
) -> dict[str, PeopleReport]:
    """`people` at the top label (key ``top``) and at each threshold (key ``@t``)."""
    out = {"top": people(y, decide(probs), speakers, sources)}
    for t in thresholds:
        out[f"@{t:g}"] = people(y, decide(probs, t), speakers, sources)
    return out


def _pct_ci(value: float, interval: Interval) -> str:
    return f"{_pct(value)} ({100 * interval[0]:.1f}-{100 * interval[1]:.1f})"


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
    speakers: list[str]
    metrics: dict[str, Any]
    people: dict[str, PeopleReport]
    """`people_metrics`: speaker-balanced, per source, at the top label and each threshold."""


@dataclass
class Report:
    """Results of several (split, variant) pairs, and optionally the training history."""

    title: str
    results: list[Result] = field(default_factory=list)
    history: dict[str, list[float]] | None = None
    notes: list[str] = field(default_factory=list)
    """Markdown lines of a section after the figures (e.g. what fine-tuning kept)."""
    notes_title: str = "Training"
    """That section's heading."""
    thresholds: tuple[float, ...] = THRESHOLDS
    """The thresholds each result is also scored at (a column pair each), in order."""

    def add(
        self,
        split: str,
        variant: str,
        y: Labels,
        probs: Probabilities,
        sources: Sequence[str],
        speakers: Sequence[str],
    ) -> Result:
        result = Result(
            split,
            variant,
            y,
            probs,
            list(sources),
            list(speakers),
            metrics(y, probs, self.thresholds),
            people_metrics(y, probs, speakers, sources, self.thresholds),
        )
        self.results.append(result)
        return result

    def markdown(self) -> str:
        rules = ["top", *(f"@{t:g}" for t in self.thresholds)]
        lines = [f"# Evaluation: {self.title}", ""]
        lines += [
            "unk accepted = the share of unknown clips (other words) accepted as a command: the top",
            "label is a command (at threshold t: and scores t or more; below t a command counts as",
            "unknown). Lower is better. Confusion matrices: the top label, no threshold.",
            "Speaker-balanced: within each class every speaker counts once (their recall of it), then",
            "the classes are averaged; 95 % intervals from a two-stage bootstrap over the speakers and",
            "their clips (`handd.learn.evaluate.speaker_balanced`). Clip-counted figures follow.",
            "",
            "## Speaker-balanced",
            "",
            "| split | variant | clips | speakers | "
            + " | ".join(f"bal acc {r} | unk accepted {r}" for r in rules)
            + " |",
            "|---" * (4 + 2 * len(rules)) + "|",
        ]
        for r in self.results:
            cells = [r.split, r.variant, str(len(r.y)), str(r.people["top"].overall.speakers)]
            for rule in rules:
                o = r.people[rule].overall
                cells += [
                    _pct_ci(o.balanced_accuracy, o.balanced_accuracy_ci95),
                    o.accepted_cell(),
                ]
            lines.append("| " + " | ".join(cells) + " |")
        lines += [
            "",
            "By source (speaker-balanced within the source), at the top label and at each threshold:",
            "",
        ]
        lines += [
            "| split | variant | source | clips | speakers | "
            + " | ".join(f"bal acc {r} | unk accepted {r}" for r in rules)
            + " |",
            "|---" * (5 + 2 * len(rules)) + "|",
        ]
        for r in self.results:
            for index, row in enumerate(r.people["top"].by_source):
                cells = [r.split, r.variant, row.group, str(row.clips), str(row.speakers)]
                for rule in rules:
                    s = r.people[rule].by_source[index]
                    cells += [
                        _pct_ci(s.balanced_accuracy, s.balanced_accuracy_ci95),
                        s.accepted_cell(),
                    ]
                lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "Speaker-balanced recall per class (speakers who said it), top label:", ""]
        lines += ["| split | variant | " + " | ".join(LABELS) + " |", "|---" * (2 + len(LABELS)) + "|"]
        for r in self.results:
            o = r.people["top"].overall
            lines.append(
                f"| {r.split} | {r.variant} | "
                + " | ".join(
                    f"{_pct(o.per_class_recall[k])} ({o.per_class_speakers[k]})"
                    if k in o.per_class_recall
                    else "-"
                    for k in LABELS
                )
                + " |"
            )
        lines += ["", "## Clip-counted (every clip counts once)", ""]
        lines += [
            "| split | variant | clips | balanced acc | accuracy | unknown accepted | "
            + " | ".join(f"bal acc @{t:g} | unk accepted @{t:g}" for t in self.thresholds)
            + " |"
        ]
        lines += ["|---" * (6 + 2 * len(self.thresholds)) + "|"]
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
            for t in self.thresholds:
                at = m["at_threshold"][f"{t:g}"]
                cells += [_pct(at["balanced_accuracy"]), _pct(at["unknown_accepted"])]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "Per-class recall, clip-counted:", ""]
        lines += ["| split | variant | " + " | ".join(LABELS) + " |", "|---" * (2 + len(LABELS)) + "|"]
        for r in self.results:
            recall = r.metrics["per_class_recall"]
            lines.append(
                f"| {r.split} | {r.variant} | "
                + " | ".join(_pct(recall[k]) if k in recall else "-" for k in LABELS)
                + " |"
            )
        if self.notes:
            lines += ["", f"## {self.notes_title}", "", *self.notes]
        return "\n".join(lines) + "\n"

    def write(self, folder: Path) -> str:
        """summary.md, confusion_<split>_<variant>.png, curves.png (with a history); returns the markdown."""
        folder.mkdir(parents=True, exist_ok=True)
        text = self.markdown()
        pictures = []
        for r in self.results:
            name = f"confusion_{_slug(r.split)}_{_slug(r.variant)}.png"
            plot_confusion(
                confusion(r.y, decide(r.probs)),
                f"{self.title}: {r.split}, {r.variant} (top label)",
                folder / name,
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
    from matplotlib.ticker import MaxNLocator

    left.plot(epochs, history["loss"], "o-", markersize=3, label="training (class-weighted)")
    left.plot(epochs, history["val_loss"], "o-", markersize=3, label="validation")
    left.set_xlabel("epoch")
    left.set_ylabel("loss")
    left.legend()
    right.plot(epochs, history["accuracy"], "o-", markersize=3, label="training accuracy")
    right.plot(epochs, history["val_accuracy"], "o-", markersize=3, label="validation accuracy")
    if "val_balanced_accuracy" in history:
        right.plot(epochs, history["val_balanced_accuracy"], label="validation balanced accuracy")
    right.set_xlabel("epoch")
    for axis in (left, right):
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole
    right.set_ylabel("accuracy")
    right.set_ylim(0, 1)
    right.legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


EVAL_SEED = 0
"""The split seed of `handd eval` (``load_folder``'s default, `handd train`'s default ``--seed``)."""


def report_thresholds(extra: Sequence[float] = ()) -> tuple[float, ...]:
    """`THRESHOLDS` and then ``extra`` (an installation's own threshold, say), each once, in that order."""
    chosen: list[float] = []
    for t in (*THRESHOLDS, *extra):
        if not 0.0 <= t <= 1.0:
            raise ValueError(f"threshold {t:g} is outside 0-1")
        if t not in chosen:
            chosen.append(float(t))
    return tuple(chosen)


def main_clips(
    folder: Path,
    models: Sequence[Path] | None,
    split: str,
    out: Path,
    noisy: bool = False,
    thresholds: Sequence[float] = (),
) -> int:
    """``handd eval clips``: each model on the chosen split of a labelled folder; markdown on stdout.

    With ``noisy``, each clip is scored once more over the folder's background noise at 5-30 dB SNR
    (`handd.learn.augment.noisy_window`, the same windows as the noisy rows of `handd train`'s report).
    Every figure is given at the top label, at `THRESHOLDS` and at each of ``thresholds`` (the CLI adds
    the config's ``decision.threshold``: the installed operating point).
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
    recordings, kept, places, skipped = [], [], [], []
    for index, clip in enumerate(clips):
        try:
            recordings.append(wavfile.read(clip.path))
            places.append(index)  # the clip's place in the split seeds its noisy window
        except AudioError as error:
            print(f"handd eval clips: skipped {error}", file=sys.stderr)
            skipped.append(clip)
            continue
        kept.append(clip)
    y = np.array([LABELS.index(clip.label) for clip in kept], np.int64)
    # The folder as a relative path or its name: the report travels, this machine's paths should not.
    title = f"{data.portable_path(folder)} ({split} split)"
    report = Report(title=title, thresholds=report_thresholds(thresholds))
    if skipped:
        # The report travels without the stderr that said so: it says itself which clips it left out.
        names = ", ".join(data.portable_path(clip.path.relative_to(folder)) for clip in skipped)
        report.notes_title = "Clips left out"
        report.notes = [f"Left out: {len(skipped)} clip(s) that are not readable WAV files ({names})."]
    for model in loaded:
        # Each model gets the window length its sidecar asks for (1 s, or 1.5 s for the Whisper encoder).
        windows = [wavfile.one_second(samples, model.window_samples) for samples in recordings]
        sets = [(split, windows)]
        if noisy:
            noisy_windows = [
                noisy_window(w, noise, EVAL_SEED, i) for w, i in zip(windows, places, strict=True)
            ]
            sets.append((f"{split} noisy", noisy_windows))
        for name, chosen in sets:
            x = np.stack([features.compute(w, model.params) for w in chosen])
            probs = int8_scores(model, x)
            variant = f"{model.model_path.name} ({model.input_quant.dtype})"
            report.add(
                name, variant, y, probs, [clip.source for clip in kept], [clip.speaker for clip in kept]
            )
    print(report.write(out), end="")
    return 1 if skipped else 0
