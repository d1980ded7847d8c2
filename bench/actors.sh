#!/usr/bin/env bash
# Env steps/s of a distributed run with 1, 2 and 4 actors (each with the default segment,
# 2 envs × 1024 steps), peer to peer (actors connect to the learner) and over a router,
# all as separate `polyc` processes on this machine. The figure is the learner's: env
# steps received between its first and last update over the wall time between them
# (metrics.jsonl), so start-up is not counted. No certifier: this measures collection and
# training only. Prints a markdown table.
#
#   bench/actors.sh                    # ACTORS="1 2 4", STEPS=150000
#   ACTORS="1 2" STEPS=60000 bench/actors.sh
set -euo pipefail
ACTORS="${ACTORS:-1 2 4}"
STEPS="${STEPS:-150000}"
# shellcheck source=bench/common.sh
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"

measure() { # topology n_actors
  local topo="$1" n="$2" run="bench-$1-$2" lport rport ep
  lport="$(port)"
  local learner_net=(--listen "tcp/127.0.0.1:$lport")
  ep="tcp/127.0.0.1:$lport"
  if [ "$topo" = router ]; then
    rport="$(port)"
    "$polyc" router --listen "tcp/127.0.0.1:$rport" --rest-http-port none > "$work/$run-router.log" 2>&1 &
    pids+=($!)
    ep="tcp/127.0.0.1:$rport"
    learner_net=(--connect "$ep")
    sleep 1
  fi
  "$polyc" learner --run "$run" --runs-dir "$work" "${learner_net[@]}" \
    --no-early-stop --max-env-steps "$STEPS" --critic-polish-updates 0 --certify-timeout-s 0 \
    > "$work/$run-learner.out" 2> "$work/$run-learner.log" &
  local lpid=$!
  pids+=($lpid)
  sleep 1
  for i in $(seq 1 "$n"); do
    "$polyc" actor --run "$run" --worker "a$i" --connect "$ep" > /dev/null 2> "$work/$run-a$i.log" &
    pids+=($!)
  done
  wait "$lpid" || { echo "learner failed ($topo, $n actors):" >&2; tail -5 "$work/$run-learner.log" >&2; return 1; }
  python3 - "$work/$run/metrics.jsonl" "$topo" "$n" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
a, b = rows[0], rows[-1]
rate = (b["env_steps"] - a["env_steps"]) / max(b["wall_s"] - a["wall_s"], 1e-9)
print(f"| {sys.argv[2]} | {sys.argv[3]} | {len(rows)} | {b['env_steps']} | {rate:,.0f} | {b['dropped_stale']} |")
PY
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  pids=()
  sleep 1
}

machine
echo "command: ACTORS=\"$ACTORS\" STEPS=$STEPS bench/actors.sh"
echo
echo "| topology | actors | updates | env steps | env steps/s (learner, first→last update) | stale batches dropped |"
echo "|---|---|---|---|---|---|"
for topo in p2p router; do
  for n in $ACTORS; do
    measure "$topo" "$n"
  done
done
