#!/usr/bin/env bash
# Run every benchmark and print its figures. Not part of CI: the machine is shared
# and timings are noisy, so the figures go into the issue's closing note instead.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-python}
echo "== real-time factor (issue #2)"
"$py" benchmarks/realtime_factor.py "$@"
echo "== control-loop timing, daemon vs bare loop (issue #3); --minutes to shorten"
"$py" benchmarks/daemon_timing.py --minutes "${MINUTES:-10}"
echo "== replay of an hour at 1 kHz: index vs loading the file (issue #4)"
"$py" benchmarks/replay_index.py --minutes "${REPLAY_MINUTES:-60}"
echo "== dashboard: sample-to-browser latency, loop lateness with 0/1/3 browsers (issue #4)"
"$py" benchmarks/dashboard_latency.py
echo "== CAN path vs sim path at 1 kHz and 500 Hz; frames through the stack (issue #5)"
"$py" benchmarks/can_path.py --seconds "${CAN_SECONDS:-40}" --rounds "${CAN_ROUNDS:-3}"
echo "== tune: vectorised sweep vs the single-scenario simulator, scenario-steps/s (issue #6)"
"$py" benchmarks/tune_sweep.py --rounds "${TUNE_ROUNDS:-3}"
