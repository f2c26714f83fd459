"""The benchmark code runs on a tiny input and writes well-formed results (no timing is asserted)."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from bench import common, peers, report, stages
from bench import run as bench_run
from handd.listen.classifier import LABELS

DATA = Path(__file__).parent / "data"
MODELS = common.MODELS
HAVE_MODELS = (MODELS / "kws.tflite").is_file() and (MODELS / "kws.json").is_file()
HAVE_DAEMON = importlib.util.find_spec("handd.daemon") is not None
needs_model = pytest.mark.skipif(not HAVE_MODELS, reason="models/kws.tflite (+ .json) is not built yet")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two fixture clips per label in Speech Commands layout (tests/data, never ../shared)."""
    root = tmp_path_factory.mktemp("tiny")
    for label in LABELS:
        clips = sorted(DATA.glob(f"{label}_*_*.wav"))[:2]
        assert len(clips) == 2, f"tests/data lacks two {label} clips"
        (root / label).mkdir()
        for clip in clips:
            shutil.copyfile(clip, root / label / clip.name)
    return root


@pytest.mark.parametrize(
    ("text", "label"),
    [
        (" Two.", "two"),
        ("2", "two"),
        ("5!", "five"),
        ("Zero, zero.", "zero"),
        ("<s> two(2) </s>", "two"),
        ("[NOISE] off <sil>", "off"),
        ("on off", "unknown"),
        ("for", "unknown"),
        ("Six.", "unknown"),
        ("10", "unknown"),
        ("", "unknown"),
    ],
)
def test_transcripts_map_to_the_nine_labels(text: str, label: str) -> None:
    assert peers.label_of_text(text) == label


def test_stratified_sample_is_seeded_and_capped() -> None:
    clips = [
        common.BenchClip(f"{label}{i}.wav", label, label, "s", f"sp{i}") for label in LABELS for i in range(5)
    ]
    first = common.stratified(clips, 3, seed=1)
    assert first == common.stratified(clips, 3, seed=1)
    assert {label: sum(c.label == label for c in first) for label in LABELS} == dict.fromkeys(LABELS, 3)
    assert first != common.stratified(clips, 3, seed=2)


def test_score_counts_unknown_accepted_and_confusion() -> None:
    result = common.score(["one", "one", "unknown", "unknown"], ["one", "two", "off", "unknown"])
    assert result["per_class_recall"] == {"one": 0.5, "unknown": 0.5}
    assert result["balanced_accuracy"] == 0.5
    assert result["unknown_accepted"] == 0.5
    matrix = result["confusion"]
    assert matrix[LABELS.index("one")][LABELS.index("two")] == 1
    assert sum(map(sum, matrix)) == 4


def _stage_row(model: str, threads: int, xnnpack: bool, invoke_ms: float) -> dict[str, Any]:
    return {
        "model": model,
        "threads": threads,
        "xnnpack": xnnpack,
        "stages": {"invoke": {"median_ms": invoke_ms}},
    }


def test_xnnpack_choice_is_the_faster_per_model_and_thread_count() -> None:
    rows = [
        _stage_row("kws", 1, False, 0.2),
        _stage_row("kws", 1, True, 0.5),
        _stage_row("paper", 1, False, 0.9),
        _stage_row("paper", 1, True, 0.3),
    ]
    choice = stages.choose_xnnpack(rows)
    assert choice["kws, 1 thread"]["choose_xnnpack"] is False
    assert choice["paper, 1 thread"]["choose_xnnpack"] is True
    assert choice["paper, 1 thread"]["speedup_of_choice"] == 3.0


def _raw(system: str, predicted: list[str], cpu_ms: float, peak_mb: float) -> dict[str, Any]:
    truth = ["one", "two", "unknown", "unknown"]
    return {
        "system": system,
        "options": {},
        "threads": 1,
        "load_cpu_s": 0.1,
        "load_wall_s": 0.1,
        "memory": {
            "baseline_rss_mb": 50.0,
            "loaded_rss_mb": 60.0,
            "model_rss_mb": 10.0,
            "peak_rss_mb": peak_mb,
            "peak_over_baseline_mb": peak_mb - 50,
        },
        "clips": [
            {
                "path": f"{t}.wav",
                "label": t,
                "predicted": p,
                "decided": p,
                "text": p,
                "cpu_ms": cpu_ms,
                "wall_ms": cpu_ms,
            }
            for t, p in zip(truth, predicted, strict=True)
        ],
    }


def test_report_from_results_has_headline_tables_and_plots(tmp_path: Path) -> None:
    rows = [
        peers.summarize(
            _raw("handd-kws", ["one", "two", "unknown", "unknown"], 1.0, 100.0), "handd-kws (daemon decision)"
        ),
        peers.summarize(
            _raw("whisper-tiny.en", ["one", "unknown", "unknown", "two"], 400.0, 300.0), "whisper-tiny.en"
        ),
    ]
    info = common.describe_data(tmp_path, "all", [common.BenchClip("a.wav", "one", "one", "s", "x")])
    result = {
        "machine": common.machine(),
        "data": info,
        "calibration_data": None,
        "calibration": {},
        "systems": rows,
        "skipped": {"pocketsphinx-kws": "not installed"},
        "ratios": peers.ratios(rows),
    }
    assert result["ratios"] == [
        {
            "handd": "handd-kws (daemon decision)",
            "peer": "whisper-tiny.en",
            "peer_cpu_over_handd": 400.0,
            "balanced_accuracy_handd_minus_peer": 0.5,
            "unknown_accepted_handd_minus_peer": -0.5,
            "peer_peak_rss_over_handd": 3.0,
        }
    ]
    common.write_json(tmp_path / "peers.json", result)
    page = report.build(tmp_path, models=tmp_path)
    text = page.read_text()
    assert "**400x** handd's" in text
    assert "| handd-kws (daemon decision) | 4 | 100.0 % (" in text, "speaker-balanced, with its interval"
    assert "pocketsphinx-kws: not run (not installed)" in text
    assert common.cpu_model() in text
    for picture in ("confusion.png", "cpu_vs_accuracy.png"):
        assert (tmp_path / picture).stat().st_size > 1000
        assert f"]({picture})" in text
    assert not (tmp_path / "latency.png").exists()  # no stage or daemon results to plot


