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
