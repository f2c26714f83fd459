"""The model outputs `make test-aarch64` compares between x86-64 and the emulated arm64 root.

    python scripts/aarch64_models.py outputs MODELS_DIR CLIP...     one JSON line per model and clip
    python scripts/aarch64_models.py compare X86 ARM MODEL    one line; exit 1 if aarch64 is off

``outputs`` runs on both machines with the same code: the speaker encoder (``ge2e.tflite``) embeds every
clip, and the trigger's Silero VAD (ONNX, when onnxruntime imports) gives its speech probability for every
512-sample chunk of every clip. ``compare`` also takes two ``handd classify`` outputs (JSON lines with
``file`` and ``scores``). What may differ, per model, is in `TOLERANCE`: the int8 keyword models must agree
byte for byte (their outputs are dequantized int8, so any kernel difference would show as a whole step);
the float32 models (Whisper, GE2E, Silero) may differ by float rounding, since XNNPACK's and onnxruntime's
kernels sum in another order on NEON than on AVX.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

TOLERANCE: dict[str, float] = {
    "kws": 0.0,  # int8: byte-identical output
    "paper": 0.0,  # int8: byte-identical output
    "whisper": 1e-3,  # float32 encoder: the printed scores (4 decimals) within 0.001, the same label
    "ge2e": 1e-4,  # float32 LSTM: every component of the unit 256-d vector within 1e-4
    "silero": 1e-4,  # float32 ONNX: every chunk's speech probability within 1e-4
    "replay": 1e-3,  # `handd replay`, default (Whisper) model: the same records, confidences within 0.001
}
"""The largest difference allowed between x86-64 and aarch64, per model."""


def outputs(models: Path, clips: list[Path]) -> None:
    from handd.listen import wavfile
    from handd.listen.speaker import SpeakerEncoder

    encoder = SpeakerEncoder.load(models / "ge2e.tflite")
    for clip in clips:
        vector = encoder.embed(wavfile.one_second(wavfile.read(clip)))
        print(json.dumps({"model": "ge2e", "file": clip.name, "values": [float(v) for v in vector]}))
    try:
        import onnxruntime  # noqa: F401
    except ImportError as error:
        print(f"aarch64_models: no onnxruntime ({error}): Silero not compared", file=sys.stderr)
        return
    from handd.listen.vad import SileroVad

    for clip in clips:
        vad = SileroVad(0.5)  # the installed model (handd.listen.vad.silero_model)
        audio = wavfile.read(clip).astype(np.float64)
        probabilities = []
        for start in range(0, audio.shape[0] - SileroVad.CHUNK + 1, SileroVad.CHUNK):
            vad.is_speech(audio[start : start + SileroVad.CHUNK])
            probabilities.append(vad.probability)
        print(json.dumps({"model": "silero", "file": clip.name, "values": probabilities}))


def _values(record: dict[str, Any]) -> tuple[str, list[float]]:
    if "scores" in record:  # handd classify
        return str(record["label"]), [float(v) for v in record["scores"].values()]
    return "", [float(v) for v in record["values"]]


def _lines(path: Path, model: str) -> list[str]:
    """The lines of ``model`` in an `outputs` file, or every line of a `handd classify` file."""
    return [line for line in path.read_text().splitlines() if json.loads(line).get("model", model) == model]


def _same_records(ours: list[dict[str, Any]], theirs: list[dict[str, Any]], tolerance: float) -> bool:
    """Replay records: every field equal but the confidence, which may differ by ``tolerance``."""
    if len(ours) != len(theirs):
        return False
    for a, b in zip(ours, theirs, strict=True):
        if {k: v for k, v in a.items() if k != "confidence"} != {
            k: v for k, v in b.items() if k != "confidence"
        }:
            return False
        if (a.get("confidence") is None) != (b.get("confidence") is None):
            return False
        if a.get("confidence") is not None and abs(a["confidence"] - b["confidence"]) > tolerance:
            return False
    return True


def compare(x86: Path, arm: Path, model: str) -> bool:
    """Print one line for ``model``; True if aarch64 is within its tolerance of x86-64."""
    tolerance = TOLERANCE[model]
    x86_lines, arm_lines = _lines(x86, model), _lines(arm, model)
    if model == "replay":
        ours, theirs = [json.loads(line) for line in x86_lines], [json.loads(line) for line in arm_lines]
        identical = x86_lines == arm_lines
        ok = identical or _same_records(ours, theirs, tolerance)
        print(
            f"replay: {len(theirs)} records on aarch64, {len(ours)} on x86-64: "
            + (
                "identical"
                if identical
                else f"the same, confidences within {tolerance:g}"
                if ok
                else "DIFFER"
            )
        )
        return ok
    if not arm_lines:
        print(f"{model}: no output on aarch64", file=sys.stderr)
        return False
    if x86_lines == arm_lines:
        print(f"{model}: {len(arm_lines)} clips, aarch64 output identical to x86-64")
        return True
    ours, theirs = [json.loads(line) for line in x86_lines], [json.loads(line) for line in arm_lines]
    if [r.get("file") for r in ours] != [r.get("file") for r in theirs]:
        print(f"{model}: the clips differ between x86-64 and aarch64", file=sys.stderr)
        return False
    worst, labels = 0.0, 0
    for a, b in zip(ours, theirs, strict=True):
        (label_a, values_a), (label_b, values_b) = _values(a), _values(b)
        labels += label_a != label_b
        if len(values_a) != len(values_b):
            print(f"{model} {a['file']}: {len(values_a)} values on x86-64, {len(values_b)} on aarch64")
            return False
        if values_a:
            worst = max(worst, float(np.max(np.abs(np.subtract(values_a, values_b)))))
    ok = labels == 0 and worst <= tolerance
    differ = f", {labels} labels differ" if "scores" in ours[0] else ""
    print(
        f"{model}: {len(ours)} clips{differ}, largest difference {worst:.3g}"
        f" (allowed {tolerance:g}): {'within the tolerance' if ok else 'DIFFERS'}"
    )
    return ok


def main(argv: list[str]) -> int:
    if len(argv) >= 3 and argv[0] == "outputs":
        outputs(Path(argv[1]), [Path(a) for a in argv[2:]])
        return 0
    if len(argv) == 4 and argv[0] == "compare":
        return 0 if compare(Path(argv[1]), Path(argv[2]), argv[3]) else 1
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