@needs_model
def test_quick_bench_writes_well_formed_results(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    argv = [
        "--quick",
        "--data",
        str(tiny),
        "--out",
        str(out),
        "--only",
        "stages",
        "--only",
        "accuracy",
        "--only",
        "peers",
        "--repetitions",
        "3",
        "--peer-clips-per-class",
        "1",
        "--models",
        str(MODELS),
    ]
    assert bench_run.main(argv) == 0

    staged = json.loads((out / "stages.json").read_text())
    assert {"machine", "data", "rows", "xnnpack_choice", "notes"} <= set(staged)
    assert staged["data"]["clips"] == 2 * len(LABELS) and staged["data"]["split"] == "all"
    configurations = {(1, False), (1, True), (2, False), (2, True)}
    for model, window_s, precision in (("whisper", 1.5, "float32"), ("kws", 1.0, "int8")):
        rows = [r for r in staged["rows"] if r["model"] == model]
        assert {(r["threads"], r["xnnpack"]) for r in rows} == configurations, model
        for row in rows:
            assert (row["window_s"], row["precision"]) == (window_s, precision)
            assert row["path"] == f"models/{model}.tflite", "named relative to the repository"
            assert set(row["stages"]) == set(stages.STAGES)
            assert all(s["n"] == 3 and s["median_ms"] >= 0 for s in row["stages"].values())
            assert row["stages"]["feature+inference cpu"]["median_ms"] > 0

    scored = json.loads((out / "accuracy.json").read_text())
    assert {r["rule"] for r in scored["rows"]} == {"classify: top label", "daemon decision"}
    for row in scored["rows"]:
        assert row["accuracy"]["clips"] == 2 * len(LABELS)
        assert 0.0 <= row["accuracy"]["balanced_accuracy"] <= 1.0

    side = json.loads((out / "peers.json").read_text())
    names = [s["name"] for s in side["systems"]]
    assert "handd-whisper (daemon decision)" in names and "handd-kws (daemon decision)" in names
    for system in ("pocketsphinx-kws", "pocketsphinx-jsgf", "whisper-tiny.en"):
        assert (system in names) != (system in side["skipped"])
    for row in side["systems"]:
        assert row["clips"] == len(LABELS)
        assert row["memory"]["peak_rss_mb"] > 0
        assert len(row["predictions"]) == len(LABELS)
        assert all(p["predicted"] in LABELS for p in row["predictions"])
    peers_run = sum(not s["system"].startswith("handd-") for s in side["systems"])
    assert len(side["ratios"]) == 2 * peers_run  # the shipped model's two decision rules against each peer
    if peers_run:  # without the bench extra (pocketsphinx, faster-whisper) no peer runs and none is compared
        assert {r["handd"] for r in side["ratios"]} == {  # the daemon's default model
            "handd-whisper (classify: top label)",
            "handd-whisper (daemon decision)",
        }

    for name in ("stages.json", "accuracy.json", "peers.json"):
        assert str(common.REPO) not in (out / name).read_text(), f"{name} names a machine's absolute path"
    page = (out / "REPORT.md").read_text()
    assert "| model | threads | XNNPACK | resample |" in page
    assert "| system | clips | speaker-balanced acc (95 % interval) |" in page
    assert "| model | rule | clips | speaker-balanced acc (95 % interval) |" in page
    assert "## Headline" in page and "![Confusion matrices](confusion.png)" in page
    assert (out / "latency.png").is_file() and (out / "cpu_vs_accuracy.png").is_file()


@needs_model
@pytest.mark.skipif(not HAVE_DAEMON, reason="handd/daemon.py (handd replay) is not there yet")
def test_daemon_bench_replays_the_stream(tiny: Path, tmp_path: Path) -> None:
    from bench import daemon_bench

    clips, info = common.load_clips(tiny, "all")
    result = daemon_bench.run(
        tiny, "all", clips, info, minutes=0.3, realtime_s=2.0, models=MODELS, out=tmp_path, log=lambda _: None
    )
    assert result["notes"] == []
    for key in ("fast", "realtime", "startup"):
        run_ = result[key]
        assert run_["exit_code"] == 0 and not run_["crashed"]
        assert run_["cpu_s"] > 0 and run_["peak_rss_mb"] > 0
        assert run_["dropped_chunks"] == 0
    assert result["realtime"]["audio_s"] == pytest.approx(2.0, abs=0.01)
    assert "recall" in result["stream"]
    assert json.loads((tmp_path / "daemon.json").read_text())["fast"]["audio_s"] > 10
    assert "| as fast as possible |" in daemon_bench.markdown(result)


def test_bench_decides_as_the_installed_configuration() -> None:
    import yaml

    installed = yaml.safe_load((common.REPO / "etc" / "handd.yaml").read_text())
    sections = common.installed_sections("trigger", "decision")
    assert sections["trigger"] == installed["trigger"]
    assert "enrollment" not in sections["decision"], "the wearer's enrollment file is not the bench's"
    config = common.installed_config("trigger", "decision")
    assert config.decision.threshold == installed["decision"]["threshold"]
    assert config.trigger.vad == installed["trigger"]["vad"]
    assert common.shown(common.MODELS / "kws.tflite") == "models/kws.tflite"
