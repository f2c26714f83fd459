"""Speech detectors the trigger can use in place of its own energy test, one decision per trigger frame.

`Trigger` cuts the stream into fixed frames (``trigger.frame_ms``) and asks a `FrameVad` whether each is
speech. ``trigger.vad`` chooses:

- ``energy`` (no object here): the trigger's own band-limited level against its adaptive noise floor;
- ``webrtc``: the WebRTC VAD's GMM (`webrtcvad`, from the ``webrtcvad-wheels`` package), one call per
  10, 20 or 30 ms frame, ``trigger.webrtc_mode`` 0-3 (3 rejects the most non-speech);
- ``silero``: Silero VAD v6 (MIT), its 16 kHz ONNX model run with onnxruntime (no torch), on 512-sample
  chunks with its 64-sample context and its recurrent state carried over. Its probability holds for the
  frames until the next chunk is complete (so it lags up to 32 ms); speech begins at
  ``trigger.silero_threshold`` and ends below that minus 0.15, as silero-vad's own segmenter does.

Each keeps its own leftovers and state, so a detector sees the same frames in any chunking of the stream
(the trigger's chunk-size invariance holds for every choice). The libraries are imported when a detector is
made, so the daemon needs them only when the config asks for them (the ``vad`` extra).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from handd.errors import ConfigError
from handd.listen.features import SAMPLE_RATE

Float64Array = npt.NDArray[np.float64]
VADS: tuple[str, ...] = ("energy", "webrtc", "silero")
SILERO_NAME = "silero_vad_16k_op15.onnx"
"""Silero VAD v6's 16 kHz ONNX model, copied unchanged from the ``silero-vad`` 6.3 wheel (MIT licence,
``models/silero_vad.LICENSE``)."""
SILERO_MODEL = Path(__file__).resolve().parents[2] / "models" / SILERO_NAME
"""Where it is in a checkout."""


def silero_model() -> Path:
    """The Silero model: the checkout's ``models/``, else where `make install` puts the models.

    An installed handd is a venv (``/opt/handd``) whose ``share/handd/models/`` holds them
    (scripts/install.sh), so the package's own directory has no ``models/`` beside it.
    """
    if SILERO_MODEL.is_file():
        return SILERO_MODEL
    return Path(sys.prefix) / "share" / "handd" / "models" / SILERO_NAME


class FrameVad(Protocol):
    """Speech or not, for each trigger frame in turn (int16 units, 16 kHz, always the same length)."""

    def is_speech(self, frame: Float64Array) -> bool: ...


class WebRtcVad:
    """The WebRTC VAD on every trigger frame."""

    def __init__(self, mode: int, frame_samples: int) -> None:
        if frame_samples * 1000 not in (10 * SAMPLE_RATE, 20 * SAMPLE_RATE, 30 * SAMPLE_RATE):
            raise ConfigError(
                "trigger.frame_ms", f"{frame_samples * 1000 / SAMPLE_RATE:g} ms; webrtc needs 10, 20 or 30"
            )
        try:
            import webrtcvad
        except ImportError as error:
            raise ConfigError(
                "trigger.vad",
                f"webrtc needs the webrtcvad-wheels package (pip install 'handd[vad]'): {error}",
            ) from error
        self._vad = webrtcvad.Vad(mode)

    def is_speech(self, frame: Float64Array) -> bool:
        pcm = np.clip(np.round(frame), -32768, 32767).astype("<i2").tobytes()
        return bool(self._vad.is_speech(pcm, SAMPLE_RATE))


class SileroVad:
    """Silero VAD through onnxruntime, on 512-sample chunks (see the module docstring)."""

    CHUNK = 512
    CONTEXT = 64

    def __init__(self, threshold: float, model_path: Path | None = None) -> None:
        model_path = silero_model() if model_path is None else model_path
        try:
            import onnxruntime
        except ImportError as error:
            raise ConfigError(
                "trigger.vad", f"silero needs onnxruntime (pip install 'handd[vad]'): {error}"
            ) from error
        if not model_path.is_file():
            raise ConfigError("trigger.vad", f"silero: {model_path} is missing")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self._session: Any = onnxruntime.InferenceSession(
            str(model_path), options, providers=["CPUExecutionProvider"]
        )
        self.threshold = threshold
        self.release = max(threshold - 0.15, 0.01)
        self._state = np.zeros((2, 1, 128), np.float32)
        self._sr = np.array(SAMPLE_RATE, np.int64)
        self._buffer = np.zeros(self.CONTEXT + self.CHUNK, np.float32)  # context, then the chunk filling
        self._filled = 0
        self._speech = False
        self.probability = 0.0
        """The last chunk's speech probability."""

    def is_speech(self, frame: Float64Array) -> bool:
        x = (np.asarray(frame, np.float64) / 32768.0).astype(np.float32)
        while x.size:
            take = min(self.CHUNK - self._filled, x.size)
            start = self.CONTEXT + self._filled
            self._buffer[start : start + take] = x[:take]
            self._filled += take
            x = x[take:]
            if self._filled == self.CHUNK:
                self._run()
        return self._speech

    def _run(self) -> None:
        out, self._state = self._session.run(
            None, {"input": self._buffer[None, :], "state": self._state, "sr": self._sr}
        )
        self.probability = float(out[0, 0])
        self._speech = self.probability >= (self.release if self._speech else self.threshold)
        self._buffer[: self.CONTEXT] = self._buffer[-self.CONTEXT :]
        self._filled = 0


def make(
    kind: str, frame_samples: int, webrtc_mode: int = 3, silero_threshold: float = 0.5
) -> FrameVad | None:
    """The detector ``trigger.vad`` names; None for ``energy`` (the trigger's own test)."""
    if kind == "energy":
        return None
    if kind == "webrtc":
        return WebRtcVad(webrtc_mode, frame_samples)
    if kind == "silero":
        return SileroVad(silero_threshold)
    raise ConfigError("trigger.vad", f"{kind!r} is not one of {', '.join(VADS)}")
