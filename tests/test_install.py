"""`make install` / `make uninstall` against a temporary root (DESTDIR), offline.

The wheel is built with this venv's setuptools (no build isolation, no index) and installed without
dependencies, so the test needs no network; everything else is the real script.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from handd.config import load_config

REPO = Path(__file__).resolve().parent.parent
INSTALL_SH = REPO / "scripts" / "install.sh"

# A venv without pip, installed into by this interpreter's pip: skips ensurepip (seconds per install).
FAST = {"HANDD_INSTALL_PIP": sys.executable}
# The installed venv's probes must import its own copy, not a work tree's PYTHONPATH.
CLEAN_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


def _config_source(tmp_path: Path) -> Path:
    """The repository's etc/handd.yaml; a stand-in while it does not exist yet."""
    real = REPO / "etc" / "handd.yaml"
    if real.is_file():
        return real
    stand_in = tmp_path / "handd.yaml"
    stand_in.write_text("# stand-in for etc/handd.yaml\ncontrol:\n  socket_path: /run/handd/control.sock\n")
    return stand_in


def _run(
    target: str, destdir: Path, config: Path, *extra: str, env_extra: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    env = {
        **(env_extra or {}),
        **os.environ,
        "DESTDIR": str(destdir),
        "PYTHON": sys.executable,
        "HANDD_CONFIG": str(config),
        "HANDD_BUILD_PYTHON": sys.executable,
        "HANDD_BUILD_ARGS": "--no-build-isolation --no-index",
        "HANDD_INSTALL_PIP_ARGS": "--no-deps --no-index",
    }
    command = (
        ["make", "-s", "-C", str(REPO), target] if not extra else ["bash", str(INSTALL_SH), target, *extra]
    )
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_install_reinstall_and_uninstall_into_destdir(tmp_path: Path) -> None:
    root = tmp_path / "root"
    config = _config_source(tmp_path)
    venv = root / "opt" / "handd"

    first = _run("install", root, config)
    assert first.returncode == 0, first.stdout + first.stderr
    out = first.stdout
    assert "not creating the handd user" in out
    for step in (
        "systemctl daemon-reload",
        "systemctl enable --now handd",
        "handctl status",
        "journalctl -u handd",
    ):
        assert step in out

    # the venv, its scripts rewritten to run from /opt/handd, and a package that imports from it
    for script in ("handd", "handctl"):
        assert (venv / "bin" / script).read_text().startswith("#!/opt/handd/bin/python")
    for path in (venv / "bin").iterdir():
        if path.is_file() and not path.is_symlink():
            assert str(root) not in path.read_text(errors="replace"), path
    probe = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import handd.ops.ctl; print(handd.ops.ctl.__file__)"],
        capture_output=True, text=True, cwd=tmp_path, check=True, env=CLEAN_ENV,
    )  # fmt: skip
    assert probe.stdout.startswith(str(venv))
    help_text = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "handd.ops.ctl", "--help"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=CLEAN_ENV,
    ).stdout
    assert "exit codes" in help_text
    assert os.readlink(root / "usr" / "local" / "bin" / "handctl") == "/opt/handd/bin/handctl"

    # config, unit, models, docs
    installed_config = root / "etc" / "handd" / "handd.yaml"
    assert installed_config.read_bytes() == config.read_bytes()
    assert (root / "etc" / "handd" / "handd.yaml.dist").read_bytes() == config.read_bytes()
    unit = root / "etc" / "systemd" / "system" / "handd.service"
    assert unit.read_bytes() == (REPO / "systemd" / "handd.service").read_bytes()
    # the I2C node the config names, the selftest unit, the udev rule and i2c-dev at boot
    bus = load_config(config).actuator.i2c_bus
    for name in ("handd", "handd-selftest"):
        drop_in = unit.parent / f"{name}.service.d" / "i2c-bus.conf"
        assert f"DeviceAllow=/dev/i2c-{bus} rw" in drop_in.read_text()
    selftest = unit.parent / "handd-selftest.service"
    assert "ExecStart=/opt/handd/bin/handd selftest" in selftest.read_text()
    assert f"allows /dev/i2c-{bus}" in out
    rule = root / "etc" / "udev" / "rules.d" / "60-handd-i2c.rules"
    assert 'GROUP="i2c", MODE="0660"' in rule.read_text()
    assert (root / "etc" / "modules-load.d" / "handd-i2c-dev.conf").read_text() == "i2c-dev\n"
    for model in (REPO / "models").glob("*.tflite"):
        assert (venv / "share" / "handd" / "models" / model.name).read_bytes() == model.read_bytes()
        sidecar = model.with_suffix(".json")
        if sidecar.exists():
            assert (venv / "share" / "handd" / "models" / sidecar.name).exists()
        bank = model.with_suffix(".bank.npz")
        if bank.exists():
            assert (venv / "share" / "handd" / "models" / bank.name).read_bytes() == bank.read_bytes()
    # the trigger's Silero VAD model, where the installed package looks for it (vad.silero_model: the
    # venv's share/handd/models, since no models/ sits beside an installed package; test_trigger checks it)
    for onnx in (REPO / "models").glob("*.onnx"):
        assert (venv / "share" / "handd" / "models" / onnx.name).read_bytes() == onnx.read_bytes()
    if (REPO / "docs" / "INSTALL.md").exists():
        assert (venv / "share" / "doc" / "handd" / "INSTALL.md").exists()

    # an edited config survives a reinstall; the new default goes beside it
    installed_config.write_text(installed_config.read_text() + "\n# edited by the technician\n")
    edited = installed_config.read_text()
    second = _run("install", root, config, env_extra=FAST)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "kept your edited" in second.stdout and "handd.yaml.new" in second.stdout
    assert installed_config.read_text() == edited
    assert (root / "etc" / "handd" / "handd.yaml.new").read_bytes() == config.read_bytes()

    # uninstall: the venv, the unit and the link go; the edited config stays
    gone = _run("uninstall", root, config)
    assert gone.returncode == 0, gone.stdout + gone.stderr
    assert not venv.exists() and not unit.exists() and not selftest.exists() and not rule.exists()
    assert not (unit.parent / "handd.service.d").exists()
    assert not (root / "usr" / "local" / "bin" / "handctl").exists()
    assert installed_config.read_text() == edited
    assert not (root / "etc" / "handd" / "handd.yaml.new").exists()
    assert "kept your edited" in gone.stdout

    purged = _run("uninstall", root, config, "--purge")
    assert purged.returncode == 0, purged.stdout + purged.stderr
    assert not (root / "etc" / "handd").exists()


