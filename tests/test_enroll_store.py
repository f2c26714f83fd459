"""The enrollment store (issue 15): atomic, durable, and it refuses what it cannot trust.

The kill test runs a writer in a subprocess that saves ever newer enrollments of a quarter megabyte each
and SIGKILLs it at random points (most land inside a write); after every kill the file must load whole,
as the old or the new version.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from handd.errors import EnrollmentError
from handd.listen import enroll_store

SHA = "a" * 64


def payload(counter: int = 0, size: int = 10) -> dict[str, object]:
    return {
        "version": 1,
        "model": {"name": "kws", "sha256": SHA},
        "counter": counter,
        "takes": [[round(0.001 * i + counter, 3) for i in range(112)] for _ in range(size)],
    }


def test_a_saved_enrollment_loads_back(tmp_path: Path) -> None:
    path = tmp_path / "state" / "enrollment.json"
    enroll_store.save(path, payload(3))
    assert enroll_store.load(path, SHA) == payload(3)
    assert not list(path.parent.glob(".*.tmp"))  # no temporary file left behind
    assert oct(path.stat().st_mode & 0o777) == "0o640"


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda data: data[: len(data) // 2], "not JSON"),
        (lambda data: data.replace(b'"counter":3', b'"counter":4'), "checksum mismatch"),
        (lambda data: data.replace(b"handd-enrollment/1", b"handd-enrollment/9"), "format"),
        (lambda data: b"", "not JSON"),
        (lambda data: b"[1, 2]", "no format field"),
        (lambda data: b'{"format": "handd-enrollment/1", "sha256": "x", "payload": 7}', "no payload"),
    ],
)
def test_a_damaged_file_is_refused_with_one_clear_message(
    tmp_path: Path, damage: object, message: str
) -> None:
    path = tmp_path / "enrollment.json"
    enroll_store.save(path, payload(3))
    path.write_bytes(damage(path.read_bytes()))  # type: ignore[operator]
    with pytest.raises(EnrollmentError) as caught:
        enroll_store.load(path, SHA)
    assert message in str(caught.value) and str(path) in str(caught.value)


def test_a_file_made_for_another_model_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "enrollment.json"
    enroll_store.save(path, payload())
    with pytest.raises(EnrollmentError) as caught:
        enroll_store.load(path, "b" * 64)
    assert "made for model kws" in str(caught.value) and "enroll again" in str(caught.value)


def test_a_bit_flip_anywhere_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "enrollment.json"
    enroll_store.save(path, payload(1))
    data = path.read_bytes()
    rng = random.Random(0)
    for _ in range(200):
        position = rng.randrange(len(data))
        flipped = bytearray(data)
        flipped[position] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(flipped))
        try:
            loaded = enroll_store.load(path, SHA)
        except EnrollmentError:
            continue
        assert loaded == payload(1)  # a flip in JSON whitespace or number formatting that changes nothing


def test_remove_is_idempotent(tmp_path: Path) -> None:
    path = tmp_path / "enrollment.json"
    enroll_store.save(path, payload())
    assert enroll_store.remove(path) is True
    assert enroll_store.remove(path) is False
    with pytest.raises(EnrollmentError, match="no enrollment file"):
        enroll_store.load(path)


WRITER = """
import sys
from handd.listen import enroll_store
sys.path.insert(0, {tests!r})
from test_enroll_store import payload
path = {path!r}
counter = int(enroll_store.load(path, {sha!r})["counter"])  # the store says how far the last writer got
while True:
    counter += 1
    enroll_store.save(path, payload(counter, size=300))
    print(counter, flush=True)
"""


@pytest.mark.slow
def test_the_store_survives_a_kill_at_any_point(tmp_path: Path) -> None:
    path = tmp_path / "enrollment.json"
    enroll_store.save(path, payload(0, size=300))
    script = WRITER.format(tests=str(Path(__file__).parent), path=str(path), sha=SHA)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), *sys.path])}
    rng = random.Random(15)
    last = 0
    kills = 0
    for _ in range(15):
        writer = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env)
        assert writer.stdout is not None
        first = writer.stdout.readline()  # it has written once: every kill below lands in a later write
        assert first.strip().isdigit(), f"the writer died before its first save (exit {writer.poll()})"
        time.sleep(rng.uniform(0.0, 0.05))
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        kills += 1
        loaded = enroll_store.load(path, SHA)  # whole, never half
        counter = int(loaded["counter"])  # type: ignore[call-overload]
        assert loaded == payload(counter, size=300)
        assert counter >= last  # the old or a newer one, never an older one
        last = counter
    assert kills == 15 and last >= 15  # each writer wrote at least once before it was killed
    enroll_store.save(path, payload(0))
    assert not list(tmp_path.glob(".enrollment.json.*.tmp"))  # a dead writer's temporary file is cleaned up
    assert json.loads(path.read_text())["payload"]["counter"] == 0
