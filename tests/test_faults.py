"""The fault campaign (bench/faults.py, `make faults`) as part of the test suite: every probe of the matrix
must pass. Marked ``faults`` (and ``slow``: it starts about a dozen daemons); `-m "not faults"` skips it."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import faults

pytestmark = [pytest.mark.faults, pytest.mark.slow]


def test_every_probe_of_the_fault_matrix_passes(tmp_path: Path) -> None:
    results = faults.run(flood_s=5.0, soak_hours=0.01, work=tmp_path, progress=False)
    print(faults.table(results))
    failed = [f"{r.probe}: {r.observed}" for r in results if not r.passed]
    assert not failed, "\n".join(failed)
    assert len(results) >= 15
