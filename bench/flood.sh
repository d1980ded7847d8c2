#!/usr/bin/env bash
# A garbage flood beside a real run: the learner's env steps/s with two actors (peer to
# peer, default segments), without and then with `polyc bench flood` publishing garbage
# on the run's transitions key from a third process for the whole run (random bytes, a
# valid header and checksum over a random body, a well-formed batch with a NaN, in
# turn). The figure is the learner's, as in bench/actors.sh: env steps between its first
# and last update over the wall time between them (metrics.jsonl). Prints a markdown
# table with the flood's rate and the learner's dropped_malformed count.
#
#   bench/flood.sh                      # STEPS=150000 BYTES=16384
set -euo pipefail
STEPS="${STEPS:-150000}"
BYTES="${BYTES:-16384}"
# shellcheck source=bench/common.sh
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"

measure() { # with_flood (0|1)
  local flood="$1" run="flood-$1" lport ep
  lport="$(port)"
  ep="tcp/127.0.0.1:$lport"
  # CPU seconds (user + system) of the learner: what decoding the garbage costs it.
  /usr/bin/time -f "%U %S" -o "$work/$run-learner.cpu" "$polyc" learner --run "$run" --runs-dir "$work" --listen "$ep" \
    --no-early-stop --max-env-steps "$STEPS" --critic-polish-updates 0 --certify-timeout-s 0 \
    > "$work/$run-learner.out" 2> "$work/$run-learner.log" &
  local lpid=$!
  pids+=($lpid)
  sleep 1
  local fpid=""
  if [ "$flood" = 1 ]; then
    "$polyc" bench flood --run "$run" --connect "$ep" --seconds 3600 --bytes "$BYTES" \
      > "$work/$run-flood.out" 2> "$work/$run-flood.log" &
    fpid=$!
    pids+=($fpid)
  fi
  for i in 1 2; do
    "$polyc" actor --run "$run" --worker "a$i" --connect "$ep" > /dev/null 2> "$work/$run-a$i.log" &
    pids+=($!)
  done
  wait "$lpid" || { echo "learner failed (flood $flood):" >&2; tail -5 "$work/$run-learner.log" >&2; return 1; }
  local rate="–"
  if [ -n "$fpid" ]; then
    kill -INT "$fpid" 2>/dev/null || true
    # The flooder's own rate: messages the learner's log counted over its wall time.
    rate="$(python3 - "$work/$run/metrics.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print(f"{rows[-1]['dropped_malformed'] / max(rows[-1]['wall_s'], 1e-9):,.0f} msgs/s")
PY
)"
  fi
  python3 - "$work/$run/metrics.jsonl" "$flood" "$rate" "$work/$run-learner.cpu" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
a, b = rows[0], rows[-1]
rate = (b["env_steps"] - a["env_steps"]) / max(b["wall_s"] - a["wall_s"], 1e-9)
cpu = sum(float(x) for x in open(sys.argv[4]).read().split()[:2])
print(f"| {'yes' if sys.argv[2] == '1' else 'no'} | {sys.argv[3]} | {len(rows)} | {b['env_steps']} | {rate:,.0f} | {b['wall_s']:.1f} | {cpu:.1f} | {b['dropped_malformed']} | {b['dropped_stale']} |")
PY
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  pids=()
  sleep 1
}

machine
echo "command: STEPS=$STEPS BYTES=$BYTES bench/flood.sh ($(cd "$root" && git rev-parse --short HEAD))"
echo
echo "| flood | garbage received by the learner | updates | env steps | env steps/s | learner wall s | learner CPU s | dropped_malformed | dropped_stale |"
echo "|---|---|---|---|---|---|---|---|---|"
measure 0
measure 1
