"""The systemd unit as the daemon and the installer see it: which I2C node it allows, the selftest unit.

`DeviceAllow=` is read the way systemd builds it: the unit file (the first found in the search path), then
its drop-ins (``NAME.d/*.conf`` of every directory, in file-name order; a name in an earlier directory hides
the same name in a later one); an empty assignment clears the list. The installer writes the I2C line as the
drop-in ``handd.service.d/i2c-bus.conf`` from ``actuator.i2c_bus``; `i2c_allowance_problem` is the daemon's
start-up check that the two still agree.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from pathlib import Path

UNIT_DIRS = (Path("/etc/systemd/system"), Path("/run/systemd/system"), Path("/usr/lib/systemd/system"))
DROP_IN = "i2c-bus.conf"
"""The installer's drop-in that allows the configured /dev/i2c-N."""


def unit_of_this_process(cgroup_file: Path = Path("/proc/self/cgroup")) -> str | None:
    """``handd.service`` when systemd started this process as that service (its cgroup says so), else None."""
    try:
        lines = cgroup_file.read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        path = line.split(":", 2)[-1]
        name = path.rstrip("/").rsplit("/", 1)[-1]
        if name.endswith(".service"):
            return name
    return None


def _assignments(path: Path, key: str) -> list[str]:
    values, section = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        name, sep, value = line.partition("=")
        if sep and section == "Service" and name.strip() == key:
            values.append(value.strip())
    return values


def unit_files(unit: str, dirs: Sequence[Path] = UNIT_DIRS) -> list[Path]:
    """The unit file and its drop-ins, in the order systemd applies them ([] when the unit is not found)."""
    main = next((d / unit for d in dirs if (d / unit).is_file()), None)
    if main is None:
        return []
    drop_ins: dict[str, Path] = {}
    for directory in dirs:
        for conf in sorted((directory / f"{unit}.d").glob("*.conf")):
            drop_ins.setdefault(conf.name, conf)
    return [main, *(drop_ins[name] for name in sorted(drop_ins))]


def device_allow(files: Sequence[Path]) -> list[str]:
    """The effective DeviceAllow= entries (``/dev/i2c-7 rw``) after every file, resets applied."""
    allowed: list[str] = []
    for path in files:
        for value in _assignments(path, "DeviceAllow"):
            if value:
                allowed.append(value)
            else:
                allowed.clear()
    return allowed


def i2c_allowance_problem(bus: int, files: Sequence[Path]) -> str | None:
    """Why the unit made of ``files`` will not let handd open /dev/i2c-``bus`` (None: it will)."""
    node = f"/dev/i2c-{bus}"
    entries = device_allow(files)
    devices = [entry.split()[0] for entry in entries]
    if node in devices or "char-i2c" in devices:
        return None
    named = sorted({d for d in devices if re.fullmatch(r"/dev/i2c-\d+", d)})
    where = ", ".join(str(p) for p in files)
    return (
        f"actuator.i2c_bus is {bus}, but the unit allows {', '.join(named) or 'no I2C device'} "
        f"(DeviceAllow= in {where}): run `sudo make install` again (it writes the drop-in "
        f"{UNIT_DIRS[0]}/handd.service.d/{DROP_IN} from the config), then `sudo systemctl daemon-reload`"
    )


def i2c_drop_in(bus: int, config_path: str) -> str:
    return (
        f"# Written by scripts/install.sh from {config_path} (actuator.i2c_bus: {bus}): the one I2C\n"
        "# node the LTC2605 is on. Rewritten by every `sudo make install`; handd refuses to start if it\n"
        "# and the config disagree. Other buses stay closed: the PMIC and the module EEPROM are on I2C.\n"
        "[Service]\n"
        f"DeviceAllow=/dev/i2c-{bus} rw\n"
    )


# Lines of handd.service the selftest unit leaves out or changes: it is a oneshot that exits, not the daemon.
_NOT_FOR_SELFTEST = re.compile(
    r"^(NotifyAccess|WatchdogSec|Restart|RestartSec|TimeoutStartSec|TimeoutStopSec|ExecStopPost|"
    r"StartLimitIntervalSec|StartLimitBurst|OOMScoreAdjust|Nice)="
)


def selftest_unit(service_text: str) -> str:
    """``handd-selftest.service`` from ``handd.service``: the same user, groups and sandbox, `handd selftest`.

    Only what makes a daemon differs (Type=notify, the watchdog, restarts, [Install]); every hardening line
    is copied, so the model runtime and the microphone are exercised under exactly the daemon's sandbox.
    Its runtime directory is its own: two units sharing /run/handd would remove it under each other.
    """
    out: list[str] = []
    section = ""
    for line in service_text.splitlines():
        stripped = line.strip()
        if stripped.startswith("["):
            section = stripped.strip("[]")
            if section == "Install":
                break
        if section == "Unit" and stripped.startswith("Description="):
            line = "Description=handd selftest: the model runtime and the microphone under handd's sandbox"
        elif section == "Service":
            if _NOT_FOR_SELFTEST.match(stripped):
                continue
            if stripped == "Type=notify":
                line = "Type=oneshot"
            elif stripped.startswith("ExecStart="):
                line = stripped.replace(" run ", " selftest ", 1)
            elif stripped == "RuntimeDirectory=handd":
                line = "RuntimeDirectory=handd-selftest"
        out.append(line)
    while out and not out[-1].strip():
        out.pop()
    header = [
        "# Generated by scripts/install.sh from handd.service (handd/ops/unit.py, selftest_unit): the",
        "# same sandbox running `handd selftest`:",
        "#   sudo systemctl start handd-selftest; journalctl -u handd-selftest",
    ]
    return "\n".join([*header, *out]) + "\n"


def _bus_number(text: str) -> int:
    """BUS on the command line: N of /dev/i2c-N, a whole number from 0."""
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not an I2C bus number (N of /dev/i2c-N)")
    return int(text)


def main(argv: Sequence[str] | None = None) -> int:
    """For the installer: ``python -m handd.ops.unit selftest-unit UNIT`` / ``i2c-drop-in BUS CONFIG``."""
    parser = argparse.ArgumentParser(prog="python -m handd.ops.unit")
    sub = parser.add_subparsers(dest="what", required=True)
    selftest = sub.add_parser("selftest-unit")
    selftest.add_argument("service", type=Path)
    drop_in = sub.add_parser("i2c-drop-in")
    drop_in.add_argument("bus", type=_bus_number)
    drop_in.add_argument("config")
    args = parser.parse_args(argv)
    if args.what == "selftest-unit":
        try:
            service = args.service.read_text()
        except OSError as error:  # one line for the installer's log, not a traceback
            print(f"{parser.prog}: cannot read {args.service}: {error.strerror or error}", file=sys.stderr)
            return 1
        sys.stdout.write(selftest_unit(service))
    else:
        sys.stdout.write(i2c_drop_in(args.bus, args.config))
    return 0


if __name__ == "__main__":
    sys.exit(main())
