"""`handd classify --enrollment` says on every line that it made no decision: its ``label`` is the adapted
top label, not what the hand would do (the daemon's threshold, other-voice bar and owner-only are not applied;
`handd replay` applies them). Its ``owner`` comes with the threshold it was judged against."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from daemon_helpers import HANDD, MODEL, env

from handd.listen import enroll_store
from handd.listen.enrollment import Enrollment

DATA = Path(__file__).parent / "data"

pytestmark = pytest.mark.slow  # an enrollment and a classify run, a model load each


def _handd(*args: str) -> subprocess.CompletedProcess[str]:
    command = [*HANDD, *args, "--model", str(MODEL)]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, env=env())


@pytest.fixture(scope="module")
def enrollment(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("enroll") / "enrollment.json"
    result = _handd("enroll", *[str(p) for p in sorted(DATA.glob("*_felix_3.wav"))], "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def test_every_enrolled_line_says_no_decision_was_made_and_what_the_voice_was_judged_against(
    enrollment: Path,
) -> None:
    wavs = [DATA / "two_felix_3.wav", DATA / "two_fsdd_2.wav", DATA / "unknown_sc2test_0.wav"]
    result = _handd("classify", *[str(w) for w in wavs], "--enrollment", str(enrollment))
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [line["file"] for line in lines] == [str(w) for w in wavs]
    voice = Enrollment.from_payload(enroll_store.load(enrollment), str(enrollment)).voice
    assert voice is not None  # felix's free speech gives the enrollment a voice profile
    for line in lines:
        assert line["decision"].startswith("not applied") and "handd replay" in line["decision"]
        assert line["voice_threshold"] == voice.threshold
        if abs(line["voice_match"] - voice.threshold) > 1e-4:  # voice_match is rounded to 4 places
            assert line["owner"] is (line["voice_match"] > voice.threshold)
