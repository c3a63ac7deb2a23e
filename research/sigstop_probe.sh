#!/bin/sh
# A real 100 ms SIGSTOP of a realtime run (issue 24's table): epneu-run for 8 s, stopped at
# STOP_AFTER (default 4) s of wall time after its start for 0.1 s, then the log read back (research/sigstop_read.py).
# Usage: research/sigstop_probe.sh OUT.mcap [epneu-run args...]
out=$1; shift
.venv/bin/epneu-run "$@" --set loop.duration=8 --set record.path="$out" --quiet &
pid=$!
sleep "${STOP_AFTER:-4.0}"
kill -STOP $pid; sleep 0.1; kill -CONT $pid
wait $pid
