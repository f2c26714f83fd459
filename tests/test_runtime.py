"""The TFLite runtime: the JetPack 5 pin, the real ImportError, every shipped model on the oldest runtime."""

from __future__ import annotations

import importlib.abc
import json
import os
import re
import subprocess
import sys
import tomllib
from collections.abc import Sequence
from importlib.machinery import ModuleSpec
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from handd.errors import ModelError
from handd.listen import runtime
from handd.listen.classifier import LABELS

REPO = Path(__file__).resolve().parent.parent
MODELS = sorted((REPO / "models").glob("*.tflite"))
# The labelled fixture clips (five_felix_3.wav ...), not the broken files kept for the error tests.
CLIPS = sorted(p for p in (REPO / "tests" / "data").glob("*.wav") if p.stem.split("_")[0] in LABELS)

# What runs in a separate interpreter: every shipped model loaded and invoked. A keyword model (sidecar
# handd-model/1) goes through Classifier on every labelled fixture clip; any other model (the speaker
# encoder) through the bare interpreter on a fixed pseudo-random input of its own shape and type.
CLASSIFY_ALL = """
import json, sys
import importlib.metadata
from pathlib import Path
import numpy as np
from handd.listen import runtime, wavfile
from handd.listen.classifier import SIDECAR_FORMAT, Classifier, make_interpreter
print(json.dumps({"runtime": importlib.metadata.version("ai-edge-litert"),
                  "module": runtime.interpreter_module().__file__}))
for model_path in sys.argv[2].split(","):
    if json.loads(Path(model_path).with_suffix(".json").read_text()).get("format") == SIDECAR_FORMAT:
        model = Classifier.load(model_path)
        for clip in sys.argv[1].split(","):
            p = model.classify(wavfile.one_second(wavfile.read(clip)))
            print(json.dumps({"model": model_path, "clip": clip, "label": p.label, "scores": p.scores}))
        continue
    interpreter = make_interpreter(Path(model_path))
    rng = np.random.default_rng(0)
    for detail in interpreter.get_input_details():
        shape, dtype = [int(d) for d in detail["shape"]], np.dtype(detail["dtype"])
        values = rng.random(shape) if dtype.kind == "f" else rng.integers(-100, 100, shape)
        interpreter.set_tensor(detail["index"], values.astype(dtype))
    interpreter.invoke()
    outputs = [interpreter.get_tensor(d["index"]).astype(float).ravel().tolist()
               for d in interpreter.get_output_details()]
    print(json.dumps({"model": model_path, "clip": None, "label": None, "outputs": outputs}))
"""


def test_the_runtime_follows_glibc() -> None:
    assert runtime.litert_requirement((2, 31)) == f"ai-edge-litert=={runtime.OLDEST_LITERT}"  # JetPack 5
    assert runtime.litert_requirement((2, 33)) == f"ai-edge-litert=={runtime.OLDEST_LITERT}"
    assert runtime.litert_requirement((2, 35)) == ""  # JetPack 6 (Ubuntu 22.04)
    assert runtime.litert_requirement((2, 36)) == ""  # Debian 12
    assert runtime.litert_requirement(None) == ""


def test_the_installer_pyproject_and_module_agree_on_the_oldest_runtime() -> None:
    install = (REPO / "scripts" / "install.sh").read_text()
    assert f'oldest_litert="{runtime.OLDEST_LITERT}"' in install
    major, minor = runtime.NEWER_LITERT_NEEDS_GLIBC
    assert f'litert_needs_glibc="{major}.{minor}"' in install
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    (litert,) = [d for d in dependencies if d.startswith("ai-edge-litert")]
    assert re.match(rf"ai-edge-litert>={re.escape(runtime.OLDEST_LITERT)}\b", litert), litert


class _Refuse(importlib.abc.MetaPathFinder):
    """Makes both runtimes fail at import as a too-new wheel does on glibc 2.31."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if fullname.split(".")[0] in ("ai_edge_litert", "tflite_runtime"):
            raise ImportError(
                f"/lib/aarch64-linux-gnu/libc.so.6: version `GLIBC_2.34' not found (required by {fullname})"
            )
        return None


def test_no_runtime_error_shows_the_real_import_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(sys.modules):
        if name.split(".")[0] in ("ai_edge_litert", "tflite_runtime"):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [_Refuse(), *sys.meta_path])
    with pytest.raises(ModelError) as caught:
        runtime.interpreter_module()
    message = str(caught.value)
    assert "ai_edge_litert: /lib/aarch64-linux-gnu/libc.so.6: version `GLIBC_2.34' not found" in message
    assert "tflite_runtime:" in message
    assert f"ai-edge-litert=={runtime.OLDEST_LITERT}" in message and "support matrix" in message


def _oldest_runtime_dir() -> Path:
    """ai-edge-litert OLDEST_LITERT unpacked once into the user's cache (pip --target, from the index)."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "handd" / "runtimes"
    target = cache / f"ai-edge-litert-{runtime.OLDEST_LITERT}"
    if not (target / ".complete").exists():
        partial = target.with_suffix(".partial")
        subprocess.run(["rm", "-rf", str(partial)], check=True)
        result = subprocess.run(
            [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-deps",
             "--target", str(partial), f"ai-edge-litert=={runtime.OLDEST_LITERT}"],
            capture_output=True, text=True, timeout=900,
        )  # fmt: skip
        assert result.returncode == 0, result.stdout + result.stderr
        (partial / ".complete").touch()
        subprocess.run(["rm", "-rf", str(target)], check=True)
        partial.rename(target)
    return target


def _classify_all(extra_path: Path | None) -> list[dict[str, object]]:
    path = [str(REPO)] if extra_path is None else [str(extra_path), str(REPO)]
    result = subprocess.run(
        [sys.executable, "-c", CLASSIFY_ALL, ",".join(map(str, CLIPS)), ",".join(map(str, MODELS))],
        capture_output=True, text=True, timeout=600, cwd=REPO,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(path)},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in result.stdout.splitlines()]


@pytest.mark.slow
@pytest.mark.skipif(not MODELS, reason="no models/*.tflite")
def test_every_shipped_model_loads_on_the_oldest_runtime() -> None:
    """Every model in models/ (a new one too) loads on OLDEST_LITERT and gives the newest runtime's answers.

    A keyword model's outputs are int8: one quantization step (1/256) is the most two runtimes' kernels may
    differ by; a float model's agree to rounding.
    """
    oldest = _classify_all(_oldest_runtime_dir())
    newest = _classify_all(None)
    assert oldest[0]["runtime"] == runtime.OLDEST_LITERT, oldest[0]
    assert newest[0]["runtime"] != runtime.OLDEST_LITERT, "the test venv should have a newer runtime"
    assert {r["model"] for r in oldest[1:]} == {str(m) for m in MODELS}
    assert len(oldest) == len(newest)
    for old, new in zip(oldest[1:], newest[1:], strict=True):
        assert (old["model"], old["clip"], old["label"]) == (new["model"], new["clip"], new["label"])
        if "scores" in new:
            old_scores, new_scores = old["scores"], new["scores"]
            assert isinstance(old_scores, dict) and isinstance(new_scores, dict)
            worst = max(abs(old_scores[k] - new_scores[k]) for k in new_scores)
            assert worst <= 1 / 256 + 1e-4, (old, new)
        else:  # a float model: the two runtimes' kernels agree to float rounding
            for a, b in zip(old["outputs"], new["outputs"], strict=True):  # type: ignore[call-overload]
                assert np.allclose(a, b, rtol=1e-3, atol=1e-5), old["model"]
