"""`handd`: the daemon and its tools (run, replay, classify, enroll, eval, train).

Every subcommand's implementation lives in its own module and is imported only when chosen, so `classify`
needs neither pyaudio nor tensorflow and `run` never imports tensorflow.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from handd import __version__

LEVER_NAMES = (
    "shipped",
    "prototypes",
    "no-false-target",
    "rise-1",
    "false-0.5",
    "gate-0.4",
    "near-other",
    "verifier",
    "verifier-1",
    "verifier--1",
    "verifier-2",
    "prototypes-verifier",
    "boost20-verifier",
    "prototypes-verifier-1",
    "prototypes-verifier-2",
    "verifier-others",
    "verifier-others-5",
    "verify-all",
    "verify-all-5",
    "verify-unenrolled",
    "verify-unenrolled-5",
    "hard-negatives",
    "hard-negatives-verify-all",
    "hard-negatives-verify-all-5",
    "hard-negatives-unenrolled",
    "hard-negatives-unenrolled-5",
    "hard-negatives-unenrolled-20",
    "loo-1",
    "loo-0.5",
    "loo-floor",
    "voice-bar-off",
    "voice-bar-0.9",
    "voice-bar-0.95",
    "voice-bar-0.99",
    "voice-bar-0.999",
    "voice-bar-0.99-below-0.1",
    "voice-bar-0.99-above-0.1",
)
"""`handd eval enroll --lever` names: `handd.learn.enroll_eval.LEVERS` (not imported here: a test keeps
the two alike)."""


NO_DECISION = "not applied: scores only (handd replay applies threshold, other-voice bar, owner-only)"
"""`handd classify --enrollment`'s word on its ``label``: the adapted top label, not what the hand would do
(the daemon's decision needs its config, the trigger's window and the stream: `handd replay` has them)."""


def _whole(text: str, least: int) -> int:
    """An argparse type's body: a whole number, ``least`` or more."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{value} is below {least}")
    return value


def _count(text: str) -> int:
    """An argparse type: a whole number, 0 or more."""
    return _whole(text, 0)


class _OneLineErrors(argparse.ArgumentParser):
    """The parser of `handd train` and `handd eval ...`: a malformed option is one stderr line (exit 2),
    not the usage (ten lines for `handd train`) with the error under it."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (`{self.prog} --help` lists the options)\n")


def _positive(text: str) -> int:
    """An argparse type: a whole number, 1 or more."""
    return _whole(text, 1)


def _share(text: str) -> float:
    """An argparse type: a threshold, 0 to 1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is outside 0-1")
    return value


