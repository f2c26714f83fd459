"""Speech Commands-style folders made of the repository's fixture clips (tests never read ../shared)."""

from __future__ import annotations

import shutil
from pathlib import Path

from handd.listen.classifier import LABELS

FIXTURES = Path(__file__).parent / "data"


def labelled_folder(root: Path, words: tuple[str, ...] = LABELS) -> Path:
    """The fixture clips of ``words`` under ``root``, one subfolder per word (the file name's first word)."""
    for wav in FIXTURES.glob("*.wav"):
        word = wav.name.split("_")[0]
        if word in words:
            (root / word).mkdir(parents=True, exist_ok=True)
            shutil.copy(wav, root / word / wav.name)
    return root
