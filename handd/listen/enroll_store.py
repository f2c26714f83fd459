"""Where an enrollment lives: one JSON file under the state directory, written so a crash cannot break it.

The file is ``{"format": "handd-enrollment/1", "sha256": H, "payload": {...}}``: ``H`` is the sha256 of the
payload's canonical JSON, so a truncated, edited or bit-flipped file is refused rather than half-used. The
payload names the model it was made for (``model.sha256``); `load` refuses a file made for another model,
because an embedding means nothing to any other network.

`save` writes a temporary file in the same directory, fsyncs it, renames it over the old one and fsyncs the
directory: after a power cut or a SIGKILL at any point, the path holds either the old file or the new one,
whole (rename is atomic within a file system; the directory fsync makes the rename itself durable). A
temporary file left by a killed writer is ignored by `load` and removed by the next `save`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import Any

from handd.errors import EnrollmentError

FORMAT = "handd-enrollment/1"
TEMP_SUFFIX = ".tmp"
MAX_BYTES = 64 << 20  # far above any real enrollment (about 0.1 MB with audio per take); refuses garbage


def _canonical(payload: dict[str, Any]) -> bytes:
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def encode(payload: dict[str, Any]) -> bytes:
    """The file's bytes for ``payload``."""
    body = _canonical(payload)
    digest = hashlib.sha256(body).hexdigest()
    head = json.dumps({"format": FORMAT, "sha256": digest}, separators=(",", ":"))
    return head[:-1].encode() + b',"payload":' + body + b"}\n"


def decode(data: bytes, path: str = "enrollment") -> dict[str, Any]:
    """The payload of a file's bytes; `EnrollmentError` for anything that is not a whole, intact file."""
    try:
        document = json.loads(data)
    except (ValueError, UnicodeDecodeError) as error:
        raise EnrollmentError(path, f"not an enrollment file (not JSON: {error})") from None
    if not isinstance(document, dict) or "format" not in document:
        raise EnrollmentError(path, "not an enrollment file (no format field)")
    if document["format"] != FORMAT:
        raise EnrollmentError(path, f"format {document['format']!r} is not {FORMAT!r}: enroll again")
    payload = document.get("payload")
    if not isinstance(payload, dict):
        raise EnrollmentError(path, "corrupt enrollment file (no payload)")
    try:
        digest = hashlib.sha256(_canonical(payload)).hexdigest()
    except ValueError:
        raise EnrollmentError(path, "corrupt enrollment file (non-finite numbers)") from None
    if digest != document.get("sha256"):
        raise EnrollmentError(path, "corrupt enrollment file (checksum mismatch)")
    return payload


def save(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` to ``path`` atomically and durably (see the module doc)."""
    target = Path(path)
    data = encode(payload)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temps(target)
        temp = target.with_name(f".{target.name}.{os.getpid()}{TEMP_SUFFIX}")
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
        try:
            view = memoryview(data)
            while view:
                written = os.write(fd, view)
                view = view[written:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temp, target)
        _fsync_dir(target.parent)
    except OSError as error:
        with contextlib.suppress(OSError, UnboundLocalError):
            temp.unlink()
        raise EnrollmentError(str(target), f"cannot write: {error.strerror or error}") from error


def load(path: str | Path, model_sha256: str | None = None) -> dict[str, Any]:
    """The payload at ``path``, checked whole and (with ``model_sha256``) made for that model."""
    source = Path(path)
    name = str(source)
    try:
        size = source.stat().st_size
        if size > MAX_BYTES:
            raise EnrollmentError(name, f"{size} bytes is not an enrollment file (limit {MAX_BYTES})")
        data = source.read_bytes()
    except FileNotFoundError:
        raise EnrollmentError(name, "no enrollment file") from None
    except OSError as error:
        raise EnrollmentError(name, f"cannot read: {error.strerror or error}") from error
    payload = decode(data, name)
    model = payload.get("model")
    if not isinstance(model, dict) or not isinstance(model.get("sha256"), str):
        raise EnrollmentError(name, "corrupt enrollment file (names no model)")
    if model_sha256 is not None and model["sha256"] != model_sha256:
        raise EnrollmentError(
            name,
            f"made for model {model.get('name', '?')} (sha256 {model['sha256'][:12]}...), not the loaded "
            f"model (sha256 {model_sha256[:12]}...): enroll again for this model",
        )
    return payload


def remove(path: str | Path) -> bool:
    """Delete the enrollment at ``path`` (durably); False when there was none."""
    target = Path(path)
    try:
        target.unlink()
    except FileNotFoundError:
        return False
    except OSError as error:
        raise EnrollmentError(str(target), f"cannot remove: {error.strerror or error}") from error
    _fsync_dir(target.parent)
    return True


def _remove_stale_temps(target: Path) -> None:
    """Temporary files of writers that are gone (a live writer's is left alone: it renames it soon)."""
    for stale in target.parent.glob(f".{target.name}.*{TEMP_SUFFIX}"):
        pid = stale.name.removesuffix(TEMP_SUFFIX).rsplit(".", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            continue
        with contextlib.suppress(OSError):
            stale.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
