"""The classifier: a TFLite model and its sidecar, checked against each other and this code.

The sidecar (``models/kws.json`` beside ``models/kws.tflite``) is the model's description: labels, feature
parameters (which feature, and the window length the trigger must cut: `Classifier.window_samples`),
quantization, parameter count, training data, metrics and the sha256 of the .tflite. `load` refuses a model
whose sidecar disagrees with it or with the feature code.

A model has one output, the class probabilities, or two: a model whose sidecar has an ``embedding`` entry
(the Whisper encoder model) also gives the pooled encoder features of the window as its second output,
always available (`Classifier.embed`, `Prediction.embedding`) at no extra cost.

With ``embedding=True`` each `Prediction` also carries the model's embedding of the window (what
enrollment adapts on): a model's second output where it has one, else the input of the dense layer that
feeds the softmax (the pooled features), read with LiteRT's ``experimental_preserve_all_tensors``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import ModelError
from handd.listen import features, runtime
from handd.listen.features import FeatureParams

LABELS: tuple[str, ...] = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")
SIDECAR_FORMAT = "handd-model/1"
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "whisper.tflite"
"""The Whisper tiny.en encoder with its head; ``models/kws.tflite`` (DS-CNN, int8) is the low-power option
and ``models/paper.tflite`` the paper's reproduction (docs/MODEL.md)."""


def sidecar_path(model_path: str | Path) -> Path:
    return Path(model_path).with_suffix(".json")


