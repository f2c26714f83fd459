"""Owner-only without a usable voice profile fails closed (issue 15): through the control socket.

`handd run` with ``decision.owner_only: true`` and no enrollment, on a recorded "two" then "three" paced in
real time. The daemon says once why owner-only cannot judge; `handctl owner-only on` is refused with that
reason; the "two" is rejected with a record saying why (no command, the hand does not move); after
`handctl owner-only off` (a deliberate act) the "three" is a command again.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_helpers import HANDD, env, records, write_config

from handd.listen import wavfile

DATA = Path(__file__).parent / "data"
LEAD_S = 3.0
GAP_S = 6.0


def handctl(socket_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(socket_path), "--timeout", "30", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env(),
    )


def status(socket_path: Path) -> dict[str, Any]:
    result = handctl(socket_path, "status", "--json")
    assert result.returncode == 0, result.stderr
    reply: dict[str, Any] = json.loads(result.stdout)
    return reply


def wait_for(what: Callable[[], bool], timeout_s: float, process: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + timeout_s
    while not what():
        assert process.poll() is None, process.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


@pytest.mark.slow
def test_owner_only_without_a_voice_profile_rejects_every_command() -> None:
    folder = Path(tempfile.mkdtemp(prefix="ho", dir="/tmp"))
    try:
        two, three = (wavfile.read(DATA / f"{w}_felix_3.wav") for w in ("two", "three"))
        silence = np.zeros(int(GAP_S * 16000))
        wav = folder / "two-then-three.wav"
        wavfile.write(
            wav, np.concatenate([np.zeros(int(LEAD_S * 16000)), two, silence, three, np.zeros(30 * 16000)])
        )
        config = write_config(
            folder, wav=wav, audio={"realtime": True}, decision={"owner_only": True, "enrollment": ""}
        )
        socket_path = folder / "c.sock"
        process = subprocess.Popen(
            [*HANDD, "run", "--config", str(config), "--socket", str(socket_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env(),
        )
        try:
            wait_for(socket_path.exists, 60, process)
            refused = handctl(socket_path, "owner-only", "on")
            assert refused.returncode == 1
            assert "voice profile" in refused.stderr and "rejects every command" in refused.stderr
            assert status(socket_path)["enrollment"]["owner_only"].startswith("on, rejecting every command")

            wait_for(lambda: status(socket_path)["counters"]["utterances"] >= 1, 30, process)
            time.sleep(1.5)  # any further window of the same "two"
            assert status(socket_path)["last_command"] is None
            off = handctl(socket_path, "owner-only", "off")
            assert off.returncode == 0 and "owner-only: off" in off.stdout
            wait_for(lambda: (status(socket_path)["last_command"] or {}).get("word") == "three", 30, process)
            process.terminate()
            stdout, _ = process.communicate(timeout=30)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
        recs = records(stdout)
        closed = [r for r in recs if r.get("event") == "owner_only_unavailable"]
        assert len(closed) == 1 and "decision.enrollment" in closed[0]["why"]
        assert [r["word"] for r in recs if r.get("event") == "command"] == ["three"]
        unverified = [r for r in recs if r.get("event") == "owner_unverified"]
        assert unverified and {r["word"] for r in unverified} == {"two"}
        assert any(
            r.get("event") == "utterance"
            and r.get("rejected") == "no_voice_profile"
            and r["heard_word"] == "two"
            for r in recs
        )
    finally:
        shutil.rmtree(folder, ignore_errors=True)
