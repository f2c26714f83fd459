"""The package layering (pyproject's [tool.importlinter] contracts) holds, and a violation fails the check."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
TRAINING_STACK = ("handd.learn", "tensorflow", "keras", "ctranslate2", "matplotlib", "tqdm")

needs_linter = pytest.mark.skipif(not LINT_IMPORTS.exists(), reason="import-linter is not installed")


def lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root,
        env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )


def copy_of_package(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    shutil.copytree(REPO / "handd", root / "handd", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", root / "pyproject.toml")
    return root


@needs_linter
def test_the_contracts_hold_on_the_package() -> None:
    result = lint_imports(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@needs_linter
@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        ("listen/features.py", "import handd.learn.train", "training stack"),
        ("hand/controller.py", "import handd.listen.trigger", "do not import each other"),
        ("ops/notify.py", "import handd.listen.capture", "do not import each other"),
        ("listen/classifier.py", "import tensorflow", "training stack"),
        ("hand/gestures.py", "import handd.daemon", "Layers"),
    ],
)
def test_a_violation_breaks_a_contract(tmp_path: Path, module: str, line: str, contract: str) -> None:
    root = copy_of_package(tmp_path)
    path = root / "handd" / module
    path.write_text(path.read_text() + f"\n{line}  # noqa\n")
    result = lint_imports(root)
    assert result.returncode != 0
    broken = [row for row in result.stdout.splitlines() if row.endswith("BROKEN")]
    assert any(contract in row for row in broken), result.stdout


def test_the_daemon_loads_no_training_module() -> None:
    code = (
        "import sys, handd.daemon, handd.cli, handd.ops.ctl; "
        f"print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in {TRAINING_STACK!r} "
        f"or m.startswith('handd.learn'))))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.split() == []
