"""Two stages on the labelled clips: a small model proposes, the encoder model confirms (issue 14, item 5).

``python -m bench.two_stage DATA --first models/kws.tflite --second models/whisper.tflite --out DIR``

Every validation and test clip of DATA (split by speaker, seed 0) is scored clean and over the background
at 5-30 dB SNR (`augment.noisy_window`, the noisy windows of ``handd eval clips --noisy``). The second
stage (the encoder model) reads its own window of the clip (the loudest 1.5 s); the first stage reads the
loudest 1 s of that same window, as a daemon with one trigger window would hand it on. Windows of the
background alone (the folder's recordings cut into windows, each at a random level) say how often the
first stage wakes the encoder for a sound that is no word.

Rules, all at the daemon's decision (a command below its threshold is ``unknown``):

- ``second@t``: the encoder alone at threshold t (the shipped default is ``second@0.7``);
- ``first@t``: the small model alone;
- ``two-stage(rule, p, t)``: the first stage proposes (rule ``top``) when its top label is a command at p
  or above, or (rule ``mass``) when the commands together hold at least p of its probability (``unknown``
  at most 1 - p); only then does the encoder run, and its decision at t is the answer (``unknown`` when
  nothing is proposed).

Equal false accepts: for each rule and p, the lowest t whose speaker-balanced unknown accepted on the
*validation* clips is at or below the encoder alone's at 0.7; of those, the (rule, p, t) with the best
validation balanced accuracy is the two-stage operating point, and test reports it. Every figure is
speaker-balanced (`evaluate.speaker_balanced`, 95 % intervals). The mean CPU per window is the first
stage's plus the share of windows it proposes times the encoder's (both measured here with
`time.process_time`, one thread).

Scores are cached under ``--cache`` by model sha256, so a rerun with another first stage only scores that.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.learn import data, evaluate
from handd.learn.augment import noisy_window
from handd.listen import features, wavfile
from handd.listen.classifier import LABELS, Classifier

UNKNOWN = LABELS.index("unknown")
PROPOSE: dict[str, tuple[float, ...]] = {
    "top": (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7),
    "mass": (0.005, 0.01, 0.02, 0.05, 0.1, 0.3),
}
CONFIRM: tuple[float, ...] = tuple(round(float(t), 2) for t in np.arange(0.30, 0.991, 0.01))
BACKGROUND_WINDOWS = 300


def windows_of(folder: Path, split: str) -> tuple[list[Any], list[np.ndarray], list[np.ndarray]]:
    """The split's clips, their clean and noisy 1.5 s windows (the noisy draw as `handd eval clips`)."""
    dataset = data.load_folder(folder)
    clips = dataset.select(split)  # type: ignore[arg-type]
    noise = [n for n in (wavfile.read(path) for path in dataset.noise) if n.size > 0]
    clean, noisy = [], []
    for index, clip in enumerate(clips):
        window = wavfile.one_second(wavfile.read(clip.path), 24000)
        clean.append(window)
        noisy.append(noisy_window(window, noise, evaluate.EVAL_SEED, index))
    return clips, clean, noisy


def background_windows(folder: Path, count: int, seed: int = 0) -> list[np.ndarray]:
    """``count`` 1.5 s windows of the folder's background recordings alone, each at -60..-20 dBFS."""
    dataset = data.load_folder(folder)
    noise = [n for n in (wavfile.read(path) for path in dataset.noise) if n.size > 24000]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        recording = noise[int(rng.integers(len(noise)))]
        start = int(rng.integers(0, recording.size - 24000))
        piece = recording[start : start + 24000]
        level = np.sqrt(max(1e-9, float(np.mean(piece * piece))))
        out.append(piece / level * 10 ** (float(rng.uniform(-60, -20)) / 20) * 32768.0)
    return out


def scores(model: Classifier, windows: list[np.ndarray], cache: Path, name: str) -> npt.NDArray[np.float32]:
    """``model``'s probabilities on ``windows`` (each cut to the model's own length, the loudest part)."""
    path = cache / f"{model.sha256[:16]}-{name}.npz"
    if path.is_file():
        return np.load(path)["probs"]
    probs = np.stack(
        [
            model.scores(features.compute(wavfile.one_second(w, model.window_samples), model.params))
            for w in windows
        ]
    ).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, probs=probs)
    return probs


