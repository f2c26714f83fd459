"""The fault campaign (bench/faults.py, `make faults`) as part of the test suite: every probe of the matrix
must pass. Marked ``faults`` (and ``slow``: it starts about a dozen daemons); `-m "not faults"` skips it."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest

from bench import faults
from handd.daemon import claim_socket
from handd.errors import ControlError
from handd.hand.buslock import BusLock
from handd.ops.control import socket_lock_path

pytestmark = [pytest.mark.faults, pytest.mark.slow]


def test_every_probe_of_the_fault_matrix_passes(tmp_path: Path) -> None:
    results = faults.run(flood_s=5.0, soak_hours=0.01, work=tmp_path, progress=False)
    print(faults.table(results))
    failed = [f"{r.probe}: {r.observed}" for r in results if not r.passed]
    assert not failed, "\n".join(failed)
    assert len(results) >= 15


def test_the_in_process_probes_start_the_daemon_as_handd_run_does(tmp_path: Path) -> None:
    """The probes that run the daemon's Pipeline in this process go through `handd run`'s start-up
    (`handd.daemon.start_up`): the socket claimed and the board locked while they run, both let go after,
    and a socket another daemon holds refuses the probe instead of being raced."""
    folder = Path(tempfile.mkdtemp(prefix="hf", dir="/tmp"))  # short: Unix socket paths max 107 bytes
    try:
        sock = folder / "bus.sock"  # the bus-failure probe's
        [probe] = faults.bus_failure(folder)
        assert probe.passed, probe.observed
        locks = [socket_lock_path(sock), folder / "simulated-i2c-1-0x41.lock"]
        for lock in locks:
            assert lock.exists(), lock  # taken...
            BusLock.acquire(lock).release()  # ...and let go
        other = claim_socket(sock)  # another daemon starting on the probe's socket
        try:
            with pytest.raises(ControlError) as refused:
                faults.bus_failure(folder)
        finally:
            other.release()
        assert refused.value.code == "socket_in_use", refused.value
    finally:
        shutil.rmtree(folder, ignore_errors=True)
