"""`python -m bench.run` (``make bench``): every benchmark, tables on stdout, results in ``bench/results/``.

Parts, in order (``--only`` picks some): ``stages`` (per-stage cost per window of each model's length),
``accuracy`` (handd's models on every clip of the split), ``peers`` (handd, PocketSphinx and Whisper on a
stratified sample of the same clips), ``daemon`` (`handd eval stream` and `handd replay` on its 10-minute
stream). Then the report.

Data: by default the speaker-disjoint test speakers of ``../shared/data/speech`` (`handd.learn.data`'s
split; the PocketSphinx thresholds are chosen on its validation speakers); ``--data DIR`` takes any folder in
Speech Commands layout, all of its clips unless ``--split`` says otherwise. ``--quick`` is a smoke run: few
repetitions, one clip per class for the peers, no calibration, a 30 s stream.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from bench import accuracy, common, daemon_bench, peers, report, stages

PARTS: tuple[str, ...] = ("stages", "accuracy", "peers", "daemon")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m bench.run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--data", type=Path, default=None, help="labelled folder (default ../shared/data/speech)"
    )
    parser.add_argument(
        "--split",
        choices=("all", "train", "val", "test"),
        default=None,
        help="which speakers (default: test for the default data, all for --data)",
    )
    parser.add_argument("--quick", action="store_true", help="a smoke run on few repetitions and clips")
    parser.add_argument("--only", choices=PARTS, action="append", default=None, help="repeatable")
    parser.add_argument("--out", type=Path, default=common.RESULTS, help="results folder")
    parser.add_argument(
        "--models", type=Path, default=common.MODELS, help="folder of kws/paper .tflite + .json"
    )
    parser.add_argument(
        "--peer-clips-per-class", type=int, default=None, help="stratified sample (default 40)"
    )
    parser.add_argument("--repetitions", type=int, default=None, help="windows per stage configuration (500)")
    parser.add_argument("--minutes", type=float, default=None, help="stream length for the daemon (10)")
    parser.add_argument("--realtime-s", type=float, default=None, help="length of the real-time replay (60)")
    parser.add_argument(
        "--peer",
        choices=peers.SYSTEMS,
        action="append",
        default=None,
        help="repeatable; default: every system",
    )
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    started = time.perf_counter()
    folder = args.data or common.DEFAULT_DATA
    split = args.split or ("all" if args.data else "test")
    if not folder.is_dir():
        print(f"bench: {folder}: no such folder of labelled speech (give one with --data)", file=sys.stderr)
        return 2
    quick = args.quick
    per_class = args.peer_clips_per_class or (1 if quick else 40)
    repetitions = args.repetitions or (30 if quick else 500)
    minutes = args.minutes or (0.5 if quick else 10.0)
    realtime_s = args.realtime_s or (3.0 if quick else 60.0)
    parts = args.only or list(PARTS)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    clips, info = common.load_clips(folder, split)
    if not clips:
        print(f"bench: {folder} has no clips in split {split!r}", file=sys.stderr)
        return 2
    print(f"bench: {common.machine_line(common.machine())}")
    print(f"bench: {common.data_line(info)}\n")

    def section(title: str, text: str) -> None:
        print(f"## {title}\n\n{text}", flush=True)

    if "stages" in parts:
        section(
            "Per-stage cost per window",
            stages.markdown(
                stages.run(clips, info, repetitions, models=args.models, export_floats=not quick, out=out)
            ),
        )
    if "accuracy" in parts:
        section(
            "handd's models on every clip",
            accuracy.markdown(
                accuracy.run(clips, info, models=args.models, export_floats=not quick, out=out)
            ),
        )
    if "peers" in parts:
        sample = common.stratified(clips, per_class, args.seed)
        sample_info = common.describe_data(
            folder,
            split,
            sample,
            f"a stratified sample of at most {per_class} clips per class (seed {args.seed})",
        )
        calibration: list[common.BenchClip] = []
        calibration_info = None
        if not quick and split == "test":
            val, _ = common.load_clips(folder, "val")
            calibration = common.stratified(val, 15, args.seed)
            calibration_info = common.describe_data(folder, "val", calibration, "15 clips per class (seed 0)")
        result = peers.run(
            sample,
            sample_info,
            systems=args.peer or peers.SYSTEMS,
            calibration_clips=calibration,
            calibration_info=calibration_info,
            models=args.models,
            out=out,
        )
        section("handd and its peers, side by side", peers.markdown(result))
    if "daemon" in parts:
        result = daemon_bench.run(
            folder, split, clips, info, minutes, realtime_s, models=args.models, out=out
        )
        section("The whole daemon", daemon_bench.markdown(result))
    elapsed = time.perf_counter() - started
    run_info = {
        "machine": common.machine(),
        "data": info,
        "argv": list(argv or sys.argv[1:]),
        "parts": parts,
        "quick": quick,
        "minutes": round(elapsed / 60, 2),
        "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    common.write_json(out / "run.json", run_info)
    page = report.build(out, args.models)
    print(f"bench: done in {elapsed / 60:.1f} min; results in {out}, report in {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
