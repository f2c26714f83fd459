"""The JetPack support matrix as `scripts/install.sh` enforces it: Python, glibc -> runtime, no JetPack 4.

Each case runs the real script with a PATH of its own (the tools it needs, plus fake interpreters or a fake
`getconf`) and fake /etc/os-release and /etc/nv_tegra_release files, so the host's Pythons do not matter.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
INSTALL_SH = REPO / "scripts" / "install.sh"
TOOLS = ("bash", "sh", "sed", "awk", "sort", "head", "grep", "cat", "uname", "id", "dirname", "env", "tr")

UBUNTU_2204 = 'PRETTY_NAME="Ubuntu 22.04.4 LTS"\nID=ubuntu\nVERSION_ID="22.04"\n'
UBUNTU_2004 = 'PRETTY_NAME="Ubuntu 20.04.6 LTS"\nID=ubuntu\nVERSION_ID="20.04"\n'
L4T = {
    6: "# R36 (release), REVISION: 3.0, GCID: 36923193, BOARD: generic, EABI: aarch64\n",
    5: "# R35 (release), REVISION: 5.0, GCID: 35550185, BOARD: t186ref, EABI: aarch64\n",
    4: "# R32 (release), REVISION: 7.4, GCID: 33514132, BOARD: t210ref, EABI: aarch64\n",
}


def _script(path: Path, text: str) -> None:
    path.write_text("#!/bin/sh\n" + text)
    path.chmod(0o755)


class Machine:
    """A fake Jetson: its PATH, os-release and nv_tegra_release."""

    def __init__(self, tmp_path: Path, os_release: str, jetpack: int | None, glibc: str) -> None:
        self.bin = tmp_path / "bin"
        self.bin.mkdir()
        for tool in TOOLS:
            found = shutil.which(tool)
            assert found, tool
            (self.bin / tool).symlink_to(found)
        _script(self.bin / "getconf", f'[ "$1" = GNU_LIBC_VERSION ] && echo "glibc {glibc}"\n')
        self.os_release = tmp_path / "os-release"
        self.os_release.write_text(os_release)
        self.tegra = tmp_path / "nv_tegra_release"
        if jetpack is not None:
            self.tegra.write_text(L4T[jetpack])

    def old_python3(self) -> None:
        """Ubuntu 22.04's python3 (3.10): found, too old."""
        _script(self.bin / "python3", 'case "$1" in --version) echo "Python 3.10.12";; *) exit 1;; esac\n')

    def python311(self) -> None:
        """python3.11 from universe (or deadsnakes): a real interpreter 3.11 or newer."""
        (self.bin / "python3.11").symlink_to(sys.executable)

    def run(self, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
        environment = {
            "PATH": str(self.bin),
            "HOME": os.environ.get("HOME", "/root"),
            "HANDD_OS_RELEASE": str(self.os_release),
            "HANDD_TEGRA_RELEASE": str(self.tegra),
            **env,
        }
        return subprocess.run(
            [str(self.bin / "bash"), str(INSTALL_SH), *args],
            env=environment, capture_output=True, text=True, timeout=60,
        )  # fmt: skip


@pytest.mark.skipif(sys.version_info < (3, 11), reason="needs a Python 3.11+ to stand in for python3.11")
def test_jetpack_6_finds_python311_beside_an_older_python3(tmp_path: Path) -> None:
    machine = Machine(tmp_path, UBUNTU_2204, 6, "2.35")
    machine.old_python3()
    machine.python311()
    result = machine.run("preflight")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "JetPack 6" in result.stdout
    assert f"python: {machine.bin / 'python3.11'}" in result.stdout
    assert "TFLite runtime: ai-edge-litert (the newest)" in result.stdout


@pytest.mark.parametrize(
    ("os_release", "apt_line"),
    [
        (
            UBUNTU_2204,
            "sudo add-apt-repository -y universe && sudo apt-get update && "
            "sudo apt-get install -y python3.11 python3.11-venv python3.11-dev",
        ),
        (
            UBUNTU_2004,
            "sudo add-apt-repository -y ppa:deadsnakes/ppa && sudo apt-get update && "
            "sudo apt-get install -y python3.11 python3.11-venv python3.11-dev",
        ),
    ],
)
def test_no_python311_fails_with_the_exact_apt_line(tmp_path: Path, os_release: str, apt_line: str) -> None:
    machine = Machine(tmp_path, os_release, 6 if "22.04" in os_release else 5, "2.35")
    machine.old_python3()
    result = machine.run("preflight")
    assert result.returncode == 1
    assert "no Python 3.11 or newer with venv here (Python 3.10.12)" in result.stderr
    assert result.stderr.rstrip().endswith(apt_line), result.stderr


@pytest.mark.skipif(sys.version_info < (3, 11), reason="needs a Python 3.11+ to stand in for python3.11")
def test_jetpack_5_glibc_231_gets_the_oldest_runtime(tmp_path: Path) -> None:
    from handd.listen import runtime

    machine = Machine(tmp_path, UBUNTU_2004, 5, "2.31")
    machine.python311()
    _script(machine.bin / "systemctl", 'echo "systemd 245 (245.4-4ubuntu3.23)"\n')
    result = machine.run("preflight")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "JetPack 5" in result.stdout and "glibc 2.31" in result.stdout
    assert f"TFLite runtime: ai-edge-litert=={runtime.OLDEST_LITERT}" in result.stdout
    assert "systemd 245 ignores the unit's PrivateIPC= and ProtectProc=" in result.stdout


def test_jetpack_4_is_refused_before_anything_is_installed(tmp_path: Path) -> None:
    machine = Machine(
        tmp_path, 'PRETTY_NAME="Ubuntu 18.04.6 LTS"\nID=ubuntu\nVERSION_ID="18.04"\n', 4, "2.27"
    )
    destdir = tmp_path / "root"
    result = machine.run("install", DESTDIR=str(destdir))
    assert result.returncode == 1
    assert "JetPack 4" in result.stderr and "not supported" in result.stderr
    assert not destdir.exists()
