"""handd: speak to a prosthetic hand.

The package reads like the pipeline: capture -> trigger -> features -> classifier -> gestures ->
controller -> actuator, with the control socket, sd_notify and logging beside it.
"""

import os

# The feature's mel product is a (40 x 257) @ (257 x 98) matrix: OpenBLAS's thread pool makes it ~30x
# slower (0.46 ms -> 16 ms median here, bench/results/REPORT.md), and worse on a busy core. One thread,
# unless the user chose otherwise; it only takes effect when handd is imported before numpy.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
