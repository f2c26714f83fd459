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
import math
import os
import sys
import tempfile
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import ModelError
from handd.listen import features, runtime
from handd.listen.features import FEATURE_KINDS, FeatureParams

LABELS: tuple[str, ...] = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")
SIDECAR_FORMAT = "handd-model/1"
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "whisper.tflite"
"""The Whisper tiny.en encoder with its head; ``models/kws.tflite`` (DS-CNN, int8) is the low-power option
and ``models/paper.tflite`` the paper's reproduction (docs/MODEL.md)."""


def sidecar_path(model_path: str | Path) -> Path:
    return Path(model_path).with_suffix(".json")


def sha256_of(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# -- the sidecar's fields: every one the code reads, checked in one walk before any of them is used, so a
# sidecar of the wrong shape is a `ModelError` naming the file and the field, never a TypeError later on.

Check = Callable[[Any], str | None]
"""A field's check: what is wrong with the value, said after it (``is not ...``), or None."""


@dataclass(frozen=True)
class Field:
    """One expected field: a check of its value, or the table of the JSON object it holds."""

    check: Check | Table
    required: bool = True


@dataclass(frozen=True)
class Table:
    """The expected fields of one JSON object; ``closed``: any other field is refused too."""

    fields: Mapping[str, Field]
    closed: bool = False


def _shown(value: Any) -> str:
    """The value as the sidecar spells it (JSON), cut short."""
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def whole(low: int, high: int) -> Check:
    """An integer (not a boolean) in [low, high]."""

    def check(value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            return f"is not a whole number in {low}..{high}"
        return None

    return check


def real(low: float, *, above: bool = False) -> Check:
    """A finite number (not a boolean) at least ``low``, or above it."""

    def check(value: Any) -> str | None:
        number = not isinstance(value, bool) and isinstance(value, int | float)
        if not number or not math.isfinite(value) or value < low or (above and value == low):
            return f"is not a finite number {'>' if above else '>='} {low:g}"
        return None

    return check


def one_of(*choices: str) -> Check:
    def check(value: Any) -> str | None:
        return None if value in choices and isinstance(value, str) else f"is not one of {', '.join(choices)}"

    return check


def equal_to(expected: str | int) -> Check:
    def check(value: Any) -> str | None:
        return None if type(value) is type(expected) and value == expected else f"is not {expected!r}"

    return check


def sha256_hex(value: Any) -> str | None:
    if isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value):
        return None
    return "is not a sha256 (64 lowercase hex digits)"


def _labels(value: Any) -> str | None:
    if not isinstance(value, list) or not all(isinstance(label, str) for label in value):
        return f"is not a list of words (handd's are {', '.join(LABELS)})"
    twice = next((label for label, count in Counter(value).items() if count > 1), None)
    if twice is not None:
        return f"names {twice!r} twice"
    if len(value) != len(LABELS):
        return f"has {len(value)} words, not handd's {len(LABELS)} ({', '.join(LABELS)})"
    if tuple(value) != LABELS:
        return f"are not handd's {', '.join(LABELS)} in this order"
    return None


def _tensor_shape(value: Any) -> str | None:
    """A tensor's shape as the model's details give it (`_check_tensors` compares the two)."""
    if not isinstance(value, list) or not value or any(whole(1, 1 << 20)(d) is not None for d in value):
        return "is not a tensor shape (a list of whole numbers from 1)"
    return None


def _capture_rate(value: Any) -> str | None:
    """The rate handd captures at. `features.compute` would resample a window to another rate, but the
    trigger (and `wavfile.one_second`) count ``window_samples`` at 16 kHz while `features.compute` counts
    them at this rate: a model of another rate would hear a window of the wrong length."""
    if equal_to(features.SAMPLE_RATE)(value) is None:
        return None
    return f"is not {features.SAMPLE_RATE}: handd captures and cuts its windows at {features.SAMPLE_RATE} Hz"


_SAMPLES = whole(1, 1 << 20)  # a count of samples: about a minute at 16 kHz is plenty for any window or frame
_QUANTIZATION = Field(
    Table(
        {
            "dtype": Field(one_of("int8", "float32")),  # the two `Classifier.scores` handles
            "scale": Field(real(0.0)),
            "zero_point": Field(whole(-128, 127)),
        },
        closed=True,
    )
)
_FEATURE = Table(
    {  # every `FeatureParams` field, each optional (its default then); semantics: `FeatureParams.from_dict`
        "kind": Field(one_of(*FEATURE_KINDS), required=False),
        "sample_rate": Field(_capture_rate, required=False),
        "window_samples": Field(_SAMPLES, required=False),
        "log_offset": Field(real(0.0, above=True), required=False),
        "nperseg": Field(_SAMPLES, required=False),
        "noverlap": Field(whole(0, 1 << 20), required=False),
        "frame_samples": Field(_SAMPLES, required=False),
        "hop_samples": Field(_SAMPLES, required=False),
        "n_fft": Field(_SAMPLES, required=False),
        "n_mels": Field(whole(1, 1024), required=False),
        "f_min_hz": Field(real(0.0), required=False),
        "f_max_hz": Field(real(0.0, above=True), required=False),
        "floor_percentile": Field(real(0.0), required=False),
        "floor_min": Field(real(-math.inf), required=False),
    },
    closed=True,
)
SIDECAR_FIELDS = Table(
    {
        "format": Field(equal_to(SIDECAR_FORMAT)),
        "tflite_sha256": Field(sha256_hex),
        "labels": Field(_labels),
        "feature": Field(_FEATURE),
        "input": Field(Table({"shape": Field(_tensor_shape), "quantization": _QUANTIZATION})),
        "output": Field(Table({"shape": Field(_tensor_shape), "quantization": _QUANTIZATION})),
        "embedding": Field(Table({"size": Field(whole(1, 1 << 16))}), required=False),
    }
)
"""What `Classifier.load` reads of a ``handd-model/1`` sidecar; the rest (metrics, provenance) is a record."""


def read_sidecar(path: Path, table: Table) -> dict[str, Any]:
    """The sidecar at ``path``, parsed and checked against ``table``; a `ModelError` naming the file and the
    field otherwise (the first one wrong, as a key path: ``input.quantization.scale``)."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ModelError(str(path), f"cannot read the sidecar ({error.strerror or error})") from error
    try:
        sidecar = json.loads(data.decode())
    except (ValueError, RecursionError) as error:  # JSONDecodeError, UnicodeDecodeError; [[[[... nested
        raise ModelError(str(path), f"sidecar is not valid JSON ({error})") from error
    problem = _problem(sidecar, table, "")
    if problem is not None:
        raise ModelError(str(path), problem)
    assert isinstance(sidecar, dict)
    return sidecar


_JSON_KINDS = {
    list: "array",
    str: "string",
    int: "number",
    float: "number",
    bool: "boolean",
    type(None): "null",
}


def _problem(value: Any, table: Table, where: str) -> str | None:
    if not isinstance(value, dict):
        if where:
            return f"{where}: {_shown(value)} is not a JSON object"
        return f"the sidecar is a JSON {_JSON_KINDS.get(type(value), 'value')}, not an object"
    unknown = sorted(set(value) - set(table.fields)) if table.closed else []
    if unknown:
        return f"{where}: {', '.join(unknown)} {'is' if len(unknown) == 1 else 'are'} not known to this handd"
    for key, expected in table.fields.items():
        at = f"{where}.{key}" if where else key
        if key not in value:
            if expected.required:
                return f"{at} is missing"
            continue
        if isinstance(expected.check, Table):
            problem = _problem(value[key], expected.check, at)
        else:
            wrong = expected.check(value[key])
            problem = f"{at}: {_shown(value[key])} {wrong}" if wrong is not None else None
        if problem is not None:
            return problem
    return None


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
        if path.is_dir():
            raise ModelError(name, "is a folder, not a model file (a .tflite beside its .json)")
        if not path.is_file():
            raise ModelError(name, "no such model file")
        side = sidecar_path(path)
        if not side.is_file():
            raise ModelError(str(side), "the model's sidecar is missing (every model travels with its .json)")
        sidecar = read_sidecar(side, SIDECAR_FIELDS)
        digest = sha256_of(path)
        expected = sidecar["tflite_sha256"]
        if expected != digest:
            raise ModelError(name, f"sha256 {digest[:12]}... does not match the sidecar's {expected[:12]}...")
        labels = tuple(sidecar["labels"])
        params = FeatureParams.from_dict(dict(sidecar["feature"]), str(side))
        input_quant = Quantization(**sidecar["input"]["quantization"])
        output_quant = Quantization(**sidecar["output"]["quantization"])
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
        for what, detail in (("input", inp), ("output", out)):  # the output: the scores, as found above
            shape, said = [int(d) for d in detail["shape"]], self.sidecar[what]["shape"]
            if shape != said:
                raise ModelError(side, f"{what}.shape: the sidecar says {said}, the model has {shape}")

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
