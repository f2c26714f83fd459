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
# `systemd-analyze security --offline=` came with systemd 250 (JetPack 5 has 245, JetPack 6 249).
OFFLINE_SECURITY_SINCE = 250


def systemd_version(executable: str | None = analyze) -> int | None:
    """The major version `systemd-analyze --version` reports ("systemd 252 (252.38-1~deb12u1)")."""
    if executable is None:
        return None
    first = subprocess.run([executable, "--version"], capture_output=True, text=True).stdout.split("\n")[0]
    match = re.match(r"systemd (\d+)", first)
    return int(match.group(1)) if match else None


def _offline_security_skip(executable: str | None = analyze) -> str | None:
    version = systemd_version(executable)
    if version is None:
        return "systemd-analyze is not installed"
    if version < OFFLINE_SECURITY_SINCE:
        return (
            f"systemd {version}: `systemd-analyze security --offline` needs systemd {OFFLINE_SECURITY_SINCE}+"
        )
    return None


needs_offline_security = pytest.mark.skipif(
    _offline_security_skip() is not None, reason=str(_offline_security_skip())
)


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


@needs_offline_security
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


def test_offline_security_check_is_skipped_before_systemd_250(tmp_path: Path) -> None:
    """JetPack 6's systemd 249 and JetPack 5's 245 have no `security --offline`: a skip, not a failure."""
    for version, skipped in ((245, True), (249, True), (250, False), (252, False)):
        fake = tmp_path / f"systemd-analyze-{version}"
        fake.write_text(f"#!/bin/sh\necho 'systemd {version} ({version}.1-1)'\necho '+PAM +AUDIT'\n")
        fake.chmod(0o755)
        reason = _offline_security_skip(str(fake))
        assert (reason is not None) == skipped, (version, reason)
        if skipped:
            assert f"systemd {version}" in str(reason) and "250" in str(reason)
    assert _offline_security_skip(None) == "systemd-analyze is not installed"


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
    # The I2C node comes from the installer's drop-in (handd.service.d/i2c-bus.conf), per the configured bus.
    assert values("DeviceAllow") == ["char-alsa rw"]
    watchdog = values("WatchdogSec")
    assert watchdog == ["5s"]
    # handd stops within 2 s of SIGTERM; systemd must not SIGKILL it before that
    (timeout,) = values("TimeoutStopSec")
    assert float(timeout.rstrip("s")) > 2
    assert values("SystemCallFilter")[0] == "@system-service"
