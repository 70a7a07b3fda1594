#!/bin/sh
# A fuzzing campaign: every harness in turn under atheris for SECONDS each (default 190),
# then its corpus minimized with libFuzzer -merge=1. JOBS (default 1) queues run side by
# side. Logs: $LOGS (default /tmp/sungate-fuzz-logs)/NAME.log and NAME.merge.log.
#   sh tests/fuzz/campaign.sh [SECONDS] [JOBS]
set -u
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
SECONDS_EACH=${1:-190}
JOBS=${2:-1}
LOGS=${LOGS:-/tmp/sungate-fuzz-logs}
mkdir -p "$LOGS"
# name:max_len, slow targets spread over the queues
TARGETS="mcap:2048 nmea:1024 session:1024 wit:512 lawicel:512 daq:512 daq_frames:512
uplink_messages:1024 uplink_frames:1024 alerts:512 api_tokens:256 cloud_params:256"
printf '%s\n' $TARGETS | xargs -P "$JOBS" -I{} sh -c '
  name=${1%%:*}; len=${1#*:}
  "$0" tests/fuzz/run_atheris.py "$name" -max_total_time="$2" -runs=100000000 \
      -max_len="$len" -print_final_stats=1 > "$3/$name.log" 2>&1
  rc=$?
  "$0" tests/fuzz/run_atheris.py "$name" --merge -max_len="$len" > "$3/$name.merge.log" 2>&1
  echo "$name: rc=$rc $(grep -E "^#[0-9]+.*DONE|Done [0-9]+ runs" "$3/$name.log" | tr "\n" " ")"
' "$PY" {} "$SECONDS_EACH" "$LOGS"
