"""A sidecar describes the model beside it and a model handd can feed.

Its ``input.shape`` and ``output.shape`` are the model's: `Classifier.load` compares them with the TFLite
model's input tensor and its scores output (for the Whisper model, which also outputs its embedding, the
output with one value per label), and refuses a sidecar that says otherwise, naming the sidecar, the
field, what it says and what the model has. Its ``feature.sample_rate`` is 16 kHz, the rate handd
captures at and the trigger cuts its windows at (`classifier._capture_rate`), or absent (16 kHz then).

Each case copies a shipped model and its sidecar into a temporary folder and edits the copy (the
sidecar's sha256 is still the copied model's).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from daemon_helpers import REPO

from handd.errors import ModelError
from handd.listen.classifier import Classifier, sidecar_path

MODELS = REPO / "models"
SHIPPED = ("kws", "paper", "whisper")

pytestmark = pytest.mark.skipif(
    not all((MODELS / f"{name}.tflite").is_file() for name in SHIPPED),
    reason="the shipped models are not here",
)


def _copy(folder: Path, name: str, what: str, value: Any, field: str = "shape") -> tuple[Path, Path]:
    """``models/<name>.tflite`` and its sidecar copied into ``folder``, the sidecar's ``<what>.<field>`` set
    to ``value`` (None: deleted): (model, sidecar)."""
    model = folder / f"{name}.tflite"
    shutil.copyfile(MODELS / f"{name}.tflite", model)
    sidecar = json.loads((MODELS / f"{name}.json").read_text())
    if value is None:
        del sidecar[what][field]
    else:
        sidecar[what][field] = value
    sidecar_path(model).write_text(json.dumps(sidecar))
    return model, sidecar_path(model)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_sidecar_gives_its_models_shapes(name: str) -> None:
    sidecar = json.loads((MODELS / f"{name}.json").read_text())
    model = Classifier.load(MODELS / f"{name}.tflite")
    assert sidecar["input"]["shape"] == list(model.input_shape)
    scores = next(d for d in model.interpreter.get_output_details() if int(d["index"]) == model.scores_tensor)
    assert sidecar["output"]["shape"] == [int(d) for d in scores["shape"]]


DISAGREE = [  # (model, field, the sidecar's shape, the model's)
    ("kws", "input", [1, 40, 99, 1], [1, 40, 98, 1]),
    ("kws", "input", [1, 40, 98], [1, 40, 98, 1]),  # the feature check passes it: it ignores the 1s
    ("kws", "output", [9], [1, 9]),
    ("paper", "input", [1, 71, 129, 1], [1, 129, 71, 1]),
    ("whisper", "input", [1, 150, 80], [1, 80, 150]),
    ("whisper", "output", [1, 768], [1, 9]),  # the embedding's shape: the sidecar describes the wrong output
]


@pytest.mark.parametrize(
    ("name", "what", "said", "has"), DISAGREE, ids=[f"{c[0]}-{c[1]}-{c[2]}" for c in DISAGREE]
)
def test_a_sidecar_shape_the_model_does_not_have_is_refused_naming_both(
    tmp_path: Path, name: str, what: str, said: list[int], has: list[int]
) -> None:
    model, side = _copy(tmp_path, name, what, said)
    with pytest.raises(ModelError) as caught:
        Classifier.load(model, embedding=name == "whisper")
    assert caught.value.path == str(side)
    assert str(caught.value) == f"{side}: {what}.shape: the sidecar says {said}, the model has {has}"


MALFORMED = [  # (field, value, what the message says after the sidecar's path)
    ("input", None, "input.shape is missing"),
    ("output", "1x9", 'output.shape: "1x9" is not a tensor shape'),
    ("output", [], "output.shape: [] is not a tensor shape"),
    ("input", [1, 40, 98, 0], "input.shape: [1, 40, 98, 0] is not a tensor shape"),
    ("input", [1, 40.0, 98, 1], "input.shape: [1, 40.0, 98, 1] is not a tensor shape"),
    ("output", [True, 9], "output.shape: [true, 9] is not a tensor shape"),
]


@pytest.mark.parametrize(("what", "value", "words"), MALFORMED, ids=[c[2][:40] for c in MALFORMED])
def test_a_shape_that_is_not_one_is_a_model_error_naming_the_field(
    tmp_path: Path, what: str, value: Any, words: str
) -> None:
    model, side = _copy(tmp_path, "kws", what, value)
    with pytest.raises(ModelError) as caught:
        Classifier.load(model)
    assert caught.value.path == str(side)
    assert words in str(caught.value)


@pytest.mark.parametrize(
    ("name", "rate"), [("kws", 8000), ("kws", 44100), ("whisper", 48000), ("paper", 22050)]
)
def test_a_model_at_another_sample_rate_is_refused_naming_the_field(
    tmp_path: Path, name: str, rate: int
) -> None:
    model, side = _copy(tmp_path, name, "feature", rate, field="sample_rate")
    with pytest.raises(ModelError) as caught:
        Classifier.load(model)
    assert caught.value.path == str(side)
    assert str(caught.value) == (
        f"{side}: feature.sample_rate: {rate} is not 16000: handd captures and cuts its windows at 16000 Hz"
    )


def test_a_sidecar_without_a_sample_rate_is_16_khz(tmp_path: Path) -> None:
    model, _ = _copy(tmp_path, "kws", "feature", None, field="sample_rate")
    assert Classifier.load(model).params.sample_rate == 16000


def test_a_folder_given_as_the_model_is_named_a_folder(tmp_path: Path) -> None:
    folder = tmp_path / "models"
    folder.mkdir()
    with pytest.raises(ModelError, match="is a folder, not a model file"):  # was: 'no such model file'
        Classifier.load(folder)
