"""systemd/handd.service: `systemd-analyze verify` passes and the security exposure is 2.0 or lower.

The unit names /opt/handd/bin/handd, which exists only on an installed device, so the checks run on a copy
whose ExecStart= points at an executable that exists here; everything else is the unit as shipped.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "handd.service"
EXEC_START = "/opt/handd/bin/handd run --config /etc/handd/handd.yaml"
MAX_EXPOSURE = 2.0

analyze = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(analyze is None, reason="systemd-analyze is not installed")


def directives() -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment in the unit, in order (keys may repeat)."""
    section, found = "", []
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        found.append((section, key.strip(), value.strip()))
    return found


def values(key: str) -> list[str]:
    return [value for _, k, value in directives() if k == key]


@pytest.fixture
def checkable_unit(tmp_path: Path) -> Path:
    true = shutil.which("true")
    assert true is not None
    text = UNIT.read_text()
    assert f"ExecStart={EXEC_START}\n" in text
    copy = tmp_path / "handd.service"
    assert "ExecStopPost=/opt/handd/bin/handd relax" in text
    copy.write_text(
        text.replace(
            f"ExecStart={EXEC_START}", f"ExecStart={true} run --config /etc/handd/handd.yaml"
        ).replace("ExecStopPost=/opt/handd/bin/handd", f"ExecStopPost={true}")
    )
    return copy


@needs_analyze
def test_verify_passes(checkable_unit: Path) -> None:
    result = subprocess.run(
        [str(analyze), "verify", checkable_unit.name],
        cwd=checkable_unit.parent,
        capture_output=True,
        text=True,
        timeout=60,
    )
    complaints = [line for line in (result.stdout + result.stderr).splitlines() if "handd.service" in line]
    assert result.returncode == 0, result.stdout + result.stderr
    assert complaints == []


@needs_analyze
def test_security_exposure_is_at_most_two(checkable_unit: Path) -> None:
    result = subprocess.run(
        [str(analyze), "security", "--offline=true", "--no-pager", checkable_unit.name],
        cwd=checkable_unit.parent,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    match = re.search(r"Overall exposure level for handd\.service: (\d+(?:\.\d+)?)", result.stdout)
    assert match, result.stdout
    exposure = float(match.group(1))
    assert exposure <= MAX_EXPOSURE, result.stdout


def test_service_contract() -> None:
    """What the daemon, the installer and the docs rely on."""
    expected = {
        "Type": "notify",
        "NotifyAccess": "main",
        "ExecStart": EXEC_START,
        "Restart": "on-failure",
        "User": "handd",
        "Group": "handd",
        "RuntimeDirectory": "handd",
        "RuntimeDirectoryMode": "0750",
        "StateDirectory": "handd",
        "PrivateNetwork": "yes",
        "RestrictAddressFamilies": "AF_UNIX",
        "IPAddressDeny": "any",
        "DevicePolicy": "closed",
        "ProtectSystem": "strict",
        "NoNewPrivileges": "yes",
        "CapabilityBoundingSet": "",
    }
    for key, value in expected.items():
        assert values(key) == [value], key
    assert set(values("SupplementaryGroups")[0].split()) == {"audio", "i2c"}
    assert sorted(values("DeviceAllow")) == ["/dev/i2c-1 rw", "char-alsa rw"]
    watchdog = values("WatchdogSec")
    assert watchdog == ["5s"]
    # handd stops within 2 s of SIGTERM; systemd must not SIGKILL it before that
    (timeout,) = values("TimeoutStopSec")
    assert float(timeout.rstrip("s")) > 2
    assert values("SystemCallFilter")[0] == "@system-service"
