"""The owner-only speaker encoder (models/ge2e.tflite, resemblyzer's GE2E converted): loads, checks its
sidecar, and tells the felix fixture's voice from others' (the real figures: docs/ENROLL.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from handd.errors import ModelError
from handd.listen import wavfile
from handd.listen.speaker import DEFAULT_SPEAKER_MODEL, SpeakerEncoder, power_frames

DATA = Path(__file__).parent / "data"
pytestmark = pytest.mark.skipif(not DEFAULT_SPEAKER_MODEL.is_file(), reason="no models/ge2e.tflite")


def test_the_same_voice_matches_better_than_others() -> None:
    encoder = SpeakerEncoder.load()
    assert encoder.tag.startswith("ge2e:") and len(encoder.tag) == 5 + 16
    vectors = {
        name: encoder.embed(wavfile.one_second(wavfile.read(DATA / f"{name}.wav")))
        for name in ("two_felix_3", "three_felix_3", "four_felix_3", "two_sc2gap_1", "two_fsdd_2")
    }
    for vector in vectors.values():
        assert vector.shape == (256,) and abs(float(np.linalg.norm(vector)) - 1.0) < 1e-4
    felix = (vectors["three_felix_3"] + vectors["four_felix_3"]) / 2
    assert vectors["two_felix_3"] @ felix > max(
        vectors["two_sc2gap_1"] @ felix, vectors["two_fsdd_2"] @ felix
    )


def test_power_frames_pad_a_window_to_one_partial() -> None:
    frames = power_frames(np.zeros(16000))
    assert frames.shape == (160, 201) and not frames.any()


def test_a_speaker_model_whose_sidecar_disagrees_is_refused(tmp_path: Path) -> None:
    model = tmp_path / "ge2e.tflite"
    shutil.copy(DEFAULT_SPEAKER_MODEL, model)
    sidecar = json.loads(DEFAULT_SPEAKER_MODEL.with_suffix(".json").read_text())
    sidecar["tflite_sha256"] = "0" * 64
    model.with_suffix(".json").write_text(json.dumps(sidecar))
    with pytest.raises(ModelError, match="sha256"):
        SpeakerEncoder.load(model)
    with pytest.raises(ModelError, match="no speaker model"):
        SpeakerEncoder.load(tmp_path / "missing.tflite")
