"""Shared by the end-to-end tests: configs in a temporary folder, replay and run as subprocesses."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent
MODEL = Path(os.environ.get("HANDD_TEST_MODEL", REPO / "models" / "kws.tflite"))
DEMO_WAV = Path(os.environ.get("HANDD_TEST_DEMO_WAV", REPO / "demo" / "demo.wav"))
HANDD = [sys.executable, "-m", "handd.cli"]


def write_config(folder: Path, wav: Path = DEMO_WAV, **sections: dict[str, Any]) -> Path:
    """A wav-source, simulated-hand config with ``sections`` merged over it."""
    config: dict[str, Any] = {
        "audio": {"source": "wav", "wav_path": str(wav), "loop": False, "realtime": False},
        "model": {"path": str(MODEL)},
        "hardware": {"driver": "simulated"},
        "log": {"format": "json"},
    }
    for name, values in sections.items():
        config.setdefault(name, {}).update(values)
    path = folder / "handd.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def records(text: str) -> list[dict[str, Any]]:
    """The JSON records of a daemon's stdout (every line must be one)."""
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def replay(wav: Path, config: Path | None = None, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    args = [*HANDD, "replay", str(wav)] + (["--config", str(config)] if config else [])
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout_s, env=env())


def env(**extra: str) -> dict[str, str]:
    variables = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    variables.update(extra)
    return variables


def last_codes(recs: list[dict[str, Any]]) -> dict[str, int]:
    codes: dict[str, int] = {}
    for record in recs:
        if record.get("event") == "dac":
            codes[record["channel"]] = record["code"]
    return codes


def codes_at(recs: list[dict[str, Any]], t: float) -> dict[str, int]:
    """Each channel's latched code at stream time ``t``."""
    return last_codes([r for r in recs if r.get("event") != "dac" or r["audio_t"] <= t])
