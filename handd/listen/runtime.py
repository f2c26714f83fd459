"""The TFLite runtime: which one loads here, and why none does.

handd runs its models on ai-edge-litert (or, where only that exists, the older tflite-runtime). Which
ai-edge-litert a Jetson can load depends on its C library, not on what pip picks: the aarch64 wheels are all
tagged manylinux_2_27, but from 2.1.6 on their shared libraries need GLIBC_2.34 and GLIBCXX_3.4.30 (read off
the wheels with ``readelf -V``; 2.1.0 still needed only GLIBC_2.30). JetPack 5 (Ubuntu 20.04) has glibc 2.31,
so pip installs a runtime there that fails at import. The installer checks glibc and installs
`OLDEST_LITERT` on such a system (scripts/install.sh, the same numbers); every shipped model must load on
it (tests/test_runtime.py).
"""

from __future__ import annotations

import importlib
import platform
from typing import Any

from handd.errors import ModelError

OLDEST_LITERT = "2.0.3"
"""The oldest ai-edge-litert handd supports: the one JetPack 5's glibc 2.31 can load."""
NEWER_LITERT_NEEDS_GLIBC = (2, 34)
"""The glibc ai-edge-litert needs from 2.1.6 on (the wheels pip picks for handd otherwise)."""
RUNTIMES = ("ai_edge_litert.interpreter", "tflite_runtime.interpreter")


def glibc_version() -> tuple[int, int] | None:
    """This process's glibc as (major, minor), or None on another C library."""
    name, version = platform.libc_ver()
    if name != "glibc" or not version:
        return None
    major, _, minor = version.partition(".")
    try:
        return int(major), int(minor.split(".")[0])
    except ValueError:
        return None


def litert_requirement(glibc: tuple[int, int] | None) -> str:
    """The pip requirement for ai-edge-litert on a system with this glibc ("" where the newest one loads)."""
    if glibc is not None and glibc < NEWER_LITERT_NEEDS_GLIBC:
        return f"ai-edge-litert=={OLDEST_LITERT}"
    return ""


def interpreter_module() -> Any:
    """The first TFLite runtime that imports; else a `ModelError` with each runtime's real ImportError."""
    failures = []
    for name in RUNTIMES:
        try:
            return importlib.import_module(name)
        except ImportError as error:
            failures.append(f"{name.split('.')[0]}: {error}")
    raise ModelError("runtime", "no TFLite runtime loads: " + "; ".join(failures) + _hint(failures))


def _hint(failures: list[str]) -> str:
    glibc = glibc_version()
    if any("GLIBC" in failure for failure in failures):
        have = f"glibc {glibc[0]}.{glibc[1]}" if glibc else "this C library"
        return (
            f". This system has {have}, older than that ai-edge-litert build needs: install the one for it, "
            f"`pip install '{litert_requirement(glibc) or 'ai-edge-litert==' + OLDEST_LITERT}'` "
            "(sudo make install does; docs/INSTALL.md, the support matrix)"
        )
    return ". Install ai-edge-litert (pip install ai-edge-litert), or tflite-runtime"
