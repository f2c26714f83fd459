"""`handd classify` as the contract says, and the sidecar checks that make a model refuse to load.

Runs the installed ``handd`` in a subprocess on the fixture WAVs in tests/data with the shipped model.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.io import wavfile as scipy_wavfile

from handd.errors import ModelError
from handd.listen import wavfile
from handd.listen.classifier import DEFAULT_MODEL, LABELS, Classifier, sidecar_path

FIXTURES = Path(__file__).parent / "data"
HANDD = Path(sys.executable).parent / "handd"
GOOD = sorted(p for p in FIXTURES.glob("*.wav") if p.name.split("_")[0] in LABELS)
BAD = [FIXTURES / "not_a_wav.wav", FIXTURES / "empty.wav", FIXTURES / "truncated.wav"]

KWS = DEFAULT_MODEL.parent / "kws.tflite"
"""The int8 DS-CNN: the sidecar-refusal cases below edit its int8 quantization entries."""

pytestmark = pytest.mark.skipif(
    not (DEFAULT_MODEL.is_file() and KWS.is_file()), reason="the shipped models are not trained yet"
)


def _classify(*paths: Path, model: Path | None = None) -> subprocess.CompletedProcess[str]:
    command = [str(HANDD), "classify", *map(str, paths)] + (["--model", str(model)] if model else [])
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)


def _records(stdout: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in stdout.splitlines()]


def test_every_fixture_gets_one_json_line_with_the_contract_keys() -> None:
    result = _classify(*GOOD)
    assert result.returncode == 0, result.stderr
    records = _records(result.stdout)
    assert [r["file"] for r in records] == [str(p) for p in GOOD]
    for record in records:
        assert set(record) == {"file", "label", "confidence", "scores"}
        assert record["label"] in LABELS
        assert set(record["scores"]) == set(LABELS)
        assert record["confidence"] == pytest.approx(max(record["scores"].values()), abs=1e-3)
        assert sum(record["scores"].values()) == pytest.approx(1.0, abs=0.05)
    # The fixtures are mostly speakers of the training split; most should come out right.
    right = sum(r["label"] == Path(r["file"]).name.split("_")[0] for r in records)
    assert right >= 0.75 * len(records), [(Path(r["file"]).name, r["label"]) for r in records]


def test_a_bad_file_is_named_the_others_are_classified_and_the_exit_is_non_zero(tmp_path: Path) -> None:
    missing = tmp_path / "missing.wav"
    good = [GOOD[0], GOOD[-1]]
    result = _classify(good[0], *BAD, missing, good[1])
    assert result.returncode != 0
    assert [r["file"] for r in _records(result.stdout)] == [str(p) for p in good]
    lines = result.stderr.strip().splitlines()
    for bad in [*BAD, missing]:
        assert any(str(bad) in line for line in lines), f"no message names {bad}: {result.stderr}"


def test_stereo_8_khz_short_and_long_clips(tmp_path: Path) -> None:
    word = wavfile.read(FIXTURES / "on_sc2test_0.wav")
    stereo = tmp_path / "stereo_44k.wav"
    from handd.listen.features import resample

    at_44k = resample(word, 16000, 44100)
    scipy_wavfile.write(stereo, 44100, np.stack([at_44k, at_44k * 0.5], axis=1).astype(np.int16))
    short = tmp_path / "short.wav"
    loud = np.flatnonzero(np.abs(word) > 0.2 * np.abs(word).max())
    wavfile.write(short, word[loud[0] : loud[0] + 6000])
    long = tmp_path / "long.wav"
    quiet = np.random.default_rng(0).standard_normal(16000 * 3) * 20
    wavfile.write(long, np.concatenate([quiet, word, quiet]))
    eight_khz = FIXTURES / "three_fsdd_2.wav"
    assert scipy_wavfile.read(eight_khz)[0] == 8000
    result = _classify(stereo, short, long, eight_khz)
    assert result.returncode == 0, result.stderr
    records = {Path(r["file"]).name: r for r in _records(result.stdout)}
    assert set(records) == {"stereo_44k.wav", "short.wav", "long.wav", "three_fsdd_2.wav"}
    reference = _records(_classify(FIXTURES / "on_sc2test_0.wav").stdout)[0]
    assert records["long.wav"]["label"] == reference["label"], "the loudest second is the word"
    assert records["stereo_44k.wav"]["label"] == reference["label"]


def test_classify_imports_neither_pyaudio_nor_tensorflow() -> None:
    code = (
        "import sys; from handd import cli; "
        f"status = cli.main(['classify', {str(GOOD[0])!r}]); "
        "heavy = sorted(m for m in ('pyaudio', 'tensorflow', 'keras') if m in sys.modules); "
        "print('HEAVY', heavy, file=sys.stderr); sys.exit(status)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    assert "HEAVY []" in result.stderr
    assert len(_records(result.stdout)) == 1


# ------------------------------------------------------------------------------------- sidecar refusal


@pytest.fixture
def model_copy(tmp_path: Path) -> Path:
    target = tmp_path / "kws.tflite"
    shutil.copy(KWS, target)
    shutil.copy(sidecar_path(KWS), sidecar_path(target))
    return target


def _edit_sidecar(model: Path, **changes: Any) -> None:
    path = sidecar_path(model)
    sidecar = json.loads(path.read_text())
    sidecar.update(changes)
    path.write_text(json.dumps(sidecar))


def test_the_shipped_model_loads(model_copy: Path) -> None:
    model = Classifier.load(model_copy)
    assert model.labels == LABELS
    assert model.input_quant.dtype == "int8" and model.output_quant.dtype == "int8"


def test_missing_sidecar_is_refused(model_copy: Path) -> None:
    sidecar_path(model_copy).unlink()
    with pytest.raises(ModelError, match="sidecar is missing"):
        Classifier.load(model_copy)


def test_sha_mismatch_is_refused(model_copy: Path) -> None:
    _edit_sidecar(model_copy, tflite_sha256="0" * 64)
    with pytest.raises(ModelError, match="sha256"):
        Classifier.load(model_copy)


def test_wrong_labels_are_refused(model_copy: Path) -> None:
    _edit_sidecar(model_copy, labels=["yes", "no"])
    with pytest.raises(ModelError, match="labels"):
        Classifier.load(model_copy)


def test_feature_shape_mismatch_is_refused(model_copy: Path) -> None:
    sidecar = json.loads(sidecar_path(model_copy).read_text())
    _edit_sidecar(model_copy, feature={**sidecar["feature"], "kind": "spectrogram", "floor_percentile": 0.0})
    with pytest.raises(ModelError, match="does not match the spectrogram feature"):
        Classifier.load(model_copy)


def test_corrupt_tflite_is_refused(model_copy: Path) -> None:
    model_copy.write_bytes(b"TFL3" + bytes(range(256)) * 4)
    from handd.listen.classifier import sha256_of

    _edit_sidecar(model_copy, tflite_sha256=sha256_of(model_copy))
    with pytest.raises(ModelError, match="not a usable TFLite model"):
        Classifier.load(model_copy)


def test_classify_names_a_refused_model(model_copy: Path) -> None:
    _edit_sidecar(model_copy, tflite_sha256="0" * 64)
    result = _classify(GOOD[0], model=model_copy)
    assert result.returncode != 0
    assert str(model_copy) in result.stderr and not result.stdout


def test_stderr_carries_no_runtime_chatter_but_keeps_real_messages() -> None:
    # LiteRT prints "INFO: Created TensorFlow Lite XNNPACK delegate for CPU." on fd 2 at the first XNNPACK
    # interpreter of a process; other writes to fd 2 while a model loads must still get through.
    script = (
        "import os\n"
        "from handd.listen import classifier\n"
        "with classifier._runtime_chatter_dropped():\n"
        "    os.write(2, b'a real message\\n')\n"
        f"classifier.Classifier.load({str(KWS)!r}, threads=1, xnnpack=True)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stderr == "a real message\n"
    raw = (
        "from handd.listen import runtime\n"
        f"runtime.interpreter_module().Interpreter(model_path={str(KWS)!r}).allocate_tensors()\n"
    )
    unfiltered = subprocess.run([sys.executable, "-c", raw], capture_output=True, text=True, timeout=60)
    assert "XNNPACK delegate" in unfiltered.stderr, "the chatter this filters is what LiteRT really prints"
