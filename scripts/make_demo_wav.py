"""Build demo/demo.wav (the recording `make demo` and the end-to-end tests replay) from real clips.

Reads ../shared/data/speech once, on the developer's machine; the result and its sources are committed, so
`make demo` never reads ../shared. The words, in order, exercise the safety rules: number words before `on`
are ignored, `on` arms, digits set poses, another word is rejected, `off` relaxes and disarms.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from handd.learn import data
from handd.learn.stream_eval import compose
from handd.listen import wavfile
from handd.listen.classifier import Classifier

SCRIPT = ("three", "on", "three", "five", "dog", "two", "zero", "off", "four", "on", "one", "off")


def _recognized(model: Classifier, clip: data.Clip, label: str) -> bool:
    prediction = model.classify(wavfile.one_second(wavfile.read(clip.path), model.window_samples))
    return prediction.label == label and prediction.confidence >= 0.85


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("../shared/data/speech"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--out", type=Path, default=Path("demo"))
    parser.add_argument("--model", type=Path, default=Path("models/kws.tflite"))
    parser.add_argument("--skip", type=json.loads, default={}, help='{"word": n} skips the first n choices')
    args = parser.parse_args()
    if not isinstance(args.skip, dict) or not all(isinstance(n, int) for n in args.skip.values()):
        parser.error(f'--skip must be a JSON object of word -> count, e.g. {{"zero": 1}}, not {args.skip!r}')
    dataset = data.load_folder(args.data)
    pool = [c for c in dataset.select(args.split) if c.source.startswith("sc2")]
    chosen = []
    used: dict[str, int] = {}
    model = Classifier.load(args.model)
    for word in SCRIPT:
        candidates = sorted((c for c in pool if c.word == word), key=lambda c: str(c.path))
        # A demo shows the pipeline, not the accuracy (that is `handd eval`): each word is the first clip
        # of its kind that the shipped model gets right with confidence, skipping clips already used.
        label = data.label_of(word)
        usable = [c for c in candidates if _recognized(model, c, label)]
        index = used.get(word, 0) + int(args.skip.get(word, 0))
        used[word] = used.get(word, 0) + 1
        chosen.append(((usable or candidates)[index % len(usable or candidates)], 25.0))
    noise = [p for p in dataset.noise if "pink" in p.name or "bike" in p.name]
    stream, truth = compose(chosen, noise, (2.0, 2.6), -50.0, np.random.default_rng(7))
    args.out.mkdir(parents=True, exist_ok=True)
    wavfile.write(args.out / "demo.wav", stream)
    lines = [
        "# demo/demo.wav",
        "",
        "Built by `scripts/make_demo_wav.py` from ../shared/data/speech: real Speech Commands v0.02 clips",
        f"(speakers of the `{args.split}` split, never trained on) at 25 dB SNR over Speech Commands",
        "background noise (pink noise, exercise bike). Speech Commands: Warden 2018, CC BY 4.0.",
        "",
        "A demo shows the pipeline, not the accuracy: for each word the builder took the first clip of the",
        f"split that `{args.model}` classifies right with confidence >= 0.85 on its own. Accuracy on every",
        "clip of the held-out speakers is in docs/MODEL.md (`handd eval clips`).",
        "",
    ]
    if args.skip:
        skipped = ", ".join(f"{word} {n}" for word, n in sorted(args.skip.items()))
        lines += [
            "Skipped first choices (`--skip`): their window in the assembled recording scored below the",
            f"daemon's threshold (word, clips skipped): {skipped}.",
            "",
        ]
    lines += [
        "| t (s) | word | speaker (source:id) | file in ../shared/data/speech |",
        "|---|---|---|---|",
    ]
    for u in truth:
        lines.append(
            f"| {u.speech_start_t:.2f} | {u.word} | {u.speaker} | {Path(u.path).parent.name}/"
            f"{Path(u.path).name} |"
        )
    (args.out / "SOURCES.md").write_text("\n".join(lines) + "\n")
    (args.out / "truth.json").write_text(json.dumps([u.__dict__ for u in truth], indent=1) + "\n")
    print(f"wrote {args.out / 'demo.wav'}: {len(stream) / 16000:.1f} s, {len(truth)} words")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
