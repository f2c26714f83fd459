"""Subprocess for tests/test_capture.py: capture through the real PyAudio/PortAudio/ALSA stack.

Run with ``HOME`` pointing at a directory whose ``.asoundrc`` defines a ``file`` PCM whose ``infile`` is a
FIFO (see `test_capture.write_asoundrc`). This process feeds the FIFO from a thread and opens
`handd.listen.capture.PyAudioSource` on that device, so the samples travel through ALSA, PortAudio's callback
thread, the resampler and the bounded queue exactly as a microphone's would.

Why a FIFO and not a plain file: ALSA's ``null`` slave has no clock, so a plain infile is read as fast as
the CPU allows and, after its end, PortAudio keeps delivering stale buffers. With a FIFO the reader blocks
once the data is consumed, so nothing is produced that the bounded queue would have to drop. The whole
payload is written with one ``write`` into a pipe made big enough to hold it, so the reader never sees a
partial period (which the file plugin would pad with stale data). PortAudio's device probes open and close
the FIFO without reading; the payload stays in the pipe for the real stream.

Arguments: PAYLOAD (raw interleaved s16le), OUT (.npz written with the 16 kHz samples and the records),
then options. Exit status 0 when the expected number of samples arrived.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import fcntl
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def feed_fifo(fifo: Path, payload: bytes, done: threading.Event) -> None:
    """Write ``payload`` into the FIFO for whichever reader keeps it open; reopen if a reader left early."""
    while not done.is_set():
        fd = os.open(fifo, os.O_WRONLY)  # blocks until ALSA opens the infile
        try:
            size = fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, max(len(payload), 65536))
            if size < len(payload):
                raise SystemExit(f"pipe holds {size} bytes, payload needs {len(payload)}")
            written = os.write(fd, payload)
            if written != len(payload):
                raise SystemExit(f"short write into the FIFO: {written} of {len(payload)} bytes")
            done.wait()
            return
        except BrokenPipeError:
            continue  # the reader closed before we wrote: start over with the next reader
        finally:
            os.close(fd)


async def capture(args: argparse.Namespace, records: list[dict[str, Any]]) -> np.ndarray:
    from handd.listen.capture import CaptureSettings, PyAudioSource

    device: str | int = int(args.device) if args.device.isdigit() else args.device
    settings = CaptureSettings(
        device=device,
        device_rate_hz=args.rate,
        channels=args.channels,
        chunk_samples=args.chunk,
        queue_chunks=1000,
        retry_initial_s=0.05,
        retry_max_s=0.2,
        stall_timeout_s=30.0,
    )
    source = PyAudioSource(settings, emit=records.append)
    payload = Path(args.payload).read_bytes()
    done = threading.Event()
    fifo = Path(args.fifo)

    def start_feeder() -> None:
        if not fifo.exists():
            os.mkfifo(fifo)
        threading.Thread(target=feed_fifo, args=(fifo, payload, done), daemon=True).start()

    if not args.late:
        start_feeder()
    else:
        # The device is missing at first (its infile does not exist): wait for the retries, then plug it in.
        async def plug_in_later() -> None:
            while sum(r["event"] == "capture_retry" for r in records) < args.late:
                await asyncio.sleep(0.01)
            start_feeder()

        plug_task = asyncio.create_task(plug_in_later(), name="plug-in")
    chunks: list[np.ndarray] = []
    got = 0
    async for chunk in source.frames():
        chunks.append(chunk)
        got += chunk.shape[0]
        if got >= args.expect:
            break
    done.set()  # the writer closes: ALSA sees EOF and PortAudio's thread is no longer blocked
    source.close()
    if args.late:
        await plug_task
    return np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int16)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("payload")
    parser.add_argument("out")
    parser.add_argument("--fifo", required=True)
    parser.add_argument("--device", default="handd_test")
    parser.add_argument("--rate", type=int, default=16000)
    parser.add_argument("--channels", type=int, default=1)
    parser.add_argument("--chunk", type=int, default=1600)
    parser.add_argument("--expect", type=int, required=True, help="16 kHz samples to collect")
    parser.add_argument("--late", type=int, default=0, help="plug the device in after this many retries")
    args = parser.parse_args()
    records: list[dict[str, Any]] = []
    started = time.monotonic()
    try:
        samples = asyncio.run(asyncio.wait_for(capture(args, records), timeout=60.0))
    except TimeoutError:
        print(
            f"capture timed out after {time.monotonic() - started:.1f} s; records: {records}", file=sys.stderr
        )
        return 3
    except OSError as error:
        if error.errno == errno.EPERM:
            print(f"cannot set the pipe size: {error}", file=sys.stderr)
        raise
    np.savez(args.out, samples=samples, records=json.dumps(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
