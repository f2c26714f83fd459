"""handd's models on every clip of the labelled folder: per-class recall, balanced accuracy, unknown accepted.

Each model (int8, and float where exported) classifies each clip's loudest second, as `handd classify` does.
Two decision rules: the top label (``classify``), and what the daemon's decision stage accepts
(`handd.listen.decision.Decider` with the default settings: a command below its threshold is ``unknown``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench import common
from bench.common import BenchClip
from bench.stages import variants

THRESHOLDS: tuple[float, ...] = (0.0, 0.3, 0.4, 0.5, 0.6, 0.7, 0.75, 0.8, 0.9)


def run(
    clips: Sequence[BenchClip],
    data_info: dict[str, Any],
    models: Path = common.MODELS,
    export_floats: bool = False,
    out: Path = common.RESULTS,
    log: Any = print,
) -> dict[str, Any]:
    """Score every model variant on ``clips``; writes ``accuracy.json`` under ``out`` and returns it."""
    from handd.listen import wavfile
    from handd.listen.classifier import Classifier
    from handd.listen.decision import Decider

    found, notes = variants(models, export_floats=export_floats)
    recordings = [wavfile.read(clip.path) for clip in clips]
    truth = [clip.label for clip in clips]
    speakers, sources = [clip.speaker for clip in clips], [clip.source for clip in clips]
    # The daemon's decision as installed (etc/handd.yaml's decision section), not the built-in default.
    config = common.installed_config("decision")
    rows = []
    for variant in found:
        log(f"accuracy: {variant.name} on {len(clips)} clips")
        classifier = Classifier.load(variant.path, threads=1, xnnpack=config.model.xnnpack)
        decider = Decider(config.decision)
        top, decided, confidence = [], [], []
        for i, samples in enumerate(recordings):
            prediction = classifier.classify(wavfile.one_second(samples, classifier.window_samples))
            accepted = decider.step(prediction.scores, 100.0 * (i + 1))  # 100 s apart: no refractory time
            top.append(prediction.label)
            decided.append(accepted.word if accepted else "unknown")
            confidence.append(prediction.confidence)
        sweep = []
        for threshold in THRESHOLDS:
            labels = [t if c >= threshold else "unknown" for t, c in zip(top, confidence, strict=True)]
            scored = common.score(truth, labels)
            sweep.append(
                {
                    "threshold": threshold,
                    "balanced_accuracy": round(scored["balanced_accuracy"], 4),
                    "unknown_accepted": round(scored["unknown_accepted"], 4),
                }
            )
        for rule, labels in (("classify: top label", top), ("daemon decision", decided)):
            rows.append(
                {
                    "model": variant.name,
                    "path": common.shown(variant.path),
                    "precision": variant.precision,
                    "rule": rule,
                    "accuracy": common.score(truth, labels, speakers, sources),
                    "by_source": _by_source(clips, labels),
                    **({"threshold_sweep": sweep} if rule.startswith("classify") else {}),
                }
            )
    result = {
        "machine": common.machine(),
        "data": data_info,
        "decision": {
            "threshold": config.decision.threshold,
            "word_thresholds": dict(config.decision.word_thresholds),
        },
        "rows": rows,
        "notes": notes,
    }
    common.write_json(out / "accuracy.json", result)
    return result


def _interval(bounds: Sequence[float]) -> str:
    return f"{100 * bounds[0]:.1f}-{100 * bounds[1]:.1f}"


def _by_source(clips: Sequence[BenchClip], labels: Sequence[str]) -> dict[str, dict[str, float]]:
    out = {}
    for source in sorted({c.source for c in clips}):
        chosen = [(c.label, p) for c, p in zip(clips, labels, strict=True) if c.source == source]
        out[source] = {
            "clips": len(chosen),
            "accuracy": round(sum(t == p for t, p in chosen) / len(chosen), 4),
        }
    return out


def markdown(result: dict[str, Any]) -> str:
    d = result["decision"]
    lines = [
        f"Machine: {common.machine_line(result['machine'])}.",
        f"Data: {common.data_line(result['data'])}.",
        f"Daemon decision: threshold {d['threshold']:g}"
        + (f", per word {d['word_thresholds']}" if d["word_thresholds"] else "")
        + ".",
        "",
    ]
    labels = list(common.LABELS)
    table = []
    for row in result["rows"]:
        a = row["accuracy"]
        recall = a["per_class_recall"]
        table.append(
            [
                row["model"],
                row["rule"],
                a["clips"],
                common.balanced_cell(a),
                common.balanced_cell(a, "unknown_accepted"),
                common.pct(a["balanced_accuracy"]),
                common.pct(a["unknown_accepted"]),
                *(common.pct(recall.get(k)) for k in labels),
            ]
        )
    lines.append(
        common.md_table(
            [
                "model",
                "rule",
                "clips",
                "speaker-balanced acc (95 % interval)",
                "unknown accepted, speaker-balanced",
                "clip-counted bal acc",
                "clip-counted unknown accepted",
                *(f"recall {k} (clips)" for k in labels),
            ],
            table,
        )
    )
    by_source = [
        [row["model"], row["rule"], s["group"], s["clips"], s["speakers"],
         f"{common.pct(s['balanced_accuracy'])} ({_interval(s['balanced_accuracy_ci95'])})",
         f"{common.pct(s['unknown_accepted'])} ({_interval(s['unknown_accepted_ci95'])})"
         if "unknown" in s["per_class_recall"] else "-"]
        for row in result["rows"] if "speaker_balanced" in row["accuracy"]
        for s in row["accuracy"]["speaker_balanced"]["by_source"]
    ]  # fmt: skip
    if by_source:
        lines += ["", "By source, speaker-balanced within the source (95 % intervals):", ""]
        lines.append(
            common.md_table(
                ["model", "rule", "source", "clips", "speakers", "balanced acc", "unknown accepted"],
                by_source,
            )
        )
    sweeps = [row for row in result["rows"] if "threshold_sweep" in row]
    if sweeps:
        lines += [
            "",
            "A single confidence threshold on the top label (below it: unknown), to choose the daemon's "
            "`decision.threshold`: balanced accuracy / unknown accepted.",
            "",
        ]
        lines.append(
            common.md_table(
                ["model", *(f"{t:g}" for t in THRESHOLDS)],
                [
                    [
                        row["model"],
                        *(
                            f"{common.pct(s['balanced_accuracy'])} / {common.pct(s['unknown_accepted'])}"
                            for s in row["threshold_sweep"]
                        ),
                    ]
                    for row in sweeps
                ],
            )
        )
    for note in result["notes"]:
        lines.append(f"\n- {note}")
    return "\n".join(lines) + "\n"