@pytest.mark.slow
def test_unedited_config_is_replaced_and_removed(tmp_path: Path) -> None:
    """The pristine copy tells an unedited config apart: it is updated in place and removed on uninstall."""
    root = tmp_path / "root"
    config = tmp_path / "handd.yaml"
    config.write_text("control: {}\n")
    # A wheel built once from a copy of the sources (an in-tree build would write build/ into the checkout).
    sources = tmp_path / "src"
    sources.mkdir()
    shutil.copy(REPO / "pyproject.toml", sources)
    shutil.copytree(REPO / "handd", sources / "handd", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
         "-w", str(tmp_path / "dist"), str(sources)],
        check=True, capture_output=True, cwd=tmp_path,
    )  # fmt: skip
    wheel = {"HANDD_WHEEL": str(next((tmp_path / "dist").glob("handd-*.whl"))), **FAST}
    assert _run("install", root, config, env_extra=wheel).returncode == 0
    venv_python = root / "opt" / "handd" / "bin" / "python"
    code = "import handd.ops.ctl; print(handd.ops.ctl.__file__)"
    probe = subprocess.run(
        [str(venv_python), "-c", code], capture_output=True, text=True, cwd=tmp_path, env=CLEAN_ENV
    )
    assert probe.stdout.startswith(str(root / "opt" / "handd")), probe.stderr
    config.write_text("control: {max_clients: 4}\n")
    again = _run("install", root, config, env_extra=wheel)
    assert again.returncode == 0, again.stdout + again.stderr
    assert (root / "etc" / "handd" / "handd.yaml").read_text() == "control: {max_clients: 4}\n"
    assert not (root / "etc" / "handd" / "handd.yaml.new").exists()
    assert _run("uninstall", root, config).returncode == 0
    assert not (root / "etc" / "handd").exists()
    assert not (root / "opt" / "handd").exists()


def test_usage_and_refusal_without_root_or_destdir(tmp_path: Path) -> None:
    usage = subprocess.run(["bash", str(INSTALL_SH)], capture_output=True, text=True)
    assert usage.returncode == 2 and "usage" in usage.stderr
    if os.getuid() == 0:
        pytest.skip("the not-root refusal needs a non-root user")
    refused = subprocess.run(
        ["bash", str(INSTALL_SH), "install"],
        capture_output=True,
        text=True,
        env={**os.environ, "DESTDIR": ""},
    )
    assert refused.returncode == 1 and "run as root" in refused.stderr


def _make_dry_run(tmp_path: Path, target: str) -> str:
    """What `make TARGET` would run on a fresh clone (no .venv yet), without running it."""
    for name in ("Makefile", "pyproject.toml", "scripts/setup.sh", "scripts/demo.sh"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / name, tmp_path / name)
    done = subprocess.run(["make", "-n", target], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_the_demo_sets_up_the_runtime_only_and_the_tests_the_extras(tmp_path: Path) -> None:
    """Issue 16 items 2 and 9: `make demo` installs no training extra (1.7 GB it does not use); `make test`
    gets train and dev, and dev brings `wheel` (test_install builds a wheel without build isolation)."""
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    demo = _make_dry_run(tmp_path / "demo", "demo")
    assert "HANDD_EXTRAS= bash scripts/setup.sh" in demo and "train" not in demo, demo
    test = _make_dry_run(tmp_path / "test", "test")
    assert "HANDD_EXTRAS=train,dev bash scripts/setup.sh" in test, test
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("wheel") for d in extras["dev"])
    runtime = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in runtime if d.split(">")[0].split("=")[0].strip() in ("tensorflow", "ctranslate2")]