def _minutes(text: str) -> float:
    """An argparse type: a time in minutes, above 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of minutes") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text} is not a time above 0 minutes")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="handd", description=__doc__)
    parser.add_argument("--version", action="version", version=f"handd {__version__}")
    sub = parser.add_subparsers(metavar="COMMAND")

    run = sub.add_parser("run", help="the daemon (what systemd starts)")
    run.add_argument(
        "--config", type=Path, default=None, help="YAML configuration (default /etc/handd/handd.yaml)"
    )
    run.add_argument("--socket", type=Path, default=None, help="control socket path (overrides the config)")
    run.set_defaults(func=_run)

    relax = sub.add_parser("relax", help="every DAC channel to 0 V now, without the daemon (ExecStopPost)")
    relax.add_argument("--config", type=Path, default=None)
    relax.set_defaults(func=_relax)

    devices = sub.add_parser("devices", help="the capture devices, and which one the config picks")
    devices.add_argument("--config", type=Path, default=None, help="default /etc/handd/handd.yaml if present")
    devices.add_argument("--json", action="store_true", help="one JSON object per device")
    devices.set_defaults(func=_devices)

    selftest = sub.add_parser(
        "selftest", help="model runtime, microphone and I2C node checked here (handd-selftest.service)"
    )
    selftest.add_argument("--config", type=Path, default=None)
    selftest.add_argument(
        "--only", action="append", choices=("model", "audio", "i2c"), default=None, help="repeatable"
    )
    selftest.set_defaults(func=_selftest)

    replay = sub.add_parser(
        "replay", help="the whole pipeline over a recording, simulated hand, JSON on stdout"
    )
    replay.add_argument("wav", type=Path)
    replay.add_argument("--config", type=Path, default=None)
    replay.add_argument("--realtime", action="store_true", help="pace the recording in real time")
    replay.set_defaults(func=_replay)

    classify = sub.add_parser("classify", help="classify whole clips, one JSON line per file")
    classify.add_argument("wavs", type=Path, nargs="+", metavar="WAV")
    classify.add_argument("--model", type=Path, default=None)
    classify.add_argument(
        "--enrollment",
        type=Path,
        default=None,
        help="adapt the scores to this enrollment (handd enroll, handctl enroll) and match the voice; no "
        "decision: handd replay applies the threshold, the other-voice bar and owner-only",
    )
    classify.add_argument("--speaker-model", type=Path, default=None, help="for the enrollment's voice match")
    classify.set_defaults(func=_classify)

    enroll = sub.add_parser(
        "enroll",
        help="an enrollment from recordings (label: the folder's name, else the file name's first word)",
    )
    enroll.add_argument("inputs", type=Path, nargs="+", metavar="WAV|DIR")
    enroll.add_argument("--out", type=Path, required=True, help="the enrollment file to write")
    enroll.add_argument("--model", type=Path, default=None)
    enroll.add_argument(
        "--threshold", type=float, default=0.7, help="the decision threshold to calibrate for (default 0.7)"
    )
    enroll.add_argument(
        "--speaker-model",
        type=Path,
        default=None,
        help="speaker encoder for the voice profile (default models/ge2e.tflite; '' for the model's own)",
    )
    enroll.set_defaults(func=_enroll)

    evaluate = sub.add_parser("eval", help="evaluate a model on labelled clips or a stream")
    evaluate.__class__ = _OneLineErrors  # add_parser has no per-command class; this one adds no state
    eval_sub = evaluate.add_subparsers(metavar="WHAT", parser_class=_OneLineErrors)
    clips = eval_sub.add_parser("clips", help="per-class recall, balanced accuracy, confusion matrix")
    clips.add_argument("folder", type=Path)
    clips.add_argument("--model", type=Path, action="append", default=None, help="repeatable")
    clips.add_argument("--split", choices=("all", "val", "test"), default="all", help="which speakers to use")
    clips.add_argument("--out", type=Path, default=Path("runs/eval"))
    clips.add_argument(
        "--noisy", action="store_true", help="also score each clip over the background noise at 5-30 dB SNR"
    )
    clips.add_argument(
        "--config",
        type=Path,
        default=None,
        help="also score at this config's decision.threshold (the installed one: etc/handd.yaml)",
    )
    clips.add_argument(
        "--threshold",
        type=_share,
        action="append",
        default=[],
        metavar="T",
        help="also score at T, 0-1 (repeatable; 0.5 and 0.7 always)",
    )
    clips.set_defaults(func=_eval_clips)
    stream = eval_sub.add_parser("stream", help="build a labelled stream, replay it, score the pipeline")
    stream.add_argument("folder", type=Path)
    stream.add_argument("--config", type=Path, default=None)
    stream.add_argument("--minutes", type=float, default=10.0)
    stream.add_argument("--split", choices=("all", "val", "test"), default="val")
    stream.add_argument("--seed", type=int, default=0)
    stream.add_argument("--out", type=Path, default=Path("runs/stream"))
    stream.add_argument(
        "--bed",
        choices=("pieces", "continuous"),
        default="pieces",
        help="background: pieces of recordings with their pauses (default), or continuous (never quiet)",
    )
    stream.add_argument(
        "--vad", choices=("energy", "webrtc", "silero"), default=None, help="override trigger.vad"
    )
    stream.add_argument("--model", type=Path, default=None, help="override model.path")
    stream.add_argument(
        "--draw",
        choices=("speaker", "clip"),
        default="speaker",
        help="each utterance: a speaker first, then one of their clips (default), or any clip of the word",
    )
    stream.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=(),
        metavar="T",
        help="a threshold curve from one replay: the stream is replayed once at threshold 1.0, which "
        "records every window's scores and every second look any lower threshold asks for, then decided "
        "again at each T and the config's own threshold by the daemon's Decider (refractory time, margin, "
        "safety words), in order: the windows do not depend on the threshold, so this is the replay at T, "
        "exactly (to the records' 4-decimal scores). The headline is the config's threshold; a second table "
        "and metrics.json's `thresholds` are the curve; records.jsonl holds the replay at 1.0. Each T from "
        "0 to below 1; refused with decision.word_thresholds, an enrollment file that exists or owner_only "
        "(the records hold no voice)",
    )
    stream.set_defaults(func=_eval_stream)

    enroll_eval = eval_sub.add_parser(
        "enroll", help="per test speaker: recall before/after enrollment, owner-only, voice-match EER"
    )
    enroll_eval.add_argument("folder", type=Path)
    enroll_eval.add_argument("--model", type=Path, default=None)
    enroll_eval.add_argument("--out", type=Path, default=Path("runs/enroll"))
    enroll_eval.add_argument(
        "--voice",
        action="append",
        choices=("model", "ge2e"),
        default=None,
        help="speaker encoders to measure (repeatable; ge2e needs resemblyzer and torch)",
    )
    enroll_eval.add_argument("--reps", type=int, default=3, help="draws of the enrollment takes")
    enroll_eval.add_argument(
        "--lever",
        action="append",
        default=None,
        choices=LEVER_NAMES,
        help="also measure these enrollment options (repeatable; handd.learn.enroll_eval.LEVERS)",
    )
    enroll_eval.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="val: where levers are chosen (each half of the validation speakers against the other)",
    )
    enroll_eval.add_argument(
        "--free-clips", type=_count, default=6, help="the wearer's other-word clips used as free speech"
    )
    enroll_eval.add_argument("--cache", type=Path, default=Path("cache"))
    enroll_eval.add_argument(
        "--write-bank",
        type=Path,
        default=None,
        metavar="PATH",
        help="also write the calibration bank (validation speakers) here, e.g. models/kws.bank.npz",
    )
    enroll_eval.set_defaults(func=_eval_enroll)

    train = sub.add_parser("train", help="train a model on a Speech Commands-style folder (train extra)")
    train.__class__ = _OneLineErrors
    train.add_argument("data", type=Path)
    train.add_argument(
        "--arch",
        choices=("kws", "paper", "whisper"),
        default="kws",
        help="whisper: a head on the pretrained Whisper tiny.en encoder (1.5 s windows)",
    )
    train.add_argument("--out", type=Path, default=Path("models/kws.tflite"))
    train.add_argument("--epochs", type=_positive, default=None, help="most epochs, 1 or more")
    train.add_argument(
        "--seed", type=_count, default=0, help="fixes the split, augmentation, weights (0 or more)"
    )
    train.add_argument("--synth", choices=("on", "off"), default="on", help="add synthesized speech")
    train.add_argument("--cache", type=Path, default=Path("cache"))
    train.add_argument(
        "--report", type=Path, default=None, help="folder for the report (default beside --out)"
    )
    train.add_argument(
        "--max-minutes",
        type=_minutes,
        default=30.0,
        help="stop training after this many minutes of wall clock (default 30)",
    )
    train.add_argument(
        "--teacher",
        type=Path,
        default=None,
        metavar="MODEL",
        help="kws/paper: distil this model (e.g. models/whisper.tflite): its softened scores on each "
        "training clip join the loss",
    )
    train.add_argument(
        "--quantization",
        choices=("float32", "float16", "dynamic_int8"),
        default=None,
        help="whisper only: how the encoder's weights are stored (default float32)",
    )
    train.add_argument(
        "--placed-copies",
        type=_count,
        default=None,
        metavar="N",
        help="whisper only: N more augmented windows per training clip, placed as the trigger places a word "
        "(its end just before the window's end) instead of centred",
    )
    train.add_argument(
        "--placed-half-words",
        type=_count,
        default=None,
        metavar="N",
        help="whisper only: N more half-word (unknown) windows placed the same way",
    )
    train.add_argument(
        "--pooling",
        choices=("mean+max", "attention", "attention+mean", "conv"),
        default=None,
        help="whisper only: how each head pools the encoder's 75 steps (default mean+max; attention: a "
        "learned softmax weighting of the steps, its weighted mean beside the max; attention+mean: beside "
        "the mean and the max; conv: the mean and max of a temporal convolution of the steps, kernel 3, "
        "64 channels, beside the mean and the max)",
    )
    train.add_argument(
        "--finetune-epochs",
        type=_count,
        default=None,
        metavar="N",
        help="whisper only: after the heads, train the encoder's last two blocks and ln_post with them for N "
        "epochs on those blocks' cached input, the best epoch on validation kept (default 2; 0: the "
        "encoder stays frozen)",
    )
    train.set_defaults(func=_train)
    return parser


def _run(args: argparse.Namespace) -> int:
    from handd import daemon

    return daemon.main_run(args.config, args.socket)


def _relax(args: argparse.Namespace) -> int:
    from handd import daemon

    return daemon.main_relax(args.config)


def _devices(args: argparse.Namespace) -> int:
    from handd.config import DEFAULT_CONFIG, load_config
    from handd.errors import HanddError
    from handd.listen.capture import list_inputs

    try:
        path = args.config or (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
        wanted = load_config(path).audio.capture.device
        devices = list_inputs(wanted)
    except (HanddError, ImportError, OSError) as error:
        print(f"handd devices: {error}", file=sys.stderr)
        return 2
    if args.json:
        for device in devices:
            print(json.dumps(device))
    else:
        for d in devices:
            mark = "*" if d["chosen"] else " "
            print(f"{mark} {d['index']:>3}  {d['name']}  ({d['channels']} ch, {d['rate_hz']} Hz)")
        chosen = [d for d in devices if d["chosen"]]
        where = f" ({path})" if path else ""
        if chosen:
            print(f"audio.capture.device {wanted!r}{where} picks the one marked *")
        elif not devices:
            print("no capture device found (is the USB microphone plugged in? `arecord -l` lists them)")
        else:
            print(f"audio.capture.device {wanted!r}{where} matches none of these capture devices")
    return 0 if any(d["chosen"] for d in devices) else 1


def _selftest(args: argparse.Namespace) -> int:
    from handd import selftest

    return selftest.main(args.config, args.only)


def _replay(args: argparse.Namespace) -> int:
    from handd import daemon

    return daemon.main_replay(args.wav, args.config, realtime=args.realtime)


def _classify(args: argparse.Namespace) -> int:
    """`handd classify`. Every error ends in one stderr line, as `handd replay`'s do: a model or an
    enrollment that cannot be used (exit 2), a WAV that cannot be read (named; the other files are still
    classified; exit 1), and anything nothing here expected as ``internal error: Type: message (while
    <step>)`` (exit 1), never a traceback."""
    try:
        return _classify_clips(args)
    except Exception as error:  # a bug: one line naming the step, as `daemon.main_replay` says one
        from handd.errors import internal_error

        print(f"handd classify: {' '.join(internal_error(error).split())}", file=sys.stderr)
        return 1


def _classify_clips(args: argparse.Namespace) -> int:
    from handd.errors import AudioError, EnrollmentError, ModelError, noting_step
    from handd.listen import enroll_store, wavfile
    from handd.listen.classifier import DEFAULT_MODEL, Classifier
    from handd.listen.enrollment import Enrollment
    from handd.listen.speaker import DEFAULT_SPEAKER_MODEL, SpeakerEncoder

    enrollment, speaker = None, None
    model_path = args.model or DEFAULT_MODEL
    try:
        with noting_step(f"loading the model {model_path}"):
            model = Classifier.load(model_path, embedding=args.enrollment is not None)
        if args.enrollment is not None:
            with noting_step(f"loading the enrollment {args.enrollment}"):
                payload = enroll_store.load(args.enrollment, model.sha256)
                enrollment = Enrollment.from_payload(payload, str(args.enrollment))
            if enrollment.voice is not None and enrollment.voice.encoder != "model":
                speaker_path = args.speaker_model or DEFAULT_SPEAKER_MODEL
                with noting_step(f"loading the speaker model {speaker_path}"):
                    speaker = SpeakerEncoder.load(speaker_path)
    except (ModelError, EnrollmentError) as error:
        print(f"handd classify: {error}", file=sys.stderr)
        return 2
    failures = 0
    for path in args.wavs:
        try:
            with noting_step(f"reading {path}"):
                samples = wavfile.one_second(wavfile.read(path), model.window_samples)
        except AudioError as error:
            print(f"handd classify: {error}", file=sys.stderr)
            failures += 1
            continue
        with noting_step(f"classifying {path}"):
            prediction = model.classify(samples)
            record = {
                "file": str(path),
                "label": prediction.label,
                "confidence": round(prediction.confidence, 4),
                "scores": prediction.scores,
            }
            if enrollment is not None and prediction.embedding is not None:
                scores = enrollment.adapt_scores(prediction.scores, prediction.embedding)
                label = max(scores, key=lambda name: scores[name])
                record.update(label=label, confidence=scores[label], scores=scores)
                record["general"] = {"label": prediction.label, "confidence": round(prediction.confidence, 4)}
                voice = enrollment.voice
                if voice is not None and (voice.encoder == "model" or speaker is not None):
                    vector = prediction.embedding if speaker is None else speaker.embed(samples)
                    match = voice.match(vector)
                    record["voice_match"] = round(match, 4)
                    record["voice_threshold"] = voice.threshold
                    record["owner"] = match >= voice.threshold
                record["decision"] = NO_DECISION
        print(json.dumps(record), flush=True)
    return 1 if failures else 0


def _enroll(args: argparse.Namespace) -> int:
    from handd.errors import AudioError, EnrollmentError, ModelError
    from handd.listen import enroll_store
    from handd.listen.classifier import DEFAULT_MODEL, Classifier
    from handd.listen.speaker import DEFAULT_SPEAKER_MODEL, SpeakerEncoder
    from handd.listen.wearer import enroll_files

    try:
        model = Classifier.load(args.model or DEFAULT_MODEL, embedding=True)
        speaker_path = DEFAULT_SPEAKER_MODEL if args.speaker_model is None else args.speaker_model
        if args.speaker_model is None and not DEFAULT_SPEAKER_MODEL.is_file():
            print(
                f"handd enroll: no {DEFAULT_SPEAKER_MODEL.name} here (--speaker-model PATH): the voice "
                "profile uses the keyword model's own embedding",
                file=sys.stderr,
            )
            speaker_path = Path("")
        speaker = SpeakerEncoder.load(speaker_path) if str(speaker_path) not in ("", ".") else None
        missing = [str(path) for path in args.inputs if not path.exists()]
        if missing:
            raise AudioError(missing[0], "no such file or folder")
        enrollment, used = enroll_files(list(args.inputs), model, args.threshold, speaker)
        enroll_store.save(args.out, enrollment.to_payload())
    except (ModelError, EnrollmentError, AudioError) as error:
        print(f"handd enroll: {error}", file=sys.stderr)
        return 2 if isinstance(error, ModelError) else 1
    summary = {"out": str(args.out), **enrollment.summary(), "files": {k: len(v) for k, v in used.items()}}
    summary["calibration"] = enrollment.info.get("calibration", {})
    if enrollment.voice is not None:
        summary["voice_threshold"] = enrollment.voice.threshold
    print(json.dumps(summary), flush=True)
    return 0


def _eval_clips(args: argparse.Namespace) -> int:
    """`handd eval clips`: every error one stderr line, as `_classify`'s: an unusable model, folder, option
    or --out (exit 2), a WAV that cannot be read (named and skipped; exit 1), a file that cannot be
    written (a full disk; exit 1), and anything nothing expected as ``internal error: ...`` (exit 1)."""
    try:
        return _eval_clips_checked(args)
    except OSError as error:
        from handd.learn.train import os_error_line

        print(f"handd eval clips: {os_error_line(error)}", file=sys.stderr)
        return 1
    except Exception as error:  # a bug: one line, as `_classify` says one
        from handd.errors import internal_error

        print(f"handd eval clips: {' '.join(internal_error(error).split())}", file=sys.stderr)
        return 1


def _eval_clips_checked(args: argparse.Namespace) -> int:
    from handd.config import load_config
    from handd.errors import HanddError
    from handd.learn import evaluate
    from handd.learn.train import writable_folder

    extra = list(args.threshold)
    if args.config is not None:
        try:
            extra.append(load_config(args.config).decision.threshold)
        except HanddError as error:
            print(f"handd eval clips: {error}", file=sys.stderr)
            return 2
    try:
        writable_folder(args.out, "--out")  # before the scoring, not after it
    except HanddError as error:
        print(f"handd eval clips: {error}", file=sys.stderr)
        return 2
    return evaluate.main_clips(args.folder, args.model, args.split, args.out, args.noisy, extra)


def _eval_stream(args: argparse.Namespace) -> int:
    from handd.learn import stream_eval

    return stream_eval.main(
        args.folder,
        args.config,
        args.minutes,
        args.split,
        args.seed,
        args.out,
        bed=args.bed,
        vad=args.vad,
        model=args.model,
        draw=args.draw,
        thresholds=args.thresholds,
    )


def _eval_enroll(args: argparse.Namespace) -> int:
    from handd.learn import enroll_eval

    encoders = tuple(dict.fromkeys(args.voice or ("model",)))
    return enroll_eval.main(
        args.folder,
        args.model,
        args.out,
        encoders,
        args.reps,
        args.cache,
        args.write_bank,
        levers=tuple(args.lever or ()),
        split=args.split,
        free_clips=args.free_clips,
    )


def _train(args: argparse.Namespace) -> int:
    """`handd train`: bad data, options or output folders end in one stderr line (exit 2), a file that
    cannot be read or written in one (exit 1, `train.main`), and anything nothing expected as ``internal
    error: ...`` (exit 1), never a traceback; a failed run leaves the old model and sidecar as they were
    (`train.staged`)."""
    try:
        from handd.learn import train
    except ImportError as error:
        print(f"handd train: needs the train extra (pip install 'handd[train]'): {error}", file=sys.stderr)
        return 2
    try:
        return train.main(args)
    except Exception as error:  # a bug: one line, as `_classify` says one
        from handd.errors import internal_error

        print(f"handd train: {' '.join(internal_error(error).split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