def sha256_of(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class Quantization:
    """Affine int8 quantization: real = scale * (q - zero_point)."""

    dtype: str
    scale: float
    zero_point: int


@dataclass(frozen=True)
class Prediction:
    label: str
    confidence: float
    scores: dict[str, float]
    invoke_s: float = 0.0
    feature_s: float = 0.0
    embedding: npt.NDArray[np.float32] | None = None
    """The window's embedding (float, dequantized) when the classifier was loaded with ``embedding=True``."""


@dataclass
class Timings:
    """Seconds spent per stage in the last call (for the benchmark)."""

    quantize_s: float = 0.0
    invoke_s: float = 0.0
    dequantize_s: float = 0.0


# LiteRT's C++ logger writes this on every interpreter with XNNPACK, straight to file descriptor 2, with no
# Python switch to turn it off: it would be a stray line in every `handd classify` and in the daemon's log.
_RUNTIME_CHATTER = ("INFO: Created TensorFlow Lite XNNPACK delegate for CPU.",)


_FD2_LOCK = threading.Lock()  # one capture at a time: two interleaved dup2s would leave fd 2 on a temp file


@contextlib.contextmanager
def _runtime_chatter_dropped() -> Iterator[None]:
    """Run the block with file descriptor 2 captured; pass on every line but LiteRT's known INFO chatter."""
    with _FD2_LOCK:
        yield from _captured_fd2()


def _captured_fd2() -> Iterator[None]:
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no stderr to speak of: nothing to keep clean
        yield
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            kept = [
                line
                for line in captured.read().decode(errors="replace").splitlines(keepends=True)
                if line.strip() not in _RUNTIME_CHATTER
            ]
            if kept:
                os.write(2, "".join(kept).encode())


def make_interpreter(
    model_path: Path, threads: int = 1, xnnpack: bool = True, preserve_all_tensors: bool = False
) -> Any:
    """A TFLite interpreter; ``xnnpack=False`` uses the built-in kernels only."""
    module = runtime.interpreter_module()
    interpreter_class = module.Interpreter
    kwargs: dict[str, Any] = {"model_path": str(model_path), "num_threads": threads}
    if preserve_all_tensors:
        kwargs["experimental_preserve_all_tensors"] = True
    if not xnnpack:
        kwargs["experimental_op_resolver_type"] = module.OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES
    try:
        with warnings.catch_warnings():
            # LiteRT warns that keeping every tensor is "for debugging": it is how a single-output model's
            # embedding is read, at the cost of a few kB of activations for the models handd ships.
            warnings.filterwarnings("ignore", message=".*experimental_preserve_all_tensors.*")
            with _runtime_chatter_dropped():
                interpreter = interpreter_class(**kwargs)
                interpreter.allocate_tensors()
    except (ValueError, RuntimeError) as error:
        raise ModelError(str(model_path), f"not a usable TFLite model ({error})") from error
    return interpreter


@dataclass
class Classifier:
    """A loaded, checked model. `predict` takes a feature, `classify` takes 1 s of audio."""

    model_path: Path
    sidecar: dict[str, Any]
    params: FeatureParams
    labels: tuple[str, ...]
    input_quant: Quantization
    output_quant: Quantization
    interpreter: Any
    timings: Timings = field(default_factory=Timings)
    embedding_tensor: int | None = None
    """Index of the embedding tensor (None: `Prediction.embedding` stays None)."""
    embedding_quant: Quantization | None = None
    scores_tensor: int = -1
    """Index of the output with one value per label (set by `_check_tensors`)."""

    @property
    def sha256(self) -> str:
        """The model's sha256 (checked against the sidecar at load): what an enrollment is tied to."""
        return str(self.sidecar["tflite_sha256"])

    @classmethod
    def load(
        cls,
        model_path: str | Path = DEFAULT_MODEL,
        threads: int = 1,
        xnnpack: bool = True,
        embedding: bool = False,
    ) -> Classifier:
        path = Path(model_path)
        name = str(path)
        if not path.is_file():
            raise ModelError(name, "no such model file")
        side = sidecar_path(path)
        if not side.is_file():
            raise ModelError(str(side), "the model's sidecar is missing (every model travels with its .json)")
        try:
            sidecar = json.loads(side.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ModelError(str(side), f"sidecar is not valid JSON ({error})") from error
        if not isinstance(sidecar, dict) or sidecar.get("format") != SIDECAR_FORMAT:
            raise ModelError(str(side), f"sidecar format is not {SIDECAR_FORMAT!r}")
        digest = sha256_of(path)
        expected = str(sidecar.get("tflite_sha256"))
        if expected != digest:
            raise ModelError(name, f"sha256 {digest[:12]}... does not match the sidecar's {expected[:12]}...")
        labels = tuple(sidecar.get("labels", ()))
        if labels != LABELS:
            raise ModelError(str(side), f"labels {list(labels)} are not handd's {list(LABELS)}")
        try:
            params = FeatureParams.from_dict(dict(sidecar["feature"]), str(side))
            input_quant = Quantization(**sidecar["input"]["quantization"])
            output_quant = Quantization(**sidecar["output"]["quantization"])
        except (KeyError, TypeError) as error:
            raise ModelError(str(side), f"sidecar lacks or mangles {error}") from error
        single_output, probe = True, None
        if embedding:
            probe = make_interpreter(path, threads=1, xnnpack=False)
            single_output = len(probe.get_output_details()) == 1
        interpreter = make_interpreter(
            path, threads=threads, xnnpack=xnnpack, preserve_all_tensors=embedding and single_output
        )
        model = cls(path, sidecar, params, labels, input_quant, output_quant, interpreter)
        model._check_tensors(str(side))
        if embedding or len(interpreter.get_output_details()) > 1:
            model._find_embedding(probe)
        return model

    def _find_embedding(self, probe: Any) -> None:
        """The second output, else the activation input of the dense layer that feeds the softmax."""
        outputs = self.interpreter.get_output_details()
        index: int | None = None
        if len(outputs) > 1:
            index = next(int(d["index"]) for d in outputs if int(d["index"]) != self.scores_tensor)
        elif probe is not None:
            ops = probe._get_ops_details()
            producer = {int(t): op for op in ops for t in op["outputs"]}
            op = producer.get(int(outputs[0]["index"]))
            if op is not None and op["op_name"] == "SOFTMAX":
                op = producer.get(int(op["inputs"][0]))
            if op is not None and op["op_name"] == "FULLY_CONNECTED":
                index = int(op["inputs"][0])
        if index is None:
            raise ModelError(str(self.model_path), "exposes no embedding (no second output, no dense head)")
        detail = next(d for d in self.interpreter.get_tensor_details() if int(d["index"]) == index)
        scale, zero_point = detail["quantization"]
        dtype = np.dtype(detail["dtype"]).name
        self.embedding_tensor = index
        self.embedding_quant = Quantization(dtype, float(scale), int(zero_point))

    def _check_tensors(self, side: str) -> None:
        inp = self.interpreter.get_input_details()[0]
        outputs = self.interpreter.get_output_details()
        described = self.sidecar.get("embedding")
        if len(outputs) not in (1, 2) or (len(outputs) == 2) != isinstance(described, dict):
            raise ModelError(
                side,
                f"the model has {len(outputs)} outputs; the sidecar "
                + ("describes an embedding" if isinstance(described, dict) else "describes no embedding"),
            )
        # The scores are the output with one value per label; the other one (if any) is the embedding.
        out = min(outputs, key=lambda d: int(np.prod(d["shape"])) != len(self.labels))
        self.scores_tensor = int(out["index"])
        if isinstance(described, dict):
            extra = next(d for d in outputs if int(d["index"]) != self.scores_tensor)
            size, dtype = int(np.prod(extra["shape"])), np.dtype(extra["dtype"]).name
            if size != int(described.get("size", -1)) or dtype != "float32":
                raise ModelError(
                    side,
                    f"embedding output is {size} x {dtype}, the sidecar says "
                    f"{described.get('size')} x float32",
                )
        features.check_params(self.params, tuple(int(d) for d in inp["shape"]), str(self.model_path))
        for what, detail, quant in (("input", inp, self.input_quant), ("output", out, self.output_quant)):
            dtype = np.dtype(detail["dtype"]).name
            scale, zero_point = detail["quantization"]
            if dtype != quant.dtype:
                raise ModelError(side, f"{what} dtype is {dtype} in the model, {quant.dtype} in the sidecar")
            if dtype == "int8" and (
                not np.isclose(scale, quant.scale, rtol=1e-6) or int(zero_point) != quant.zero_point
            ):
                raise ModelError(
                    side, f"{what} quantization ({scale}, {zero_point}) disagrees with the sidecar"
                )
        if int(np.prod(out["shape"])) != len(self.labels):
            raise ModelError(
                str(self.model_path), f"output has {out['shape']} values, not {len(self.labels)}"
            )

    @property
    def input_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.interpreter.get_input_details()[0]["shape"])

    def scores(self, feature: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Class probabilities for one feature (float, as `features.compute` returns it)."""
        inp = self.interpreter.get_input_details()[0]
        t0 = time.perf_counter()
        x = feature.reshape(self.input_shape)
        if self.input_quant.dtype == "int8":
            q = np.round(x / self.input_quant.scale + self.input_quant.zero_point)
            x = np.clip(q, -128, 127).astype(np.int8)
        else:
            x = x.astype(np.float32)
        t1 = time.perf_counter()
        self.interpreter.set_tensor(inp["index"], x)
        self.interpreter.invoke()
        raw: npt.NDArray[Any] = np.asarray(self.interpreter.get_tensor(self.scores_tensor)).reshape(-1)
        t2 = time.perf_counter()
        if self.output_quant.dtype == "int8":
            probs: npt.NDArray[np.float32] = (
                raw.astype(np.float32) - self.output_quant.zero_point
            ) * np.float32(self.output_quant.scale)
        else:
            probs = np.asarray(raw, dtype=np.float32)
        self.timings = Timings(t1 - t0, t2 - t1, time.perf_counter() - t2)
        return probs

    @property
    def has_embedding(self) -> bool:
        return self.embedding_tensor is not None

    @property
    def window_samples(self) -> int:
        """Samples (16 kHz) of the window this model classifies: what the trigger must cut for it."""
        return self.params.window_samples

    def embed(self, samples: npt.NDArray[Any], rate: int = features.SAMPLE_RATE) -> npt.NDArray[np.float32]:
        """The embedding of one window of audio (for the encoder model: its pooled features, 768 values)."""
        if self.embedding_tensor is None:
            raise ModelError(str(self.model_path), "no embedding (load it with embedding=True)")
        self.scores(features.compute(samples, self.params, rate))
        embedding = self.read_embedding()
        assert embedding is not None
        return embedding

    def read_embedding(self) -> npt.NDArray[np.float32] | None:
        """The embedding of the feature the last `scores` call classified (None without ``embedding``)."""
        if self.embedding_tensor is None or self.embedding_quant is None:
            return None
        raw = np.asarray(self.interpreter.get_tensor(self.embedding_tensor)).reshape(-1)
        quant = self.embedding_quant
        if quant.dtype in ("int8", "uint8", "int16"):
            return ((raw.astype(np.float32) - quant.zero_point) * np.float32(quant.scale)).astype(np.float32)
        return raw.astype(np.float32)

    def predict(self, feature: npt.NDArray[np.float32]) -> Prediction:
        probs = self.scores(feature)
        best = int(np.argmax(probs))
        return Prediction(
            label=self.labels[best],
            confidence=float(probs[best]),
            scores={label: round(float(p), 4) for label, p in zip(self.labels, probs, strict=True)},
            invoke_s=self.timings.invoke_s,
            embedding=self.read_embedding(),
        )

    def classify(self, samples: npt.NDArray[Any], rate: int = features.SAMPLE_RATE) -> Prediction:
        """One window of audio (int16 units or int16), any rate, exactly as the daemon does it (a window of
        another length than `window_samples` is zero-padded or cut at the end: see `features.compute`)."""
        t0 = time.perf_counter()
        feature = features.compute(samples, self.params, rate)
        t1 = time.perf_counter()
        prediction = self.predict(feature)
        return dataclasses.replace(prediction, feature_s=t1 - t0)
