"""Labelled speech folders and their speaker-disjoint split.

A folder in Speech Commands layout has one subfolder per word plus ``_background_noise_/`` with long noise
recordings. `load_folder` reads

- ``../shared/data/speech``: label folders that are already handd's labels, and ``manifest.csv`` naming each
  file's word, source and speaker (a speaker id names one person across sources);
- the Google Speech Commands v0.02 download: 35 word folders, files ``<speaker>_nohash_<n>.wav``, and
  ``validation_list.txt`` / ``testing_list.txt`` (used as the split when present);
- any folder with label subfolders (speaker from the ``_nohash_`` prefix, else one speaker per file).

Words map onto `classifier.LABELS`: a command word is its own label, every other word is ``unknown``.

`split_speakers` puts every speaker in exactly one of train / val / test, deterministically (a hash of the
speaker and the seed orders them), source by source so every source is split: a one-speaker source trains,
a source of a few speakers gives one to val and one to test, a large source gives about 20 % each, with
speakers who said a digit spread over the splits first (digits are rare in Speech Commands).
"""

from __future__ import annotations

import csv
import hashlib
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from handd.errors import TrainingError
from handd.listen.classifier import LABELS

Split = Literal["train", "val", "test"]
SPLITS: tuple[Split, ...] = ("train", "val", "test")
NOISE_FOLDER = "_background_noise_"
COMMANDS: tuple[str, ...] = tuple(label for label in LABELS if label != "unknown")
DIGITS: tuple[str, ...] = ("zero", "one", "two", "three", "four", "five")

# The 35 words of Google Speech Commands v0.02 (the ones that are not commands are `unknown` here).
SPEECH_COMMANDS_WORDS: tuple[str, ...] = (
    "backward", "bed", "bird", "cat", "dog", "down", "eight", "five", "follow", "forward", "four", "go",
    "happy", "house", "learn", "left", "marvin", "nine", "no", "off", "on", "one", "right", "seven",
    "sheila", "six", "stop", "three", "tree", "two", "up", "visual", "wow", "yes", "zero",
)  # fmt: skip


def portable_path(path: str | Path) -> str:
    """How a sidecar or a report names a data folder or a file: as given when relative, relative to the
    working folder when under it, else by its name alone (never by this machine's absolute path)."""
    given = Path(path)
    if not given.is_absolute():
        return given.as_posix()
    try:
        return given.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return given.name


def label_of(word: str) -> str:
    """handd's label for a spoken word (or a folder name)."""
    word = word.lower()
    return word if word in COMMANDS else "unknown"


@dataclass(frozen=True)
class Clip:
    """One labelled recording."""

    path: Path
    label: str
    """One of `classifier.LABELS`."""
    word: str
    """What was said (for ``unknown``, which word)."""
    source: str
    """Where it came from (``sc2test``, ``fsdd``, ``synth-espeak``, ...)."""
    speaker: str
    """Speaker id, unique across sources."""
    split: Split | None = None
    """Fixed by the data set itself (Speech Commands lists), else None until `split_speakers`."""


@dataclass(frozen=True)
class Dataset:
    root: Path
    clips: tuple[Clip, ...]
    noise: tuple[Path, ...] = field(default=())
    """Long background recordings for mixing (``_background_noise_/*.wav``)."""

    def select(self, split: Split | Literal["all"]) -> list[Clip]:
        """Clips of one split (after `assign_splits`), or all of them."""
        if split == "all":
            return list(self.clips)
        return [clip for clip in self.clips if clip.split == split]


def load_folder(root: str | Path, seed: int = 0) -> Dataset:
    """Every clip under ``root`` with its label, source and speaker, and its split (see module doc)."""
    base = Path(root)
    if not base.is_dir():
        raise TrainingError(f"{base}: not a folder of labelled speech")
    noise_dir = base / NOISE_FOLDER
    noise = tuple(sorted(noise_dir.glob("*.wav"))) if noise_dir.is_dir() else ()
    manifest = base / "manifest.csv"
    clips = _from_manifest(base, manifest) if manifest.is_file() else _from_folders(base)
    if not clips:
        raise TrainingError(f"{base}: no labelled .wav files in label subfolders")
    return Dataset(base, tuple(assign_splits(clips, seed)), noise)