def cpu_per_window(model: Classifier, windows: list[np.ndarray], count: int = 100) -> float:
    """Mean CPU seconds (features + inference, one thread) per window of ``model``."""
    chosen = [wavfile.one_second(w, model.window_samples) for w in windows[:count]]
    model.scores(features.compute(chosen[0], model.params))  # warm-up
    t0 = time.process_time()
    for window in chosen:
        model.scores(features.compute(window, model.params))
    return (time.process_time() - t0) / len(chosen)


def decide(probs: npt.NDArray[np.float32], threshold: float) -> npt.NDArray[np.int64]:
    return evaluate.decide(probs, threshold)


def proposed(first: npt.NDArray[np.float32], rule: str, propose: float) -> npt.NDArray[np.bool_]:
    if rule == "mass":
        return np.asarray(1.0 - first[:, UNKNOWN] >= propose)
    top = first.argmax(axis=1)
    return np.asarray((top != UNKNOWN) & (first.max(axis=1) >= propose))


def two_stage(
    first: npt.NDArray[np.float32],
    second: npt.NDArray[np.float32],
    rule: str,
    propose: float,
    confirm: float,
) -> npt.NDArray[np.int64]:
    return np.where(proposed(first, rule, propose), decide(second, confirm), UNKNOWN)


def quick(
    y: npt.NDArray[np.int64], predicted: npt.NDArray[np.int64], weights: np.ndarray
) -> tuple[float, float]:
    """(speaker-balanced balanced accuracy, speaker-balanced unknown accepted) without the intervals."""
    balanced = float(np.sum(weights * (predicted == y)))
    unknown = y == UNKNOWN
    share = weights[unknown] / weights[unknown].sum()
    return balanced, float(np.sum(share * (predicted[unknown] != UNKNOWN)))


def people(y: npt.NDArray[np.int64], predicted: npt.NDArray[np.int64], speakers: list[str]) -> dict[str, Any]:
    score = evaluate.speaker_balanced(y, predicted, speakers)
    commands = [r for label, r in score.per_class_recall.items() if label != "unknown"]
    return {
        "balanced_accuracy": round(score.balanced_accuracy, 4),
        "balanced_accuracy_ci95": [round(v, 4) for v in score.balanced_accuracy_ci95],
        "unknown_accepted": round(score.unknown_accepted, 4),
        "unknown_accepted_ci95": [round(v, 4) for v in score.unknown_accepted_ci95],
        "command_recall": round(float(np.mean(commands)), 4),
    }


