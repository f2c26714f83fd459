"""The unit's I2C allowance follows the configured bus; the selftest unit has the daemon's sandbox."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from handd.config import load_config
from handd.daemon import unit_problem
from handd.ops import unit

REPO = Path(__file__).resolve().parent.parent
SERVICE = REPO / "systemd" / "handd.service"


def _install_unit(etc: Path, bus: int | None, extra: str | None = None) -> None:
    etc.mkdir(parents=True, exist_ok=True)
    shutil.copy(SERVICE, etc / "handd.service")
    drop_ins = etc / "handd.service.d"
    drop_ins.mkdir(exist_ok=True)
    if bus is not None:
        (drop_ins / unit.DROP_IN).write_text(unit.i2c_drop_in(bus, "/etc/handd/handd.yaml"))
    if extra is not None:
        (drop_ins / "override.conf").write_text(extra)


def test_the_drop_in_allows_exactly_the_configured_bus(tmp_path: Path) -> None:
    etc = tmp_path / "etc"
    _install_unit(etc, 7)
    files = unit.unit_files("handd.service", (etc, tmp_path / "run", tmp_path / "lib"))
    assert files == [etc / "handd.service", etc / "handd.service.d" / unit.DROP_IN]
    assert unit.device_allow(files) == ["char-alsa rw", "/dev/i2c-7 rw"]
    assert unit.i2c_allowance_problem(7, files) is None
    problem = unit.i2c_allowance_problem(8, files)
    assert problem is not None
    assert (
        "actuator.i2c_bus is 8, but the unit allows /dev/i2c-7" in problem and "sudo make install" in problem
    )


def test_an_empty_device_allow_resets_the_list(tmp_path: Path) -> None:
    etc = tmp_path / "etc"
    _install_unit(etc, 7, extra="[Service]\nDeviceAllow=\nDeviceAllow=char-alsa rw\n")  # sorts after i2c-bus
    files = unit.unit_files("handd.service", (etc,))
    assert unit.device_allow(files) == ["char-alsa rw"]
    assert "allows no I2C device" in str(unit.i2c_allowance_problem(7, files))


def test_the_shipped_unit_alone_allows_no_bus(tmp_path: Path) -> None:
    _install_unit(tmp_path, None)
    assert "allows no I2C device" in str(
        unit.i2c_allowance_problem(1, unit.unit_files("handd.service", (tmp_path,)))
    )


def test_the_daemon_checks_its_unit_at_start_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    etc = tmp_path / "etc"
    _install_unit(etc, 1)
    cgroup = tmp_path / "cgroup"
    cgroup.write_text("0::/system.slice/handd.service\n")
    config_file = tmp_path / "handd.yaml"
    config_file.write_text("actuator: {i2c_bus: 7}\n")
    config = load_config(config_file)
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    assert unit_problem(config, cgroup, (etc,)) is None, "not started by systemd: nothing to compare"
    monkeypatch.setenv("INVOCATION_ID", "0123456789abcdef")
    assert "actuator.i2c_bus is 7, but the unit allows /dev/i2c-1" in str(
        unit_problem(config, cgroup, (etc,))
    )
    _install_unit(etc, 7)
    assert unit_problem(config, cgroup, (etc,)) is None
    cgroup.write_text("0::/user.slice/user-1000.slice/session-3.scope\n")
    assert unit.unit_of_this_process(cgroup) is None


def test_the_selftest_unit_keeps_every_sandbox_line() -> None:
    service = SERVICE.read_text()
    selftest = unit.selftest_unit(service)

    def service_lines(text: str) -> list[str]:
        lines, section = [], ""
        for raw in text.splitlines():
            line = raw.strip()
            if line.startswith("["):
                section = line
            elif line and not line.startswith("#") and section == "[Service]":
                lines.append(line)
        return lines

    daemon_only = (
        "Type=",
        "NotifyAccess=",
        "WatchdogSec=",
        "Restart",
        "Timeout",
        "ExecStopPost=",
        "ExecStart=",
    )
    daemon_only += ("RuntimeDirectory=", "Nice=", "OOMScoreAdjust=")
    kept = [line for line in service_lines(service) if not line.startswith(daemon_only)]
    assert [line for line in service_lines(selftest) if not line.startswith(daemon_only)] == kept
    assert "Type=oneshot" in selftest and "[Install]" not in selftest and "WatchdogSec" not in selftest
    assert "ExecStart=/opt/handd/bin/handd selftest --config /etc/handd/handd.yaml" in selftest
    assert "RuntimeDirectory=handd-selftest" in selftest


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_selftest_unit_verifies(tmp_path: Path) -> None:
    true = shutil.which("true")
    text = unit.selftest_unit(SERVICE.read_text()).replace("/opt/handd/bin/handd", str(true))
    (tmp_path / "handd-selftest.service").write_text(text)
    result = subprocess.run(
        ["systemd-analyze", "verify", "handd-selftest.service"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    complaints = [line for line in (result.stdout + result.stderr).splitlines() if "handd-selftest" in line]
    assert result.returncode == 0 and complaints == [], result.stdout + result.stderr


def test_the_installers_commands_fail_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert unit.main(["selftest-unit", str(tmp_path / "missing.service")]) == 1  # was: a traceback
    assert capsys.readouterr().err == (
        f"python -m handd.ops.unit: cannot read {tmp_path / 'missing.service'}: No such file or directory\n"
    )
    with pytest.raises(SystemExit) as usage:  # was: a drop-in allowing /dev/i2c--1
        unit.main(["i2c-drop-in", "-1", "/etc/handd/handd.yaml"])
    assert usage.value.code == 2
    assert "'-1' is not an I2C bus number" in capsys.readouterr().err