def _from_manifest(base: Path, manifest: Path) -> list[Clip]:
    clips = []
    with manifest.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = {"path", "label", "word", "source", "speaker"} - set(reader.fieldnames or ())
        if missing:
            raise TrainingError(f"{manifest}: lacks the columns {sorted(missing)}")
        for row in reader:
            if row["label"] == NOISE_FOLDER:
                continue
            label = row["label"] if row["label"] in LABELS else label_of(row["word"])
            # The manifest's speaker ids are people, whatever the source: sc2test and sc2gap share speakers.
            speaker = row["speaker"] or f"{row['source']}:{Path(row['path']).stem}"
            clips.append(Clip(base / row["path"], label, row["word"] or label, row["source"], speaker))
    return clips


def _from_folders(base: Path) -> list[Clip]:
    fixed = {name: _read_list(base / f"{name}_list.txt") for name in ("validation", "testing")}
    clips = []
    for folder in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))):
        for path in sorted(folder.glob("*.wav")):
            relative = f"{folder.name}/{path.name}"
            split: Split | None = None
            if fixed["validation"] is not None or fixed["testing"] is not None:
                split = "train"
                if fixed["validation"] and relative in fixed["validation"]:
                    split = "val"
                elif fixed["testing"] and relative in fixed["testing"]:
                    split = "test"
            speaker = path.stem.split("_nohash_")[0] if "_nohash_" in path.stem else path.stem
            word = folder.name.lower()
            clips.append(Clip(path, label_of(word), word, base.name, f"{base.name}:{speaker}", split))
    return clips


def _read_list(path: Path) -> set[str] | None:
    if not path.is_file():
        return None
    return {line.strip() for line in path.read_text().splitlines() if line.strip()}


def assign_splits(clips: Sequence[Clip], seed: int = 0) -> list[Clip]:
    """Clips with ``split`` set: the data set's own lists where it has them, else `split_speakers`."""
    free = [clip for clip in clips if clip.split is None]
    table = split_speakers(free, seed)
    return [clip if clip.split is not None else replace(clip, split=table[clip.speaker]) for clip in clips]


def split_speakers(
    clips: Iterable[Clip], seed: int = 0, val_fraction: float = 0.2, test_fraction: float = 0.2
) -> dict[str, Split]:
    """speaker -> split: speaker-disjoint, deterministic, every multi-speaker source split."""
    clips = list(clips)
    sources: dict[str, Counter[str]] = defaultdict(Counter)
    labels: dict[str, set[str]] = defaultdict(set)
    for clip in clips:
        sources[clip.speaker][clip.source] += 1
        labels[clip.speaker].add(clip.label)
    by_source: dict[str, list[str]] = defaultdict(list)
    for speaker, counts in sources.items():
        by_source[counts.most_common(1)[0][0]].append(speaker)  # a speaker lives in its main source
    table: dict[str, Split] = {}
    for _source, speakers in sorted(by_source.items()):
        n = len(speakers)
        if n < 3:
            table.update(dict.fromkeys(speakers, "train"))
            continue
        n_val = max(1, round(n * val_fraction))
        n_test = max(1, round(n * test_fraction))

        def rarity(speaker: str) -> int:
            said = labels[speaker]
            return 0 if said & set(DIGITS) else 1 if said & {"on", "off"} else 2

        ordered = sorted(speakers, key=lambda s: (rarity(s), _hash(s, seed)))
        # Deal the speakers out in a fixed pattern so each stratum lands in the splits in proportion.
        pattern = _pattern(n, n_val, n_test)
        for speaker, split in zip(ordered, pattern, strict=True):
            table[speaker] = split
    return table


def _pattern(n: int, n_val: int, n_test: int) -> list[Split]:
    """n splits with n_val 'val' and n_test 'test' spread evenly (a Bresenham deal)."""
    out: list[Split] = []
    given = {"val": 0, "test": 0}
    for i in range(n):
        due_val = (i + 1) * n_val / n - given["val"]
        due_test = (i + 1) * n_test / n - given["test"]
        if due_val >= due_test and due_val >= 0.5:
            out.append("val")
            given["val"] += 1
        elif due_test >= 0.5:
            out.append("test")
            given["test"] += 1
        else:
            out.append("train")
    return out


def _hash(speaker: str, seed: int) -> str:
    return hashlib.sha1(f"{seed}:{speaker}".encode()).hexdigest()


def summary(clips: Iterable[Clip]) -> dict[str, object]:
    """Clip and speaker counts per source and label, for the model sidecar."""
    clips = list(clips)
    return {
        "clips": len(clips),
        "speakers": len({clip.speaker for clip in clips}),
        "by_source": {
            source: {"clips": count, "speakers": len({c.speaker for c in clips if c.source == source})}
            for source, count in sorted(Counter(clip.source for clip in clips).items())
        },
        "by_label": dict(sorted(Counter(clip.label for clip in clips).items())),
    }
