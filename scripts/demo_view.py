"""Show what the demo daemon does, from its JSON log: commands, gestures, and the DAC channels."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

FINGERS = ("thumb", "index", "middle", "ring", "little")


def describe(record: dict[str, Any]) -> str | None:
    event = record.get("event")
    t = f"[{float(record.get('audio_t', 0.0)):7.2f} s]"
    if event == "command":
        return (
            f"{t} heard  {record['word']!r:9} confidence {record['confidence']:.2f} (state {record['state']})"
        )
    if event == "utterance" and record.get("word") is None:
        why = record.get("rejected")
        return f"{t} ignored {record['label']!r} ({why}, confidence {record['confidence']:.2f})"
    if event == "gesture":
        fingers = " ".join(
            f"{name}={'#' if p >= 0.5 else '.'}" for name, p in zip(FINGERS, record["pose"], strict=False)
        )
        return f"{t} pose   {fingers}  <- {record['word']}"
    if event in ("ready", "stopped", "fault", "thermal_cutback", "ontime_limit", "signal"):
        extra = {k: v for k, v in record.items() if k not in ("event", "ts", "level")}
        return f"{t} {event} {extra}"
    return None


def read(path: Path) -> list[dict[str, Any]]:
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("log", type=Path)
    parser.add_argument("--follow", action="store_true")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--skip-seen", action="store_true")
    parser.add_argument("--summary", action="store_true")
    args = parser.parse_args()
    state = args.log.with_suffix(".seen")
    seen = int(state.read_text()) if args.skip_seen and state.exists() else 0
    if args.follow:
        deadline = time.monotonic() + args.seconds
        while time.monotonic() < deadline:
            records = read(args.log)
            for record in records[seen:]:
                line = describe(record)
                if line:
                    print(line, flush=True)
            seen = len(records)
            time.sleep(0.2)
        state.write_text(str(seen))
        return 0
    records = read(args.log)
    codes: dict[str, int] = {}
    for record in records:
        if record.get("event") == "dac":
            codes[record["channel"]] = int(record["code"])
    commands = sum(1 for r in records if r.get("event") == "command")
    gestures = sum(1 for r in records if r.get("event") == "gesture")
    print(f"demo: {commands} commands accepted, {gestures} poses applied")
    print("demo: last DAC codes per channel: " + ", ".join(f"{c}={v}" for c, v in sorted(codes.items())))
    print(
        "demo: every channel relaxed at exit: "
        + ("yes" if codes and all(v == 0 for v in codes.values()) else "NO")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
