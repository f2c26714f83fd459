"""A dedicated speaker encoder for owner-only mode: resemblyzer's GE2E d-vector, converted to TFLite.

GE2E (Wan et al. 2018, as trained and shipped by resemblyzer 0.1.4, Apache-2.0) is a 3-layer LSTM (256
units) over 40-band mel power frames (25 ms Hann windows, 10 ms hop, 16 kHz), a dense layer with ReLU and
an L2 norm: one 256-d unit vector per 1.6 s partial utterance. `handd.learn.speaker.convert` rebuilds it in
Keras with resemblyzer's weights, folds the mel filterbank in as the first (bias-free) layer, and writes
``models/ge2e.tflite`` with a sidecar; here only numpy and the TFLite runtime run it.

The front end is resemblyzer's for one window: the level raised to -30 dBFS if quieter, the window padded
to a 1.6 s partial (as `VoiceEncoder.embed_utterance` pads a short utterance), the power spectrogram of
centred frames. resemblyzer's webrtcvad trimming is not done: the trigger's window is already the speech.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import ModelError
from handd.listen.classifier import (
    Field,
    Table,
    equal_to,
    make_interpreter,
    read_sidecar,
    sha256_hex,
    sha256_of,
)

SIDECAR_FORMAT = "handd-speaker/1"
DEFAULT_SPEAKER_MODEL = Path(__file__).resolve().parents[2] / "models" / "ge2e.tflite"
SAMPLE_RATE = 16000
N_FFT = 400
HOP = 160
PARTIAL_FRAMES = 160
TARGET_DBFS = -30.0
SIDECAR_FIELDS = Table(
    {
        "format": Field(equal_to(SIDECAR_FORMAT)),
        "tflite_sha256": Field(sha256_hex),
        "input": Field(  # the front end it was converted for: this module's, or it hears other frames
            Table(
                {
                    "power_frames": Field(equal_to(PARTIAL_FRAMES)),
                    "n_fft": Field(equal_to(N_FFT)),
                    "hop": Field(equal_to(HOP)),
                    "sample_rate": Field(equal_to(SAMPLE_RATE)),
                }
            ),
            required=False,
        ),
    }
)
"""What `SpeakerEncoder.load` reads of a ``handd-speaker/1`` sidecar (`classifier.read_sidecar` checks it)."""


def power_frames(samples: npt.NDArray[Any], frames: int = PARTIAL_FRAMES) -> npt.NDArray[np.float32]:
    """(frames, N_FFT // 2 + 1) power spectrogram of float samples in [-1, 1], as librosa computes it
    (centred frames, zero padding, periodic Hann window)."""
    x = np.asarray(samples, np.float64)
    need = frames * HOP
    if x.shape[0] < need:
        x = np.pad(x, (0, need - x.shape[0]))
    padded = np.pad(x, (N_FFT // 2, N_FFT // 2))
    window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(N_FFT) / N_FFT)
    starts = np.arange(frames) * HOP
    framed = np.stack([padded[s : s + N_FFT] for s in starts]) * window
    power: npt.NDArray[np.float32] = (np.abs(np.fft.rfft(framed, axis=1)) ** 2).astype(np.float32)
    return power


def normalize_level(samples: npt.NDArray[Any], target_dbfs: float = TARGET_DBFS) -> npt.NDArray[np.float64]:
    """Raise (never lower) the level to ``target_dbfs`` RMS, as resemblyzer's ``normalize_volume``."""
    x = np.asarray(samples, np.float64)
    rms = float(np.sqrt(np.mean(x * x))) if x.size else 0.0
    if rms <= 0.0:
        return x
    gain_db = target_dbfs - 20 * np.log10(rms)
    return x * (10 ** (gain_db / 20)) if gain_db > 0 else x


@dataclass
class SpeakerEncoder:
    """The converted GE2E model: `embed(window)` -> unit 256-d voice vector."""

    path: Path
    sidecar: dict[str, Any]
    interpreter: Any

    name = "ge2e"

    @classmethod
    def load(cls, path: str | Path = DEFAULT_SPEAKER_MODEL, threads: int = 1) -> SpeakerEncoder:
        model = Path(path)
        side = model.with_suffix(".json")
        if not model.is_file() or not side.is_file():
            raise ModelError(str(model), "no speaker model (and its .json sidecar) here")
        sidecar = read_sidecar(side, SIDECAR_FIELDS)
        if sidecar["tflite_sha256"] != sha256_of(model):
            raise ModelError(str(model), "sha256 does not match the sidecar's")
        interpreter = make_interpreter(model, threads=threads)
        shape = tuple(int(d) for d in interpreter.get_input_details()[0]["shape"])
        if shape[1:] != (PARTIAL_FRAMES, N_FFT // 2 + 1):
            want = (1, PARTIAL_FRAMES, N_FFT // 2 + 1)
            raise ModelError(str(model), f"input shape {shape} is not {want}")
        return cls(model, sidecar, interpreter)

    @property
    def sha256(self) -> str:
        return str(self.sidecar["tflite_sha256"])

    @property
    def tag(self) -> str:
        """What a voice profile made with this encoder records as its encoder: ``ge2e:<sha256 prefix>``."""
        return f"{self.name}:{self.sha256[:16]}"

    def embed(self, samples: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """The voice vector of one window (int16 units, 16 kHz)."""
        x = normalize_level(np.asarray(samples, np.float64) / 32768.0)
        frames = power_frames(x)[None, :, :]
        inp = self.interpreter.get_input_details()[0]
        out = self.interpreter.get_output_details()[0]
        self.interpreter.set_tensor(inp["index"], frames)
        self.interpreter.invoke()
        vector = np.asarray(self.interpreter.get_tensor(out["index"]), np.float32).reshape(-1)
        norm = float(np.linalg.norm(vector))
        unit: npt.NDArray[np.float32] = (vector / norm if norm > 0 else vector).astype(np.float32)
        return unit
