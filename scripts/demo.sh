#!/usr/bin/env bash
# `make demo`: the daemon on a looped recording with the simulated hand (etc/demo.yaml), driven for a while,
# inspected with handctl, then stopped with SIGTERM. Prints what the hand did.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=.venv/bin
seconds="${DEMO_SECONDS:-35}"
work=$(mktemp -d /tmp/handd-demo.XXXXXX)
socket="$work/control.sock"
log="$work/handd.jsonl"

echo "demo: handd run --config etc/demo.yaml (recording: demo/demo.wav, looped, real time; simulated LTC2605)"
"$bin/handd" run --config etc/demo.yaml --socket "$socket" >"$log" 2>"$work/stderr" &
pid=$!
trap 'kill -TERM $pid 2>/dev/null || true' EXIT
for _ in $(seq 50); do [ -S "$socket" ] && break; sleep 0.2; done
if ! [ -S "$socket" ]; then
    echo "demo: the daemon did not start:" >&2
    cat "$work/stderr" "$log" >&2
    exit 1
fi
"$bin/python" scripts/demo_view.py --follow "$log" --seconds "$((seconds / 2))"
echo
echo "demo: handctl status (halfway)"
"$bin/handctl" --socket "$socket" status
"$bin/python" scripts/demo_view.py --follow "$log" --seconds "$((seconds - seconds / 2))" --skip-seen
echo
echo "demo: SIGTERM"
kill -TERM "$pid"
wait "$pid" && status=0 || status=$?
trap - EXIT
"$bin/python" scripts/demo_view.py --summary "$log"
echo "demo: daemon exit status $status; full log: $log"
exit "$status"
