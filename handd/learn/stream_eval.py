"""`handd eval stream`: the whole pipeline scored on a labelled stream built from real clips.

The stream: a background-noise bed built from the folder's ``_background_noise_`` recordings, utterances
every few seconds, each scaled to a random SNR over the bed; about a third are other words (`unknown`).
Two beds (``--bed``):

- ``pieces`` (the default, as before): pieces of 5-20 s of one recording after another, each scaled to the
  bed level and butted together; a recording's own quiet stretches (digital silence in some of the Precise
  ones) stay in, so the bed has pauses and abrupt changes. The SNR is against the bed's overall level.
- ``continuous``: the bed is never quiet. Two layers (say a fan and a tap at once), each a sequence of
  5-20 s pieces of the recordings with their near-silent frames (below -70 dBFS) cut out and 0.5 s
  cross-fades between pieces, the second layer 0-10 dB under the first; the sum drifts slowly in level
  (+-4 dB over tens of seconds), as a room's noise does. Each utterance's SNR is against the bed around it
  (1 s either side), so it is what a listener hears at that moment.

Each utterance is drawn speaker first (``--draw speaker``, the default): a word (or "another word"), then one
of the speakers with a clip of it, then one of that speaker's clips, so a speaker with 50 takes of every
digit (FSDD's) weighs as much as one with a single take and the stream figures count people. ``--draw
clip`` is the old composer: any clip of the word, so the speakers with many takes say most of the stream.

It is replayed through the daemon's own `Pipeline` (audio time, simulated hand) and scored:

- recall per command word: a `command` record with the right word between the utterance's start and 1.5 s
  after its end;
- substitutions: a `command` record with another command word during a command utterance;
- unknown accepted: a `command` record during an unknown utterance;
- triggers in noise: a `command` record outside every utterance;
- false movements: `gesture` records caused by a voice word that was not said (substitutions, accepted
  unknowns and triggers in noise that moved a finger), per hour of stream;
- latency from speech end (true end, from the clip's energy envelope), in three parts that are reported
  apart: the trigger's, in audio time (the frame at which the window was complete: the hangover, the
  detector's lag); the wait for the rest of the capture chunk holding that frame (the daemon only sees
  whole chunks, ``audio.capture.chunk_samples``); the classifier's compute, as wall time (what a live
  daemon on this machine, at its load, would add) and as the CPU time of the thread (what an unshared
  core adds). The headline latency is the wall one: audio + chunk + compute wall;
- replay speed: stream seconds per wall second;
- window placement (from the daemon's ``utterance`` records: every classified window): per command or
  other-word utterance the first window that overlaps its speech, the distance of its centre from the
  speech centre (median, p90), the share of utterances whose window holds the whole speech, those that got
  no window, and how many windows ended at ``trigger.max_speech_s`` (``reason`` ``max_speech``) in all and
  on an utterance;
- partial-word firings: accepted commands whose window held less than half of the word's speech;
- 95 % intervals for the recall (Wilson) and the false movements per hour (exact Poisson): a 10-minute
  stream holds about 120 commands, and none of its false movements still allows 22 per hour.

For the false-movement count the gestures start armed and `off` does not disarm, so every accepted number word
would move the hand: the count is the pessimistic one.

A threshold curve from one replay (``--thresholds T ...``, `threshold_curve`): the stream is replayed once
at ``decision.threshold`` `RECORDING_THRESHOLD` (1.0), where no window is accepted (save one scored 1.0), so
every first window whose best command reaches ``decision.second_look_from`` gets its second look and every
window's scores are in the records. Then, for each threshold, a fresh `Decider` (the config's decision at
that threshold: margin, refractory time and safety words as in the daemon) decides the recorded windows in
their order, a second-look window only where that `Decider` asked for it after its utterance's first
window (`Decider.wants_second_look`); an accepted word becomes a ``command`` record at its window's time, and
a ``gesture`` record when the `GestureMachine` (armed, ``off`` not disarming, as above) moves the hand; the
records are scored as a run's. The headline figures are the config's own threshold (always in the curve).

It is exact, not an estimate: the trigger's windows do not depend on the decision (a second look adds a
window, it moves none); a window's decision depends only on its scores, its time and the words accepted
before it (the refractory time), which the re-decision replays in the same order with the daemon's own
`Decider`; and a window that any threshold below 1 looks at again was rejected for its confidence at 1.0
too, so its second look is in the records (those only the recording asked for are skipped). Below
``second_look_from`` as well: a window under such a threshold has its best command under
``second_look_from`` and no second look, while one rejected there as ``unknown`` or for the margin with its
best command at ``second_look_from`` or above still asks for one, which 1.0 asks for too. The one
exception, a look withheld in the recording by the refractory time after a window scored 1.0, is counted
(``missing_second_looks`` per threshold, and a stderr line). Checked against real runs at four
thresholds, one below ``second_look_from``, on a fixture stream (tests/test_stream_eval_curve.py) and, at
0.85, on the validation and test streams (docs/MODEL.md). Limits: a threshold from 0 to below 1; refused are
``word_thresholds`` (the curve moves one threshold for every word), and an enrollment file that exists or
owner-only (the enrollment's adaptation and the voice rules need the voice, which the records do not
hold). The records round scores to 4 decimals and times to 1 ms: a window whose top
score rounds to the threshold itself could go the other way live. The compute times in the latency are the
recording run's. ``records.jsonl`` holds the recording run's records (every window with its scores and
every second look; its few commands are threshold 1.0's), not the re-decided commands, so the curve can be
re-decided from it later; ``metrics.json`` holds the headline and a ``thresholds`` list.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import json
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from handd.hand.gestures import GestureMachine, GestureSettings
from handd.learn import data
from handd.listen import wavfile
from handd.listen.classifier import LABELS
from handd.listen.decision import Accepted, Decider, DecisionSettings
from handd.listen.features import SAMPLE_RATE
from handd.logs import Emitter, Record

if TYPE_CHECKING:
    from handd.config import Config

COMMANDS = tuple(label for label in LABELS if label != "unknown")
MATCH_AFTER_END_S = 1.5
LATENCY_PARTS = ("latency", "latency_audio", "chunk_wait", "compute", "compute_cpu", "latency_cpu")
"""Per hit, from the true speech end (module docstring): ``latency`` = chunk end + compute wall (the
headline), ``latency_audio`` = the frame that completed the window (the trigger's part), ``chunk_wait`` =
the rest of its capture chunk, ``compute``/``compute_cpu`` = the classifier's wall / CPU time,
``latency_cpu`` = chunk end + compute CPU (a core of its own). With ``trigger.chunk_rest_s`` the window
takes the rest of its chunk, so the chunk's wait moves into the trigger's part (and ``chunk_wait`` is 0):
the sum, the latency, is the same."""
Bed = Literal["pieces", "continuous"]
BEDS: tuple[Bed, ...] = ("pieces", "continuous")
Draw = Literal["speaker", "clip"]
DRAWS: tuple[Draw, ...] = ("speaker", "clip")
CROSSFADE_S = 0.5
QUIET_DBFS = -70.0
"""Continuous bed: 10 ms frames of a recording quieter than this are cut out (digital silence, pauses)."""
DRIFT_DB = 4.0
DRIFT_KNOT_S = 10.0
SECOND_LAYER_DB = (0.0, 10.0)
LOCAL_SNR_S = 1.0
CURVE_ONLY = ("threshold", "second_looks", "missing_second_looks")
"""A curve point's own fields, not the headline's."""
RECORDING_THRESHOLD = 1.0
"""The threshold of the one replay a threshold curve is re-decided from (module docstring): every window a
threshold below it rejects for its confidence it rejects too, so each second look they ask for is recorded."""


@dataclass(frozen=True)
class Utterance:
    """One clip placed in the stream; times in stream seconds."""

    label: str
    word: str
    path: str
    speaker: str
    start_t: float
    speech_start_t: float
    speech_end_t: float
    end_t: float
    snr_db: float


@dataclass(frozen=True)
class StreamSpec:
    minutes: float = 10.0
    snr_db: tuple[float, float] = (5.0, 30.0)
    gap_s: tuple[float, float] = (2.0, 4.0)
    other_fraction: float = 1 / 3
    bed_dbfs: float = -45.0
    seed: int = 0
    bed: Bed = "pieces"
    """``pieces`` or ``continuous`` (the module docstring)."""
    draw: Draw = "speaker"
    """``speaker``: a speaker first, then one of their clips; ``clip``: any clip of the word (the module
    docstring)."""


def speech_bounds(samples: npt.NDArray[np.float64], rate: int = SAMPLE_RATE) -> tuple[int, int]:
    """First and last sample of the clip's speech: 10 ms frames within 30 dB of the loudest."""
    hop = rate // 100
    frames = samples[: len(samples) // hop * hop].reshape(-1, hop)
    if frames.size == 0:
        return 0, len(samples)
    energy_db = 10 * np.log10(np.mean(frames * frames, axis=1) + 1e-3)
    active = np.flatnonzero(energy_db > energy_db.max() - 30.0)
    return int(active[0] * hop), int(min(len(samples), (active[-1] + 1) * hop))


def _rms(x: npt.NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(x * x) + 1e-12))


def build_stream(
    clips: Sequence[data.Clip], noise: Sequence[Path], spec: StreamSpec
) -> tuple[npt.NDArray[np.float64], list[Utterance]]:
    """A random labelled stream of ``spec.minutes``: the samples (int16 units, 16 kHz) and the truth."""
    rng = np.random.default_rng(spec.seed)
    in_order: dict[str, list[data.Clip]] = {}  # label -> its clips in the folder's order
    by_speaker: dict[str, dict[str, list[data.Clip]]] = {}  # label -> speaker -> their clips of it
    for clip in clips:
        in_order.setdefault(clip.label, []).append(clip)
        by_speaker.setdefault(clip.label, {}).setdefault(clip.speaker, []).append(clip)
    labels = sorted(label for label in in_order if label != "unknown")
    if not labels:
        raise ValueError("no command-word clips to build a stream from")
    budget = spec.minutes * 60 * SAMPLE_RATE - spec.gap_s[1] * SAMPLE_RATE
    chosen: list[tuple[data.Clip, float]] = []
    while budget > 0:
        if "unknown" in in_order and rng.random() < spec.other_fraction:
            label = "unknown"
        else:
            label = labels[int(rng.integers(len(labels)))]
        if spec.draw == "speaker":
            speakers = sorted(by_speaker[label])
            group = by_speaker[label][speakers[int(rng.integers(len(speakers)))]]
        else:  # any clip of the word (the composer before the speaker draw)
            group = in_order[label]
        clip = group[int(rng.integers(len(group)))]
        chosen.append((clip, float(rng.uniform(*spec.snr_db))))
        budget -= len(_trimmed(str(clip.path))) + float(np.mean(spec.gap_s)) * SAMPLE_RATE
    return compose(chosen, noise, spec.gap_s, spec.bed_dbfs, rng, spec.bed)


@functools.lru_cache(maxsize=4096)
def _trimmed(path: str) -> npt.NDArray[np.float64]:
    """The clip without its long silences: 100 ms kept either side of the speech."""
    samples = wavfile.read(path)
    start, end = speech_bounds(samples)
    return samples[max(0, start - 1600) : end + 1600]


def compose(
    chosen: Sequence[tuple[data.Clip, float]],
    noise: Sequence[Path],
    gap_s: tuple[float, float],
    bed_dbfs: float,
    rng: np.random.Generator,
    bed_kind: Bed = "pieces",
) -> tuple[npt.NDArray[np.float64], list[Utterance]]:
    """The clips in order, each at its SNR over a noise bed, with random gaps; samples and truth.

    The clips and gaps are drawn before the bed, so one seed gives the same utterances at the same times
    over either bed."""
    pieces = []
    t = int(rng.uniform(*gap_s) * SAMPLE_RATE)
    for clip, snr in chosen:
        samples = _trimmed(str(clip.path))
        pieces.append((t, samples, clip, snr, speech_bounds(samples)))
        t += len(samples) + int(rng.uniform(*gap_s) * SAMPLE_RATE)
    total = t
    bed = _noise_bed(noise, total, rng) if bed_kind == "pieces" else continuous_bed(noise, total, rng)
    bed_rms = 32768.0 * 10 ** (bed_dbfs / 20)
    bed *= bed_rms / _rms(bed)
    stream = bed.copy()
    utterances = []
    around = int(LOCAL_SNR_S * SAMPLE_RATE)
    for offset, samples, clip, snr, (start, end) in pieces:
        level = bed_rms
        if bed_kind == "continuous":
            level = _rms(bed[max(0, offset - around) : offset + len(samples) + around])
        gain = level * 10 ** (snr / 20) / _rms(samples[start:end])
        stream[offset : offset + len(samples)] += samples * gain
        utterances.append(
            Utterance(
                clip.label, clip.word, str(clip.path), clip.speaker, offset / SAMPLE_RATE,
                (offset + start) / SAMPLE_RATE, (offset + end) / SAMPLE_RATE,
                (offset + len(samples)) / SAMPLE_RATE, round(snr, 1),
            )
        )  # fmt: skip
    peak = np.max(np.abs(stream))
    if peak > 32767:
        stream *= 32767 / peak
    return stream, utterances


def _noise_bed(noise: Sequence[Path], total: int, rng: np.random.Generator) -> npt.NDArray[np.float64]:
    if not noise:
        return rng.normal(0.0, 1.0, total)
    recordings = [wavfile.read(path) for path in noise]
    bed = np.zeros(total)
    t = 0
    while t < total:
        source = recordings[int(rng.integers(len(recordings)))]
        length = min(total - t, int(rng.uniform(5, 20) * SAMPLE_RATE), len(source))
        begin = int(rng.integers(0, len(source) - length + 1))
        piece = source[begin : begin + length] / _rms(source)
        bed[t : t + length] = piece
        t += length
    return bed


def continuous_bed(noise: Sequence[Path], total: int, rng: np.random.Generator) -> npt.NDArray[np.float64]:
    """A bed that is never quiet (module docstring): two cross-faded layers of the recordings without their
    quiet frames, the second 0-10 dB under the first, drifting +-4 dB in level. Any scale: it is normalised
    by the caller."""
    recordings = [_audible(wavfile.read(path)) for path in noise]
    recordings = [r for r in recordings if r.size >= SAMPLE_RATE // 10]
    if not recordings:
        return rng.normal(0.0, 1.0, total)
    first = _layer(recordings, total, rng)
    second = _layer(recordings, total, rng) * 10 ** (-rng.uniform(*SECOND_LAYER_DB) / 20)
    knots = np.arange(0.0, total / SAMPLE_RATE + 2 * DRIFT_KNOT_S, DRIFT_KNOT_S)
    drift_db = np.interp(np.arange(total) / SAMPLE_RATE, knots, rng.uniform(-DRIFT_DB, DRIFT_DB, len(knots)))
    return (first + second) * 10 ** (drift_db / 20)


def _audible(samples: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The recording without its 10 ms frames quieter than `QUIET_DBFS`."""
    hop = SAMPLE_RATE // 100
    frames = samples[: len(samples) // hop * hop].reshape(-1, hop)
    level = 10 * np.log10(np.mean(frames * frames, axis=1) / 32768.0**2 + 1e-12)
    kept: npt.NDArray[np.float64] = frames[level > QUIET_DBFS].ravel()
    return kept


def _layer(
    recordings: Sequence[npt.NDArray[np.float64]], total: int, rng: np.random.Generator
) -> npt.NDArray[np.float64]:
    """5-20 s pieces of random recordings, each at unit RMS, overlapping by an equal-power cross-fade."""
    out = np.zeros(total)
    t, first = 0, True
    while t < total:
        source = recordings[int(rng.integers(len(recordings)))]
        length = min(int(rng.uniform(5, 20) * SAMPLE_RATE), len(source))
        begin = int(rng.integers(0, len(source) - length + 1))
        piece = source[begin : begin + length] / _rms(source[begin : begin + length])
        fade = min(int(CROSSFADE_S * SAMPLE_RATE), length // 3)
        ramp = np.sin(0.5 * np.pi * (np.arange(fade) + 0.5) / fade) if fade else np.zeros(0)
        if not first:
            piece[:fade] *= ramp
        piece[length - fade :] *= ramp[::-1]
        end = min(total, t + length)
        out[t:end] += piece[: end - t]
        t += max(1, length - fade)
        first = False
    return out


def score(utterances: Sequence[Utterance], records: Sequence[Record], duration_s: float) -> dict[str, Any]:
    """The streaming metrics of the module doc from the pipeline's records."""
    commands = [r for r in records if r.get("event") == "command"]
    moves = [r for r in records if r.get("event") == "gesture" and r.get("word") in COMMANDS]
    windows = {round(float(r["audio_t"]), 3): r for r in records if r.get("event") == "utterance"}

    def utterance_at(t: float) -> Utterance | None:
        for u in utterances:
            if u.start_t <= t <= u.speech_end_t + MATCH_AFTER_END_S:
                return u
        return None

    hits: Counter[str] = Counter()
    said: Counter[str] = Counter(u.label for u in utterances)
    substitutions = unknown_accepted = noise_triggers = false_moves = 0
    latencies: dict[str, list[float]] = {part: [] for part in LATENCY_PARTS}
    matched: set[int] = set()
    for record in commands:
        t = float(record["audio_t"])
        u = utterance_at(t)
        if u is None:
            noise_triggers += 1
        elif u.label == "unknown":
            unknown_accepted += 1
        elif record["word"] == u.label and id(u) not in matched:
            matched.add(id(u))
            hits[u.label] += 1
            window: Record = windows.get(round(t, 3), {})
            heard = float(window.get("chunk_end_t", t))
            wall = float(window.get("compute_ms", 0.0)) / 1000
            cpu = float(window["compute_cpu_ms"]) / 1000 if "compute_cpu_ms" in window else wall
            latencies["latency"].append(heard - u.speech_end_t + wall)
            latencies["latency_audio"].append(t - u.speech_end_t)
            latencies["chunk_wait"].append(heard - t)
            latencies["compute"].append(wall)
            latencies["compute_cpu"].append(cpu)
            latencies["latency_cpu"].append(heard - u.speech_end_t + cpu)
        elif record["word"] != u.label:
            substitutions += 1
    for move in moves:
        u = utterance_at(float(move["audio_t"]))
        if u is None or u.label != move["word"]:
            false_moves += 1
    said_commands = sum(said[w] for w in COMMANDS)
    hours = duration_s / 3600
    placement = _placement(utterances, records, commands)
    return {
        "duration_s": round(duration_s, 1),
        "utterances": len(utterances),
        "command_utterances": said_commands,
        "other_utterances": said["unknown"],
        "recall": round(sum(hits.values()) / said_commands, 4) if said_commands else None,
        "recall_per_word": {w: round(hits[w] / said[w], 4) if said[w] else None for w in COMMANDS},
        "substitutions": substitutions,
        "unknown_accepted": unknown_accepted,
        "unknown_accepted_rate": round(unknown_accepted / said["unknown"], 4) if said["unknown"] else None,
        "triggers_in_noise": noise_triggers,
        "false_movements": false_moves,
        "false_movements_per_hour": round(false_moves / hours, 2) if hours else None,
        "recall_ci95": _wilson(sum(hits.values()), said_commands),
        "false_movements_per_hour_ci95": (
            [round(bound / hours, 2) for bound in _poisson_interval(false_moves)] if hours else None
        ),
        **{
            f"{part}_p{q}_ms": round(float(np.percentile(values, q)) * 1000, 1) if values else None
            for part, values in latencies.items()
            for q in (50, 95)
        },
        **placement,
    }


def _placement(
    utterances: Sequence[Utterance], records: Sequence[Record], commands: Sequence[Record]
) -> dict[str, Any]:
    """Where the trigger put its windows (the module docstring's placement figures)."""
    windows = [r for r in records if r.get("event") == "utterance" and "window_start_t" in r]
    if not windows:
        return {}
    spans = np.array([[float(w["window_start_t"]), float(w["window_end_t"])] for w in windows])
    offsets, whole, missed, overlong_on_speech = [], 0, 0, 0
    for u in utterances:
        overlapping = np.flatnonzero((spans[:, 0] < u.speech_end_t) & (spans[:, 1] > u.speech_start_t))
        if not overlapping.size:
            missed += 1
            continue
        first = int(overlapping[0])
        start, end = spans[first]
        offsets.append(abs(0.5 * (start + end) - 0.5 * (u.speech_start_t + u.speech_end_t)))
        whole += int(start <= u.speech_start_t + 1e-3 and end >= u.speech_end_t - 1e-3)
        overlong_on_speech += int(windows[first].get("reason") == "max_speech")
    window_at = {round(float(w["audio_t"]), 3): spans[i] for i, w in enumerate(windows)}
    partial = 0
    for record in commands:
        span = window_at.get(round(float(record["audio_t"]), 3))
        if span is None:
            continue
        for u in utterances:
            held = min(span[1], u.speech_end_t) - max(span[0], u.speech_start_t)
            if held > 0:
                partial += int(held < 0.5 * (u.speech_end_t - u.speech_start_t))
                break
    offset_ms = np.array(offsets) * 1000
    return {
        "windows": len(windows),
        "utterances_without_window": missed,
        "windows_max_speech": sum(int(w.get("reason") == "max_speech") for w in windows),
        "utterances_max_speech": overlong_on_speech,
        "window_holds_whole_speech": round(whole / len(offsets), 4) if offsets else None,
        "window_offset_p50_ms": round(float(np.percentile(offset_ms, 50)), 1) if offsets else None,
        "window_offset_p90_ms": round(float(np.percentile(offset_ms, 90)), 1) if offsets else None,
        "partial_word_firings": partial,
    }


def _wilson(successes: int, trials: int, z: float = 1.96) -> list[float] | None:
    """95 % Wilson score interval of a proportion: how far a recall over few utterances can be trusted."""
    if trials == 0:
        return None
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return [round(float(centre - half), 4), round(float(centre + half), 4)]


def _poisson_interval(count: int) -> tuple[float, float]:
    """Exact (Garwood) 95 % interval of a Poisson count: 0 events in 10 minutes still allows 22 per hour."""
    from scipy.stats import chi2

    low = 0.0 if count == 0 else float(chi2.ppf(0.025, 2 * count)) / 2
    return low, float(chi2.ppf(0.975, 2 * count + 2)) / 2


def curve_thresholds(decision: DecisionSettings, thresholds: Sequence[float]) -> list[float]:
    """The thresholds of the curve: those asked for and the config's own, in order; none without any."""
    return sorted({*thresholds, decision.threshold}) if thresholds else []


def curve_refusal(decision: DecisionSettings, thresholds: Sequence[float]) -> str | None:
    """Why the threshold curve of ``decision`` over ``thresholds`` (and its own), re-decided from one replay,
    would not be exact (one line), or None when it would be, or no curve is asked for (module docstring)."""
    if not thresholds:
        return None
    outside = [t for t in curve_thresholds(decision, thresholds) if not 0.0 <= t < 1.0]
    if outside:
        own = " (decision.threshold is always in the curve)" if decision.threshold in outside else ""
        return (
            f"--thresholds: {' '.join(f'{t:g}' for t in outside)} outside [0, 1){own}: below 1, where the "
            "one replay at 1 decides them exactly"
        )
    if decision.word_thresholds:
        return (
            "--thresholds moves one threshold for every word, so it cannot keep decision.word_thresholds "
            f"{dict(decision.word_thresholds)}: set them to {{}} or run without --thresholds"
        )
    if decision.owner_only or (decision.enrollment and Path(decision.enrollment).exists()):
        what = "owner_only is on" if decision.owner_only else f"the enrollment {decision.enrollment} exists"
        return (
            f"--thresholds re-decides from the classifier's scores alone, without the voice, and {what} "
            "(its adaptation, owner-only and the other-voice bar need the voice): set decision.enrollment "
            "to '' and owner_only to false, or run without --thresholds"
        )
    return None


def redecide(
    records: Sequence[Record], decision: DecisionSettings, gestures: GestureSettings
) -> tuple[list[Record], int, int]:
    """The records a replay at ``decision`` would have made, from one at `RECORDING_THRESHOLD` (module
    docstring): the windows it would have classified (as recorded, their decision fields the recording's),
    a ``command`` per accepted word and a ``gesture`` per move; how many of those windows were second
    looks; and how many second looks it asked for that the recording does not hold (0 when the curve is
    exact: the recording's refractory time after a window scored 1.0 can withhold one)."""
    decider, hand = Decider(decision), GestureMachine(gestures)
    looking_again: set[tuple[float, float]] = set()  # utterances whose second look this decider asked for
    out: list[Record] = []
    second_looks = 0
    for window in records:
        if window.get("event") != "utterance":
            continue
        utterance = (float(window["speech_start_t"]), float(window["speech_end_t"]))
        if window.get("second_look"):
            if utterance not in looking_again:
                continue  # one only a lower threshold (the recording's) asked for
            looking_again.discard(utterance)
            second_looks += 1
        scores, now = window["scores"], float(window["audio_t"])
        outcome = decider.decide(scores, now)
        out.append(window)
        if not window.get("second_look") and decider.wants_second_look(scores):
            looking_again.add(utterance)
        if isinstance(outcome, Accepted):
            out.append({"event": "command", "word": outcome.word, "confidence": outcome.confidence,
                        "audio_t": window["audio_t"]})  # fmt: skip
            pose = hand.word(outcome.word, now).pose
            if pose is not None:
                out.append({"event": "gesture", "word": outcome.word, "pose": list(pose),
                            "audio_t": window["audio_t"]})  # fmt: skip
    return out, second_looks, len(looking_again)


def threshold_curve(
    utterances: Sequence[Utterance],
    records: Sequence[Record],
    duration_s: float,
    config: Config,
    thresholds: Sequence[float],
) -> list[dict[str, Any]]:
    """`score` of the replay at each threshold (and ``second_looks``, ``missing_second_looks``), re-decided
    from ``records`` of one at `RECORDING_THRESHOLD`; ``config`` is the evaluated one (its decision and
    gestures)."""
    curve = []
    for threshold in thresholds:
        decision = dataclasses.replace(config.decision, threshold=threshold)
        redecided, second_looks, missing = redecide(records, decision, config.gestures)
        metrics = score(utterances, redecided, duration_s)
        curve.append(
            {"threshold": threshold, "second_looks": second_looks, "missing_second_looks": missing, **metrics}
        )
    return curve


async def _replay(config: Config, wav: Path) -> tuple[list[Record], float]:
    from handd.daemon import AudioClock, Pipeline
    from handd.hand.ltc2605 import FakeLTC2605
    from handd.ops.notify import Notifier

    records: list[Record] = []
    emit = Emitter(log=False)
    emit.add_listener(records.append)
    clock = AudioClock()
    from handd.listen.capture import WavSource

    source = WavSource(wav, loop=False, realtime=False, chunk_samples=config.audio.capture.chunk_samples)
    bus = FakeLTC2605(address=config.actuator.address, clock=clock.now, emit=emit)
    pipeline = Pipeline(
        config, source, bus, emit, Notifier.disabled(), None, flush_each_chunk=True, clock=clock, live=False,
        record_scores=True,
    )  # fmt: skip
    started = time.perf_counter()
    await pipeline.run()
    return records, time.perf_counter() - started


def evaluate(config: Config, clips: Sequence[data.Clip], noise: Sequence[Path], spec: StreamSpec,
             out: Path, thresholds: Sequence[float] = ()) -> dict[str, Any]:  # fmt: skip
    """Build the stream, replay it, score it; writes stream.wav, truth.json and metrics.json under ``out``.

    With ``thresholds``, one replay at `RECORDING_THRESHOLD` scored at each of them and the config's own
    threshold (module docstring): the headline is the config's, ``metrics["thresholds"]`` the curve."""
    curve_at = curve_thresholds(config.decision, thresholds)
    problem = curve_refusal(config.decision, thresholds)
    if problem is not None:
        raise ValueError(problem)
    out.mkdir(parents=True, exist_ok=True)
    stream, utterances = build_stream(clips, noise, spec)
    wav = out / "stream.wav"
    wavfile.write(wav, stream)
    (out / "truth.json").write_text(json.dumps([dataclasses.asdict(u) for u in utterances], indent=1))
    config = dataclasses.replace(
        config, gestures=dataclasses.replace(config.gestures, start_state="armed", off_disarms=False)
    )
    replayed = config
    if curve_at:
        replayed = dataclasses.replace(
            config, decision=dataclasses.replace(config.decision, threshold=RECORDING_THRESHOLD)
        )
    records, wall_s = asyncio.run(_replay(replayed, wav))
    duration_s = len(stream) / SAMPLE_RATE
    curve = threshold_curve(utterances, records, duration_s, config, curve_at)
    if curve:
        own = next(point for point in curve if point["threshold"] == config.decision.threshold)
        metrics = {k: v for k, v in own.items() if k not in CURVE_ONLY}
    else:
        metrics = score(utterances, records, duration_s)
    metrics["replay_speed_x"] = round(duration_s / wall_s, 1)
    metrics["snr_db"] = list(spec.snr_db)
    metrics["speakers"] = len({u.speaker for u in utterances})
    metrics["model"] = config.model.path
    metrics["bed"] = spec.bed
    metrics["draw"] = spec.draw
    metrics["chunk_samples"] = config.audio.capture.chunk_samples
    metrics["trigger"] = dataclasses.asdict(config.trigger)
    decision = config.decision
    metrics["decision"] = {"threshold": decision.threshold, "word_thresholds": dict(decision.word_thresholds),
                           "margin": decision.margin, "refractory_s": decision.refractory_s}  # fmt: skip
    metrics["vad"] = config.trigger.vad
    if curve:
        metrics["recorded_at_threshold"] = RECORDING_THRESHOLD
        metrics["thresholds"] = curve
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    with (out / "records.jsonl").open("w") as handle:
        for record in records:
            handle.write(json.dumps(record, default=str) + "\n")
    return metrics


def markdown(metrics: dict[str, Any]) -> str:
    rows = [
        ("stream", f"{metrics['duration_s'] / 60:.1f} min, {metrics['utterances']} utterances "
                   f"({metrics['other_utterances']} other words), {metrics['speakers']} speakers, "
                   f"SNR {metrics['snr_db'][0]:g}-{metrics['snr_db'][1]:g} dB"),
        ("command recall", f"{_pct(metrics['recall'])}{_interval(metrics.get('recall_ci95'), _pct)}"),
        ("substitutions", str(metrics["substitutions"])),
        ("unknown words accepted", f"{metrics['unknown_accepted']} "
                                   f"({_pct(metrics['unknown_accepted_rate'])})"),
        ("triggers in noise", str(metrics["triggers_in_noise"])),
        ("false movements per hour", f"{metrics['false_movements_per_hour']}"
                                     f"{_interval(metrics.get('false_movements_per_hour_ci95'), str)}"),
        ("latency from speech end p50 / p95 (wall: audio + chunk + compute here)",
         f"{metrics['latency_p50_ms']} / {metrics['latency_p95_ms']} ms"),
        *(
            [("of which the trigger, audio time p50 / p95",
              f"{metrics['latency_audio_p50_ms']} / {metrics['latency_audio_p95_ms']} ms"),
             ("the rest of the capture chunk p50 / p95",
              f"{metrics['chunk_wait_p50_ms']} / {metrics['chunk_wait_p95_ms']} ms"),
             ("compute, wall p50 / p95 (CPU p50 / p95)",
              f"{metrics['compute_p50_ms']} / {metrics['compute_p95_ms']} ms "
              f"({metrics['compute_cpu_p50_ms']} / {metrics['compute_cpu_p95_ms']} ms)"),
             ("latency with compute on a core of its own (CPU time) p50 / p95",
              f"{metrics['latency_cpu_p50_ms']} / {metrics['latency_cpu_p95_ms']} ms")]
            if "latency_audio_p50_ms" in metrics else []
        ),
        ("replay speed", f"{metrics['replay_speed_x']}x real time"),
    ]  # fmt: skip
    if "windows" in metrics:
        rows += [
            ("bed", str(metrics.get("bed", "pieces"))),
            ("utterances whose window ran to max_speech_s",
             f"{metrics['utterances_max_speech']} of {metrics['utterances']} "
             f"({metrics['windows_max_speech']} such windows in all)"),
            ("utterances without a window", str(metrics["utterances_without_window"])),
            ("window holds the whole speech", _pct(metrics["window_holds_whole_speech"])),
            ("window centre to speech centre p50 / p90",
             f"{metrics['window_offset_p50_ms']} / {metrics['window_offset_p90_ms']} ms"),
            ("commands fired on less than half a word", str(metrics["partial_word_firings"])),
        ]  # fmt: skip
    lines = ["| metric | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]
    per_word = " ".join(f"{w} {_pct(r)}" for w, r in metrics["recall_per_word"].items())
    return "\n".join([*lines, "", f"recall per word: {per_word}"])


def curve_markdown(metrics: dict[str, Any]) -> str:
    """The threshold curve (``metrics["thresholds"]``) as a table, one row per threshold."""
    own = metrics["decision"]["threshold"]
    lines = [
        "| threshold | command recall (95 % interval) | substitutions | unknown words accepted "
        "| triggers in noise | false movements per hour (95 % interval) | latency p95 |",
        "|---|---|---|---|---|---|---|",
    ]
    for point in metrics["thresholds"]:
        mark = " (config)" if point["threshold"] == own else ""
        lines.append(
            f"| {point['threshold']:g}{mark} | {_pct(point['recall'])}"
            f"{_interval(point['recall_ci95'], _pct, '')} "
            f"| {point['substitutions']} | {point['unknown_accepted']} | {point['triggers_in_noise']} "
            f"| {point['false_movements_per_hour']}"
            f"{_interval(point['false_movements_per_hour_ci95'], str, '')} "
            f"| {point['latency_p95_ms']} ms |"
        )
    return "\n".join(lines)


def _interval(
    bounds: Sequence[float] | None, show: Callable[[float], str], label: str = "95 % interval "
) -> str:
    return "" if not bounds else f" ({label}{show(bounds[0])} to {show(bounds[1])})"


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f} %"


def main(
    folder: Path,
    config_path: Path | None,
    minutes: float,
    split: str,
    seed: int,
    out: Path,
    bed: Bed = "pieces",
    vad: str | None = None,
    model: Path | None = None,
    draw: Draw = "speaker",
    thresholds: Sequence[float] = (),
) -> int:
    """``handd eval stream``; ``vad`` and ``model`` override ``trigger.vad`` and ``model.path``;
    ``thresholds``: the curve from one replay (module docstring)."""
    from handd.config import load_config
    from handd.errors import ConfigError
    from handd.settings import build

    config = load_config(config_path)
    if vad is not None:
        try:
            trigger = build(
                type(config.trigger), {**dataclasses.asdict(config.trigger), "vad": vad}, "trigger"
            )
        except ConfigError as error:
            print(f"handd eval stream: {error}")
            return 2
        config = dataclasses.replace(config, trigger=trigger)
    if model is not None:
        config = dataclasses.replace(
            config, model=dataclasses.replace(config.model, path=str(model.resolve()))
        )
    problem = curve_refusal(config.decision, thresholds)
    if problem is not None:
        print(f"handd eval stream: {problem}", file=sys.stderr)
        return 2
    dataset = data.load_folder(folder)
    clips = dataset.select(split)  # type: ignore[arg-type]
    if not clips:
        print(f"handd eval stream: {folder} has no clips in split {split!r}")
        return 2
    spec = StreamSpec(minutes=minutes, seed=seed, bed=bed, draw=draw)
    metrics = evaluate(config, clips, dataset.noise, spec, out, thresholds)
    print(markdown(metrics))
    if "thresholds" in metrics:
        print(f"\nthe thresholds, re-decided from the one replay at threshold {RECORDING_THRESHOLD}:\n")
        print(curve_markdown(metrics))
        for point in metrics["thresholds"]:
            if point["missing_second_looks"]:
                print(
                    f"handd eval stream: at {point['threshold']:g}, {point['missing_second_looks']} second"
                    " looks were asked for that the replay at 1.0 did not record: that row is not exact",
                    file=sys.stderr,
                )
    print(f"\n(records, stream and truth in {out})")
    return 0
