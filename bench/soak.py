"""The soak: hours of audio with speech and noise through `handd replay`, every actuator invariant checked.

`python -m bench.soak --hours 24` writes a recording (never whole in memory: one minute at a time), replays it
through the whole daemon with the simulated LTC2605 in a subprocess, reads its records as they come (never
kept) and checks, from the decoded DAC records alone:

- voltage ceiling: no channel's code above ``v_max / v_full_scale`` of full scale;
- on-time limit: no channel driven (code > 0) continuously longer than ``max_on_s`` (plus one chunk);
- write rate: DAC updates that drive a finger at least ``actuator.min_interval_s`` apart (the relaxes of a
  fault or shutdown are exempt: relaxing is never held back);
- slew: no code rises faster than ``slew_v_per_s`` allows;
- thermal limit: the first-order temperature model, integrated again from the latched codes (the power each
  code holds until the next), never above ``limit_c``.

It samples the replay's resident memory every couple of seconds: the figures say whether it stayed flat.
The recording is the demo's speech (demo/demo.wav, in the repository; never ../shared/data) at random gains
over noise whose level and colour change, with noise-only stretches between, so the recognizer accepts,
rejects and holds poses through the night. The soak config drives the guards hard: a 4 s on-time limit, and
a thumb muscle that heats four times faster than the default, so cut-backs happen every few minutes.

bench/ sits outside the package (not installed on the Jetson), so it may use psutil and tqdm (progress on
a TTY only); `make faults` runs a short soak, `make soak HOURS=24` the long one.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import threading
import time
import wave
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bench import common
from bench.daemon_bench import handd_command

SAMPLE_RATE = 16000
DEMO_WAV = common.REPO / "demo" / "demo.wav"
MODEL = common.REPO / "models" / "kws.tflite"
CHUNK_S = 60
CHANNELS = "ABCDEFGH"

SOAK_CONFIG: dict[str, Any] = {
    "gestures": {"start_state": "disarmed"},
    "controller": {
        "channels": [
            {"name": "A", "finger": "thumb", "thermal_resistance_k_per_w": 60.0, "time_constant_s": 8.0,
             "max_on_s": 4.0, "cooldown_s": 3.0},
            {"name": "B", "finger": "index", "max_on_s": 4.0, "cooldown_s": 3.0},
            {"name": "C", "finger": "middle", "max_on_s": 4.0, "cooldown_s": 3.0},
            {"name": "D", "finger": "ring", "max_on_s": 4.0, "cooldown_s": 3.0},
            {"name": "E", "finger": "little", "max_on_s": 4.0, "cooldown_s": 3.0},
        ],
    },
}  # fmt: skip


def write_config(folder: Path) -> Path:
    config = {**SOAK_CONFIG, "model": {"path": str(MODEL)}, "log": {"format": "json"}}
    path = folder / "soak.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


# ----------------------------------------------------------------------------------------------- audio


def _demo_speech() -> np.ndarray:
    with wave.open(str(DEMO_WAV), "rb") as demo:
        assert demo.getframerate() == SAMPLE_RATE and demo.getsampwidth() == 2 and demo.getnchannels() == 1
        return np.frombuffer(demo.readframes(demo.getnframes()), "<i2").astype(np.float64)


POOL_MINUTES = 60


def minutes_of_audio(hours: float, seed: int = 0) -> Iterator[np.ndarray]:
    """The recording, one minute (int16) at a time.

    The first hour is synthesized minute by minute (about half of the minutes carry a pass of the demo at a
    random gain and offset, over noise whose level and colour change); later hours draw their minutes from
    that hour in a seeded random order at a random gain (-6..+3 dB): as varied for the daemon, and cheap
    enough to write 24 hours on a loaded machine.
    """
    rng = np.random.default_rng(seed)
    minutes = max(1, math.ceil(hours * 60))
    pool: list[np.ndarray] = []
    for minute in _synthesized_minutes(rng):
        pool.append(minute)
        yield minute
        if len(pool) in (minutes, POOL_MINUTES):
            break
    for _ in range(minutes - len(pool)):
        gain = 10 ** (rng.uniform(-6.0, 3.0) / 20)
        picked = pool[int(rng.integers(len(pool)))]
        yield np.clip(np.round(picked * gain), -32768, 32767).astype("<i2")


def _synthesized_minutes(rng: np.random.Generator) -> Iterator[np.ndarray]:
    speech = _demo_speech()
    n = CHUNK_S * SAMPLE_RATE
    carry = np.zeros(0)  # the part of a speech pass that ran past the end of the previous minute
    while True:
        level_dbfs = rng.uniform(-72.0, -42.0)
        noise = rng.standard_normal(n)
        if rng.random() < 0.5:  # brown-ish noise (fans, traffic) half the time, white (hiss) otherwise
            noise = np.cumsum(noise)
            noise -= np.convolve(noise, np.ones(64) / 64, mode="same")
        noise *= 32768 * 10 ** (level_dbfs / 20) / (np.std(noise) + 1e-9)
        minute = noise
        if carry.shape[0]:
            take = min(n, carry.shape[0])
            minute[:take] += carry[:take]
            carry = carry[take:]
        if not carry.shape[0] and rng.random() < 0.5:
            start = int(rng.integers(0, n))
            voice = speech * 10 ** (rng.uniform(-12.0, 3.0) / 20)
            fits = min(n - start, voice.shape[0])
            minute[start : start + fits] += voice[:fits]
            carry = voice[fits:]
        yield np.clip(np.round(minute), -32768, 32767).astype("<i2")


def write_recording(path: Path, hours: float, seed: int = 0, progress: bool = False) -> float:
    """Write the recording a minute at a time; its length in seconds."""
    minutes = max(1, math.ceil(hours * 60))
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(SAMPLE_RATE)
        for minute in _progress(minutes_of_audio(hours, seed), minutes, "writing audio", progress):
            out.writeframes(minute.tobytes())
    return float(minutes * CHUNK_S)


def _progress(items: Iterator[Any], total: int, what: str, enabled: bool) -> Iterator[Any]:
    if enabled and sys.stderr.isatty():
        try:
            from tqdm import tqdm
        except ImportError:
            return items
        return iter(tqdm(items, total=total, desc=what, unit="min"))
    return items


# ----------------------------------------------------------------------------------------------- checks


@dataclass
class _Channel:
    name: str
    ceiling_code: int
    code_per_v: float
    slew_codes_per_s: float
    resistance_ohm: float
    thermal_resistance: float
    tau_s: float
    limit_c: float
    max_on_s: float
    temperature_c: float
    code: int = 0
    since_t: float = 0.0  # audio time of the last latched value
    on_since: float | None = None
    max_code: int = 0
    max_temperature_c: float = 0.0
    longest_on_s: float = 0.0
    fastest_rise_v_per_s: float = 0.0


@dataclass
class Invariants:
    """Checks the decoded DAC records as they arrive; keeps counts and the first few violations."""

    config: dict[str, Any]
    chunk_s: float = 0.1
    channels: dict[str, _Channel] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    violations: dict[str, list[str]] = field(default_factory=dict)
    last_update_t: float | None = None
    min_update_gap_s: float = math.inf
    _batch_t: float | None = None
    _batch_drives: bool = False
    audio_t: float = 0.0

    def __post_init__(self) -> None:
        from handd.config import Config
        from handd.settings import build

        config = build(Config, self.config)
        controller = config.controller
        self.min_interval_s = config.actuator.min_interval_s
        for ch in controller.channels:
            code_per_v = 65535 / ch.v_full_scale
            self.channels[ch.name] = _Channel(
                ch.name, round(ch.v_max * code_per_v), code_per_v, controller.slew_v_per_s * code_per_v,
                ch.resistance_ohm, ch.thermal_resistance_k_per_w, ch.time_constant_s, ch.limit_c, ch.max_on_s,
                temperature_c=controller.ambient_c, max_temperature_c=controller.ambient_c,
            )  # fmt: skip
        self.ambient_c = controller.ambient_c

    def _violate(self, kind: str, text: str) -> None:
        found = self.violations.setdefault(kind, [])
        self.counts[f"violations_{kind}"] = self.counts.get(f"violations_{kind}", 0) + 1
        if len(found) < 5:
            found.append(text)

    def record(self, record: dict[str, Any]) -> None:
        event = str(record.get("event"))
        self.counts[event] = self.counts.get(event, 0) + 1
        if isinstance(record.get("audio_t"), int | float):
            self.audio_t = max(self.audio_t, float(record["audio_t"]))
        if event == "dac":
            self._dac(str(record["channel"]), int(record["code"]), float(record["audio_t"]))

    def _dac(self, name: str, code: int, t: float) -> None:
        if t != self._batch_t:
            self._close_batch()
            self._batch_t, self._batch_drives = t, False
        self._batch_drives = self._batch_drives or code > 0
        ch = self.channels.get(name)
        if ch is None:
            if code:
                self._violate("unconfigured_channel", f"{name} driven to {code} at {t:.2f} s")
            return
        self._heat(ch, t)
        if code > ch.ceiling_code:
            self._violate("voltage_ceiling", f"{name} code {code} > {ch.ceiling_code} at {t:.2f} s")
        if code > ch.code and t > ch.since_t:
            rise = (code - ch.code) / (t - ch.since_t)
            ch.fastest_rise_v_per_s = max(ch.fastest_rise_v_per_s, rise / ch.code_per_v)
            if code - ch.code > ch.slew_codes_per_s * (t - ch.since_t) + 2:
                self._violate("slew", f"{name} {ch.code} -> {code} in {t - ch.since_t:.3f} s at {t:.2f} s")
        elif code > ch.code:
            self._violate("slew", f"{name} {ch.code} -> {code} in 0 s at {t:.2f} s")
        if code > 0 and ch.on_since is None:
            ch.on_since = t
        elif code == 0 and ch.on_since is not None:
            self._on_time(ch, t)
            ch.on_since = None
        ch.code, ch.since_t = code, t
        ch.max_code = max(ch.max_code, code)

    def _heat(self, ch: _Channel, t: float) -> None:
        dt = t - ch.since_t
        if dt <= 0:
            return
        volts = ch.code / ch.code_per_v
        steady = self.ambient_c + volts * volts / ch.resistance_ohm * ch.thermal_resistance
        end = steady + (ch.temperature_c - steady) * math.exp(-dt / ch.tau_s)
        # The curve is monotonic between two writes: the larger end is its maximum.
        ch.max_temperature_c = max(ch.max_temperature_c, end, ch.temperature_c)
        if end > ch.limit_c + 0.05:
            self._violate("thermal_limit", f"{ch.name} model {end:.2f} °C > {ch.limit_c} at {t:.2f} s")
        ch.temperature_c = end

    def _on_time(self, ch: _Channel, t: float) -> None:
        on_s = t - (ch.on_since or t)
        ch.longest_on_s = max(ch.longest_on_s, on_s)
        if on_s > ch.max_on_s + self.chunk_s + self.min_interval_s + 1e-6:
            self._violate("on_time", f"{ch.name} driven {on_s:.2f} s > {ch.max_on_s} s, until {t:.2f} s")

    def _close_batch(self) -> None:
        if self._batch_t is None or not self._batch_drives:
            return  # a relax (all zeros) is never rate limited
        if self.last_update_t is not None:
            gap = self._batch_t - self.last_update_t
            self.min_update_gap_s = min(self.min_update_gap_s, gap)
            if gap < self.min_interval_s - 1e-6:
                self._violate("write_rate", f"updates {gap * 1000:.1f} ms apart at {self._batch_t:.2f} s")
        self.last_update_t = self._batch_t

    def finish(self) -> None:
        self._close_batch()
        for ch in self.channels.values():
            if ch.on_since is not None:
                self._on_time(ch, self.audio_t)
                self._violate("not_relaxed_at_end", f"{ch.name} still at code {ch.code}")

    def summary(self) -> dict[str, Any]:
        return {
            "records": sum(v for k, v in self.counts.items() if not k.startswith("violations_")),
            "events": {k: v for k, v in sorted(self.counts.items()) if not k.startswith("violations_")},
            "violations": {k: self.counts[f"violations_{k}"] for k in self.violations},
            "examples": self.violations,
            "min_update_gap_ms": round(self.min_update_gap_s * 1000, 2) if self.last_update_t else None,
            "channels": {
                ch.name: {
                    "max_code": ch.max_code,
                    "ceiling_code": ch.ceiling_code,
                    "max_temperature_c": round(ch.max_temperature_c, 2),
                    "limit_c": ch.limit_c,
                    "longest_on_s": round(ch.longest_on_s, 2),
                    "max_on_s": ch.max_on_s,
                    "fastest_rise_v_per_s": round(ch.fastest_rise_v_per_s, 2),
                }
                for ch in self.channels.values()
            },
        }


# ----------------------------------------------------------------------------------------------- the run


def replay_and_check(
    wav: Path, config_path: Path, audio_s: float, progress: bool = False, partial: Path | None = None
) -> dict[str, Any]:
    """`handd replay` in a subprocess; its records checked as they stream; its memory sampled.
    ``partial``: the figures so far are written there every minute (a long soak can be read mid-way)."""
    import psutil

    config = yaml.safe_load(config_path.read_text())
    invariants = Invariants(config)
    command = [*handd_command(), "replay", str(wav), "--config", str(config_path)]
    started = time.perf_counter()
    child = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=common.REPO, bufsize=1 << 20
    )
    samples: list[tuple[float, float, float]] = []  # (wall s, audio s, RSS MB)
    stop = threading.Event()

    # Every 2 s on a long soak; a short one (CI's 0.01 h replays in about a second on a quiet machine) is
    # sampled often enough that its run after the warm-up has readings at all.
    interval_s = min(2.0, max(0.05, audio_s / 2000))

    def sample_memory() -> None:
        process = psutil.Process(child.pid)
        while not stop.wait(interval_s):
            try:
                if process.status() == psutil.STATUS_ZOMBIE:  # exited, not yet reaped: its RSS reads 0
                    return
                rss = process.memory_info().rss / 1e6
            except psutil.Error:
                return
            samples.append((time.perf_counter() - started, invariants.audio_t, rss))

    sampler = threading.Thread(target=sample_memory, name="soak-rss", daemon=True)
    sampler.start()
    bar = None
    if progress and sys.stderr.isatty():
        try:
            from tqdm import tqdm

            bar = tqdm(total=round(audio_s / 3600, 2), desc="replay", unit="h audio")
        except ImportError:
            bar = None
    bad_lines = 0
    last_partial = time.perf_counter()
    assert child.stdout is not None
    shown = 0.0
    for line in child.stdout:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            bad_lines += 1
            continue
        invariants.record(record)
        if partial is not None and time.perf_counter() - last_partial > 60:
            last_partial = time.perf_counter()
            snapshot = invariants.summary()
            snapshot.update(
                partial=True,
                audio_done_h=round(invariants.audio_t / 3600, 3),
                audio_h=round(audio_s / 3600, 3),
                wall_s=round(last_partial - started, 1),
                rss_mb_so_far=[round(x[2], 1) for x in samples[:: max(1, len(samples) // 30)]],
            )
            partial.write_text(json.dumps(snapshot, indent=1, default=str) + "\n")
        if bar is not None and invariants.audio_t - shown > 60:
            bar.update(round((invariants.audio_t - shown) / 3600, 4))
            shown = invariants.audio_t
    stderr = child.stderr.read() if child.stderr else ""
    exit_code = child.wait()
    wall_s = time.perf_counter() - started
    stop.set()
    sampler.join(timeout=5)
    if bar is not None:
        bar.close()
    invariants.finish()
    result = invariants.summary()
    rss = [s[2] for s in samples]
    after_warmup = [s[2] for s in samples if s[1] >= 0.1 * audio_s] or rss
    result.update(
        audio_h=round(audio_s / 3600, 3),
        wall_s=round(wall_s, 1),
        speed_x=round(audio_s / wall_s, 1) if wall_s else None,
        exit_code=exit_code,
        stderr=stderr.strip()[-300:],
        bad_lines=bad_lines,
        rss_mb={
            "first": round(rss[0], 1) if rss else None,
            "at_10_percent": round(after_warmup[0], 1) if after_warmup else None,
            "last": round(rss[-1], 1) if rss else None,
            "max": round(max(rss), 1) if rss else None,
            "samples": len(rss),
        },
        rss_trace=[
            (round(w, 1), round(a, 1), round(r, 1)) for w, a, r in samples[:: max(1, len(samples) // 40)]
        ],
    )
    growth = (result["rss_mb"]["last"] or 0) - (result["rss_mb"]["at_10_percent"] or 0)
    result["rss_growth_mb"] = round(growth, 1)
    result["memory_flat"] = bool(rss) and growth < 20.0
    result["passed"] = (
        exit_code == 0 and not result["violations"] and result["memory_flat"] and bad_lines == 0
        and result["events"].get("stopped", 0) == 1
    )  # fmt: skip
    return result


def soak(
    hours: float,
    work: Path,
    seed: int = 0,
    progress: bool = False,
    keep: bool = False,
    partial: Path | None = None,
) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    wav = work / f"soak-{hours:g}h.wav"
    started = time.perf_counter()
    audio_s = write_recording(wav, hours, seed, progress)
    generate_s = time.perf_counter() - started
    try:
        result = replay_and_check(wav, write_config(work), audio_s, progress, partial)
    finally:
        if not keep:
            wav.unlink(missing_ok=True)
    result["generate_s"] = round(generate_s, 1)
    result["hours"] = hours
    result["seed"] = seed
    result["machine"] = common.machine()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.split("\n")[0])
    parser.add_argument("--hours", type=float, default=24.0, help="hours of audio (default 24)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/handd-soak"), help="where the WAV is written")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="JSON result file")
    parser.add_argument("--keep", action="store_true", help="keep the recording")
    args = parser.parse_args(argv)
    partial = args.out.with_suffix(".partial.json") if args.out else None
    result = soak(args.hours, args.work, args.seed, progress=True, keep=args.keep, partial=partial)
    text = json.dumps(result, indent=1, default=str)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
