"""/dev/i2c-N as a technician meets it: the bus and address named, a missing node, a node it may not open."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import Any

import pytest
import smbus2

from handd import logs
from handd.config import load_config
from handd.daemon import open_bus
from handd.errors import I2CError
from handd.hand import i2c_node
from handd.hand.ltc2605 import SMBusI2C


class OpenedSMBus:
    """Stands in for smbus2.SMBus (the library's class): opens nothing."""

    def __init__(self, bus: int) -> None:
        self.bus = bus

    def close(self) -> None:
        pass


def test_an_open_failure_names_the_configured_address_and_the_buses_present() -> None:
    with pytest.raises(I2CError) as caught:
        SMBusI2C(250, 0x41)
    message = str(caught.value)
    assert message.startswith("i2c open at 0x41: cannot open /dev/i2c-250")  # not 0x00
    assert "modprobe i2c-dev" in message and "Orin 7, Xavier 8" in message and "buses here:" in message
    assert (caught.value.address, caught.value.errno) == (0x41, errno.ENOENT)


def test_the_daemon_says_which_bus_and_address_it_opened(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(smbus2, "SMBus", OpenedSMBus)
    config_file = tmp_path / "handd.yaml"
    config_file.write_text("actuator: {i2c_bus: 7, address: 0x41}\n")
    records: list[dict[str, Any]] = []
    emit = logs.Emitter()
    emit.add_listener(records.append)
    bus = open_bus(load_config(config_file), lambda: 0.0, emit)
    assert isinstance(bus, SMBusI2C)
    (opened,) = [r for r in records if r["event"] == "i2c_open"]
    assert opened["device"] == "/dev/i2c-7" and opened["address"] == "0x41"


def _char_device(path: Path, mode: int) -> Path:
    try:
        os.mknod(path, stat.S_IFCHR | mode, os.makedev(89, 7))  # i2c-dev's major number
    except PermissionError:
        pytest.skip("making a device node needs root")
    path.chmod(mode)
    return path


def test_a_node_the_service_user_cannot_open_is_explained(tmp_path: Path) -> None:
    node = _char_device(tmp_path / "i2c-7", 0o600)
    os.chown(node, 0, 0)
    problem = i2c_node.access_problem(node, uid=64000, groups=[64001])
    assert problem is not None
    assert "root:root 0600" in problem and "group i2c with mode 0660" in problem and "udev" in problem
    assert i2c_node.access_problem(node, uid=0, groups=[0]) is None  # root opens it; the service could not
    assert i2c_node.service_warning(node) is not None
    os.chown(node, 0, 64001)
    node.chmod(0o660)
    assert i2c_node.access_problem(node, uid=64000, groups=[64001]) is None


def test_a_missing_node_lists_the_buses_that_exist(tmp_path: Path) -> None:
    for bus in (0, 1, 7):
        _char_device(tmp_path / f"i2c-{bus}", 0o660)
    assert i2c_node.buses_present(tmp_path) == [str(tmp_path / f"i2c-{bus}") for bus in (0, 1, 7)]
    problem = i2c_node.access_problem(tmp_path / "i2c-8")
    assert problem is not None and "does not exist" in problem and str(tmp_path / "i2c-7") in problem


def test_the_bus_table_matches_the_config_comment_and_the_install_guide() -> None:
    repo = Path(__file__).resolve().parent.parent
    config = (repo / "etc" / "handd.yaml").read_text()
    guide = (repo / "docs" / "INSTALL.md").read_text()
    for family, pins in i2c_node.HEADER_BUS.items():
        for text in (config, guide):
            assert f"/dev/i2c-{pins['3/5']}" in text, family
    assert "Orin" in config and "Xavier" in config and "Nano" in config
