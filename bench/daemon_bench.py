"""The whole daemon on a long recording, and the streaming metrics of `handd eval stream`.

1. `handd eval stream FOLDER --split S --minutes M` runs in a subprocess; it builds a labelled stream from the
   clips (speech at 5-30 dB SNR over background noise, a third of the utterances other words), replays it
   through the pipeline and scores it (recall, false movements per hour, latency p50/p95). Its metrics are
   kept; its stream (``stream.wav``) is the recording of step 2.
2. `handd replay WAV` (default configuration, simulated hand) runs as a subprocess on that recording as fast
   as possible, and `handd replay WAV --realtime` on its first ``realtime_s`` seconds. `os.wait4` gives the
   child's own CPU time, ``/proc/PID/status`` (VmHWM, read every 50 ms) its peak RSS; the JSON records give
   the utterances (compute time, latency), the commands, and any ``overrun`` records (dropped capture
   chunks). A replay of 2 s of silence measures the
   start-up cost (imports, model load, shutdown), which is in every replay's CPU time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import wave
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import common
from bench.common import BenchClip


def handd_command() -> list[str]:
    script = Path(sys.executable).parent / "handd"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "handd.cli"]


def audio_seconds(path: Path) -> float:
    with wave.open(str(path), "rb") as handle:
        return handle.getnframes() / handle.getframerate()


def cut(path: Path, seconds: float, out: Path) -> Path:
    """The first ``seconds`` of a 16-bit WAV, written to ``out``."""
    with wave.open(str(path), "rb") as source, wave.open(str(out), "wb") as target:
        target.setparams(source.getparams())
        target.writeframes(source.readframes(int(seconds * source.getframerate())))
    return out


def silence(out: Path, seconds: float = 2.0) -> Path:
    with wave.open(str(out), "wb") as target:
        target.setnchannels(1)
        target.setsampwidth(2)
        target.setframerate(16000)
        target.writeframes(np.zeros(int(seconds * 16000), np.int16).tobytes())
    return out


def replay(wav: Path, realtime: bool, work: Path, config: Path | None = None) -> dict[str, Any]:
    """`handd replay` on ``wav`` in a subprocess: wall and CPU time, peak RSS, what its records say."""
    stdout, stderr = work / f"{wav.stem}-{'rt' if realtime else 'fast'}.jsonl", work / "replay.err"
    command = [
        *handd_command(),
        "replay",
        str(wav),
        *(["--config", str(config)] if config else []),
        *(["--realtime"] if realtime else []),
    ]
    with stdout.open("w") as out, stderr.open("w") as err:
        started = time.perf_counter()
        child = subprocess.Popen(command, stdout=out, stderr=err, cwd=common.REPO)
        peak_mb = 0.0
        while True:  # VmHWM only grows: its last reading before the exit is the peak (see common.peak_rss_mb)
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            peak_mb = max(peak_mb, common.peak_rss_mb(child.pid) or 0.0)
            time.sleep(0.05)
        wall = time.perf_counter() - started
        child.returncode = os.waitstatus_to_exitcode(status)
    records = []
    for line in stdout.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    audio_s = audio_seconds(wav)
    cpu = usage.ru_utime + usage.ru_stime
    utterances = [r for r in records if r.get("event") == "utterance"]
    overruns = [r for r in records if r.get("event") == "overrun"]
    return {
        "command": f"handd replay {wav.name}" + (" --realtime" if realtime else ""),
        "realtime": realtime,
        "exit_code": child.returncode,
        "stderr_tail": stderr.read_text()[-500:] if child.returncode else "",
        "audio_s": round(audio_s, 2),
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "cpu_user_s": round(usage.ru_utime, 3),
        "cpu_system_s": round(usage.ru_stime, 3),
        "cpu_s_per_audio_s": round(cpu / audio_s, 5) if audio_s else None,
        "replay_speed_x": round(audio_s / wall, 1) if wall else None,
        "peak_rss_mb": round(peak_mb, 1),
        "records": len(records),
        "utterances": len(utterances),
        "commands": sum(r.get("event") == "command" for r in records),
        "gestures": sum(r.get("event") == "gesture" for r in records),
        "overrun_records": len(overruns),
        "dropped_chunks": max((int(r.get("dropped", 0)) for r in overruns), default=0),
        "compute_ms": [float(r["compute_ms"]) for r in utterances if "compute_ms" in r],
        "latency_ms": [round(float(r["latency_s"]) * 1000, 2) for r in utterances if "latency_s" in r],
        "crashed": any(r.get("event") == "crash" for r in records),
    }


def stream_eval(
    folder: Path, split: str, minutes: float, work: Path, config: Path | None = None, seed: int = 0
) -> dict[str, Any]:
    """`handd eval stream` in a subprocess; its metrics and the path of the stream it built."""
    out = work / "stream"
    command = [
        *handd_command(),
        "eval",
        "stream",
        str(folder),
        "--split",
        split,
        "--minutes",
        f"{minutes:g}",
        "--seed",
        str(seed),
        "--out",
        str(out),
        *(["--config", str(config)] if config else []),
    ]
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=common.REPO, check=False)
    wall = time.perf_counter() - started
    metrics_file = out / "metrics.json"
    if done.returncode != 0 or not metrics_file.is_file():
        return {"error": f"handd eval stream exited {done.returncode}: {(done.stderr or done.stdout)[-800:]}"}
    metrics: dict[str, Any] = json.loads(metrics_file.read_text())
    shown = " ".join(["handd", *command[len(handd_command()) :]]).replace(str(out), "TMP/stream")
    shown = shown.replace(str(folder), common.shown(folder))
    if isinstance(metrics.get("model"), str):
        metrics["model"] = common.shown(metrics["model"])
    metrics["command"] = shown.replace(str(config), "TMP/bench.yaml") if config else shown
    metrics["wall_s"] = round(wall, 1)
    metrics["stream_wav"] = str(out / "stream.wav")
    return metrics


def build_recording(clips: Sequence[BenchClip], seconds: float, out: Path, seed: int = 0) -> Path:
    """A plain recording (clips 2-4 s apart over faint noise) when `handd eval stream` cannot make one."""
    from handd.listen import wavfile

    rng = np.random.default_rng(seed)
    pieces, total = [], 0
    while total < seconds * 16000 and clips:
        clip = clips[int(rng.integers(len(clips)))]
        gap = np.zeros(int(rng.uniform(2, 4) * 16000))
        samples = wavfile.read(clip.path)
        pieces += [gap, samples]
        total += len(gap) + len(samples)
    stream = np.concatenate(pieces)[: int(seconds * 16000)] if pieces else np.zeros(int(seconds * 16000))
    stream = stream + rng.normal(0, 30, stream.shape)
    wavfile.write(out, stream)
    return out


def run(
    folder: Path,
    split: str,
    clips: Sequence[BenchClip],
    data_info: dict[str, Any],
    minutes: float = 10.0,
    realtime_s: float = 60.0,
    models: Path = common.MODELS,
    out: Path = common.RESULTS,
    log: Any = print,
) -> dict[str, Any]:
    """Stream metrics and the daemon's cost; writes ``daemon.json`` under ``out`` and returns it."""
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as folder_name:
        work = Path(folder_name)
        # The daemon as installed: the trigger and decision sections of etc/handd.yaml (the built-in defaults
        # are the kws model's), on the default model unless --models names another folder.
        config = work / "bench.yaml"
        sections = common.installed_sections("trigger", "decision")
        if models.resolve() != common.MODELS.resolve():
            sections["model"] = {"path": str((models / "kws.tflite").resolve())}
        config.write_text(json.dumps(sections) + "\n")  # JSON is YAML
        log(f"daemon: handd eval stream {common.shown(folder)} --split {split} --minutes {minutes:g}")
        stream = stream_eval(folder, split, minutes, work, config)
        if "error" not in stream and stream["duration_s"] < 0.95 * minutes * 60:
            # The stream builder budgets 4.5 s per utterance; trimmed clips make it come out short.
            asked = round(minutes * minutes * 60 / stream["duration_s"], 2)
            log(
                f"daemon: that stream was {stream['duration_s'] / 60:.1f} min; again with --minutes {asked:g}"
            )
            stream = stream_eval(folder, split, asked, work, config)
        if "error" in stream:
            notes.append(stream["error"])
            recording = build_recording(clips, minutes * 60, work / "recording.wav")
            recording_note = (
                f"{minutes:g} min of clips 2-4 s apart over faint noise (handd eval stream failed)"
            )
        else:
            recording = Path(stream.pop("stream_wav"))
            recording_note = (
                f"the stream `handd eval stream` built ({stream['duration_s'] / 60:.1f} min, "
                f"{stream['utterances']} utterances, SNR {stream['snr_db'][0]:g}-{stream['snr_db'][1]:g} dB)"
            )
        log("daemon: start-up cost (2 s of silence)")
        startup = replay(silence(work / "silence.wav"), False, work, config)
        log(f"daemon: handd replay of {audio_seconds(recording):.0f} s, as fast as possible")
        fast = replay(recording, False, work, config)
        short = cut(recording, realtime_s, work / "realtime.wav")
        log(f"daemon: handd replay --realtime of {audio_seconds(short):.0f} s")
        paced = replay(short, True, work, config)
    for run_ in (startup, fast, paced):
        if run_["exit_code"] != 0 or run_["crashed"]:
            notes.append(f"{run_['command']} exited {run_['exit_code']}: {run_['stderr_tail']}")
    for run_ in (fast, paced):
        run_["cpu_s_per_audio_s_without_startup"] = round(
            max(0.0, run_["cpu_s"] - startup["cpu_s"]) / run_["audio_s"], 5
        )
    paced["lag_s"] = round(paced["wall_s"] - paced["audio_s"] - startup["wall_s"], 3)
    result = {
        "machine": common.machine(),
        "data": data_info,
        "recording": recording_note,
        "realtime_note": f"the real-time run is the first {realtime_s:g} s of it (keeps the bench short)",
        "stream": stream,
        "startup": startup,
        "fast": fast,
        "realtime": paced,
        "notes": notes,
    }
    common.write_json(out / "daemon.json", result)
    return result


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"Machine: {common.machine_line(result['machine'])}.",
        f"Data: {common.data_line(result['data'])}; recording: {result['recording']}; "
        f"{result['realtime_note']}.",
        "",
    ]
    rows = []
    for key, title in (
        ("fast", "as fast as possible"),
        ("realtime", "real-time paced"),
        ("startup", "start-up only"),
    ):
        r = result[key]
        compute = common.summarize_ms(v / 1000 for v in r["compute_ms"])
        rows.append(
            [
                title,
                f"{r['audio_s']:.0f}",
                f"{r['wall_s']:.1f}",
                f"{r['cpu_s']:.2f}",
                f"{r['cpu_s_per_audio_s']:.4f}",
                f"{r.get('cpu_s_per_audio_s_without_startup', float('nan')):.4f}",
                f"{r['replay_speed_x']:g}x",
                f"{r['peak_rss_mb']:.0f}",
                r["utterances"],
                r["commands"],
                f"{r['overrun_records']} / {r['dropped_chunks']}",
                f"{compute['median_ms']:.2f} / {compute['p99_ms']:.2f}" if compute["n"] else "-",
            ]
        )
    lines.append(
        common.md_table(
            [
                "`handd replay`",
                "audio s",
                "wall s",
                "CPU s",
                "CPU s per audio s",
                "same, minus start-up",
                "speed",
                "peak RSS MB",
                "utterances",
                "commands",
                "overruns / dropped chunks",
                "compute ms median / p99",
            ],
            rows,
        )
    )
    paced = result["realtime"]
    lines.append(
        f"\nReal-time run: ended {paced['lag_s']:+.2f} s after the audio did (start-up subtracted). "
        "A WAV source paces itself and cannot drop chunks; drops are counted by the microphone source."
    )
    stream = result["stream"]
    if "error" not in stream:
        lines += ["", f"`{stream['command']}`:", ""]
        lines.append(
            common.md_table(
                ["metric", "value"],
                [
                    [
                        "stream",
                        f"{stream['duration_s'] / 60:.1f} min, {stream['utterances']} utterances "
                        f"({stream['other_utterances']} other words), {stream['speakers']} speakers",
                    ],
                    ["command recall", common.pct(stream["recall"])],
                    ["substitutions", stream["substitutions"]],
                    [
                        "unknown words accepted",
                        f"{stream['unknown_accepted']} ({common.pct(stream['unknown_accepted_rate'])})",
                    ],
                    ["triggers in noise", stream["triggers_in_noise"]],
                    ["false movements per hour", stream["false_movements_per_hour"]],
                    [
                        "latency from speech end p50 / p95",
                        f"{stream['latency_p50_ms']} / {stream['latency_p95_ms']} ms",
                    ],
                    ["replay speed", f"{stream['replay_speed_x']}x real time"],
                ],
            )
        )
        per_word = ", ".join(f"{w} {common.pct(r)}" for w, r in stream["recall_per_word"].items())
        lines.append(f"\nRecall per word: {per_word}.")
    for note in result["notes"]:
        lines.append(f"\n- {note}")
    return "\n".join(lines) + "\n"
