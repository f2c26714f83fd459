"""Per-stage micro-benchmarks: what one window costs, stage by stage, per model and runtime setting.

Each model gets windows of the length its sidecar asks for (1 s for kws and paper, 1.5 s for whisper).

Stages, timed with ``time.perf_counter`` around each call, for every window:

- ``resample``: one window of 48 kHz audio to 16 kHz (`handd.listen.features.resample`: a 48 kHz
  device's cost);
- ``feature``: `handd.listen.features.compute` with the model's feature parameters;
- ``quantize``, ``invoke``, ``dequantize``: `handd.listen.classifier.Classifier.scores` and its ``timings``;
- ``decision``: `handd.listen.decision.Decider.step` on the scores;
- ``feature+inference``: feature through dequantize (the recognizer's cost per utterance at 16 kHz input);
- ``feature+inference cpu``: the same span in process CPU time (``time.process_time``: all the process's
  threads), the figure a loaded machine does not inflate by preempting the bench;
- ``chain``: resample through decision, one timer around all of it.

Configurations: each model (``models/whisper.tflite``, float32; ``models/kws.tflite`` and
``models/paper.tflite``, int8, and a float export of each int8 one when it exists) x 1 and 2 interpreter
threads x XNNPACK on and off. Each configuration is timed in a block of consecutive windows (interleaving
them window by window would let a 2-thread interpreter's spinning worker threads slow the next
configuration down), in two rounds, the second in reverse order, so that a change in the machine's load
during the run hits them alike.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench import common
from bench.common import BenchClip

STAGES: tuple[str, ...] = (
    "resample",
    "feature",
    "quantize",
    "invoke",
    "dequantize",
    "decision",
    "feature+inference",
    "feature+inference cpu",
    "chain",
)
MODEL_NAMES: tuple[str, ...] = ("whisper", "kws", "paper")
FLOAT_SUFFIXES: tuple[str, ...] = ("_float", "-float", ".float", "_f32")


@dataclass(frozen=True)
class Variant:
    """A model file to benchmark: ``name`` as tables show it."""

    name: str
    path: Path
    precision: str


def variants(
    models: Path = common.MODELS, names: Sequence[str] = MODEL_NAMES, export_floats: bool = False
) -> tuple[list[Variant], list[str]]:
    """The models under ``models`` (precision from the sidecar), and notes on the ones that are missing.

    For an int8 model, a float one is a ``<name>_float.tflite`` beside it, or (``export_floats``) one
    converted here from the Keras model `handd train` saved
    (``cache/keras/<name>-<arch>-seed<seed>.keras``), kept in ``cache/bench-float/`` and reused while
    the int8 model and the Keras file are unchanged.
    """
    found, notes = [], []
    for name in names:
        path = models / f"{name}.tflite"
        if not path.is_file():
            notes.append(f"{name}: {common.shown(path)} does not exist")
            continue
        precision = _precision(path)
        found.append(Variant(name, path, precision))
        if precision != "int8":
            continue
        floats = [models / f"{name}{suffix}.tflite" for suffix in FLOAT_SUFFIXES]
        existing = [p for p in floats if p.is_file()]
        if existing:
            found.append(Variant(f"{name} float", existing[0], "float32"))
            continue
        exported, why = float_from_keras(path) if export_floats else (None, "not exported in a --quick run")
        if exported:
            found.append(Variant(f"{name} float", exported, "float32"))
            notes.append(f"{name} float: {why}")
        else:
            notes.append(f"{name} float: n/a ({why})")
    return found, notes


def _precision(path: Path) -> str:
    """``int8`` or ``float32``: the model input's type, from its sidecar (``int8`` when it does not say)."""
    from handd.listen.classifier import sidecar_path

    try:
        dtype = json.loads(sidecar_path(path).read_text())["input"]["quantization"]["dtype"]
    except (OSError, ValueError, KeyError, TypeError):
        return "int8"
    return "int8" if dtype == "int8" else str(dtype)


FLOAT_CACHE = common.REPO / "cache" / "bench-float"


