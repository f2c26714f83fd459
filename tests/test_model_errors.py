"""A sidecar of the wrong shape is a model error naming the file and the field, never a TypeError.

Every field `Classifier.load` and `SpeakerEncoder.load` read is checked against one table
(`classifier.SIDECAR_FIELDS`, `speaker.SIDECAR_FIELDS`) before it is used. Each case here breaks one field of
a copy of a shipped sidecar beside a link to the shipped .tflite; the end-to-end cases run `handd replay`,
`handd run` and `handd classify` on such a copy: exit 2, one stderr line naming the sidecar and the field,
and the hand never driven.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_helpers import HANDD, REPO, env, records, replay, write_config

from handd.errors import ModelError
from handd.listen import speaker, wavfile
from handd.listen.classifier import SIDECAR_FIELDS, Classifier, Table, read_sidecar, sidecar_path
from handd.listen.features import FeatureParams
from handd.listen.speaker import SpeakerEncoder

MODELS = REPO / "models"
Edit = Callable[[Any], Any]

pytestmark = pytest.mark.skipif(
    not all((MODELS / f"{name}.tflite").is_file() for name in ("kws", "whisper", "ge2e")),
    reason="the shipped models are not here",
)


def _set(*keys: str, value: Any = None, delete: bool = False) -> Edit:
    """An edit that sets (or deletes) the field at the key path ``keys``."""

    def edit(sidecar: Any) -> Any:
        holder = sidecar
        for key in keys[:-1]:
            holder = holder[key]
        if delete:
            del holder[keys[-1]]
        else:
            holder[keys[-1]] = value
        return sidecar

    return edit


def _broken_copy(folder: Path, name: str, edit: Edit) -> tuple[Path, Path]:
    """A link to ``models/<name>.tflite`` with a copy of its sidecar, edited: (model, sidecar)."""
    model = folder / f"{name}.tflite"
    model.symlink_to(MODELS / f"{name}.tflite")
    sidecar = edit(json.loads((MODELS / f"{name}.json").read_text()))
    sidecar_path(model).write_text(json.dumps(sidecar))
    return model, sidecar_path(model)


LABELS = ["zero", "one", "two", "three", "four", "five", "on", "off", "unknown"]
KEYWORD_CASES = [  # (model, edit, what the message says after the sidecar's path)
    ("kws", _set("labels", value=None), "labels: null is not a list of words"),
    ("kws", _set("labels", value="zero one two"), 'labels: "zero one two" is not a list of words'),
    ("kws", _set("labels", value=LABELS[:-1]), "has 8 words, not handd's 9"),
    ("kws", _set("labels", value=[*LABELS[:-1], "zero"]), "names 'zero' twice"),
    ("kws", _set("labels", delete=True), "labels is missing"),
    ("kws", _set("input", "quantization", "scale", value="0.18"), 'input.quantization.scale: "0.18" is not'),
    ("kws", _set("input", "quantization", "scale", value=-0.18), "input.quantization.scale: -0.18 is not"),
    (
        "kws",
        _set("output", "quantization", "zero_point", value=1e30),
        "output.quantization.zero_point: 1e+30",
    ),
    ("kws", _set("output", "quantization", "bits", value=8), "output.quantization: bits is not known"),
    ("kws", _set("input", "quantization", value=None), "input.quantization: null is not a JSON object"),
    ("kws", _set("input", delete=True), "input is missing"),
    ("kws", _set("feature", value="logmel"), 'feature: "logmel" is not a JSON object'),
    (
        "kws",
        _set("feature", "frame_samples", value=None),
        "feature.frame_samples: null is not a whole number",
    ),
    ("kws", _set("feature", "hop_samples", value=0), "feature.hop_samples: 0 is not a whole number"),
    ("kws", _set("feature", "n_fft", value=512.5), "feature.n_fft: 512.5 is not a whole number"),
    ("kws", _set("feature", "log_offset", value="1e-10"), 'feature.log_offset: "1e-10" is not a finite'),
    ("kws", _set("feature", "window_samples", value=True), "feature.window_samples: true is not a whole"),
    ("kws", _set("feature", "noverlap", value=256), "feature noverlap 256 is not below nperseg 256"),
    ("kws", _set("feature", "f_max_hz", value=9000.0), "is not a band below Nyquist (8000 Hz)"),
    ("kws", _set("tflite_sha256", value=5), "tflite_sha256: 5 is not a sha256"),
    ("kws", lambda sidecar: [sidecar], "the sidecar is a JSON array, not an object"),
    ("kws", lambda sidecar: 3, "the sidecar is a JSON number, not an object"),
    # The float32 model: its quantization entries were never compared with the model, so never checked.
    ("whisper", _set("input", "quantization", "scale", value=float("nan")), "input.quantization.scale: NaN"),
    ("whisper", _set("output", "quantization", "scale", value=-1.0), "output.quantization.scale: -1.0 is"),
    ("whisper", _set("output", "quantization", "zero_point", value="0"), 'zero_point: "0" is not a whole'),
    ("whisper", _set("embedding", value="768"), 'embedding: "768" is not a JSON object'),
    ("whisper", _set("embedding", "size", value="768"), 'embedding.size: "768" is not a whole number'),
]


@pytest.mark.parametrize(("name", "edit", "words"), KEYWORD_CASES, ids=[c[2][:40] for c in KEYWORD_CASES])
def test_a_malformed_model_sidecar_is_a_model_error_naming_the_sidecar_and_the_field(
    tmp_path: Path, name: str, edit: Edit, words: str
) -> None:
    model, side = _broken_copy(tmp_path, name, edit)
    with pytest.raises(ModelError) as caught:
        Classifier.load(model)
    assert caught.value.path == str(side)
    assert words in str(caught.value)


SPEAKER_CASES = [
    (lambda sidecar: [sidecar], "the sidecar is a JSON array, not an object"),
    (lambda sidecar: None, "the sidecar is a JSON null, not an object"),
    (_set("format", value=["handd-speaker/1"]), "format: [\"handd-speaker/1\"] is not 'handd-speaker/1'"),
    (_set("tflite_sha256", delete=True), "tflite_sha256 is missing"),
    (_set("input", value=None), "input: null is not a JSON object"),
    (_set("input", "n_fft", value=512), "input.n_fft: 512 is not 400"),
]


@pytest.mark.parametrize(("edit", "words"), SPEAKER_CASES, ids=[c[1][:40] for c in SPEAKER_CASES])
def test_a_malformed_speaker_sidecar_is_a_model_error_naming_it_and_the_field(
    tmp_path: Path, edit: Edit, words: str
) -> None:
    model, side = _broken_copy(tmp_path, "ge2e", edit)
    with pytest.raises(ModelError) as caught:
        SpeakerEncoder.load(model)
    assert caught.value.path == str(side)
    assert words in str(caught.value)


@pytest.mark.parametrize("name", ["kws", "ge2e"])
@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"[" * 100_000, "maximum recursion depth"),  # json.loads raised RecursionError, not ValueError
        (b"\xff\xfe{}", "'utf-8' codec can't decode byte 0xff"),
    ],
    ids=["nested 100000 deep", "not UTF-8"],
)
def test_a_sidecar_that_is_not_json_text_is_a_model_error_naming_it(
    tmp_path: Path, name: str, content: bytes, words: str
) -> None:
    model = tmp_path / f"{name}.tflite"
    model.symlink_to(MODELS / f"{name}.tflite")
    sidecar_path(model).write_bytes(content)
    with pytest.raises(ModelError) as caught:
        (SpeakerEncoder if name == "ge2e" else Classifier).load(model)
    assert caught.value.path == str(sidecar_path(model))
    assert "sidecar is not valid JSON" in str(caught.value) and words in str(caught.value)


@pytest.mark.parametrize(
    ("name", "table"),
    [
        ("kws", SIDECAR_FIELDS),
        ("paper", SIDECAR_FIELDS),
        ("whisper", SIDECAR_FIELDS),
        ("ge2e", speaker.SIDECAR_FIELDS),
    ],
)
def test_the_shipped_sidecars_fit_their_table(name: str, table: Table) -> None:
    assert read_sidecar(MODELS / f"{name}.json", table)["tflite_sha256"]


def test_the_feature_table_has_every_feature_parameter() -> None:
    feature = SIDECAR_FIELDS.fields["feature"].check
    assert isinstance(feature, Table) and feature.closed
    assert set(feature.fields) == set(FeatureParams.__dataclass_fields__)


def _quiet_wav(folder: Path) -> Path:
    path = folder / "quiet.wav"
    wavfile.write(path, np.zeros(16000, dtype=np.int16))
    return path


_HANDD_WORDS = "(handd's are zero, one, two, three, four, five, on, off, unknown)"


def _lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.strip() and "TensorFlow Lite" not in line]


END_TO_END = [
    (_set("labels", value=None), "labels: null is not a list of words"),
    (_set("input", "quantization", "scale", value="0.18"), 'input.quantization.scale: "0.18" is not'),
    (_set("feature", value="logmel"), 'feature: "logmel" is not a JSON object'),
]


@pytest.mark.parametrize(("edit", "words"), END_TO_END, ids=[c[1][:30] for c in END_TO_END])
def test_replay_with_a_malformed_sidecar_is_one_line_exit_2_and_nothing_moves(
    tmp_path: Path, edit: Edit, words: str
) -> None:
    model, side = _broken_copy(tmp_path, "kws", edit)
    result = replay(_quiet_wav(tmp_path), write_config(tmp_path, model={"path": str(model)}))
    assert result.returncode == 2, result.stderr
    [line] = _lines(result.stderr)
    assert line.startswith(f"handd replay: {side}: ") and words in line, line
    recs = records(result.stdout)
    assert [r["file"] for r in recs if r["event"] == "model_error"] == [str(side)]
    assert {r["code"] for r in recs if r["event"] == "dac"} == {0}  # the start-up relax, nothing else


def test_run_with_a_malformed_sidecar_is_one_line_exit_2_in_the_stopped_record(
    tmp_path: Path, sock_dir: Path
) -> None:
    model, side = _broken_copy(tmp_path, "kws", _set("labels", value=None))
    config = write_config(tmp_path, _quiet_wav(tmp_path), model={"path": str(model)})
    result = subprocess.run(
        [*HANDD, "run", "--config", str(config), "--socket", str(sock_dir / "c.sock")],
        capture_output=True, text=True, timeout=60, env=env(),
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert _lines(result.stderr) == [f"handd: {side}: labels: null is not a list of words " + _HANDD_WORDS]
    recs = records(result.stdout)
    assert [r["exit_code"] for r in recs if r["event"] == "stopped"] == [2]
    assert {r["code"] for r in recs if r["event"] == "dac"} == {0}


def test_classify_with_a_malformed_sidecar_is_one_line_exit_2(tmp_path: Path) -> None:
    model, side = _broken_copy(tmp_path, "kws", _set("labels", value=None))
    result = subprocess.run(
        [*HANDD, "classify", str(_quiet_wav(tmp_path)), "--model", str(model)],
        capture_output=True, text=True, timeout=60, env=env(),
    )  # fmt: skip
    assert result.returncode == 2
    assert _lines(result.stderr) == [
        f"handd classify: {side}: labels: null is not a list of words {_HANDD_WORDS}"
    ]
    assert not result.stdout
