"""handd's benchmarks: `python -m bench.run` (``make bench``) and `python -m bench.report` (``make report``).

    common.py        machine description, the labelled clips (speaker-disjoint test split), metrics, tables
    stages.py        per-stage cost per window of each model's length (resample, feature, invoke, decision)
    peers.py         handd, PocketSphinx 5 (keyword spotting, grammar) and Whisper tiny.en on the same clips
    daemon_bench.py  the whole daemon (`handd replay`) on a 10-minute recording, and `handd eval stream`
    report.py        bench/results/REPORT.md with the tables and the plots
    run.py           all of the above, in that order

Benchmarks measure; they do not assert. Everything they print is also written to ``bench/results/`` as JSON,
and every table names the machine and the data it came from.
"""

# handd first: importing it chooses numpy's OpenBLAS thread count (handd/__init__.py), which only works
# before numpy loads; so the benchmarks run with the setting the daemon runs with.
import handd  # noqa: F401