def float_from_keras(int8_path: Path, cache: Path = FLOAT_CACHE) -> tuple[Path | None, str]:
    """A float32 TFLite (and sidecar) of the Keras model behind ``int8_path``; (None, why) if impossible."""
    from handd.listen.classifier import sha256_of, sidecar_path

    try:
        sidecar = json.loads(sidecar_path(int8_path).read_text())
        keras_path = (
            common.REPO
            / "cache"
            / "keras"
            / (f"{int8_path.stem}-{sidecar['architecture']}-seed{sidecar['seed']}.keras")
        )
    except (OSError, ValueError, KeyError) as error:
        return None, f"the int8 sidecar does not say which Keras model it came from ({error})"
    if not keras_path.is_file():
        return None, f"no float export beside the model and no Keras model at {common.shown(keras_path)}"
    age_s = int8_path.stat().st_mtime - keras_path.stat().st_mtime
    if not 0 <= age_s < 3600:
        return (
            None,
            f"{common.shown(keras_path)} was not saved in the training run that wrote {int8_path.name}",
        )
    out = cache / f"{int8_path.stem}_float.tflite"
    source = {"int8_sha256": sha256_of(int8_path), "keras_sha256": sha256_of(keras_path)}
    if out.is_file() and sidecar_path(out).is_file():
        cached = json.loads(sidecar_path(out).read_text())
        if cached.get("derived_from") == source and cached.get("tflite_sha256") == sha256_of(out):
            return out, f"converted from {keras_path.name} (cached in {common.shown(cache)})"
    if importlib.util.find_spec("tensorflow") is None:
        return (
            None,
            "no float export beside the model, and tensorflow is not installed to convert the Keras one",
        )
    cache.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "bench.stages", "float-export", str(keras_path), str(out)]
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"}
    done = subprocess.run(command, env=env, cwd=common.REPO, capture_output=True, text=True, check=False)
    if done.returncode != 0 or not out.is_file():
        return None, f"converting {keras_path.name} failed: {done.stderr.strip()[-300:]}"
    float_sidecar = {
        **sidecar,
        "input": {**sidecar["input"], "quantization": {"dtype": "float32", "scale": 0.0, "zero_point": 0}},
        "output": {**sidecar["output"], "quantization": {"dtype": "float32", "scale": 0.0, "zero_point": 0}},
        "tflite_sha256": sha256_of(out),
        "derived_from": source,
        "note": f"float32 TFLite converted by bench.stages from {common.shown(keras_path)} for the benchmark",
    }
    sidecar_path(out).write_text(json.dumps(float_sidecar, indent=2) + "\n")
    return out, f"converted from {keras_path.name} (cached in {common.shown(cache)})"


def _float_export_worker(keras_path: Path, out: Path) -> None:
    import keras
    import tensorflow as tf

    model = keras.models.load_model(keras_path, compile=False)
    blob = tf.lite.TFLiteConverter.from_keras_model(model).convert()
    partial = out.with_suffix(".part")
    partial.write_bytes(blob)
    partial.replace(out)


def windows_from(
    clips: Sequence[BenchClip], count: int, seed: int = 0, samples: int = 16000
) -> list[npt.NDArray[np.float64]]:
    """``count`` windows of ``samples`` (16 kHz, int16 units) of real speech, or seeded noise without clips.

    Each clip's loudest window of that length (a shorter clip zero-padded), as `handd classify` takes it.
    """
    from handd.listen import wavfile

    rng = np.random.default_rng(seed)
    if not clips:
        return [rng.normal(0, 3000, samples) for _ in range(count)]
    order = rng.permutation(len(clips))[:count]
    return [wavfile.one_second(wavfile.read(clips[int(i)].path), samples) for i in order]


def _load(variant: Variant, threads: int, xnnpack: bool) -> Any:
    from handd.listen.classifier import Classifier

    return Classifier.load(variant.path, threads=threads, xnnpack=xnnpack)


