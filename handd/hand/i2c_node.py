"""The I2C character device /dev/i2c-N: is it there, may this process open it, what is wrong if not.

Which bus the LTC2605 is on depends on the module, because the 40-pin header's I2C pins are wired to a
different controller on each Jetson (the developer kits; another carrier board may differ, `i2cdetect -l`
lists the buses):

    module                      pins 3 (SDA) / 5 (SCL)      pins 27 (SDA) / 28 (SCL)
    Orin (JetPack 6, 5)         /dev/i2c-7                  /dev/i2c-1
    Xavier (JetPack 5)          /dev/i2c-8                  /dev/i2c-1
    Nano (JetPack 4 only)       /dev/i2c-1                  /dev/i2c-0

The node exists once the i2c-dev module is loaded; the service's user (`handd`) may open it when udev gives
it to group i2c with mode 0660 (the installer's rule, like i2c-tools' 60-i2c-tools.rules).
"""

from __future__ import annotations

import grp
import os
import pwd
import stat
from pathlib import Path

HEADER_BUS = {
    "orin": {"3/5": 7, "27/28": 1},
    "xavier": {"3/5": 8, "27/28": 1},
    "nano": {"3/5": 1, "27/28": 0},
}
"""The bus behind the 40-pin header's I2C pin pairs, per module family (the table above)."""
GROUP = "i2c"


def node_path(bus: int) -> Path:
    return Path(f"/dev/i2c-{bus}")


def buses_present(dev: Path = Path("/dev")) -> list[str]:
    """The /dev/i2c-* nodes that exist, in bus order."""
    found = [p for p in dev.glob("i2c-*") if p.name[4:].isdigit()]
    return [str(p) for p in sorted(found, key=lambda p: int(p.name[4:]))]


def _name_of_group(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _name_of_user(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def describe(path: Path) -> str:
    """``/dev/i2c-7 (root:i2c 0660)``, or the path alone when it cannot be read."""
    try:
        info = path.stat()
    except OSError:
        return str(path)
    owner = f"{_name_of_user(info.st_uid)}:{_name_of_group(info.st_gid)}"
    return f"{path} ({owner} {stat.S_IMODE(info.st_mode):04o})"


def missing_hint(path: Path, dev: Path = Path("/dev")) -> str:
    present = buses_present(dev)
    return (
        f"{path} does not exist: load i2c-dev (sudo modprobe i2c-dev; /etc/modules-load.d/i2c-dev.conf) and "
        f"check actuator.i2c_bus (pins 3/5: Orin 7, Xavier 8; buses here: {', '.join(present) or 'none'})"
    )


def access_problem(path: Path, uid: int | None = None, groups: list[int] | None = None) -> str | None:
    """Why a process with ``uid`` and ``groups`` (default: this one) cannot open ``path`` read-write."""
    uid = os.geteuid() if uid is None else uid
    groups = [os.getegid(), *os.getgroups()] if groups is None else groups
    try:
        info = path.stat()
    except FileNotFoundError:
        return missing_hint(path, path.parent)
    except OSError as error:
        return f"cannot stat {path}: {error.strerror}"
    if not stat.S_ISCHR(info.st_mode):
        return f"{path} is not a character device"
    if uid == 0:
        return None
    mode = stat.S_IMODE(info.st_mode)
    if (info.st_uid == uid and mode & 0o600 == 0o600) or mode & 0o006 == 0o006:
        return None
    if info.st_gid in groups and mode & 0o060 == 0o060:
        return None
    names = ", ".join(_name_of_group(g) for g in sorted(set(groups)))
    return (
        f"{describe(path)} cannot be opened by {_name_of_user(uid)} (groups {names}): it must be group "
        f"{GROUP} with mode 0660 (the udev rule `sudo make install` installs; then `sudo udevadm trigger`) "
        f"and the user in group {GROUP}"
    )


def service_warning(path: Path) -> str | None:
    """A node that root can open but the service's user could not (not group i2c, or no group rw)."""
    try:
        info = path.stat()
    except OSError:
        return None
    if _name_of_group(info.st_gid) == GROUP and stat.S_IMODE(info.st_mode) & 0o060 == 0o060:
        return None
    return (
        f"{describe(path)}: the service's user needs group {GROUP} and mode 0660 "
        "(the udev rule `sudo make install` installs; then `sudo udevadm trigger`)"
    )
