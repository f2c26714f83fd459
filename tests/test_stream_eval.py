"""`handd eval stream` scoring: hits, substitutions, accepted unknowns, noise triggers, false movements,
latency, and the 95 % intervals that say how much a short stream can show."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handd.learn import data, stream_eval
from handd.learn.stream_eval import Utterance
from handd.listen import wavfile


def utterance(label: str, start: float, end: float) -> Utterance:
    return Utterance(label, label, f"{label}.wav", "s1", start, start, end, end + 0.05, 20.0)


def command(word: str, t: float) -> dict[str, object]:
    return {"event": "command", "word": word, "audio_t": t}


def gesture(word: str, t: float) -> dict[str, object]:
    return {"event": "gesture", "word": word, "audio_t": t}


def test_score_counts_each_outcome_once() -> None:
    said = [
        utterance("two", 1.0, 1.4),  # heard right, moves
        utterance("four", 5.0, 5.4),  # heard as "five": substitution and a false movement
        utterance("unknown", 9.0, 9.4),  # accepted as "one": a false movement
        utterance("on", 13.0, 13.3),  # missed
    ]
    records = [
        command("two", 1.5), gesture("two", 1.5),
        command("five", 5.5), gesture("five", 5.5),
        command("one", 9.5), gesture("one", 9.5),
        command("three", 20.0), gesture("three", 20.0),  # nothing was said: a trigger in noise
        {"event": "utterance", "audio_t": 1.5, "compute_ms": 2.0},
    ]  # fmt: skip
    metrics = stream_eval.score(said, records, duration_s=3600.0)
    assert metrics["command_utterances"] == 3 and metrics["other_utterances"] == 1
    assert metrics["recall"] == pytest.approx(1 / 3, abs=1e-4)
    assert metrics["recall_per_word"]["two"] == 1.0 and metrics["recall_per_word"]["on"] == 0.0
    assert (metrics["substitutions"], metrics["unknown_accepted"], metrics["triggers_in_noise"]) == (1, 1, 1)
    assert metrics["false_movements"] == 3 and metrics["false_movements_per_hour"] == 3.0
    assert metrics["latency_p50_ms"] == pytest.approx(102.0)  # 0.1 s after the speech end + 2 ms compute
    low, high = metrics["recall_ci95"]
    assert low < 1 / 3 < high


def test_wilson_interval_matches_the_textbook_values() -> None:
    # 97 of 120: the Wilson 95 % interval is 0.729 to 0.869.
    low, high = stream_eval._wilson(97, 120)  # type: ignore[misc]
    assert low == pytest.approx(0.729, abs=0.002) and high == pytest.approx(0.869, abs=0.002)
    assert stream_eval._wilson(0, 0) is None
    assert stream_eval._wilson(120, 120)[1] == pytest.approx(1.0)  # type: ignore[index]


def test_poisson_interval_shows_what_a_short_stream_cannot_rule_out() -> None:
    # No false movement in 10 minutes is still consistent with 22 per hour.
    low, high = stream_eval._poisson_interval(0)
    assert low == 0.0 and high == pytest.approx(3.689, abs=0.001)
    metrics = stream_eval.score([utterance("two", 1.0, 1.4)], [command("two", 1.5)], duration_s=600.0)
    assert metrics["false_movements_per_hour_ci95"] == [0.0, pytest.approx(22.13, abs=0.01)]
    low, high = stream_eval._poisson_interval(14)
    assert low == pytest.approx(7.65, abs=0.01) and high == pytest.approx(23.49, abs=0.01)


def test_markdown_shows_the_intervals() -> None:
    metrics = stream_eval.score([utterance("two", 1.0, 1.4)], [command("two", 1.5)], duration_s=600.0)
    metrics |= {"replay_speed_x": 100.0, "snr_db": [5.0, 30.0], "speakers": 1}
    text = stream_eval.markdown(metrics)
    assert "| command recall | 100.0 % (95 % interval 20.6 % to 100.0 %) |" in text
    assert "| false movements per hour | 0.0 (95 % interval 0.0 to 22.13) |" in text


# -- the continuous-noise bed and the window-placement figures --------------------------------------------


def _noise_folder(tmp_path: Path) -> list[Path]:
    """Two recordings: a hum that stops (2 s of digital silence in the middle) and a hiss."""
    rng = np.random.default_rng(0)
    t = np.arange(6 * 16000) / 16000
    hum = 3000 * np.sin(2 * np.pi * 120 * t) + 300 * rng.standard_normal(t.size)
    hum[2 * 16000 : 4 * 16000] = 0.0
    paths = [tmp_path / "hum.wav", tmp_path / "hiss.wav"]
    wavfile.write(paths[0], hum)
    wavfile.write(paths[1], rng.standard_normal(8 * 16000) * 2000)
    return paths


def _levels_db(x: np.ndarray) -> np.ndarray:
    frames = x[: x.size // 1600 * 1600].reshape(-1, 1600)
    return 10 * np.log10(np.mean(frames * frames, axis=1) + 1e-9)


def test_the_continuous_bed_is_never_quiet(tmp_path: Path) -> None:
    noise = _noise_folder(tmp_path)
    total = 120 * 16000
    pieces = stream_eval._noise_bed(noise, total, np.random.default_rng(1))  # type: ignore[attr-defined]
    continuous = stream_eval.continuous_bed(noise, total, np.random.default_rng(1))
    assert continuous.shape == (total,)
    assert np.min(_levels_db(pieces)) < np.median(_levels_db(pieces)) - 40, "the hum's silence is in"
    levels = _levels_db(continuous[:-16000])  # the last piece fades out at the very end
    assert np.min(levels) > np.median(levels) - 12, "no 100 ms of the continuous bed is quiet"
    assert np.max(levels) - np.min(levels) > 3, "it drifts and changes, it is not one steady hiss"


def _clips(tmp_path: Path) -> list[data.Clip]:
    rng = np.random.default_rng(2)
    clips = []
    for i, label in enumerate(("two", "off", "unknown")):
        t = np.arange(8000) / 16000
        word = np.concatenate(
            [np.zeros(4000), 8000 * np.sin(2 * np.pi * 200 * t) * np.hanning(8000), np.zeros(4000)]
        )
        path = tmp_path / f"{label}_{i}.wav"
        wavfile.write(path, word + rng.standard_normal(word.size))
        clips.append(data.Clip(path, label, label, "toy", f"s{i}", "test"))
    return clips


@pytest.mark.parametrize("bed", stream_eval.BEDS)
def test_one_seed_places_the_same_utterances_over_either_bed_at_their_snr(tmp_path: Path, bed: str) -> None:
    noise, clips = _noise_folder(tmp_path), _clips(tmp_path)
    spec = stream_eval.StreamSpec(minutes=1.0, seed=4, bed=bed)  # type: ignore[arg-type]
    stream, truth = stream_eval.build_stream(clips, noise, spec)
    reference = stream_eval.StreamSpec(minutes=1.0, seed=4)
    assert [(u.path, u.start_t, u.snr_db) for u in truth] == [
        (u.path, u.start_t, u.snr_db) for u in stream_eval.build_stream(clips, noise, reference)[1]
    ]
    bed_only = stream.copy()
    for u in truth:
        bed_only[int(u.start_t * 16000) : int(u.end_t * 16000)] = np.nan
    if bed == "continuous":
        u = truth[3]
        a, b = int(u.speech_start_t * 16000), int(u.speech_end_t * 16000)
        around = bed_only[max(0, a - 16000) : b + 16000]
        around = around[~np.isnan(around)]
        speech_db = 10 * np.log10(np.mean(stream[a:b] ** 2))
        # Speech + bed against the bed near it: within a few dB of the SNR asked for (the bed adds power).
        assert speech_db - 10 * np.log10(np.mean(around**2)) == pytest.approx(u.snr_db, abs=3.0)


def test_placement_figures_from_the_utterance_records() -> None:
    said = [utterance("two", 1.0, 1.4), utterance("off", 5.0, 5.6), utterance("on", 9.0, 9.3)]
    windows = [
        # centred on "two": 0 ms off, holds it whole; fires
        {"event": "utterance", "audio_t": 1.6, "window_start_t": 0.7, "window_end_t": 1.7, "reason": "end"},
        # "off" ran to max_speech_s and its window caught its last 0.2 s only; fires
        {"event": "utterance", "audio_t": 6.6, "window_start_t": 5.4, "window_end_t": 6.4,
         "reason": "max_speech"},
        # a window on noise
        {"event": "utterance", "audio_t": 20.0, "window_start_t": 19.0, "window_end_t": 20.0,
         "reason": "end"},
    ]  # fmt: skip
    records = [*windows, command("two", 1.6), command("off", 6.6)]
    m = stream_eval.score(said, records, duration_s=3600.0)
    assert m["windows"] == 3 and m["utterances_without_window"] == 1, "nothing on 'on'"
    assert m["windows_max_speech"] == 1 and m["utterances_max_speech"] == 1
    assert m["window_holds_whole_speech"] == 0.5
    assert m["window_offset_p50_ms"] == pytest.approx(0.5 * (0.0 + 600.0))
    assert m["partial_word_firings"] == 1, "'off' fired on a third of the word"
    assert json.loads(json.dumps(m)) == m, "plain JSON numbers (metrics.json)"
    text = stream_eval.markdown(m | {"replay_speed_x": 1.0, "snr_db": [5.0, 30.0], "speakers": 1})
    assert "| utterances whose window ran to max_speech_s | 1 of 3 (1 such windows in all) |" in text


def test_latency_is_reported_in_its_parts() -> None:
    said = [utterance("two", 1.0, 1.4)]
    records = [
        command("two", 1.52),
        # the window was complete at 1.52 s (audio), its chunk ended at 1.6 s, then 40 ms of wall time
        # of which 25 ms on the CPU
        {
            "event": "utterance",
            "audio_t": 1.52,
            "chunk_end_t": 1.6,
            "compute_ms": 40.0,
            "compute_cpu_ms": 25.0,
        },
    ]
    m = stream_eval.score(said, records, duration_s=3600.0)
    assert m["latency_audio_p50_ms"] == pytest.approx(120.0)
    assert m["chunk_wait_p50_ms"] == pytest.approx(80.0)
    assert (m["compute_p50_ms"], m["compute_cpu_p50_ms"]) == (pytest.approx(40.0), pytest.approx(25.0))
    assert m["latency_p50_ms"] == pytest.approx(240.0), "the headline: audio + chunk + wall compute"
    assert m["latency_cpu_p50_ms"] == pytest.approx(225.0)
    text = stream_eval.markdown(m | {"replay_speed_x": 1.0, "snr_db": [5.0, 30.0], "speakers": 1})
    assert "| of which the trigger, audio time p50 / p95 | 120.0 / 120.0 ms |" in text


def _many_takes(tmp_path: Path) -> list[data.Clip]:
    """Speaker "many" has 30 takes of "two", speaker "once" one; one other word each."""
    t = np.arange(8000) / 16000
    word = np.concatenate([np.zeros(2000), 8000 * np.sin(2 * np.pi * 200 * t) * np.hanning(8000)])
    path = tmp_path / "two.wav"
    wavfile.write(path, word)
    clips = [data.Clip(path, "two", "two", "toy", "many", "test") for _ in range(30)]
    clips.append(data.Clip(path, "two", "two", "toy", "once", "test"))
    clips += [data.Clip(path, "unknown", "dog", "toy", s, "test") for s in ("many", "once")]
    return clips


@pytest.mark.parametrize(("draw", "share_once"), [("speaker", (0.35, 0.65)), ("clip", (0.0, 0.12))])
def test_the_stream_counts_speakers_not_takes(
    tmp_path: Path, draw: str, share_once: tuple[float, float]
) -> None:
    clips = _many_takes(tmp_path)
    spec = stream_eval.StreamSpec(minutes=6.0, seed=0, draw=draw)  # type: ignore[arg-type]
    _, truth = stream_eval.build_stream(clips, _noise_folder(tmp_path), spec)
    twos = [u for u in truth if u.label == "two"]
    assert len(twos) > 50
    share = sum(u.speaker == "once" for u in twos) / len(twos)
    assert share_once[0] <= share <= share_once[1], share