def run(
    clips: Sequence[BenchClip],
    data_info: dict[str, Any],
    repetitions: int = 500,
    threads: Sequence[int] = (1, 2),
    models: Path = common.MODELS,
    export_floats: bool = False,
    out: Path = common.RESULTS,
    log: Any = print,
) -> dict[str, Any]:
    """Measure every configuration; writes ``stages.json`` under ``out`` and returns it."""
    from handd.config import Config
    from handd.listen import features
    from handd.listen.decision import Decider

    found, notes = variants(models, export_floats=export_floats)
    count = min(64, max(1, repetitions))
    windows48: dict[int, list[npt.NDArray[np.float64]]] = {}  # by window length at 16 kHz
    configs = []
    for variant in found:
        for n in threads:
            for xnnpack in (False, True):
                try:
                    classifier = _load(variant, n, xnnpack)
                except Exception as error:  # a model that does not load is a result, not a crash of the bench
                    notes.append(f"{variant.name} threads {n} xnnpack {xnnpack}: {error}")
                    continue
                configs.append((variant, n, xnnpack, classifier))
                length = classifier.window_samples
                if length not in windows48:
                    windows16 = windows_from(clips, count, samples=length)
                    windows48[length] = [features.resample(w, 16000, 48000) for w in windows16]
    log(f"stages: {len(configs)} configurations x {repetitions} windows")
    decision = Config().decision
    samples: list[dict[str, list[float]]] = [{s: [] for s in STAGES} for _ in configs]
    deciders = [Decider(decision) for _ in configs]
    warmup = min(20, repetitions)
    first = (repetitions + 1) // 2
    order = [(k, first) for k in range(len(configs))]
    order += [(k, repetitions - first) for k in reversed(range(len(configs)))]
    now = 0.0
    for k, count in order:
        classifier = configs[k][3]
        inputs = windows48[classifier.window_samples]
        for i in range(warmup + count):
            x48 = inputs[i % len(inputs)]
            now += 1.0
            t0 = time.perf_counter()
            x16 = features.resample(x48, 48000)
            t1 = time.perf_counter()
            cpu1 = time.process_time()
            feature = features.compute(x16, classifier.params)
            t2 = time.perf_counter()
            probs = classifier.scores(feature)
            cpu2 = time.process_time()
            scores = {label: float(p) for label, p in zip(classifier.labels, probs, strict=True)}
            t3 = time.perf_counter()
            deciders[k].step(scores, now)
            t4 = time.perf_counter()
            if i < warmup:
                continue
            timing = classifier.timings
            s = samples[k]
            s["resample"].append(t1 - t0)
            s["feature"].append(t2 - t1)
            s["quantize"].append(timing.quantize_s)
            s["invoke"].append(timing.invoke_s)
            s["dequantize"].append(timing.dequantize_s)
            s["decision"].append(t4 - t3)
            s["feature+inference"].append(t2 - t1 + timing.quantize_s + timing.invoke_s + timing.dequantize_s)
            s["feature+inference cpu"].append(cpu2 - cpu1)
            s["chain"].append(t4 - t0)
    rows = []
    for (variant, n, xnnpack, classifier), s in zip(configs, samples, strict=True):
        rows.append(
            {
                "model": variant.name,
                "path": common.shown(variant.path),
                "precision": variant.precision,
                "feature_kind": classifier.params.kind,
                "window_s": round(classifier.window_samples / 16000, 3),
                "threads": n,
                "xnnpack": xnnpack,
                "stages": {stage: common.summarize_ms(values) for stage, values in s.items()},
                "chain_ms": [round(v * 1000, 4) for v in s["chain"]],
                "invoke_ms": [round(v * 1000, 4) for v in s["invoke"]],
            }
        )
    result = {
        "machine": common.machine(),
        "data": data_info,
        "windows": count,
        "repetitions": repetitions,
        "rows": rows,
        "xnnpack_choice": choose_xnnpack(rows),
        "feature_blas_threads": blas_threads_effect(
            sorted({row["feature_kind"] for row in rows}), repetitions
        ),
        "daemon_default_xnnpack": Config().model.xnnpack,
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
        "notes": notes,
    }
    common.write_json(out / "stages.json", result, compact=True)
    return result


def blas_threads_effect(kinds: Sequence[str], repetitions: int) -> list[dict[str, Any]]:
    """The feature's cost with OpenBLAS's default threads and with one (``OPENBLAS_NUM_THREADS=1``).

    The log-mel feature multiplies by the mel matrix through numpy, hence OpenBLAS, whose worker threads
    compete with everything else on a 2-core machine. Each setting runs in a fresh process (OpenBLAS reads
    it at start).
    """
    out = []
    for kind in kinds:
        for threads in (None, "1"):
            # OpenBLAS's own default is one thread per core; handd (imported first) would otherwise set 1.
            env = {**os.environ, "OPENBLAS_NUM_THREADS": threads or str(os.cpu_count() or 1)}
            command = [sys.executable, "-m", "bench.stages", "feature-worker", kind, str(repetitions)]
            done = subprocess.run(
                command, env=env, cwd=common.REPO, capture_output=True, text=True, check=False
            )
            if done.returncode != 0:
                out.append(
                    {
                        "feature_kind": kind,
                        "openblas_threads": threads or "default",
                        "error": done.stderr[-500:],
                    }
                )
                continue
            timing = json.loads(done.stdout)
            label = threads or f"{os.cpu_count()} (OpenBLAS's default)"
            out.append({"feature_kind": kind, "openblas_threads": label, "feature": timing})
    return out


def _feature_worker(kind: str, repetitions: int) -> dict[str, float]:
    from handd.listen import features

    # The shipped models' features: the paper's spectrogram, kws's floor-relative logmel, Whisper's log-mel.
    params = {"spectrogram": features.PAPER, "whisper": features.WHISPER}.get(kind, features.LOGMEL_FLOOR)
    rng = np.random.default_rng(0)
    windows = [rng.normal(0, 3000, params.window_samples) for _ in range(16)]
    timings = []
    for i in range(20 + repetitions):
        t0 = time.perf_counter()
        features.compute(windows[i % len(windows)], params)
        if i >= 20:
            timings.append(time.perf_counter() - t0)
    return common.summarize_ms(timings)


