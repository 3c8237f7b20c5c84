#!/usr/bin/env bash
# Run every benchmark and print its figures. Not part of CI: the machine is shared
# and timings are noisy, so the figures go into the issue's closing note instead.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-python}
echo "== real-time factor"
"$py" benchmarks/realtime_factor.py "$@"
echo "== control-loop timing, daemon vs bare loop; --minutes to shorten"
"$py" benchmarks/daemon_timing.py --minutes "${MINUTES:-10}"
echo "== daemon start-up: spawn to the loop running, to the run, to the API; and SIGINT to exit"
"$py" benchmarks/daemon_start.py --rounds "${START_ROUNDS:-10}"
echo "== the daemon's tick in process: hot, and with the loop's sleep between ticks, against a bare sleeping loop"
"$py" benchmarks/tick_cost.py --rounds "${TICK_ROUNDS:-3}"
echo "== replay of an hour at 1 kHz: index vs loading the file"
"$py" benchmarks/replay_index.py --minutes "${REPLAY_MINUTES:-60}"
echo "== dashboard: sample-to-browser latency, loop lateness with 0/1/3 browsers"
"$py" benchmarks/dashboard_latency.py
echo "== CAN path (ATI and CiA 404 sensors) vs sim path at 1 kHz and 500 Hz; frames through the stack"
"$py" benchmarks/can_path.py --seconds "${CAN_SECONDS:-40}" --rounds "${CAN_ROUNDS:-3}"
echo "== tune: the sweep on the shared tick vs the old numpy sweep, scenario-steps/s"
"$py" benchmarks/tune_sweep.py --rounds "${TUNE_ROUNDS:-3}"
echo "== recording: size per hour and encoding cost against the previous format"
"$py" benchmarks/recording_size.py --rounds "${RECORDING_ROUNDS:-5}"
echo "== E-stop request-to-state latency: quiet vs beside 50 telemetry sockets and 200 status requests in flight"
"$py" benchmarks/estop_latency.py --rounds "${ESTOP_ROUNDS:-3}"