def _pct(row: dict[str, Any], key: str) -> str:
    low, high = row[f"{key}_ci95"]
    return f"{100 * row[key]:.1f} % ({100 * low:.1f}-{100 * high:.1f})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--first", type=Path, action="append", required=True)
    parser.add_argument("--second", type=Path, default=Path("models/whisper.tflite"))
    parser.add_argument("--cache", type=Path, default=Path("cache/two_stage"))
    parser.add_argument("--out", type=Path, default=Path("runs/two_stage"))
    args = parser.parse_args()
    second = Classifier.load(args.second)
    sets: dict[str, Any] = {}
    for split in ("val", "test"):
        clips, clean, noisy = windows_of(args.data, split)
        sets[split] = (clips, {"clean": clean, "noisy": noisy})
    background = background_windows(args.data, BACKGROUND_WINDOWS)
    second_cpu = cpu_per_window(second, sets["val"][1]["clean"])
    result: dict[str, Any] = {"second": {"model": str(args.second), "sha256": second.sha256}, "first": []}
    result["second"]["cpu_ms_per_window"] = round(1000 * second_cpu, 2)
    lines = []
    for first_path in args.first:
        first = Classifier.load(first_path)
        first_cpu = cpu_per_window(first, sets["val"][1]["clean"])
        entry: dict[str, Any] = {"model": str(first_path), "sha256": first.sha256}
        entry["cpu_ms_per_window"] = round(1000 * first_cpu, 2)
        probs = {}
        for split, (_clips, kinds) in sets.items():
            for kind, windows in kinds.items():
                probs[(split, kind)] = (
                    scores(first, windows, args.cache, f"{split}-{kind}"),
                    scores(second, windows, args.cache, f"{split}-{kind}"),
                )
        background_first = scores(first, background, args.cache, "background")
        # The operating point: equal false accepts with the encoder alone at 0.7, on the validation clips.
        val_clips = sets["val"][0]
        y_val = np.array([LABELS.index(c.label) for c in val_clips], np.int64)
        weights = evaluate.speaker_weights(y_val, [c.speaker for c in val_clips])
        f_val, s_val = probs[("val", "clean")]
        _, reference_unknown = quick(y_val, decide(s_val, 0.7), weights)
        best: tuple[float, str, float, float] | None = None
        sweep = []
        for rule, grid in PROPOSE.items():
            for p in grid:
                for t in CONFIRM:
                    balanced, unknown = quick(y_val, two_stage(f_val, s_val, rule, p, t), weights)
                    if unknown <= reference_unknown + 1e-9:
                        sweep.append(
                            {"rule": rule, "propose": p, "confirm": t, "val_balanced": round(balanced, 4)}
                        )
                        if best is None or balanced > best[0]:
                            best = (balanced, rule, p, t)
                        break
        assert best is not None  # at t = 0.7 the two-stage accepts no more than the encoder alone
        _, rule_best, p_best, t_best = best
        entry["operating_point"] = {"rule": rule_best, "propose": p_best, "confirm": t_best}
        entry["val_sweep_at_equal_false_accepts"] = sweep
        rows: dict[str, Any] = {}
        for (split, kind), (f, s) in probs.items():
            clips = sets[split][0]
            y = np.array([LABELS.index(c.label) for c in clips], np.int64)
            speakers = [c.speaker for c in clips]
            share = float(proposed(f, rule_best, p_best).mean())
            share_unknown = float(proposed(f, rule_best, p_best)[y == UNKNOWN].mean())
            rows[f"{split} {kind}"] = {
                "second@0.7": people(y, decide(s, 0.7), speakers),
                "first@0.7": people(y, decide(f, 0.7), speakers),
                "two-stage": people(y, two_stage(f, s, rule_best, p_best, t_best), speakers),
                "proposed_share": round(share, 4),
                "proposed_share_unknown": round(share_unknown, 4),
                "two_stage_cpu_ms_per_window": round(1000 * (first_cpu + share * second_cpu), 2),
            }
            # The same comparison with the confirm threshold matched on this set itself (seen, not chosen).
            w = evaluate.speaker_weights(y, speakers)
            _, ref = quick(y, decide(s, 0.7), w)
            for t in CONFIRM:
                if quick(y, two_stage(f, s, rule_best, p_best, t), w)[1] <= ref + 1e-9:
                    rows[f"{split} {kind}"]["two-stage matched here"] = {
                        "confirm": t,
                        **people(y, two_stage(f, s, rule_best, p_best, t), speakers),
                    }
                    break
        entry["rows"] = rows
        entry["background_proposed_share"] = round(
            float(proposed(background_first, rule_best, p_best).mean()), 4
        )
        result["first"].append(entry)
        lines.append(
            f"## first stage {first_path} (proposes: {rule_best} >= {p_best}; confirm at {t_best})\n"
        )
        lines.append(
            f"CPU per window: first {entry['cpu_ms_per_window']} ms, encoder "
            f"{result['second']['cpu_ms_per_window']} ms; background windows proposed "
            f"{100 * entry['background_proposed_share']:.1f} %\n"
        )
        lines.append(
            "| set | rule | balanced acc (95 %) | command recall | unknown accepted (95 %) | CPU ms/window |"
        )
        lines.append("|---|---|---|---|---|---|")
        for name, row in rows.items():
            for rule in ("second@0.7", "first@0.7", "two-stage", "two-stage matched here"):
                if rule not in row:
                    continue
                r = row[rule]
                cpu = {
                    "second@0.7": result["second"]["cpu_ms_per_window"],
                    "first@0.7": entry["cpu_ms_per_window"],
                }.get(rule, row["two_stage_cpu_ms_per_window"])
                label = (
                    rule
                    if rule != "two-stage matched here"
                    else f"two-stage, confirm {r['confirm']} (matched on this set)"
                )
                lines.append(
                    f"| {name} | {label} | {_pct(r, 'balanced_accuracy')} "
                    f"| {100 * r['command_recall']:.1f} % | {_pct(r, 'unknown_accepted')} | {cpu} |"
                )
            lines.append(
                f"| {name} | proposed | {100 * row['proposed_share']:.1f} % of windows, "
                f"{100 * row['proposed_share_unknown']:.1f} % of unknown clips | | | |"
            )
        lines.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "two_stage.json").write_text(json.dumps(result, indent=2) + "\n")
    text = "\n".join(lines)
    (args.out / "two_stage.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