def choose_xnnpack(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per model and thread count: median invoke with XNNPACK on and off, and the faster one."""
    choice: dict[str, dict[str, Any]] = {}
    for row in rows:
        if not row["xnnpack"]:
            continue
        off = next(
            (
                r
                for r in rows
                if r["model"] == row["model"] and r["threads"] == row["threads"] and not r["xnnpack"]
            ),
            None,
        )
        if off is None:
            continue
        on_ms, off_ms = row["stages"]["invoke"]["median_ms"], off["stages"]["invoke"]["median_ms"]
        choice[f"{row['model']}, {row['threads']} thread{'s' if row['threads'] > 1 else ''}"] = {
            "model": row["model"],
            "threads": row["threads"],
            "invoke_median_ms_xnnpack_on": on_ms,
            "invoke_median_ms_xnnpack_off": off_ms,
            "choose_xnnpack": bool(on_ms < off_ms),
            "speedup_of_choice": round(max(on_ms, off_ms) / min(on_ms, off_ms), 2)
            if min(on_ms, off_ms) > 0
            else None,
        }
    return choice


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"Machine: {common.machine_line(result['machine'])}.",
        f"Data: {result['windows']} windows of each model's length ({_lengths(result['rows'])}) of "
        f"{common.data_line(result['data'])}, "
        f"each configuration timed on {result['repetitions']} windows (after 20 warm-up); median / p99, ms; "
        f"numpy's OpenBLAS threads: {result.get('openblas_threads', 'default')} (as the daemon runs).",
        "",
    ]
    headers = ["model", "threads", "XNNPACK", *STAGES]
    table = []
    for row in result["rows"]:
        cells = [
            f"{row['stages'][s]['median_ms']:.3f} / {row['stages'][s]['p99_ms']:.3f}"
            if s in row["stages"]
            else "-"
            for s in STAGES
        ]
        table.append([row["model"], row["threads"], "on" if row["xnnpack"] else "off", *cells])
    lines.append(common.md_table(headers, table))
    if result["xnnpack_choice"]:
        lines += ["", "XNNPACK or the built-in kernels (median invoke):", ""]
        lines.append(
            common.md_table(
                ["model, threads", "XNNPACK on ms", "XNNPACK off ms", "choose"],
                [
                    [
                        key,
                        f"{c['invoke_median_ms_xnnpack_on']:.3f}",
                        f"{c['invoke_median_ms_xnnpack_off']:.3f}",
                        f"XNNPACK {'on' if c['choose_xnnpack'] else 'off'} "
                        f"({c['speedup_of_choice']}x faster)",
                    ]
                    for key, c in result["xnnpack_choice"].items()
                ],
            )
        )
        lines.append(
            f"\nThe daemon's default (`model.xnnpack` in the config): {result['daemon_default_xnnpack']}."
        )
    blas = [b for b in result.get("feature_blas_threads", []) if "feature" in b]
    if blas:
        lines += [
            "",
            "The feature alone, OpenBLAS's default (one thread per core) against `OPENBLAS_NUM_THREADS=1` "
            "(fresh process each, seeded noise windows), median / p99 ms:",
            "",
        ]
        lines.append(
            common.md_table(
                ["feature", "OpenBLAS threads", "median / p99 ms"],
                [
                    [
                        b["feature_kind"],
                        b["openblas_threads"],
                        f"{b['feature']['median_ms']:.3f} / {b['feature']['p99_ms']:.3f}",
                    ]
                    for b in blas
                ],
            )
        )
    for note in result["notes"]:
        lines.append(f"\n- {note}")
    return "\n".join(lines) + "\n"


def _lengths(rows: Sequence[dict[str, Any]]) -> str:
    """``whisper 1.5 s, kws 1 s, ...``: each model's window, as the table's rows have it."""
    seen = {row["model"]: row.get("window_s", 1.0) for row in rows}
    return ", ".join(f"{model} {window:g} s" for model, window in seen.items()) or "none"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.stages", description="(internal) one feature's timing"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    worker = sub.add_parser("feature-worker")
    worker.add_argument("kind", choices=("spectrogram", "logmel", "whisper"))
    worker.add_argument("repetitions", type=int)
    export = sub.add_parser("float-export")
    export.add_argument("keras", type=Path)
    export.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    if args.command == "float-export":
        _float_export_worker(args.keras, args.out)
    else:
        print(json.dumps(_feature_worker(args.kind, args.repetitions)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
